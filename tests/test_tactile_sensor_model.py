"""The tactile sensor model: noise, offset, drift, saturation, latency, dead taxels and faults."""
import numpy as np
import pytest

from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.sensor import SensorConfig, TactileSensor
from retouch_rl.envs.sim import TactileHandSim

SHAPE = (5, 120, 3)
DT = 0.02


def _frames(n, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-2, 2, SHAPE).astype(np.float32) for _ in range(n)]


def _run(cfg, frames, seed=0, fault=None, params=None):
    sensor = TactileSensor(cfg, SHAPE)
    out = [sensor.reset(np.random.default_rng(seed), frames[0], fault, params)]
    out += [sensor(f, (k + 1) * DT, DT) for k, f in enumerate(frames[1:])]
    return np.stack(out)


def test_the_ideal_sensor_reports_the_true_forces_at_once():
    frames = _frames(5)
    assert np.array_equal(_run(SensorConfig.ideal(), frames), np.stack(frames))


def test_noise_scales_with_force_above_a_floor():
    cfg = SensorConfig.ideal().with_(noise_rel=0.05, noise_floor=0.01)
    true = np.zeros(SHAPE, np.float32)
    true[0] = 4.0  # one finger pressed at 4 N per axis, the others unloaded
    out = _run(cfg, [true] * 400)
    err = out - true
    assert err[:, 0].std() == pytest.approx(0.05 * 4.0 + 0.01, rel=0.05)
    assert err[:, 1:].std() == pytest.approx(0.01, rel=0.05)
    assert abs(err.mean()) < 2e-3


def test_the_zero_offset_is_fixed_within_an_episode_and_redrawn_per_episode():
    cfg = SensorConfig.ideal().with_(offset_std=0.02)
    zero = [np.zeros(SHAPE, np.float32)] * 3
    a, b, again = _run(cfg, zero, seed=1), _run(cfg, zero, seed=2), _run(cfg, zero, seed=1)
    assert np.array_equal(a[0], a[2]) and a[0].std() == pytest.approx(0.02, rel=0.1)
    assert not np.allclose(a[0], b[0])
    assert np.array_equal(a, again)  # reproducible from the seed


def test_drift_is_a_slow_random_walk_per_finger():
    cfg = SensorConfig.ideal().with_(drift_std=0.005)
    out = np.stack([_run(cfg, [np.zeros(SHAPE, np.float32)] * 251, seed=s) for s in range(40)])
    # Common to a finger's taxels, growing like sqrt(t): 0.005 * sqrt(5 s) after 250 steps.
    assert np.allclose(out[:, :, :, 0], out[:, :, :, 7])
    assert out[:, -1].std() == pytest.approx(0.005 * np.sqrt(250 * DT), rel=0.2)
    assert out[:, 10].std() < out[:, -1].std() / 3


def test_saturation_clips_each_axis():
    cfg = SensorConfig.ideal().with_(saturation=3.0)
    true = np.full(SHAPE, 5.0, np.float32)
    true[..., 1] = -7.0
    out = _run(cfg, [true])
    assert out[..., 0].max() == 3.0 and out[..., 1].min() == -3.0


def test_the_report_lags_by_the_latency():
    frames = _frames(6)
    out = _run(SensorConfig.ideal().with_(latency_frames=2), frames)
    assert np.array_equal(out[2:], np.stack(frames[:-2]))
    assert np.array_equal(out[1], frames[0])  # the start repeats the first frame


def test_dead_taxels_read_zero_for_the_whole_episode():
    cfg = SensorConfig.ideal().with_(dead_fraction=0.05)
    out = _run(cfg, [np.ones(SHAPE, np.float32)] * 3)
    dead = (out == 0).all(-1)
    assert np.array_equal(dead[0], dead[2])
    assert 0.02 < dead[0].mean() < 0.09


@pytest.mark.parametrize("fault", ["dead_finger", "stuck_finger", "sensor_drift"])
def test_a_finger_fault_starts_at_its_time(fault):
    frames = _frames(60)
    params = {"fault_finger": 2, "fault_start_s": 0.5, "drift_rate": 1.0}
    out = _run(SensorConfig.ideal(), frames, fault=fault, params=params)
    start = int(0.5 / DT)
    truth = np.stack(frames)
    assert np.array_equal(out[:start], truth[:start])
    assert np.array_equal(out[:, [0, 1, 3, 4]], truth[:, [0, 1, 3, 4]])  # other fingers untouched
    finger = out[start:, 2]
    if fault == "dead_finger":
        assert (finger == 0).all()
    elif fault == "stuck_finger":
        assert (finger == finger[0]).all()
    else:
        offset = (finger - truth[start:, 2])[..., 2].mean(-1)  # normal axis
        assert offset == pytest.approx(1.0 * (np.arange(len(offset))) * DT, abs=1e-5)


def test_a_fault_setting_in_the_env_kills_the_finger_after_its_start():
    sim = TactileHandSim("ButtonPress", "dead_finger", setting_params={"fault_finger": 1, "fault_start_s": 0.0})
    sim.reset(0)
    while sim.termination is None and np.abs(sim.true_tactile[1]).max() == 0:
        sim.step(sim.expert_action())
    assert np.abs(sim.true_tactile[1]).max() > 0 and (sim.tactile[1] == 0).all()
    with pytest.raises(ValueError, match="setting_params.fault_finger"):
        TactileHandSim("ButtonPress", "dead_finger", setting_params={"fault_finger": 7}).reset(0)


def test_the_default_sensor_is_noisy_and_ideal_turns_it_off():
    frames = {}
    for name, cfg in (("default", SimConfig()), ("ideal", SimConfig(sensor=SensorConfig.ideal()))):
        sim = TactileHandSim("ButtonPress", cfg=cfg)
        sim.reset(3)
        frames[name] = (sim.tactile.copy(), sim.true_tactile.copy())
    assert np.array_equal(*frames["ideal"])
    assert np.abs(frames["default"][0] - frames["default"][1]).mean() > 1e-3


@pytest.mark.parametrize("field, value", [("noise_rel", -0.1), ("dead_fraction", 1.5), ("latency_frames", 1.5)])
def test_bad_sensor_settings_name_the_field(field, value):
    with pytest.raises(ValueError, match=f"SensorConfig.{field}"):
        SensorConfig().with_(**{field: value})
