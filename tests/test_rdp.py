"""RDP, the slow-fast diffusion baseline: its tactile PCA, tokenizer, latent diffusion, losses and windows."""
from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.distributions import Normal, kl_divergence

import retouch_rl.data
from retouch_rl.baseline_signals import RDPKeys
from retouch_rl.data import write_synthetic_dataset
from retouch_rl.data.rdp_windows import RDPWindows, tactile_frames
from retouch_rl.data.window_sampler import WindowIndex, WindowSampler
from retouch_rl.modules.rdp import RDPConfig, RDPPolicy
from retouch_rl.modules.tactile_pca import TactilePCA, fit_tactile_pca
from retouch_rl.objectives.rdp_loss import AsymmetricTokenizerLoss, LatentDiffusionLoss, RDPLoss, latent_stats
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

pytest.importorskip("diffusers")  # the LDP's schedulers: the ``baselines`` extra (in ``dev``)


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("rdp") / "demos"
    return write_synthetic_dataset(root, num_episodes=6, image_size=16, min_length=24, max_length=30, seed=3)


@pytest.fixture(scope="module")
def windows(demos):
    return RDPWindows(demos)


@pytest.fixture(scope="module")
def pca(demos) -> TactilePCA:
    return fit_tactile_pca(tactile_frames(demos))


def _policy(windows, pca, **overrides) -> RDPPolicy:
    torch.manual_seed(0)
    cfg = RDPConfig.preset("tiny", num_tasks=len(windows.dataset.meta.tasks), **overrides)
    policy = RDPPolicy(cfg, windows.dataset.layout)
    policy.set_pca(pca)
    policy.set_normalization(windows.dataset.stats)
    return policy


def _fitted(windows, pca, **overrides) -> RDPPolicy:
    policy = _policy(windows, pca, **overrides)
    policy.set_latent_normalization(latent_stats(policy, windows.action_chunk_batches("train")))
    return policy


def _batch(windows, starts=(0, 5, 17, 23)):
    episodes = [i % len(windows.dataset) for i in range(len(starts))]
    return windows.read(episodes, list(starts))


def _observation(td):
    return td.select(Keys.IMAGES, Keys.TASK_ID, Keys.PROPRIO, Keys.TACTILE)


# --- tactile PCA ------------------------------------------------------------------------------
def test_pca_recovers_a_planted_low_rank_basis_and_projects_directly():
    g = torch.Generator().manual_seed(0)
    fingers, taxels, rank, n = 5, 120, 3, 400
    basis = torch.linalg.qr(torch.randn(fingers, 3 * taxels, rank, generator=g)).Q.transpose(1, 2)  # (F, r, 360)
    scales = torch.tensor([3.0, 2.0, 1.0])
    coeffs = torch.randn(n, fingers, rank, generator=g) * scales
    offset = torch.randn(fingers, 3 * taxels, generator=g)
    flat = offset + torch.einsum("nfr,frw->nfw", coeffs, basis) + 1e-3 * torch.randn(n, fingers, 3 * taxels, generator=g)
    frames = flat.unflatten(-1, (taxels, 3))
    pca = fit_tactile_pca([frames], dim=5)
    # The planted structure explains everything; the top 3 components span the planted basis.
    assert (pca.explained_variance() > 0.999).all()
    assert (pca.explained_variance_ratio[:, 3:] < 1e-4).all()
    top = pca.components[:, :rank]
    torch.testing.assert_close(top.transpose(1, 2) @ top, basis.transpose(1, 2) @ basis, atol=1e-3, rtol=0)
    torch.testing.assert_close(pca.component_std[:, :rank], scales.expand(fingers, -1), atol=0.25, rtol=0)
    # transform is the direct projection of the centred, flattened finger vectors.
    direct = torch.stack([(flat[:, f] - flat[:, f].mean(0)) @ pca.components[f].T for f in range(fingers)], 1)
    torch.testing.assert_close(pca.transform(frames), direct, atol=1e-3, rtol=1e-4)
    assert pca.embed(frames).shape == (n, fingers * 5)
    torch.testing.assert_close(pca.embed(frames)[:, :rank].std(0), torch.ones(rank), atol=0.05, rtol=0)
    # Deterministic: the frames in another order give the same basis, signs included.
    again = fit_tactile_pca(frames[torch.randperm(n, generator=g)].split(64), dim=5)  # streamed, another order
    torch.testing.assert_close(again.components[:, :rank], top, atol=1e-4, rtol=0)
    assert "explain" in pca.report()


