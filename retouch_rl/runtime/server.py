"""A policy server on loopback: websockets + msgpack, one session per connection.

The robot computer sends observations; the server runs ``full_pass`` / ``refine`` and answers
with the chunk. The backbone's K/V cache (the large part of the state) stays in the connection's
session, so a refinement message carries only the newest observation and the landed latents.
Messages are in ``docs/runtime.md``.

A bad message (not msgpack, oversized, a missing key, a wrong shape, NaN) gets an ``error`` reply
naming the field and the expected shape, and the connection stays open; other connections are
never affected. Inference runs on one thread, so requests of several clients queue there in
arrival order instead of competing for the cores.
"""
from __future__ import annotations

import asyncio
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import torch
from tensordict import TensorDict

from retouch_rl.modules.policy_compile import InferenceOptions, warm_up
from retouch_rl.runtime import wire
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

log = logging.getLogger(__name__)
# websockets logs every connection at INFO; the recipe prints its own line, and only problems are logged.
transport_log = logging.getLogger(f"{__name__}.websockets")
transport_log.setLevel(logging.WARNING)


def policy_metadata(policy: torch.nn.Module, max_bytes: int) -> dict:
    """What a client needs to build its requests and its state spec (sent on connect)."""
    cfg = policy.cfg
    return {
        "type": "metadata", "protocol": wire.PROTOCOL, "variant": cfg.variant, "views": list(cfg.views),
        "image_size": cfg.image_size, "task_names": list(cfg.task_names), "uses_tactile": bool(policy.uses_tactile),
        "horizon": HORIZON, "state_dim": STATE_DIM, "latents_shape": [policy.num_slots, cfg.expert_dim],
        "tactile_frame": list(policy.tactile_frame),
        "max_message_bytes": max_bytes,
    }


class Session:
    """One connection's carried state: the context of its latest full pass, and that chunk's id."""

    def __init__(self, policy: torch.nn.Module, seed: int = 0, device: torch.device | str = "cpu") -> None:
        self.policy, self.device = policy, torch.device(device)
        self.state: TensorDict | None = None  # context, chunk_state, noise of the current chunk
        self.chunk_id = 0
        self.gen = torch.Generator().manual_seed(seed)

    def handle(self, message: dict) -> dict:
        kind = message.get("type")
        if kind == "full_pass":
            return self.full_pass(message)
        if kind == "refine":
            return self.refine(message)
        if kind == "reset":
            self.state = None
            return {"type": "reset", "id": message.get("id")}
        raise wire.WireError("type", f"type: expected full_pass, refine or reset, got {kind!r}")

    def _inputs(self, message: dict) -> TensorDict:
        obs = wire.observation(message, self.policy.cfg.views,
                               self.policy.tactile_frame if self.policy.uses_tactile else None)
        td = TensorDict({Keys.PROPRIO: obs["proprio"][None]}, batch_size=[1])
        if "tactile_window" in obs:
            td.set(Keys.TACTILE_WINDOW, obs["tactile_window"][None])
        td.set(Keys.IMAGES, TensorDict({v: x[None] for v, x in obs["images"].items()}, batch_size=[1]))
        if obs["task_id"] is not None:
            td.set(Keys.TASK_ID, torch.tensor([obs["task_id"]]))
        if obs["instruction"] is not None:
            td.set_non_tensor(Keys.INSTRUCTION, obs["instruction"])
        return td.to(self.device)  # the replies go back through .cpu() (wire.pack)

    @torch.no_grad()
    def full_pass(self, message: dict) -> dict:
        td = self._inputs(message)
        noise = wire.noise_field(message) if "noise" in message else torch.randn(HORIZON, STATE_DIM, generator=self.gen)
        td.set(Keys.NOISE, noise[None].to(self.device))
        start = time.perf_counter()
        out = self.policy.full_pass(td)
        ms = 1e3 * (time.perf_counter() - start)
        self.state = out.select(Keys.CONTEXT, Keys.CHUNK_STATE, Keys.NOISE)
        self.chunk_id += 1
        return self._result(message, out, ms)

    @torch.no_grad()
    def refine(self, message: dict) -> dict:
        if self.state is None:
            raise wire.WireError("type", "type: refine before any full_pass on this connection; send full_pass first")
        chunk_id = wire.int_field(message, "chunk_id", 0, 2**62)
        if chunk_id != self.chunk_id:
            raise wire.WireError("chunk_id", f"chunk_id: refine of chunk {chunk_id}, but this connection's context is "
                                 f"chunk {self.chunk_id}")
        offset = wire.int_field(message, "offset", 1, HORIZON - 1)
        update = message.get("update_latents", True)
        if not isinstance(update, bool):
            raise wire.WireError("update_latents", f"update_latents: expected a bool, got {update!r}")
        td = self._inputs(message)
        for key in (Keys.CONTEXT, Keys.CHUNK_STATE, Keys.NOISE):  # set one by one: the stored state is never written
            td.set(key, self.state.get(key))
        if self.policy.num_slots:
            latents = wire.array_field(message, "latents", (self.policy.num_slots, self.policy.cfg.expert_dim),
                                       "float32")
            td.set(Keys.LATENTS, latents[None].to(self.device))
        else:
            td.set(Keys.LATENTS, torch.zeros(1, 0, self.policy.cfg.expert_dim, device=self.device))
        start = time.perf_counter()
        out = self.policy.refine(td, offset, update_latents=update)
        return self._result(message, out, 1e3 * (time.perf_counter() - start))

    def _result(self, message: dict, out: TensorDict, ms: float) -> dict:
        return {"type": "result", "id": message.get("id"), "chunk_id": self.chunk_id, "compute_ms": ms,
                "chunk": out.get(Keys.CHUNK)[0], "latents": out.get(Keys.LATENTS)[0],
                "chunk_state": out.get(Keys.CHUNK_STATE)[0], "noise": out.get(Keys.NOISE)[0]}


