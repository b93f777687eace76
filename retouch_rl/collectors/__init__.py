"""Multi-rate execution in simulated time, TorchRL collectors, and rubric evaluation (docs/execution.md)."""
from retouch_rl.collectors.builders import CollectorConfig, EnvConfig, WorkerCrash, make_collector
from retouch_rl.collectors.latency import LatencyConfig, LatencyModel
from retouch_rl.collectors.multirate_policy import MultiRatePolicy
from retouch_rl.collectors.schedules import SCHEDULE_NAMES, Schedule, make_schedule

__all__ = [
    "CollectorConfig",
    "EnvConfig",
    "LatencyConfig",
    "LatencyModel",
    "MultiRatePolicy",
    "SCHEDULE_NAMES",
    "Schedule",
    "WorkerCrash",
    "make_collector",
    "make_schedule",
]