def test_pca_refuses_bad_inputs():
    frames = torch.randn(8, 5, 120, 3)
    with pytest.raises(ValueError, match=r"tactile pca dim: expected 1 <= dim <= 360"):
        fit_tactile_pca([frames], dim=361)
    with pytest.raises(ValueError, match="tactile frames: expected shape"):
        fit_tactile_pca([torch.randn(8, 5, 120)])
    with pytest.raises(ValueError, match=r"tactile frames: expected an iterable of \(n, F, N, 3\) tensors, got one tensor"):
        fit_tactile_pca(frames)
    with pytest.raises(ValueError, match="tactile frames: expected at least one"):
        fit_tactile_pca([])
    unfitted = RDPPolicy(RDPConfig.preset("tiny", num_tasks=3)).pca
    with pytest.raises(ValueError, match="tactile pca: not fitted"):
        unfitted.transform(frames)


# --- windows ----------------------------------------------------------------------------------
def test_the_data_layer_imports_no_model_code():
    # data flows into the model: retouch_rl/data/ must run (and be tested) without retouch_rl/modules/.
    offenders = []
    for path in sorted(Path(retouch_rl.data.__file__).parent.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                name = "." * node.level + (node.module or "")
                names = [name] + [f"{name}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            if any(n.startswith(("..modules", "retouch_rl.modules")) for n in names):
                offenders.append(f"{path.name}:{node.lineno}")
    assert offenders == []


def test_tactile_frames_stream_the_training_split_into_the_same_pca(demos):
    train = demos.split.ids("train")
    assert 0 < len(train) < len(demos)  # the other split's frames must be left out
    batches = list(tactile_frames(demos, batch=7))
    assert all(b.dtype == torch.float32 and b.shape[0] <= 7 and b.shape[1:] == (5, 120, 3) for b in batches)
    every = torch.cat([torch.from_numpy(np.array(demos.arrays(i)["tactile"], dtype=np.float32)) for i in train])
    torch.testing.assert_close(torch.cat(batches), every)
    streamed, whole = fit_tactile_pca(batches), fit_tactile_pca([every])
    torch.testing.assert_close(streamed.components, whole.components, atol=1e-5, rtol=0)
    torch.testing.assert_close(streamed.mean, whole.mean)
    with pytest.raises(ValueError, match="split: expected 'train' or 'test', got 'nope'"):
        tactile_frames(demos, "nope")


def test_windows_hold_the_raw_chunk_frames_and_the_observation_at_t(windows):
    ds = windows.dataset
    maps, last = ds.arrays(0), ds.episodes[0].length - 1
    td = windows.read([0, 0], [3, last - 4])
    tactile = torch.from_numpy(np.array(maps["tactile"]))
    idx = [*range(last - 4, last + 1)] + [last] * 11  # past the end the last frame repeats
    assert td[RDPKeys.TACTILE_CHUNK].shape == (2, HORIZON, 5, 120, 3)
    torch.testing.assert_close(td[RDPKeys.TACTILE_CHUNK][1], tactile[idx])
    torch.testing.assert_close(td[RDPKeys.TACTILE_CHUNK][0], tactile[3:19])
    torch.testing.assert_close(td[Keys.TACTILE][0], tactile[3])
    assert td[Keys.ACTION_MASK][1].tolist() == [True] * 5 + [False] * 11
    torch.testing.assert_close(td[Keys.ACTION_CHUNK][1], torch.from_numpy(np.array(maps["action"]))[idx])


# --- the Asymmetric Tokenizer -----------------------------------------------------------------
def test_tokenizer_kl_and_l1_terms_equal_direct_computations(windows, pca):
    policy = _policy(windows, pca)
    loss = AsymmetricTokenizerLoss(policy, seed=7)
    td = _batch(windows, starts=(0, 12, 23, 26))  # the last windows run past their episodes' ends
    mask = td[Keys.ACTION_MASK]
    assert not mask.all()
    with torch.no_grad():
        out = loss(td)
        actions = policy.normalize_actions(td[Keys.ACTION_CHUNK])
        mu, log_var = policy.tokenizer.encode(actions)
        kl = kl_divergence(Normal(mu, (0.5 * log_var).exp()), Normal(0.0, 1.0)).sum((1, 2)).mean()
        z = mu + (0.5 * log_var).exp() * torch.randn(mu.shape, generator=torch.Generator().manual_seed(7))
        frames = td[RDPKeys.TACTILE_CHUNK].flatten(-2) - policy.pca.mean  # (B, 16, F, 3N), centred per finger
        touch = torch.einsum("bsfw,fdw->bsfd", frames, policy.pca.components) / policy.pca.component_std
        decoded = policy.tokenizer.decode(z, touch.flatten(-2))
    torch.testing.assert_close(out["kl"], kl)
    torch.testing.assert_close(out["loss_kl"], 1e-6 * kl)
    direct = torch.stack([(decoded[i, j] - actions[i, j]).abs().mean()
                          for i in range(4) for j in range(HORIZON) if mask[i, j]]).mean()
    torch.testing.assert_close(out["loss_action"], direct)


def test_decoder_actions_react_to_touch_with_the_latent_fixed(windows, pca):
    policy = _policy(windows, pca).eval()
    td = _batch(windows)
    touch = policy.pca.embed(td[RDPKeys.TACTILE_CHUNK])  # (B, 16, F * D)
    latent = torch.randn(4, policy.cfg.latent_steps, policy.cfg.latent_channels, generator=torch.Generator().manual_seed(1))
    pressed = touch.clone()
    pressed[:, 8:] += 2.0  # contact from step 8 on; the latent is unchanged
    with torch.no_grad():
        base, other = policy.tokenizer.decode(latent, touch), policy.tokenizer.decode(latent, pressed)
    torch.testing.assert_close(other[:, :8], base[:, :8])  # causal: earlier actions cannot see later touch
    assert (other[:, 8:] - base[:, 8:]).abs().amin(-1).amin(-1).min() > 1e-4  # every later step reacts


def test_fast_steps_replay_the_whole_chunk_decode_from_raw_frames(windows, pca):
    policy = _fitted(windows, pca).eval()
    ds = windows.dataset
    frames = torch.from_numpy(np.array(ds.arrays(1)["tactile"][:HORIZON]))  # (16, F, N, 3)
    td = _observation(_batch(windows, starts=(0, 0)))
    policy.slow_step(td, torch.Generator().manual_seed(0))
    actions = []
    for k in range(HORIZON):
        td.set(Keys.TACTILE, frames[k].expand(2, -1, -1, -1).clone())
        actions.append(policy.fast_step(td)[Keys.ACTION])
    assert td[Keys.PHASE].tolist() == [HORIZON, HORIZON]
    with torch.no_grad():
        whole = policy.tokenizer.decode(td[RDPKeys.LATENT], policy.pca.embed(frames).expand(2, -1, -1))
    torch.testing.assert_close(torch.stack(actions, 1), policy.denormalize_actions(whole), atol=1e-5, rtol=1e-5)
    with pytest.raises(ValueError, match=r"policy/phase: expected steps in \[0, 16\)"):
        policy.fast_step(td)


# --- the Latent Diffusion Policy --------------------------------------------------------------
def test_ldp_loss_equals_a_direct_noise_mse_and_leaves_the_tokenizer_frozen(windows, pca):
    policy = _fitted(windows, pca)
    loss = LatentDiffusionLoss(policy, seed=5)
    td = _batch(windows)
    out = loss(td)
    out["loss_diffusion"].backward()
    assert all(p.grad is None for p in policy.parameter_groups()["tokenizer"])  # the AT stays frozen
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameter_groups()["diffusion"])
    ldp = policy.diffusion
    with torch.no_grad():
        mu, _ = policy.tokenizer.encode(policy.normalize_actions(td[Keys.ACTION_CHUNK]))
        x0 = (mu - ldp.latent_mean) / ldp.latent_std
        g = torch.Generator().manual_seed(5)
        t = torch.randint(0, policy.cfg.train_timesteps, (4,), generator=g)
        eps = torch.randn(x0.shape, generator=g)
        noisy = ldp.train_scheduler.add_noise(x0, eps, t)
        a = ldp.train_scheduler.alphas_cumprod[t][:, None, None]
        torch.testing.assert_close(noisy, a.sqrt() * x0 + (1 - a).sqrt() * eps)
        direct = (ldp.unet(noisy, t, policy.observation(td)) - eps).pow(2).mean()
    torch.testing.assert_close(out["loss_diffusion"].detach(), direct)


def test_sampling_is_deterministic_by_seed(windows, pca):
    policy = _fitted(windows, pca).eval()
    obs = _observation(_batch(windows))

    def latent(seed: int) -> torch.Tensor:
        return policy.slow_step(obs.clone(), torch.Generator().manual_seed(seed))[RDPKeys.LATENT]

    torch.testing.assert_close(latent(3), latent(3), atol=0, rtol=0)
    assert (latent(3) - latent(4)).abs().max() > 1e-3
    ddpm = _fitted(windows, pca, sampler="ddpm").eval()
    first = ddpm.slow_step(obs.clone(), torch.Generator().manual_seed(3))[RDPKeys.LATENT]
    torch.testing.assert_close(ddpm.slow_step(obs.clone(), torch.Generator().manual_seed(3))[RDPKeys.LATENT], first,
                               atol=0, rtol=0)


def test_the_latent_is_refreshed_every_slow_every_steps(windows, pca, monkeypatch):
    policy = _fitted(windows, pca).eval()
    calls = []
    sample = policy.diffusion.sample
    monkeypatch.setattr(policy.diffusion, "sample", lambda cond, g=None: calls.append(cond.shape[0]) or sample(cond, g))
    td = _observation(_batch(windows, starts=(0, 5)))
    phases = []
    for _ in range(2 * policy.cfg.slow_every + 1):
        td = policy(td)
        phases.append(td[Keys.PHASE][0].item())
    assert calls == [2, 2, 2]  # steps 0, 13 and 26
    assert phases == [*range(1, 14), *range(1, 14), 1]
    assert td[Keys.ACTION].shape == (2, STATE_DIM)
    # Envs out of step: only the due env gets a new latent.
    calls.clear()
    td.set(Keys.PHASE, torch.tensor([policy.cfg.slow_every, 4]))
    held = td[RDPKeys.LATENT].clone()
    td = policy(td)
    assert calls == [1] and td[Keys.PHASE].tolist() == [1, 5]
    torch.testing.assert_close(td[RDPKeys.LATENT][1], held[1])
    assert (td[RDPKeys.LATENT][0] - held[0]).abs().max() > 1e-4


def test_config_and_policy_refuse_bad_values(windows, pca):
    with pytest.raises(ValueError, match=r"rdp.slow_every: expected <= the horizon 16"):
        RDPConfig.preset("tiny", slow_every=17)
    with pytest.raises(ValueError, match=r"rdp.down_dims: expected 1 or more levels"):
        RDPConfig.preset("tiny", down_dims=(16, 32, 64, 128))
    with pytest.raises(ValueError, match=r"rdp.n_groups: expected a divisor"):
        RDPConfig.preset("tiny", n_groups=5)
    policy = _policy(windows, pca)
    with pytest.raises(ValueError, match="rdp latent normalization: not set"):
        LatentDiffusionLoss(policy)(_batch(windows))
    with pytest.raises(ValueError, match=r"tactile: missing, expected shape \(B, 5, 120, 3\)"):
        policy.touch_embedding(_batch(windows).exclude(Keys.TACTILE))


def test_config_round_trips_through_its_stored_form_and_names_its_tasks():
    cfg = RDPConfig.preset("tiny", num_tasks=2, tasks=["ButtonPress", "SpongeWipe"])
    assert cfg.tasks == ("ButtonPress", "SpongeWipe") and cfg.task_names == cfg.tasks
    assert RDPConfig.from_stored({**cfg.to_dict(), "family": "rdp"}) == cfg
    assert len(RDPConfig.preset("tiny").task_names) == 7  # no names stored: the built-in tasks
    with pytest.raises(ValueError, match=r"rdp.tasks: expected num_tasks=3 names \(or none\)"):
        RDPConfig.preset("tiny", num_tasks=3, tasks=("ButtonPress",))
    with pytest.raises(ValueError, match=r"rdp config: unknown fields \['dim'\]"):
        RDPConfig.from_stored({**cfg.to_dict(), "dim": 8})


def test_rdp_loss_is_the_loss_of_the_policys_stage(windows, pca):
    policy = _policy(windows, pca)
    loss, td = RDPLoss(policy, seed=3), _batch(windows)
    first = loss(td)
    assert sorted(k for k in first.keys() if k.startswith("loss_")) == ["loss_action", "loss_kl"]
    assert first["stage"].item() == 1.0
    policy.enter_diffusion_stage(latent_stats(policy, windows.action_chunk_batches("train")))
    second = loss(td)
    assert sorted(k for k in second.keys() if k.startswith("loss_")) == ["loss_diffusion"]
    assert int(policy.stage) == 2 and second["stage"].item() == 2.0
    torch.testing.assert_close(second["loss_diffusion"], LatentDiffusionLoss(policy, seed=4)(td)["loss_diffusion"])
    policy.stage.fill_(3)
    with pytest.raises(ValueError, match="rdp stage: expected 1 or 2, got 3"):
        loss(td)


# --- training ---------------------------------------------------------------------------------
def _sampler(windows, batch_size: int = 16) -> WindowSampler:
    index = WindowIndex.build(windows.dataset, windows.dataset.split.ids("train"))
    return WindowSampler(index, batch_size=batch_size, seed=0)


def test_tiny_tokenizer_trains_on_a_synthetic_dataset(windows, pca):
    policy = _policy(windows, pca).train()
    loss, sampler = AsymmetricTokenizerLoss(policy, seed=1), _sampler(windows)
    opt = torch.optim.AdamW(policy.parameter_groups()["tokenizer"], lr=1e-2)
    losses = []
    for k in range(40):
        out = loss(windows.batch(sampler, k))
        opt.zero_grad()
        (out["loss_action"] + out["loss_kl"]).backward()
        opt.step()
        losses.append(out["loss_action"].item())
    assert np.mean(losses[-5:]) < 0.4 * np.mean(losses[:3]), losses


def test_tiny_latent_diffusion_trains_on_a_synthetic_dataset(windows, pca):
    # The AT is left at its initialization here: stage 2 only needs a fixed map from chunks to latents.
    policy = _fitted(windows, pca).train()
    sampler = _sampler(windows, batch_size=32)
    probe = windows.batch(_sampler(windows), 1000)

    def probe_loss() -> float:  # the same windows, steps and noise every time
        with torch.no_grad():
            return LatentDiffusionLoss(policy, seed=9)(probe)["loss_diffusion"].item()

    before, loss = probe_loss(), LatentDiffusionLoss(policy, seed=1)
    opt = torch.optim.AdamW(policy.parameter_groups()["diffusion"], lr=3e-3)
    for k in range(40):
        out = loss(windows.batch(sampler, k))
        opt.zero_grad()
        out["loss_diffusion"].backward()
        opt.step()
    # Noise prediction learns slowly (1.11 -> 0.77 here); a model that did not learn stays near 1.1.
    assert probe_loss() < 0.8 * before, (before, probe_loss())


def test_checkpoint_restores_the_pca_and_latent_statistics(windows, pca, tmp_path):
    policy = _fitted(windows, pca).eval()
    torch.save(policy.state_dict(), tmp_path / "rdp.pt")
    fresh = RDPPolicy(policy.cfg, windows.dataset.layout).eval()
    fresh.load_state_dict(torch.load(tmp_path / "rdp.pt", weights_only=True))
    assert bool(fresh.pca.fitted) and bool(fresh.diffusion.latent_fitted)
    obs = _observation(_batch(windows))
    first = policy(policy.slow_step(obs.clone(), torch.Generator().manual_seed(2)))[Keys.ACTION]
    again = fresh(fresh.slow_step(obs.clone(), torch.Generator().manual_seed(2)))[Keys.ACTION]
    torch.testing.assert_close(again, first, atol=0, rtol=0)
