"""The multi-rate ReTouch policy as a TorchRL policy module [SPEC 5].

``MultiRatePolicy`` wraps any object with the ``ReTouchPolicy`` interface (``full_pass(td)``,
``refine(td, offset, update_latents)``, ``state_spec()``) and turns it into a per-step policy that
any TorchRL collector can run. A policy with only ``full_pass`` (a baseline such as
``ViTacFormerPolicy``: no refinement, no latents, no state of its own) runs under the schedules
that never refine (the execution baselines, ``no_intra_chunk``); a refining schedule refuses it.
What such a policy reads beyond ``POLICY_INPUTS`` it names in ``observation_keys`` (forwarded
here; the env adds them: ``envs/torchrl_env.observation_transforms``). Per env and per step it:

1. lands the in-flight result whose latency has elapsed (see ``schedules`` and ``latency``);
2. calls ``full_pass`` on the envs that start a chunk, and ``refine`` on the envs at a
   refinement offset, each batched over exactly those envs by index selection;
3. emits ``action``: the chunk's action at the env's phase, or the held last command.

All state lives in the rollout TensorDict under ``Keys.POLICY`` and is registered with a
``StatePrimer`` (``make_tensordict_primer()``), so partial resets re-initialise exactly the envs
that reset. It is env *state*, not an observation: a step holds it once, at the root (the state
after the step's call), not again under ``"next"``. State is written out of place: step tensors
share storage, and an in-place write would change steps the collector already stored. A step
replaces only the entries it changes (most steps: the clock and ``last_action``).

Shapes (B envs; an unbatched env is treated as B = 1):
  in:  ``proprio`` (B, 18), ``tactile_window`` (B, 10, 5, 120, 3), the images / instruction the
       wrapped policy reads, and the state below.
  out: ``action`` (B, 18) and the state: C's ``state_spec()`` keys (context, chunk_state, noise,
       latents (B, 20, D)), ``chunk`` (B, 16, 18), the clock fields of ``schedules`` (B,),
       ``last_action`` (B, 18), ``pending_chunk`` (B, 16, 18), ``pending_latents`` (B, 20, D);
       the execution baselines (``schedule=temporal_ensemble|rtc|async_blend``) add the entries of
       ``execution_baselines.stream_state_spec``.
"""
from __future__ import annotations

import time
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import TensorDictPrimer

from retouch_rl.collectors import schedules as S
from retouch_rl.collectors.latency import LatencyConfig, LatencyModel
from retouch_rl.modules.policy_compile import InferenceOptions
from retouch_rl.modules.seeded_noise import SeededNoise
from retouch_rl.schema import HORIZON, STATE_DIM, Keys

CONTROL_DT = 0.02  # the env's default control period (50 Hz); pass the env's own value
LAST_ACTION = (Keys.POLICY, "last_action")
PENDING_CHUNK = (Keys.POLICY, "pending_chunk")
PENDING_LATENTS = (Keys.POLICY, "pending_latents")
# Keys the wrapped policy's full pass writes and we carry across steps (besides CONTEXT).
_PASS_KEYS = (Keys.CHUNK_STATE, Keys.NOISE, Keys.LATENTS, Keys.CHUNK)
# What ``full_pass``/``refine`` read (the contract); only these are handed to the wrapped policy.
POLICY_INPUTS = (Keys.IMAGES, Keys.INSTRUCTION, Keys.TASK_ID, Keys.PROPRIO, Keys.TACTILE_WINDOW, Keys.POLICY)


class StatePrimer(TensorDictPrimer):
    """A ``TensorDictPrimer`` whose entries are env *state*, not observations.

    The stock primer registers its entries as observations, so every step repeats them under
    ``"next"`` (the env carries each into ``"next"``; step_mdp then carries ``"next"`` back to the
    root) and a collector stacks and copies them twice. The policy's state is an input of the next
    step, which is what TorchRL's ``state_spec`` describes: its entries live at the root only, and
    step_mdp keeps them from the root. Reset is unchanged (zeros, and on a partial reset only the
    envs that reset), so a rollout is the same step for step, with half the leaves.
    """

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        return observation_spec  # not an observation: nothing under "next"

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        # The stock primer's observation-spec hook is what adds (and batch-expands) the entries.
        input_spec["full_state_spec"] = super().transform_observation_spec(input_spec["full_state_spec"])
        return input_spec

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict  # step_mdp carries the state from the root


