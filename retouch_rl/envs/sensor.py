"""The tactile sensor model: what the pads report, on top of the contact mechanics.

``TaxelForceReader`` gives each taxel's true force. A real skin adds errors, and a policy trained
on perfect taxels meets them only at deployment. ``TactileSensor`` adds, per taxel and axis:

| effect | model | default |
|---|---|---|
| noise | Gaussian, ``noise_rel * abs(f) + noise_floor`` standard deviation, new each frame | 3 %, 0.01 N |
| zero offset | Gaussian per taxel and axis, drawn once per episode (imperfect tare) | 0.02 N |
| drift | a random walk per finger and axis (temperature, creep of the elastomer) | 0.005 N/sqrt(s) |
| saturation | each axis clipped to ``+-saturation`` | 8 N |
| latency | the frame reported is ``latency_frames`` control steps old | 1 (20 ms) |
| dead taxels | a ``dead_fraction`` of taxels read 0, drawn once per episode | 1 % |

The defaults are those of a capacitive or piezoresistive fingertip array of about this pitch
(noise at about a centinewton, tens of ms of latency, a few newtons of range per taxel).
``SensorConfig.ideal()`` (Hydra ``sensor=ideal``) turns everything off.

Faults are settings of every task (``SENSOR_FAULTS``), each with its parameters: ``dead_finger``
(one finger reads 0 from ``start_s``), ``stuck_finger`` (it repeats its reading at ``start_s``),
``sensor_drift`` (its offset grows at ``rate`` N/s from ``start_s``, mostly along the normal).
"""
from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass, replace

import numpy as np
from numba import njit

from retouch_rl.envs.params import Param, draw
from retouch_rl.schema import FINGERS


@dataclass(frozen=True)
class SensorConfig:
    """Errors of the simulated tactile skin (see the module docstring for the model)."""

    noise_rel: float = 0.03
    noise_floor: float = 0.01
    offset_std: float = 0.02
    drift_std: float = 0.005
    saturation: float = 8.0
    latency_frames: int = 1
    dead_fraction: float = 0.01

    @classmethod
    def ideal(cls) -> SensorConfig:
        """A perfect sensor: the true taxel forces, at once."""
        return cls(0.0, 0.0, 0.0, 0.0, float("inf"), 0, 0.0)

    @property
    def is_ideal(self) -> bool:
        return self == SensorConfig.ideal()

    def validate(self) -> SensorConfig:
        for name, v in asdict(self).items():
            if not v >= 0:
                raise ValueError(f"SensorConfig.{name}: expected >= 0, got {v}")
        if not self.dead_fraction <= 1:
            raise ValueError(f"SensorConfig.dead_fraction: expected in [0, 1], got {self.dead_fraction}")
        if int(self.latency_frames) != self.latency_frames:
            raise ValueError(f"SensorConfig.latency_frames: expected an integer, got {self.latency_frames}")
        return self

    def with_(self, **kw) -> SensorConfig:
        return replace(self, **kw).validate()

    @classmethod
    def from_dict(cls, values) -> SensorConfig:
        """From a config node (Hydra's ``sensor`` group); unknown keys are named."""
        values = dict(values)
        unknown = sorted(set(values) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"sensor: unknown keys {unknown}; valid: {sorted(cls.__dataclass_fields__)}")
        return cls(**{k: float(v) if k != "latency_frames" else int(v) for k, v in values.items()}).validate()


_FINGER = Param(1, f"the faulty finger, an index into {list(FINGERS)}", minimum=0)
_START = Param((1.0, 4.0), "sim time the fault starts (drawn per episode from a range), s", train=(1.0, 4.0),
               test=(0.5, 8.0), minimum=0.0)
SENSOR_FAULTS: dict[str, dict[str, Param]] = {
    "dead_finger": {"fault_finger": _FINGER, "fault_start_s": _START},
    "stuck_finger": {"fault_finger": _FINGER, "fault_start_s": _START},
    "sensor_drift": {
        "fault_finger": _FINGER,
        "fault_start_s": _START,
        "drift_rate": Param((0.05, 0.2), "offset growth per taxel (drawn per episode from a range), N/s, "
                            "on the normal axis and 30 % of it on each shear axis",
                            train=(0.05, 0.2), test=(0.05, 0.5), minimum=0.0),
    },
}