def error_reply(message: Any, err: Exception) -> dict:
    field = getattr(err, "field", None) or str(err).split(":", 1)[0]
    request_id = message.get("id") if isinstance(message, dict) else None
    return {"type": "error", "id": request_id, "field": field, "error": " ".join(str(err).split())}


class PolicyServer:
    """Serve ``policy`` on ``ws://host:port`` (``port=0``: a free port, read ``.port`` after ``start``).

    ``inference`` (``policy_compile.InferenceOptions``: precision, compile) is set on the policy
    after it moves to ``device``; with a compile mode the policy is warmed up here, so the first
    robot's first request does not wait for the compiler."""

    def __init__(self, policy: torch.nn.Module, host: str = "127.0.0.1", port: int = 0,
                 max_message_bytes: int = wire.DEFAULT_MAX_BYTES, seed: int = 0, device: str = "cpu",
                 inference: InferenceOptions | None = None) -> None:
        self.device = torch.device(device)
        self.policy = policy.to(self.device).eval()
        if inference is not None:
            self.policy.set_inference(inference.precision, inference.compile)
        self.host, self.port, self.max_bytes, self.seed = host, int(port), int(max_message_bytes), int(seed)
        self.metadata = policy_metadata(policy, self.max_bytes)
        self.requests = {"served": 0, "refused": 0, "connections": 0}
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="policy-server")
        if inference is not None and inference.compile != "none":
            # On the inference thread: CUDA-graph trees are recorded per thread.
            self._pool.submit(warm_up, self.policy, self.device).result()
        self._thread: threading.Thread | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    async def _handler(self, ws) -> None:
        from websockets.exceptions import ConnectionClosed

        self.requests["connections"] += 1
        try:
            await self._serve_connection(ws)
        except ConnectionClosed:  # the client left, or sent a frame over the hard limit (closed with 1009)
            pass

    async def _serve_connection(self, ws) -> None:
        session = Session(self.policy, self.seed, self.device)
        await ws.send(wire.pack(self.metadata))
        loop = asyncio.get_running_loop()
        async for raw in ws:
            message = None
            try:
                message = wire.unpack(raw, self.max_bytes)
                reply = await loop.run_in_executor(self._pool, session.handle, message)
                self.requests["served"] += 1
            except ValueError as err:  # WireError and the policy's own named input errors
                reply = error_reply(message, err)
                self.requests["refused"] += 1
            except Exception as err:  # a bug must not take the other connections down
                log.exception("policy server: request failed")
                reply = error_reply(message, RuntimeError(f"internal: {type(err).__name__}: {err}"))
                self.requests["refused"] += 1
            await ws.send(wire.pack(reply))

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        # Messages up to max_bytes get a named error reply from unpack; beyond twice that, websockets
        # closes the connection (1009) before buffering it, so one client cannot exhaust the memory.
        async with serve(self._handler, self.host, self.port, max_size=2 * self.max_bytes + 1024,
                         compression=None, logger=transport_log) as server:
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            await self._stop.wait()

    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as e:  # e.g. the port is taken: reported by start()
            self._error = e
            self._ready.set()
        finally:
            self._loop.close()

    def start(self, timeout: float = 30.0) -> PolicyServer:
        """Serve on a background thread; returns once the socket is bound."""
        self._thread = threading.Thread(target=self._run, name="policy-server-loop", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout):
            raise RuntimeError(f"policy server: not listening on {self.host}:{self.port} after {timeout} s")
        if self._error is not None:
            raise ValueError(f"port: cannot serve on {self.host}:{self.port} ({self._error})")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(10)
        self._pool.shutdown(wait=True)

    def __enter__(self) -> PolicyServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
