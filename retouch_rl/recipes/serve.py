"""Serve a trained policy over websockets + msgpack, for a robot computer (a runtime client).

``retouch-rl serve checkpoint=<export|checkpoint|run> [host=127.0.0.1] [port=8000]`` loads the
policy and serves it until Ctrl-C, SIGTERM or ``seconds=``. Each connection gets its own session:
the backbone's K/V cache of its latest full pass stays on the server, refinements send only the
newest observation. ``server.json`` in the run folder holds the url (the bound port, also for
``port=0``), the policy's metadata and, at exit, the request counts. Messages: ``docs/runtime.md``.
"""
from __future__ import annotations

import json
import signal
import threading
import time
from pathlib import Path

from omegaconf import DictConfig

from retouch_rl.atomic import write_text_atomic
from retouch_rl.training.runtime import check_float, check_int, resolve_run_dir, save_config, set_threads


def check_config(cfg: DictConfig) -> None:
    """Every field, before the policy loads (one-line errors naming the field)."""
    if not cfg.checkpoint:
        raise ValueError("checkpoint: required, e.g. checkpoint=runs/train/<run>/policy.safetensors")
    if not isinstance(cfg.host, str) or not cfg.host:
        raise ValueError(f"host: expected an interface name or address such as 127.0.0.1, got {cfg.host!r}")
    check_int(cfg, "port", 0)
    if cfg.port > 65535:
        raise ValueError(f"port: expected an integer in [0, 65535], got {cfg.port}")
    check_float(cfg, "max_message_mb", 0.0, low_open=True)
    if cfg.seconds is not None:
        check_float(cfg, "seconds", 0.0, low_open=True)
    check_int(cfg, "seed", 0)
    check_int(cfg, "num_threads", 1, optional=True)
    check_device(cfg.device)
    inference_options(cfg)


def inference_options(cfg: DictConfig):
    """``precision`` and ``compile`` (docs/runtime.md), checked."""
    from retouch_rl.modules.policy_compile import InferenceOptions

    return InferenceOptions(str(cfg.precision), str(cfg.compile))


def check_device(name) -> None:
    import torch

    try:
        device = torch.device(str(name))
    except RuntimeError:
        raise ValueError(f"device: expected cpu, cuda or cuda:<index>, got {name!r}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device: {name!r} requested, but torch sees no CUDA device; use device=cpu")
    if device.type not in ("cpu", "cuda"):
        raise ValueError(f"device: expected cpu, cuda or cuda:<index>, got {name!r}")


def write_server_json(run_dir: Path, server, **extra) -> Path:
    info = {"url": server.url, "host": server.host, "port": server.port, "metadata": server.metadata,
            "requests": dict(server.requests), **extra}
    return write_text_atomic(run_dir / "server.json", json.dumps(info, indent=2))


def main(cfg: DictConfig) -> Path:
    from retouch_rl.collectors.policy_loading import load_policy
    from retouch_rl.runtime.server import PolicyServer

    check_config(cfg)
    set_threads(cfg.num_threads)
    policy = load_policy(cfg.checkpoint)
    # A taken port fails here, before anything is written.
    server = PolicyServer(policy, str(cfg.host), int(cfg.port), int(float(cfg.max_message_mb) * 2**20),
                          seed=int(cfg.seed), device=str(cfg.device), inference=inference_options(cfg)).start()
    run_dir = resolve_run_dir(cfg, "serve")
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(cfg, run_dir)
    write_server_json(run_dir, server, state="serving")
    print(f"serving {policy.cfg.variant} ({policy.cfg.name}) on {server.url}", flush=True)
    start, stop = time.monotonic(), threading.Event()
    if threading.current_thread() is threading.main_thread():  # `kill <pid>` stops it as Ctrl-C does
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        while not stop.wait(0.05) and (cfg.seconds is None or time.monotonic() - start < float(cfg.seconds)):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
        write_server_json(run_dir, server, state="stopped", seconds=round(time.monotonic() - start, 3))
    return run_dir
