"""Wall-clock execution of an exported policy: executor, workers, robot interface, policy server.

| file | what it holds |
|---|---|
| `executor.py` | `RealtimeExecutor`: one command per control tick, the schedules of `collectors.schedules` |
| `workers.py` | the context and refinement worker threads, and the `Job` of a call in flight |
| `latency_log.py` | the per-chunk `latency.jsonl` log and the run's summary |
| `robot.py` | the `Robot` protocol and `SimRobot` (the MuJoCo env in real time or in lockstep) |
| `wire.py` | the msgpack message format, arrays as an ext type, field checks |
| `server.py`, `client.py` | `PolicyServer` (websockets) and `PolicyClient` (a remote policy) |
"""
from retouch_rl.runtime.client import PolicyClient, ServerError
from retouch_rl.runtime.executor import RealtimeExecutor, RuntimeConfig
from retouch_rl.runtime.latency_log import ChunkLog, summary_table
from retouch_rl.runtime.robot import Robot, SimRobot
from retouch_rl.runtime.server import PolicyServer

__all__ = ["ChunkLog", "PolicyClient", "PolicyServer", "RealtimeExecutor", "Robot", "RuntimeConfig", "ServerError",
           "SimRobot", "summary_table"]
