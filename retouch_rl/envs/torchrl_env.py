"""TorchRL side: a native batched ``EnvBase`` over ``num_envs`` simulations of one task.

Keys (per env; a leading ``[num_envs]`` dim when ``num_envs > 1``):
``tactile`` (5, 120, 3), ``tactile_window`` (10, 5, 120, 3), ``proprio`` (18,),
``("images", view)`` (H, W, 3) uint8 for each view when ``render=True``, ``instruction`` (str),
``task_id`` (), ``score`` (), ``success`` (), ``expert_action`` (18,) with ``expert_labels=True``;
with ``expert_chunks=True`` the DAgger label of every 16th step (``Keys.LABEL_*``: the expert's
chunk from that state and the touch that follows it, ``envs/counterfactual.py``; zeros elsewhere);
with ``contact_state=True`` the privileged contact state the contact metrics read (``Keys.CONTACT``:
``pad_force`` (5, 3), ``object_velocity`` (5, 3) for a task that names its object, ``pulling`` ());
``action`` (18,); ``reward`` (1,) = credit gained; ``done``/``terminated``/``truncated`` (1,).

The simulations are stepped in one process, one after the other: MuJoCo's step is far cheaper
than a process hop on two cores (``benchmarks/bench_env.py`` measures it).

``observation_transforms(keys)`` adds what a policy reads beyond these keys (its
``observation_keys``): ViTacFormer's 16-frame ``proprio_history``/``touch_history``, through
TorchRL's ``CatFrames`` over the per-step proprio and touch signal (``TouchSignal``).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import CatFrames, EnvBase, Transform, UnsqueezeTransform

from retouch_rl.baseline_signals import HISTORY_FRAMES, ViTacKeys, touch_dim
from retouch_rl.envs.config import SimConfig
from retouch_rl.envs.counterfactual import expert_chunk
from retouch_rl.envs.gym_env import TactileHandEnv
from retouch_rl.schema import HISTORY, HORIZON, STATE_DIM, TACTILE_FRAME, VIEWS, Keys


class TactileHandTorchEnv(EnvBase):
    """``num_envs`` copies of one task, batched natively (see module docstring for the keys)."""

    def __init__(
        self,
        task: str,
        setting: str = "standard",
        num_envs: int = 1,
        render: bool = True,
        image_size: int = 96,
        seed: int = 0,
        expert_labels: bool = False,
        cfg: SimConfig | None = None,
        device: str | torch.device | None = None,  # None: CPU tensors with no device tag, so a
        # Collector with default options (policy device None) need not cast every step's TensorDict
        setting_params: dict | None = None,
        task_names: Sequence[str] | None = None,
        expert_chunks: bool = False,
        contact_state: bool = False,
    ):
        if int(num_envs) < 1:
            raise ValueError(f"num_envs: expected >= 1, got {num_envs}")
        self.num_envs = int(num_envs)
        batch = torch.Size([self.num_envs]) if self.num_envs > 1 else torch.Size([])
        super().__init__(batch_size=batch, device=device)
        self.envs = [TactileHandEnv(task, setting, render, image_size, cfg, setting_params=setting_params,
                                    task_names=task_names) for _ in range(self.num_envs)]
        self.task = task
        self.setting = setting
        self.render_images = bool(render)
        self.image_size = int(image_size)
        self.expert_labels = bool(expert_labels)
        self.expert_chunks = bool(expert_chunks)
        self.contact_state = bool(contact_state)
        self.has_object = self.envs[0].sim.object_body is not None
        self.control_dt = self.envs[0].control_dt
        self.instruction = self.envs[0].instruction
        self._episodes = np.zeros(self.num_envs, dtype=np.int64)
        self._make_specs()
        self.set_seed(seed)

    # ---- specs ---------------------------------------------------------------------------------
    def _make_specs(self) -> None:
        b = self.batch_size
        sim = self.envs[0].sim
        low = torch.as_tensor(sim.low, dtype=torch.float32).expand(*b, STATE_DIM)
        high = torch.as_tensor(sim.high, dtype=torch.float32).expand(*b, STATE_DIM)
        obs = {
            Keys.TACTILE: Unbounded((*b, *TACTILE_FRAME), dtype=torch.float32),
            Keys.TACTILE_WINDOW: Unbounded((*b, HISTORY, *TACTILE_FRAME), dtype=torch.float32),
            Keys.PROPRIO: Unbounded((*b, STATE_DIM), dtype=torch.float32),
            Keys.TASK_ID: Categorical(len(self.envs[0].task_names), shape=b, dtype=torch.int64),
            Keys.SCORE: Bounded(0.0, 1.0, shape=b, dtype=torch.float32),
            Keys.SUCCESS: Categorical(2, shape=b, dtype=torch.bool),
            Keys.INSTRUCTION: NonTensor(shape=b, example_data=self.instruction),
        }
        if self.expert_labels:
            obs[Keys.EXPERT_ACTION] = Bounded(low.clone(), high.clone(), shape=(*b, STATE_DIM), dtype=torch.float32)
        if self.expert_chunks:
            obs[Keys.LABELLED[0]] = Composite({
                Keys.LABELLED[1]: Categorical(2, shape=b, dtype=torch.bool),
                Keys.LABEL_CHUNK[1]: Unbounded((*b, HORIZON, STATE_DIM), dtype=torch.float32),
                Keys.LABEL_TACTILE[1]: Unbounded((*b, HORIZON, *TACTILE_FRAME), dtype=torch.float32),
                Keys.LABEL_MASK[1]: Categorical(2, shape=(*b, HORIZON), dtype=torch.bool),
            }, shape=b)
        if self.contact_state:
            obs[Keys.CONTACT] = Composite(self._contact_specs(b), shape=b)
        if self.render_images:
            s = self.image_size
            obs[Keys.IMAGES] = Composite(
                {v: Bounded(0, 255, shape=(*b, s, s, 3), dtype=torch.uint8) for v in VIEWS}, shape=b
            )
        self.observation_spec = Composite(obs, shape=b)
        self.action_spec = Bounded(low.clone(), high.clone(), shape=(*b, STATE_DIM), dtype=torch.float32)
        self.reward_spec = Unbounded((*b, 1), dtype=torch.float32)
        self.done_spec = Composite(
            {k: Categorical(2, shape=(*b, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")},
            shape=b,
        )

    def _contact_specs(self, b: torch.Size) -> dict:
        pads = (*b, TACTILE_FRAME[0], 3)
        specs = {Keys.PAD_FORCE[1]: Unbounded(pads, dtype=torch.float32),
                 Keys.PULLING[1]: Categorical(2, shape=b, dtype=torch.bool)}
        if self.has_object:
            specs[Keys.OBJECT_VELOCITY[1]] = Unbounded(pads, dtype=torch.float32)
        return specs

    # ---- EnvBase hooks -------------------------------------------------------------------------
    def _set_seed(self, seed: int | None) -> None:
        self._seed = 0 if seed is None else int(seed)
        self._episodes[:] = 0

    def _episode_seed(self, i: int) -> int:
        """Seed of env ``i``'s next episode: a pure function of (seed, env index, episode count)."""
        ss = np.random.SeedSequence([self._seed, i, int(self._episodes[i])])
        self._episodes[i] += 1
        return int(ss.generate_state(1)[0])

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = self._reset_mask(tensordict)
        for i, env in enumerate(self.envs):
            if mask[i]:
                env.reset(seed=self._episode_seed(i))
        dones = torch.zeros((self.num_envs, 1), dtype=torch.bool)
        return self._pack(dones, dones, dones, reward=None)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get(Keys.ACTION).detach().cpu().numpy().reshape(self.num_envs, STATE_DIM)
        rewards = np.zeros((self.num_envs, 1), dtype=np.float32)
        term = torch.zeros((self.num_envs, 1), dtype=torch.bool)
        trunc = torch.zeros_like(term)
        for i, env in enumerate(self.envs):
            _, r, te, tr, _ = env.step(action[i])
            rewards[i, 0], term[i, 0], trunc[i, 0] = r, te, tr
        return self._pack(term | trunc, term, trunc, reward=torch.from_numpy(rewards))

    def _reset_mask(self, tensordict) -> np.ndarray:
        if tensordict is None or "_reset" not in tensordict.keys():
            return np.ones(self.num_envs, dtype=bool)
        return tensordict.get("_reset").reshape(self.num_envs).cpu().numpy().astype(bool)

    def _pack(self, done, terminated, truncated, reward) -> TensorDictBase:
        """The output TensorDict. A single env skips stacking (the per-step overhead matters at
        > 1000 steps/s); the instruction's non-tensor leaf is built once and shared."""
        sims = [e.sim for e in self.envs]
        one = self.num_envs == 1

        def gather(values):
            return torch.from_numpy(values[0] if one else np.stack(values))

        data = {
            Keys.TACTILE: gather([s.tactile for s in sims]),
            Keys.TACTILE_WINDOW: gather([s.tactile_window for s in sims]),
            Keys.PROPRIO: gather([s.proprio for s in sims]),
            Keys.TASK_ID: torch.full(self.batch_size, self.envs[0].task_id, dtype=torch.int64),
            Keys.SCORE: torch.tensor([s.status.credit for s in sims], dtype=torch.float32).reshape(self.batch_size),
            Keys.SUCCESS: torch.tensor([s.status.success for s in sims], dtype=torch.bool).reshape(self.batch_size),
            "done": done.reshape(*self.batch_size, 1),
            "terminated": terminated.reshape(*self.batch_size, 1),
            "truncated": truncated.reshape(*self.batch_size, 1),
        }
        if reward is not None:
            data["reward"] = reward.reshape(*self.batch_size, 1)
        if self.expert_labels:
            data[Keys.EXPERT_ACTION] = gather([e.expert_action() for e in self.envs])
        if self.expert_chunks:
            data[Keys.LABELLED[0]] = {k: gather(v) for k, v in self._labels(sims).items()}
        if self.contact_state:
            data[Keys.CONTACT] = self._contact(sims, gather)
        if self.render_images:
            views = [e.images() for e in self.envs]
            data[Keys.IMAGES] = {v: gather([im[v] for im in views]) for v in VIEWS}
        td = TensorDict(data, batch_size=self.batch_size, device=self.device)
        td.set(Keys.INSTRUCTION, self._instruction_leaf())
        return td

    def _contact(self, sims, gather) -> dict[str, torch.Tensor]:
        """The privileged contact state of each sim: true pad forces, the object's pad-relative
        velocity, and whether the task's pull acts (``Keys.CONTACT``)."""
        out = {Keys.PAD_FORCE[1]: gather([s.true_tactile.sum(1) for s in sims]),
               Keys.PULLING[1]: torch.tensor([s.task.pulling() for s in sims], dtype=torch.bool).reshape(self.batch_size)}
        if self.has_object:
            out[Keys.OBJECT_VELOCITY[1]] = gather([s.object_velocity().astype(np.float32) for s in sims])
        return out

    @staticmethod
    def _labels(sims) -> dict[str, list[np.ndarray]]:
        """The counterfactual expert chunk of each sim at a chunk start (every HORIZON steps), zeros elsewhere."""
        out: dict[str, list[np.ndarray]] = {"labelled": [], "action": [], "tactile": [], "mask": []}
        for sim in sims:
            due = sim.steps % HORIZON == 0 and sim.termination is None
            label = expert_chunk(sim) if due else {
                "action": np.zeros((HORIZON, STATE_DIM), np.float32),
                "tactile": np.zeros((HORIZON, *TACTILE_FRAME), np.float32),
                "mask": np.zeros(HORIZON, bool)}
            out["labelled"].append(np.asarray(due))
            for k, v in label.items():
                out[k].append(v)
        return out

    def _instruction_leaf(self):
        if getattr(self, "_instruction", None) is None:
            if self.num_envs == 1:
                self._instruction = NonTensorData(self.instruction, device=self.device)
            else:
                text = [NonTensorData(self.instruction, device=self.device) for _ in self.envs]
                self._instruction = NonTensorStack(*text)
        return self._instruction

    def close(self, *, raise_if_closed: bool = True) -> None:
        for env in getattr(self, "envs", []):
            env.close()
        super().close(raise_if_closed=raise_if_closed)


