"""Tactile augmentation: each sensor error, its strength, and one consistent stream per sample."""
import pytest
import torch
from tensordict import TensorDict

from retouch_rl.data.tactile_augment import TactileAugmentConfig, augment_tactile
from retouch_rl.schema import Keys

B, T, F, N = 6, 10, 5, 120


def _batch(seed=0):
    g = torch.Generator().manual_seed(seed)
    window = torch.rand(B, T, F, N, 3, generator=g) + 0.5  # no zeros of its own
    offsets = torch.rand(B, 3, T, F, N, 3, generator=g) + 0.5
    future = torch.rand(B, 16, F, N, 3, generator=g)
    return TensorDict({Keys.TACTILE_WINDOW: window, Keys.OFFSET_TACTILE_WINDOWS: offsets,
                       Keys.FUTURE_TACTILE: future}, batch_size=[B])


def _run(cfg, seed=1):
    td = _batch()
    clean = td.clone()
    augment_tactile(td, cfg, torch.Generator().manual_seed(seed))
    return clean, td


def test_everything_off_changes_nothing_and_the_future_stays_clean():
    clean, td = _run(TactileAugmentConfig())
    assert (td == clean).all()
    clean, td = _run(TactileAugmentConfig(dropout=0.3, noise=0.1, gain_drift=0.2))
    assert torch.equal(td[Keys.FUTURE_TACTILE], clean[Keys.FUTURE_TACTILE])


def test_dropout_zeroes_about_its_share_of_taxels_frame_by_frame():
    _, td = _run(TactileAugmentConfig(dropout=0.2))
    zero = (td[Keys.TACTILE_WINDOW] == 0).all(-1)  # (B, T, F, N)
    assert zero.float().mean() == pytest.approx(0.2, abs=0.02)
    assert not torch.equal(zero[:, 0], zero[:, 1])  # a different draw each frame


def test_dead_taxels_are_dead_in_every_frame_and_window_of_a_sample():
    _, td = _run(TactileAugmentConfig(dead_taxels=0.1))
    w, o = td[Keys.TACTILE_WINDOW], td[Keys.OFFSET_TACTILE_WINDOWS]
    dead = (w[:, 0] == 0).all(-1)  # (B, F, N)
    assert dead.float().mean() == pytest.approx(0.1, abs=0.02)
    assert ((w == 0).all(-1) == dead[:, None]).all()
    assert ((o == 0).all(-1) == dead[:, None, None]).all()
    assert not torch.equal(dead[0], dead[1])  # drawn per sample


def test_gain_drift_scales_each_finger_alike_in_all_windows():
    clean, td = _run(TactileAugmentConfig(gain_drift=0.2))
    gain = td[Keys.TACTILE_WINDOW] / clean[Keys.TACTILE_WINDOW]  # (B, T, F, N, 3)
    per_finger = gain[:, 0, :, 0, 0]  # (B, F)
    assert torch.allclose(gain, per_finger[:, None, :, None, None].expand_as(gain), rtol=1e-5)
    offset_gain = td[Keys.OFFSET_TACTILE_WINDOWS] / clean[Keys.OFFSET_TACTILE_WINDOWS]
    assert torch.allclose(offset_gain[:, :, 0, :, 0, 0], per_finger[:, None].expand(-1, 3, -1), rtol=1e-5)
    assert per_finger.std() == pytest.approx(0.2, abs=0.08)


def test_additive_noise_has_its_std():
    clean, td = _run(TactileAugmentConfig(noise=0.05))
    err = td[Keys.TACTILE_WINDOW] - clean[Keys.TACTILE_WINDOW]
    assert err.std() == pytest.approx(0.05, rel=0.05) and abs(err.mean()) < 2e-3


def test_time_jitter_lags_the_stream_and_holds_its_first_frame():
    clean, td = _run(TactileAugmentConfig(time_jitter=3))
    w, c = td[Keys.TACTILE_WINDOW], clean[Keys.TACTILE_WINDOW]
    lags = []
    for b in range(B):
        lag = next(d for d in range(4) if torch.equal(w[b, d:], c[b, : T - d]))
        assert all(torch.equal(w[b, t], c[b, 0]) for t in range(lag))
        assert torch.equal(td[Keys.OFFSET_TACTILE_WINDOWS][b, :, lag:], clean[Keys.OFFSET_TACTILE_WINDOWS][b, :, : T - lag])
        lags.append(lag)
    assert len(set(lags)) > 1 and max(lags) <= 3


def test_the_same_generator_seed_gives_the_same_batch():
    cfg = TactileAugmentConfig(dropout=0.1, gain_drift=0.1, dead_taxels=0.05, noise=0.02, time_jitter=2)
    assert (_run(cfg, seed=4)[1] == _run(cfg, seed=4)[1]).all()
    assert not (_run(cfg, seed=4)[1] == _run(cfg, seed=5)[1]).all()


@pytest.mark.parametrize("field, value", [("dropout", 1.0), ("noise", -0.1), ("time_jitter", 1.5)])
def test_bad_strengths_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"data.tactile_augment.{field}"):
        TactileAugmentConfig(**{field: value})