def clock_key(name: str) -> tuple[str, str]:
    """The TensorDict key of a clock field; ``phase`` is the schema's ``Keys.PHASE``."""
    return Keys.PHASE if name == "phase" else (Keys.POLICY, name)


def _policy_subspec(spec: Composite) -> Composite:
    """Accept C's ``state_spec()`` with or without the leading ``policy`` level."""
    return spec[Keys.POLICY] if Keys.POLICY in spec.keys() else spec


def _scatter(base: Any, idx: torch.Tensor | None, value: Any) -> Any:
    """Out-of-place ``base[idx] = value`` for a tensor or a TensorDict (``idx=None``: all rows)."""
    if idx is None:
        return value
    if isinstance(base, TensorDictBase):
        return base.apply(lambda b, v: b.index_put((idx,), v.to(b.dtype)), value)
    return base.index_put((idx,), value.to(base.dtype))


def _rows(mask: torch.Tensor) -> torch.Tensor | None:
    """Indices of the selected envs, or ``None`` when all are selected (no copy needed)."""
    return None if bool(mask.all()) else mask.nonzero().squeeze(-1)


class MultiRatePolicy(SeededNoise, TensorDictModuleBase):
    """Run a ReTouch-style policy at chunk rate with intra-chunk refinement, in sim time.

    ``inference`` (a ``policy_compile.InferenceOptions`` or a dict of its fields ``precision``,
    ``compile``) is set on the wrapped policy (``set_inference``): bf16 and a compiled FAE on a GPU."""

    def __init__(
        self,
        policy: torch.nn.Module,
        schedule: str = "blocking",
        *,
        offsets: tuple[int, ...] | None = None,
        latency: LatencyConfig | None = None,
        control_dt: float = CONTROL_DT,
        seed: int = 0,
        input_keys: tuple = POLICY_INPUTS,
        validate: bool = True,
        schedule_options: S.StreamOptions | dict | None = None,
        inference: InferenceOptions | dict | None = None,
    ) -> None:
        super().__init__()
        if not callable(getattr(policy, "full_pass", None)):
            raise ValueError(f"policy: expected an object with a full_pass() method, got {type(policy).__name__}")
        self.schedule = S.make_schedule(schedule, offsets, schedule_options)
        if self.schedule.refine_offsets and not callable(getattr(policy, "refine", None)):
            raise ValueError(f"schedule: {schedule!r} refines inside the chunk, but {type(policy).__name__} has no "
                             f"refine(); use a schedule without refinement: {', '.join(S.STREAM_SCHEDULES)} "
                             "or no_intra_chunk")
        if inference is not None:
            self._set_inference(policy, inference)
        self.policy = policy
        # Env entries the wrapped policy reads besides the schema's (added by env transforms).
        self.observation_keys = tuple(getattr(policy, "observation_keys", ()))
        variant = getattr(getattr(policy, "cfg", None), "variant", "full")
        S.check_variant(self.schedule, variant)
        self.stream = None  # the execution baselines stream full passes (execution_baselines.py)
        if self.schedule.stream is not None:
            # Imported here: execution_baselines reads this module's keys and helpers.
            from retouch_rl.collectors.execution_baselines import StreamExecution

            self.stream = StreamExecution(self.schedule, policy)
        self.latency = LatencyModel(latency or LatencyConfig(), control_dt)
        self.seed = int(seed)
        self.input_keys = (*input_keys, *self.observation_keys)
        # validate=False: the wrapped policy skips its input checks (ReTouchPolicy's fast path), for
        # envs whose specs already guarantee the inputs; the results are the same bits.
        self._call = {} if validate else {"validate": False}
        self._state_spec = self._build_state_spec()
        self.in_keys = [Keys.PROPRIO, Keys.TACTILE_WINDOW, *self.observation_keys, *self._state_keys()]
        self.out_keys = [Keys.ACTION, *self._state_keys()]

    @staticmethod
    def _set_inference(policy: torch.nn.Module, inference: InferenceOptions | dict) -> None:
        """``inference`` (precision, compile; ``policy_compile.py``) on the wrapped policy, which
        keeps it: every wrapper of one model shares its compiled graphs."""
        if not isinstance(inference, InferenceOptions):
            unknown = sorted(set(inference) - {"precision", "compile"})
            if unknown:
                raise ValueError(f"inference: unknown fields {unknown}; expected precision and/or compile")
        options = inference if isinstance(inference, InferenceOptions) else InferenceOptions(**dict(inference))
        if not callable(getattr(policy, "set_inference", None)):
            raise ValueError(f"inference: {type(policy).__name__} has no set_inference(); pass inference=None")
        policy.set_inference(options.precision, options.compile)

    # --- state spec and primer -----------------------------------------------------------
    def _build_state_spec(self) -> Composite:
        """The wrapped policy's state (none without ``state_spec()``), the chunk, the clock; the
        pending latents only for a policy that has latents to refine."""
        own = self.policy.state_spec() if callable(getattr(self.policy, "state_spec", None)) else Composite()
        inner = _policy_subspec(own).clone()
        if Keys.CHUNK[1] not in inner.keys():
            inner[Keys.CHUNK[1]] = Unbounded((HORIZON, STATE_DIM))
        inner[LAST_ACTION[1]] = Unbounded((STATE_DIM,))
        inner[PENDING_CHUNK[1]] = Unbounded((HORIZON, STATE_DIM))
        if Keys.LATENTS[1] in inner.keys():
            latents = inner[Keys.LATENTS[1]]
            inner[PENDING_LATENTS[1]] = Unbounded(latents.shape, dtype=latents.dtype)
        for name in S.CLOCK_FIELDS:
            dtype = S.CLOCK_DTYPES.get(name, torch.int64)
            if name == "phase":
                inner[name] = Bounded(0, HORIZON - 1, (), dtype=dtype)
            else:
                inner[name] = Unbounded((), dtype=dtype)
        if self.stream is not None:
            from retouch_rl.collectors.execution_baselines import stream_state_spec

            inner.update(stream_state_spec(self.schedule))
        return Composite({Keys.POLICY: inner})

    def state_spec(self) -> Composite:
        """Unbatched spec of everything carried under ``Keys.POLICY``."""
        return self._state_spec.clone()

    def _state_keys(self) -> list[tuple[str, ...]]:
        return [k for k in self._state_spec.keys(True, True)]

    def make_tensordict_primer(self) -> StatePrimer:
        """The primer that creates (and on reset re-zeros) the carried state, as env state."""
        return StatePrimer(self.state_spec(), expand_specs=True)

    def env_transforms(self) -> list:
        """What an env appends to run this policy: the transforms adding its ``observation_keys``
        (``envs/torchrl_env.observation_transforms``), then the state primer."""
        from retouch_rl.envs.torchrl_env import observation_transforms

        return [*observation_transforms(self.observation_keys), self.make_tensordict_primer()]

    # --- noise ---------------------------------------------------------------------------
    def _noise(self, n: int) -> torch.Tensor:
        """(n, 16, 18) flow-matching noise from the wrapper's own seeded stream (``SeededNoise``)."""
        return torch.randn((n, HORIZON, STATE_DIM), generator=self.generator)

    # --- one step ------------------------------------------------------------------------
    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims > 1:
            raise ValueError(f"tensordict: expected batch_size (B,) or (), got {tuple(tensordict.batch_size)}")
        state = _CarriedState(tensordict.get(Keys.POLICY), unbatched=tensordict.batch_dims == 0)
        clock = {n: state.get(n) for n in S.CLOCK_FIELDS}
        proprio = state.lift(tensordict.get(Keys.PROPRIO))
        # The command held while the first chunk is computed is the pose the episode started in.
        last = torch.where(clock["active"][:, None], state.get(LAST_ACTION[1]), proprio)

        if self.stream is not None:
            action, clock = self.stream.step(self, tensordict, state, clock, last)
        else:
            action, clock = self._chunk_step(tensordict, state, clock, last)

        state.set(LAST_ACTION[1], action)
        for name, value in clock.items():
            state.set(name, value)
        state.write_into(tensordict)
        return tensordict.set(Keys.ACTION, state.lower(action))

    def _chunk_step(self, tensordict: TensorDictBase, state: _CarriedState, clock: dict, last: torch.Tensor):
        """The chunk schedules' step: land, call, act; returns ``(action (B, 18), clock)``."""
        clock = S.plan_step(
            clock,
            self.schedule,
            on_land=lambda mask: self._land(state, mask),
            on_full=lambda mask: self._full_pass(tensordict, state, mask),
            on_refine=lambda offset, mask: self._refine(tensordict, state, offset, mask),
        )
        hold = S.holding(clock, self.schedule)
        chunk = state.get(Keys.CHUNK[1])
        planned = chunk.gather(1, clock["phase"].view(-1, 1, 1).expand(-1, 1, STATE_DIM)).squeeze(1)
        action = torch.where(hold[:, None], last, planned)
        return action, S.advance(clock, self.schedule)

    def _land(self, state: _CarriedState, mask: torch.Tensor) -> None:
        """Swap the landed refinement results of ``mask`` envs into the current chunk and latents."""
        inner = self._state_spec[Keys.POLICY]
        for key, pending in ((Keys.CHUNK, PENDING_CHUNK), (Keys.LATENTS, PENDING_LATENTS)):
            if pending[1] not in inner.keys():
                continue
            now = state.get(key[1])
            m = mask.view(-1, *([1] * (now.ndim - 1)))
            state.set(key[1], torch.where(m, state.get(pending[1]), now))

    def _select(self, tensordict: TensorDictBase, state: _CarriedState, idx: torch.Tensor | None) -> TensorDictBase:
        """The envs ``idx`` of the policy inputs (batched), with the current (partly updated) state."""
        work = tensordict.select(*(k for k in self.input_keys if k != Keys.POLICY), strict=False)  # shallow
        work = work.unsqueeze(0) if state.unbatched else work
        view = work.set(Keys.POLICY, state.as_tensordict())
        return view if idx is None else view[idx]

    def _full_pass(self, tensordict: TensorDictBase, state: _CarriedState, due: torch.Tensor) -> int:
        """Run ``full_pass`` on the ``due`` envs with fresh noise; return its latency in steps."""
        idx = _rows(due)
        sub = self._select(tensordict, state, idx)
        sub.set(Keys.NOISE, self._noise(sub.batch_size[0]))
        start = time.perf_counter()
        out = self.policy.full_pass(sub, **self._call)
        steps = self.latency.steps(True, time.perf_counter() - start)
        inner = self._state_spec[Keys.POLICY]
        for key in (Keys.CONTEXT, *_PASS_KEYS):
            if key[1] in inner.keys():
                state.set(key[1], _scatter(state.get(key[1]), idx, out.get(key)))
        return steps

    def _refine(self, tensordict: TensorDictBase, state: _CarriedState, offset: int, due: torch.Tensor) -> int:
        """Run ``refine`` on the ``due`` envs; its result waits as pending until it lands."""
        idx = _rows(due)
        sub = self._select(tensordict, state, idx)
        start = time.perf_counter()
        out = self.policy.refine(sub, offset, update_latents=self.schedule.update_latents, **self._call)
        steps = self.latency.steps(False, time.perf_counter() - start)
        state.set(PENDING_CHUNK[1], _scatter(state.get(PENDING_CHUNK[1]), idx, out.get(Keys.CHUNK)))
        state.set(PENDING_LATENTS[1], _scatter(state.get(PENDING_LATENTS[1]), idx, out.get(Keys.LATENTS)))
        return steps


