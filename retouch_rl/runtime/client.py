"""The policy server's client: a remote policy with the local policy's contract.

``PolicyClient(url)`` has ``full_pass(td)``, ``refine(td, offset, update_latents)`` and
``state_spec()``, so the runtime drives a remote policy exactly as a local one. The difference is
where the backbone's K/V cache lives: on the server, in this connection's session. The client
carries only the small state (``chunk_state``, ``noise``, ``latents``, ``chunk``) and the id of
the chunk whose context the server holds.

One request is in flight per connection (a lock): the server's session is sequential anyway.
A refused request raises ``ServerError`` (a ``ValueError``) with the server's one-line message.
"""
from __future__ import annotations

import itertools
import threading
import time
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded

from retouch_rl.runtime import wire
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

CHUNK_ID = (Keys.POLICY, "chunk_id")
SERVER_MS = (Keys.POLICY, "compute_ms")  # the server's own compute time of the call


class ServerError(ValueError):
    """The server refused a request; ``field`` is the entry it named."""

    def __init__(self, reply: dict) -> None:
        super().__init__(str(reply.get("error", "server error")))
        self.field = reply.get("field")


def _first(td: TensorDictBase, key) -> Any:
    """Entry ``key`` of the one robot in ``td`` (batch () or (1,))."""
    value = td.get(key)
    return value[0] if td.batch_dims == 1 and isinstance(value, torch.Tensor) else value


def observation_message(td: TensorDictBase, views: tuple[str, ...], uses_tactile: bool) -> dict:
    """The ``obs`` map of one robot's observation TensorDict."""
    if td.batch_dims > 1 or (td.batch_dims == 1 and td.batch_size[0] != 1):
        raise ValueError(f"td: a remote policy serves one robot, expected batch_size () or (1,), "
                         f"got {tuple(td.batch_size)}")
    obs: dict[str, Any] = {"proprio": _first(td, Keys.PROPRIO),
                           "images": {v: _first(td, (Keys.IMAGES, v)) for v in views}}
    if uses_tactile:
        obs["tactile_window"] = _first(td, Keys.TACTILE_WINDOW)
    text = td.get(Keys.INSTRUCTION, None)
    if text is not None:
        text = td.get_non_tensor(Keys.INSTRUCTION)
        obs["instruction"] = text[0] if isinstance(text, list) else str(text)
    if Keys.TASK_ID in td.keys():
        obs["task_id"] = int(_first(td, Keys.TASK_ID).reshape(-1)[0])
    return obs


class PolicyClient:
    """A connection to ``retouch-rl serve``; see the module docstring."""

    def __init__(self, url: str, timeout: float = 30.0) -> None:
        if not str(url).startswith(("ws://", "wss://")):
            raise ValueError(f"server: expected a ws://host:port url, got {url!r}")
        self.timeout = timeout
        self._ws = self._connect(str(url), timeout)
        self.metadata = wire.unpack(self._ws.recv(timeout), max_bytes=2**30)
        if self.metadata.get("protocol") != wire.PROTOCOL:
            raise ValueError(f"server: {url} speaks protocol {self.metadata.get('protocol')!r}, "
                             f"expected {wire.PROTOCOL}")
        self.views = tuple(self.metadata["views"])
        self.uses_tactile = bool(self.metadata["uses_tactile"])
        self.variant = self.metadata["variant"]
        self._ids = itertools.count()
        self._lock = threading.Lock()

    # --- transport -------------------------------------------------------------------------------
    @staticmethod
    def _connect(url: str, timeout: float):
        """Connect, retrying a refused connection until ``timeout``: a robot started together with
        its server connects once the server has loaded the policy."""
        from websockets.sync.client import connect

        end = time.monotonic() + timeout
        while True:
            try:
                # legacy=True: a connection held open across calls, not a context manager.
                return connect(url, open_timeout=timeout, max_size=None, compression=None, legacy=True)
            except ConnectionRefusedError as e:
                if time.monotonic() > end:
                    raise ValueError(f"server: nothing listens on {url} after {timeout:g} s ({e})") from None
                time.sleep(0.2)
            except OSError as e:
                raise ValueError(f"server: cannot connect to {url} ({e})") from None

    def send_bytes(self, data: bytes | str) -> dict:
        """Send a raw frame and return the decoded reply (for tests of the server's refusals)."""
        with self._lock:
            self._ws.send(data)
            return wire.unpack(self._ws.recv(self.timeout), max_bytes=2**30)

    def request(self, message: dict) -> dict:
        """Send one request; return its ``result`` reply or raise ``ServerError``."""
        message = {**message, "id": next(self._ids)}
        reply = self.send_bytes(wire.pack(message))
        if reply.get("type") == "error":
            raise ServerError(reply)
        if reply.get("id") != message["id"]:
            raise RuntimeError(f"server: reply to request {reply.get('id')!r}, expected {message['id']}")
        return reply

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- the policy contract ---------------------------------------------------------------------
    def state_spec(self) -> Composite:
        """What the client carries under ``Keys.POLICY`` (the context stays on the server)."""
        slots, dim = self.metadata["latents_shape"]
        policy = Composite(chunk_state=Unbounded((STATE_DIM,)), noise=Unbounded((HORIZON, STATE_DIM)),
                           latents=Unbounded((slots, dim)), chunk=Unbounded((HORIZON, STATE_DIM)),
                           chunk_id=Unbounded((), dtype=torch.int64))
        return Composite({Keys.POLICY: policy})

    def full_pass(self, td: TensorDictBase) -> TensorDictBase:
        """Context + offset-0 chunk on the server; uses ``Keys.NOISE`` when ``td`` has it."""
        message: dict[str, Any] = {"type": "full_pass", "obs": observation_message(td, self.views, self.uses_tactile)}
        if Keys.NOISE in td.keys(True):
            message["noise"] = _first(td, Keys.NOISE)
        return self._write(td, self.request(message), full=True)

    def refine(self, td: TensorDictBase, offset: int, update_latents: bool = True) -> TensorDictBase:
        """Refinement at ``offset`` against the context of the chunk ``td`` carries."""
        message = {"type": "refine", "obs": observation_message(td, self.views, self.uses_tactile),
                   "offset": int(offset), "update_latents": bool(update_latents),
                   "chunk_id": int(_first(td, CHUNK_ID)), "latents": _first(td, Keys.LATENTS)}
        return self._write(td, self.request(message), full=False)

    def _write(self, td: TensorDictBase, reply: dict, full: bool) -> TensorDictBase:
        keys = ("chunk", "latents", "chunk_state", "noise") if full else ("chunk", "latents")
        lift = (lambda x: x[None]) if td.batch_dims == 1 else (lambda x: x)
        for name in keys:
            td.set((Keys.POLICY, name), lift(torch.from_numpy(reply[name])))
        if full:
            td.set(CHUNK_ID, lift(torch.tensor(int(reply["chunk_id"]))))
        td.set(SERVER_MS, lift(torch.tensor(float(reply["compute_ms"]))))
        return td