class TactileSensor:
    """Turns true taxel forces ``(F, N, 3)`` into the reported frame, one control step at a time."""

    def __init__(self, cfg: SensorConfig, shape: tuple[int, int, int]):
        self.cfg = cfg.validate()
        self.ideal = cfg.is_ideal
        self.shape = tuple(shape)
        self.fault: str | None = None
        self._queue: deque[np.ndarray] = deque(maxlen=int(cfg.latency_frames) + 1)

    def reset(self, rng: np.random.Generator, first: np.ndarray, fault: str | None = None, params=None) -> np.ndarray:
        """Start an episode from the true frame ``first``; returns the first reported frame."""
        if fault is not None and fault not in SENSOR_FAULTS:
            raise ValueError(f"sensor fault: unknown {fault!r}; valid: {list(SENSOR_FAULTS)}")
        self.fault = fault
        if fault is not None:
            finger = int(params["fault_finger"])
            if not 0 <= finger < self.shape[0] or finger != params["fault_finger"]:
                raise ValueError(f"setting_params.fault_finger: expected an integer in [0, {self.shape[0] - 1}], "
                                 f"got {params['fault_finger']}")
            self.fault_finger = finger
            self.fault_start = draw(rng, params["fault_start_s"])
            self.drift_rate = draw(rng, params.get("drift_rate", 0.0))
        self._rng = rng
        c, f = self.cfg, self.shape[0]
        self._offset = rng.normal(0.0, c.offset_std, self.shape) if c.offset_std else np.zeros(self.shape)
        self._drift = np.zeros((f, self.shape[2]))
        self._alive = rng.random(self.shape[:2]) >= c.dead_fraction
        self._stuck: np.ndarray | None = None
        self._queue.clear()
        self._queue.extend([first] * self._queue.maxlen)
        return self._report(first, 0.0, 0.0)

    def __call__(self, true: np.ndarray, t: float, dt: float) -> np.ndarray:
        """The reported frame at sim time ``t``, given this step's true frame; ``dt`` s since the last."""
        self._queue.append(true)
        return self._report(self._queue[0], t, dt)

    def _report(self, true: np.ndarray, t: float, dt: float) -> np.ndarray:
        c = self.cfg
        if self.ideal and self.fault is None:
            return true.astype(np.float32, copy=True)
        if c.drift_std and dt > 0:
            self._drift += self._rng.normal(0.0, c.drift_std * np.sqrt(dt), self._drift.shape)
        out = np.empty(self.shape, np.float32)
        _corrupt(true, self._rng, c.noise_rel, c.noise_floor, self._offset, self._drift, self._alive,
                 c.saturation, out)
        return self._apply_fault(out, t)

    def _apply_fault(self, out: np.ndarray, t: float) -> np.ndarray:
        if self.fault is None or t < self.fault_start:
            return out
        f = self.fault_finger
        sat = self.cfg.saturation
        if self.fault == "dead_finger":
            out[f] = 0.0
        elif self.fault == "stuck_finger":
            if self._stuck is None:
                self._stuck = out[f].copy()
            out[f] = self._stuck
        else:  # sensor_drift
            out[f] = np.clip(out[f] + self.drift_rate * (t - self.fault_start) * np.array([0.3, 0.3, 1.0]), -sat, sat)
        return out


@njit(cache=True)
def _corrupt(true, rng, noise_rel, noise_floor, offset, drift, alive, saturation, out):
    """``out[f, j, a]``: the true force plus noise (``noise_rel * abs(f) + noise_floor`` std), the
    episode's offset and the finger's drift, zero on dead taxels, clipped to the saturation.
    One fused pass (the control loop runs it every step); ``rng`` is the episode's generator."""
    n_f, n_j, n_a = true.shape
    for f in range(n_f):
        for j in range(n_j):
            for a in range(n_a):
                x = true[f, j, a]
                x += rng.standard_normal() * (noise_rel * abs(x) + noise_floor) + offset[f, j, a] + drift[f, a]
                out[f, j, a] = min(max(x, -saturation), saturation) if alive[f, j] else 0.0