class _CarriedState:
    """One step's view of the carried state, batched ``(B, ...)`` even for an unbatched env.

    Most steps read the clock, the chunk and the last command and replace only those: an entry is
    lifted to ``(B, ...)`` when it is read, and only the entries replaced are written back, out of
    place. The whole state is assembled only for the steps that call the wrapped policy.
    """

    def __init__(self, stored: TensorDictBase, unbatched: bool) -> None:
        self.stored, self.unbatched = stored, unbatched
        self.read: dict[str, Any] = {}  # entries as read, lifted
        self.new: dict[str, Any] = {}  # entries replaced this step

    def lift(self, value: Any) -> Any:
        return value.unsqueeze(0) if self.unbatched else value

    def lower(self, value: Any) -> Any:
        return value.squeeze(0) if self.unbatched else value

    def get(self, name: str) -> Any:
        if name in self.new:
            return self.new[name]
        if name not in self.read:
            self.read[name] = self.lift(self.stored.get(name))
        return self.read[name]

    def set(self, name: str, value: Any) -> None:
        if value is not self.read.get(name):  # a clock field the step left alone stays as stored
            self.new[name] = value

    def as_tensordict(self) -> TensorDictBase:
        """All entries, batched, as the wrapped policy reads them (a shallow copy: nothing is written into)."""
        td = self.lift(self.stored) if self.unbatched else self.stored.copy()
        for name, value in self.new.items():
            td.set(name, value)
        return td

    def write_into(self, tensordict: TensorDictBase) -> None:
        """Replace (never write into) the entries of ``tensordict`` this step changed."""
        for name, value in self.new.items():
            tensordict.set((Keys.POLICY, name), self.lower(value))
