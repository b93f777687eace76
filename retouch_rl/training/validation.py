"""Offline validation of a ReTouch policy on held-out chunks: the deployed FAE's actions and its
latents against the HAE's, at offset 0 and at each refinement offset (App. C.3) [SPEC 8].

``diagnose_batch`` gives per-sample metrics of One-shot (offset-0 latents kept) and ReTouch
(recursively refined latents) refinement; ``validation_metrics`` averages the ReTouch ones over
fixed held-out batches for the training loop (``eval/fae_mse``, ``eval/latent_cos`` and their
``@<offset>`` versions); ``start_metrics`` asks whether the policy reads the scene at all. ``retouch-rl diagnose-refinement`` builds its table on the same functions.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from retouch_rl.modules.masked_mean import masked_mean
from retouch_rl.modules.policy import ReTouchPolicy
from retouch_rl.modules.refinement import carried_prefix_length
from retouch_rl.schema import ARM_DOF, HORIZON, REFINE_OFFSETS, STATE_DIM, Keys

JOINTS = {"all": slice(0, STATE_DIM), "arm": slice(0, ARM_DOF), "hand": slice(ARM_DOF, STATE_DIM)}
SAME_START = 1e-8  # rad^2: first chunks spread less than this start alike (no scene to read)


def hae_targets(policy: ReTouchPolicy, td, context) -> torch.Tensor:
    """(B, S, D) HAE states at the future-tactile positions, at the alignment layer (S = 20 for five fingers)."""
    hae = policy.hae
    state = policy.normalize_state(td.get(Keys.PROPRIO))
    slots = hae.tactile.future_tokens(td.get(Keys.FUTURE_TACTILE))
    latents, _ = hae.encode_prefix(context, hae.prefix_tokens(state, td.get(Keys.TACTILE_WINDOW), slots))
    return latents


def latent_cosine(policy: ReTouchPolicy, latents: torch.Tensor, target: torch.Tensor, offset: int) -> torch.Tensor:
    """(B,) mean token cosine of ``g(Z)`` and the HAE targets over tokens whose interval starts >= o
    (the tokens after the carried prefix)."""
    first = int(carried_prefix_length(torch.tensor(offset), policy.fae.num_fingers))
    return F.cosine_similarity(policy.projector(latents), target, dim=-1)[:, first:].mean(-1)


def suffix_mse(chunk: torch.Tensor, truth: torch.Tensor, mask: torch.Tensor, offset: int) -> dict[str, torch.Tensor]:
    """(B,) action MSE over the valid steps ``o..15`` in joint units, per joint group."""
    err = (chunk[:, offset:] - truth[:, offset:]).pow(2)
    return {g: masked_mean(err[..., j].mean(-1), mask[:, offset:], dim=-1) for g, j in JOINTS.items()}


def diagnose_batch(policy: ReTouchPolicy, td, generator: torch.Generator, offsets) -> dict:
    """Per-sample metrics ``{offset: {method: {"cos": (B,), "mse_all": (B,), ...}}}`` of one batch.
    Offset 0 is the full pass (both methods alike); ``cos`` needs an HAE and a projector."""
    batch = td.batch_size[0]
    td = td.clone(False).set(Keys.NOISE, torch.randn(batch, HORIZON, STATE_DIM, generator=generator))
    td = policy.full_pass(td)
    latents0 = td.get(Keys.LATENTS)
    target = None
    if policy.hae is not None and policy.projector is not None:
        target = hae_targets(policy, td, td.get(Keys.CONTEXT))

    def metrics(res, latents, offset: int) -> dict[str, torch.Tensor]:
        mse = suffix_mse(res.get(Keys.CHUNK), td.get(Keys.ACTION_CHUNK), td.get(Keys.ACTION_MASK), offset)
        cos = {} if target is None else {"cos": latent_cosine(policy, latents, target, offset)}
        return {**cos, **{f"mse_{g}": v for g, v in mse.items()}}

    first = metrics(td, latents0, 0)
    out, carried = {0: {"one_shot": first, "retouch": first}}, latents0
    for offset in offsets:
        window = td.get(Keys.OFFSET_TACTILE_WINDOWS)[:, REFINE_OFFSETS.index(offset)]
        base = td.clone(False).set(Keys.TACTILE_WINDOW, window)
        one = policy.refine(base.clone(False).set(Keys.LATENTS, latents0), offset, update_latents=False)
        rt = policy.refine(base.clone(False).set(Keys.LATENTS, carried), offset)
        carried = rt.get(Keys.LATENTS)
        out[offset] = {"one_shot": metrics(one, latents0, offset), "retouch": metrics(rt, carried, offset)}
    return out


@torch.no_grad()
def validation_metrics(policy: ReTouchPolicy, batches: list, seed: int, offsets=REFINE_OFFSETS) -> dict[str, float]:
    """Held-out means over ``batches`` with noise from ``seed`` (comparable across steps):
    ``eval/fae_mse`` (the deployed FAE's chunk vs the demo's, joint units) and, with an HAE and a
    projector, ``eval/latent_cos``; both also at each refinement offset (``eval/fae_mse@4``, ...)."""
    gen = torch.Generator().manual_seed(seed)
    sums: dict[str, float] = {}
    for td in batches:
        for offset, methods in diagnose_batch(policy, td, gen, offsets).items():
            at = f"@{offset}" if offset else ""
            for name, key in (("mse_all", "fae_mse"), ("cos", "latent_cos")):
                if name in methods["retouch"]:
                    k = f"eval/{key}{at}"
                    sums[k] = sums.get(k, 0.0) + float(methods["retouch"][name].mean()) / len(batches)
    return sums


@torch.no_grad()
def start_metrics(policy: ReTouchPolicy, starts, seed: int) -> dict[str, float]:
    """The first chunk of each held-out episode (``starts``: ``(E,)`` windows at t = 0), arm joints.

    Every episode starts from the same pose, so there only the images say where the target is:
    ``eval/start_mse`` is the arm's action MSE and ``eval/start_blind_ratio`` its ratio to a
    scene-blind guess (the mean of those first chunks). A ratio near 1 or above means the policy
    does not read the scene: later chunks can still look right by following the state's path.
    Where every episode starts alike (a fixed layout) the guess is right and there is no ratio.
    """
    gen = torch.Generator().manual_seed(seed)
    td = starts.clone(False).set(Keys.NOISE, torch.randn(starts.batch_size[0], HORIZON, STATE_DIM, generator=gen))
    arm = JOINTS["arm"]
    pred, truth = policy.full_pass(td).get(Keys.CHUNK)[..., arm], starts.get(Keys.ACTION_CHUNK)[..., arm]
    mse = float((pred - truth).pow(2).mean())
    blind = float((truth - truth.mean(0, keepdim=True)).pow(2).mean())
    ratio = {"eval/start_blind_ratio": mse / blind} if blind > SAME_START else {}
    return {"eval/start_mse": mse, **ratio}