# ---- derived observations ------------------------------------------------------------------------
PROPRIO_FRAME = "proprio_frame"  # (1, 18): this step's proprio, one frame for CatFrames
TOUCH_FRAME = "touch_frame"  # (1, 6F): this step's tactile_features


class TouchSignal(Transform):
    """``touch_frame`` ``(..., 1, 6F)``: ``tactile_features`` of this step's frame, i.e. each finger's
    resultant force and its difference to the previous frame, read from the last two frames of
    ``tactile_window`` (at an episode start the first frame repeats there: a zero difference).

    The taxel sums are numpy float64 sums cast to float32 after the difference, as
    ``HistoryWindows.touch`` computes them from the stored frames, so the deployed signal is the
    training signal bit for bit (a recorded step's stored ``tactile`` is this step's frame).
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[Keys.TACTILE_WINDOW], out_keys=[TOUCH_FRAME])

    def _apply_transform(self, window: torch.Tensor) -> torch.Tensor:
        force = np.asarray(window[..., -2:, :, :, :].cpu().numpy(), dtype=np.float64).sum(-2)  # (..., 2, F, 3)
        force = torch.from_numpy(force).flatten(-2)  # (..., 2, 3F)
        signal = torch.cat([force[..., 1:, :], force[..., 1:, :] - force[..., :1, :]], -1)  # (..., 1, 6F)
        return signal.to(torch.float32)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        window = observation_spec[Keys.TACTILE_WINDOW]
        fingers = window.shape[-3]
        observation_spec[TOUCH_FRAME] = Unbounded((*window.shape[:-4], 1, touch_dim(fingers)), dtype=torch.float32,
                                                  device=window.device)
        return observation_spec


HISTORY_KEYS = (ViTacKeys.PROPRIO_HISTORY, ViTacKeys.TOUCH_HISTORY)


def observation_transforms(keys: Sequence) -> list[Transform]:
    """The env transforms that add ``keys`` (a policy's ``observation_keys``) to every step.

    ViTacFormer's histories (``HISTORY_KEYS``): the step's proprio and ``TouchSignal``, stacked over
    the last 16 steps by ``CatFrames`` (oldest first); before the episode's first step, its first
    frame repeats (``padding="same"``), as ``HistoryWindows`` pads a training window.
    """
    keys = tuple(keys)
    if not keys:
        return []
    unknown = [k for k in keys if k not in HISTORY_KEYS]
    if unknown:
        raise ValueError(f"observation_keys: no env transform adds {unknown}; known: {list(HISTORY_KEYS)}")
    return [
        TouchSignal(),
        UnsqueezeTransform(dim=-2, in_keys=[Keys.PROPRIO], out_keys=[PROPRIO_FRAME]),
        CatFrames(N=HISTORY_FRAMES, dim=-2, in_keys=[PROPRIO_FRAME, TOUCH_FRAME], out_keys=list(HISTORY_KEYS),
                  padding="same"),
    ]


class CopyExpertAction(torch.nn.Module):
    """Identity: the expert's label is the action."""

    def forward(self, expert_action: torch.Tensor) -> torch.Tensor:
        return expert_action.clone()


def expert_policy() -> TensorDictModule:
    """A policy that plays the env's ``expert_action`` (needs ``make_env(..., expert_labels=True)``)."""
    return TensorDictModule(CopyExpertAction(), in_keys=[Keys.EXPERT_ACTION], out_keys=[Keys.ACTION])


def make_env(
    task: str,
    setting: str = "standard",
    num_envs: int = 1,
    render: bool = True,
    image_size: int = 96,
    seed: int = 0,
    expert_labels: bool = False,
    setting_params: dict | None = None,
    task_names: Sequence[str] | None = None,
    expert_chunks: bool = False,
    contact_state: bool = False,
    **kw,
) -> TactileHandTorchEnv:
    """A TorchRL env of ``task`` (a registered task: ``registered_tasks()``) in ``setting`` (one of
    ``SETTINGS[task]``).

    ``setting_params`` overrides the setting's parameters (``Task.params``; ``retouch-rl show-env``
    lists them). ``task_names`` is the task list ``task_id`` indexes (a policy's
    ``cfg.task_names``; default ``default_task_names(task)``). ``expert_chunks`` adds the DAgger
labels and ``contact_state`` the privileged contact state of the contact metrics (module
    docstring). Extra keyword arguments are ``SimConfig`` fields (e.g. ``substeps=5``) or
    ``cfg=SimConfig(...)``.
    """
    cfg = kw.pop("cfg", None) or SimConfig()
    fields = set(SimConfig.__dataclass_fields__)
    unknown = sorted(set(kw) - fields)
    if unknown:
        raise ValueError(f"make_env: unknown options {unknown}; valid SimConfig fields: {sorted(fields)}")
    cfg = cfg.with_(**kw) if kw else cfg
    return TactileHandTorchEnv(task, setting, num_envs, render, image_size, seed, expert_labels, cfg,
                               setting_params=setting_params, task_names=task_names, expert_chunks=expert_chunks,
                               contact_state=contact_state)
