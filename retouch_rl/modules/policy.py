"""The ReTouch policy: context backbone -> action experts -> refinement operator [SPEC 3-5].

``ReTouchPolicy`` holds the backbone, the deployed FAE and, for training only, the HAE and the
alignment projector. Inference is two calls, carried through the TensorDict under ``Keys.POLICY``, each a
``TensorDictSequential`` of the steps in ``policy_steps.py`` (``ReTouchPolicy.steps``):

- ``full_pass(td)``: TPE -> backbone (once per chunk, cached as ``Keys.CONTEXT``) -> FAE at offset 0;
- ``refine(td, offset)``: TPE -> refinement operator (FAE only), with the newest tactile window and
  the carried latents.

The token counts follow the tactile layout (``F`` fingers, ``N`` taxels each): windows are
``(B, 10, F, N, 3)``, latents ``(B, 4F, D)``.

Normalization: actions and proprio are normalized with dataset statistics held as buffers;
``Keys.CHUNK`` is always denormalized (absolute joint commands, rad). ``Keys.CHUNK_STATE`` is the raw
proprio at the chunk start. With ``actions="delta"`` the experts model the chunk minus that state
on the joints of ``delta_mask`` (``action_mean``/``action_std`` then hold those deltas' statistics):
a reach is a small motion from where the arm is, and a position servo's force is its target minus
its measured angle, so both are resolved finely. The training losses live in ``objectives/policy_loss.py``.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.action_expert import ActionExpert
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.context_backbone import ContextBackbone, ScratchContextBackbone
from retouch_rl.modules.flow_matching import sample_noise
from retouch_rl.modules.policy_compile import InferenceOptions, autocast, compiled_passes, inference_dtype
from retouch_rl.modules.policy_export import export_deployable, load_deployable
from retouch_rl.modules.policy_steps import INTERMEDIATE_KEYS, build_steps, encode_context
from retouch_rl.modules.refinement import RefinementOperator, offsets_tensor
from retouch_rl.modules.tactile_encoder import TactilePatchEncoder
from retouch_rl.modules.taxel_normalization import TaxelNormalization
from retouch_rl.schema import HISTORY, HORIZON, REFINE_OFFSETS, STATE_DIM, STD_FLOOR, Keys, check_tensor, tactile_frame

# The inputs full_pass/refine read, by name: what ``set_keys`` may rename (the carried state keeps its keys).
INPUT_KEYS = {"images": Keys.IMAGES, "instruction": Keys.INSTRUCTION, "task_id": Keys.TASK_ID,
              "proprio": Keys.PROPRIO, "tactile_window": Keys.TACTILE_WINDOW}


def _mean_std(stats: Any, name: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``(name_mean, name_std)``, both ``(18,)``, checked."""
    mean, std = _stat(stats, name, "mean"), _stat(stats, name, "std")
    if mean is None or std is None:
        raise ValueError(f"stats: missing {name}_mean/{name}_std (entries of the dataset's stats.json), "
                         f"expected shape ({STATE_DIM},)")
    check_tensor(f"{name}_mean", mean, (STATE_DIM,), batch_dims=0)
    check_tensor(f"{name}_std", std, (STATE_DIM,), batch_dims=0)
    if (std < 0).any():
        raise ValueError(f"{name}_std: expected values >= 0, got {std.tolist()}")
    return mean, std


def _stat(stats: Any, name: str, part: str) -> torch.Tensor | None:
    """``stats["<name>_<part>"]`` (a ``DatasetStats`` or a flat mapping); None when absent."""
    try:
        value = stats[f"{name}_{part}"]
    except KeyError:
        return None
    return torch.as_tensor(value, dtype=torch.float32)


class ReTouchPolicy(TensorDictModuleBase):
    """The ReTouch policy (any variant of ``PolicyConfig.variant``); ``forward`` is ``full_pass``.

    ``deploy=True`` builds only what deployment needs (backbone + FAE), as ``load_deployable`` does.
    ``backbone`` may be any object following ``ContextBackbone`` (e.g. a pretrained pi0 adapter).
    ``layout`` is the hand: its finger and taxel counts set every tactile shape and token count.
    ``steps``/``pipelines`` expose the TensorDict composition; ``set_keys`` renames the inputs.
    ``set_inference`` picks the deployment precision and compilation (``policy_compile.py``).
    """

    # float32 and eager until ``set_inference``: training and the tests see the plain math.
    inference = InferenceOptions()
    _passes = None  # the operator's compiled expert passes (policy_compile.CompiledPasses) or None

    def __init__(
        self,
        cfg: PolicyConfig | None = None,
        layout: TactileLayout | None = None,
        deploy: bool = False,
        backbone: ContextBackbone | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else PolicyConfig.preset("small")
        self._keys = dict(INPUT_KEYS)
        self.in_keys = self._input_keys()
        self.out_keys = [Keys.CONTEXT, Keys.CHUNK_STATE, Keys.NOISE, Keys.LATENTS, Keys.CHUNK]
        self.layout = layout if layout is not None else builtin_layout()
        self.backbone = backbone if backbone is not None else ScratchContextBackbone(cfg)
        self._check_backbone()
        self.fae = ActionExpert(cfg, self.layout, foresight_queries=True)
        self.hae = self.projector = None
        if not deploy and cfg.switches.foresight:
            self.hae = ActionExpert(cfg, self.layout, foresight_queries=False)
            d, p = cfg.expert_dim, cfg.projector_dim
            self.projector = nn.Sequential(nn.Linear(d, p), nn.SiLU(), nn.Linear(p, d))
        for name in ("action", "proprio"):
            self.register_buffer(f"{name}_mean", torch.zeros(STATE_DIM))
            self.register_buffer(f"{name}_std", torch.ones(STATE_DIM))
        if cfg.actions == "delta":  # 1 on the joints modelled as deltas (set with the statistics)
            self.register_buffer("delta_mask", torch.ones(STATE_DIM))
        self._compose()

    def _compose(self) -> None:
        # Not submodules: the steps share the modules above, so the state_dict keys stay theirs.
        self.__dict__["_steps"], self.__dict__["_pipelines"] = build_steps(self, self._keys)
        self._steps["refine"].operator.passes = self._passes  # one operator serves every expert step

    def _input_keys(self) -> list:
        k = self._keys
        images = (k["images"],) if isinstance(k["images"], str) else tuple(k["images"])
        return [(*images, v) for v in self.cfg.views] + [
            k["instruction"], k["task_id"], k["proprio"], k["tactile_window"], Keys.NOISE,
        ]

    def set_keys(self, **keys) -> ReTouchPolicy:
        """Read the inputs of ``full_pass``/``refine`` under other keys, by name (``INPUT_KEYS``):
        ``images`` (the views go below it), ``instruction``, ``task_id``, ``proprio``, ``tactile_window``.
        The carried state keeps its keys under ``Keys.POLICY``; ``encode_context`` and the training
        loss read our names (the loss renames a batch in TorchRL's names itself). Returns ``self``."""
        unknown = sorted(set(keys) - set(INPUT_KEYS))
        if unknown:
            raise ValueError(f"set_keys: unknown inputs {unknown}; expected some of {sorted(INPUT_KEYS)}")
        self._keys.update(keys)
        self.in_keys = self._input_keys()
        self._compose()
        return self

    def use_torchrl_vla_keys(self) -> ReTouchPolicy:
        """``set_keys`` with TorchRL's VLA names (``retouch_rl/vla_keys.py``) for the inputs that have
        one: ``("observation", "state")``, ``("observation", "image")``, ``language_instruction``; so
        a TorchRL VLA TensorDict is fed directly."""
        from retouch_rl.vla_keys import TORCHRL_VLA_KEYS

        return self.set_keys(**{name: TORCHRL_VLA_KEYS[key] for name, key in INPUT_KEYS.items() if key in TORCHRL_VLA_KEYS})

    def set_inference(self, precision: str = "fp32", compile: str = "none") -> ReTouchPolicy:
        """Deployment speed of ``full_pass``/``refine`` (``policy_compile.py``): ``precision`` auto |
        bf16 | fp32 (bf16 autocast; outputs stay float32) and ``compile`` none | default |
        reduce-overhead (the FAE's passes through ``torch.compile``, captured as CUDA graphs on CUDA).
        The same options again keep the compiled graphs. Returns ``self``."""
        options = InferenceOptions(precision, compile)
        inference_dtype(options.precision, self.action_mean.device)  # bf16 on a device without it fails here
        if options.compile != self.inference.compile:
            self._passes = compiled_passes(self.fae, options.compile)
            self._steps["refine"].operator.passes = self._passes
        self.inference = options
        return self

    @property
    def steps(self) -> dict[str, TensorDictModuleBase | None]:
        """The TensorDict steps ``full_pass`` and ``refine`` compose (``policy_steps.py``), by name:
        ``tactile`` (None without touch), ``context``, ``foresight``, ``refine``, ``one_shot``
        (refine with the latents kept). They share this policy's parameters and statistics."""
        return dict(self._steps)

    @property
    def pipelines(self) -> dict[str, TensorDictModuleBase]:
        """The ``TensorDictSequential`` behind ``full_pass`` (``"full_pass"``) and ``refine``
        (``"refine"``; ``"one_shot"`` with ``update_latents=False``), without the input checks;
        run alone, they leave the intermediates (tactile tokens, offset) in the TensorDict."""
        return dict(self._pipelines)

    @property
    def tactile_frame(self) -> tuple[int, int, int]:
        """``(F, N, 3)``: one tactile frame of this policy's layout."""
        return tactile_frame(self.layout)

    @property
    def num_slots(self) -> int:
        """Foresight-query / latent tokens: 4 segments x the layout's fingers (0 without foresight)."""
        return self.fae.num_slots

    def _check_backbone(self) -> None:
        b, c = self.backbone, self.cfg
        got = (b.num_layers, b.kv_heads, b.head_dim)
        if got != (c.num_layers, c.kv_heads, c.head_dim):
            raise ValueError(
                f"backbone: expected (num_layers, kv_heads, head_dim) = {(c.num_layers, c.kv_heads, c.head_dim)} "
                f"to match the experts, got {got}"
            )

    @property
    def uses_tactile(self) -> bool:
        return self.cfg.switches.tactile != "none"

    # --- normalization ----------------------------------------------------------------------------
    def set_normalization(self, stats: Mapping[str, Any] | Any) -> None:
        """Load dataset statistics: ``action_*``/``proprio_*`` ``(18,)`` and ``taxel_*`` ``(3,)`` mean/std,
        and with ``actions="delta"`` also ``action_delta_*`` ``(18,)``.

        With ``actions="delta"`` a joint is modelled as a delta where its delta spread is narrower
        than its absolute one (the arm, a pressing finger); a joint the demos hold at one target (a
        curled finger) stays absolute, since its delta would carry the state's whole spread.
        ``stats`` is a ``DatasetStats`` or a flat mapping with the same entries (``stats["action_mean"]``).
        """
        (action_mean, action_std), (proprio_mean, proprio_std) = _mean_std(stats, "action"), _mean_std(stats, "proprio")
        if self.cfg.actions == "delta":
            delta_mean, delta_std = _mean_std(stats, "action_delta")
            use = delta_std < action_std
            self.delta_mask.copy_(use.float())
            action_mean, action_std = torch.where(use, delta_mean, action_mean), torch.where(use, delta_std, action_std)
        for name, value in (("action_mean", action_mean), ("action_std", action_std.clamp_min(STD_FLOOR)),
                            ("proprio_mean", proprio_mean), ("proprio_std", proprio_std.clamp_min(STD_FLOOR))):
            getattr(self, name).copy_(value)
        mean, std = _stat(stats, "taxel", "mean"), _stat(stats, "taxel", "std")
        if mean is not None and std is not None:
            for enc in self.tactile_encoders():
                enc.set_normalization(mean, std.clamp_min(STD_FLOOR))

    def tactile_encoders(self) -> list[TaxelNormalization]:
        """Each expert's own tactile encoder (for freezing, pretrained loading, statistics)."""
        return [e.tactile for e in (self.fae, self.hae) if e is not None and e.tactile is not None]

    def load_pretrained_tpe(self, path: str | Path) -> None:
        """Initialize both experts' TPE copies from stage-1 weights (``TPEPretrainLoss.export_encoder``),
        after checking the sha256 in its header (a file without one, e.g. from
        ``TactilePatchEncoder.save``, loads with a warning)."""
        encoders = self.tactile_encoders()
        if self.cfg.switches.tactile != "tpe" or not all(isinstance(e, TactilePatchEncoder) for e in encoders):
            raise ValueError(f"variant {self.cfg.variant!r}: has no Tactile-Patch Encoder to load")
        for enc in encoders:
            if isinstance(enc, TactilePatchEncoder):  # always, after the check above
                enc.load_pretrained(path)

    def normalize_state(self, proprio: torch.Tensor) -> torch.Tensor:
        return (proprio - self.proprio_mean) / self.proprio_std

    def _origin(self, state: torch.Tensor) -> torch.Tensor | float:
        """``(B, 1, 18)``: what the modelled chunk is relative to (the state on delta joints, else 0)."""
        return (state * self.delta_mask).unsqueeze(1) if self.cfg.actions == "delta" else 0.0

    def normalize_actions(self, actions: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """``(B, 16, 18)`` absolute joint targets -> the experts' normalized chunk; ``state`` ``(B, 18)``
        is the raw chunk-start proprio (used by ``actions="delta"``)."""
        return (actions - self._origin(state) - self.action_mean) / self.action_std

    def denormalize_actions(self, chunk: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The inverse of ``normalize_actions``: absolute joint targets ``(B, 16, 18)``, rad."""
        return chunk * self.action_std + self.action_mean + self._origin(state)

    # --- inputs -----------------------------------------------------------------------------------
    def encode_context(self, td: TensorDict, validate: bool = True) -> TensorDict:
        """Backbone pass: the per-layer K/V cache of ``td``'s images and instruction/task id."""
        return encode_context(self.backbone, self.cfg.views, td, validate)

    def _proprio(self, td: TensorDict, key=Keys.PROPRIO, validate: bool = True) -> torch.Tensor:
        x = td.get(key)
        return check_tensor(str(key), x, (STATE_DIM,), batch_dims=1) if validate else x

    def _window(self, td: TensorDict, key=Keys.TACTILE_WINDOW, validate: bool = True) -> torch.Tensor | None:
        if not self.uses_tactile:
            return None
        if not validate:
            return td.get(key)
        frame = self.tactile_frame
        if key not in td.keys(True):
            raise ValueError(f"{key}: missing, expected (B, {HISTORY}, {', '.join(map(str, frame))}) for layout "
                             f"{self.layout.name!r}")
        return check_tensor(str(key), td.get(key), (HISTORY, *frame), batch_dims=1)

    # --- inference --------------------------------------------------------------------------------
    def full_pass(self, td: TensorDict, generator: torch.Generator | None = None, *, validate: bool = True) -> TensorDict:
        """Backbone + FAE at offset 0. Writes CONTEXT, CHUNK_STATE, NOISE, LATENTS, CHUNK (see schema).

        ``Keys.NOISE`` ``(B, 16, 18)`` is used when present; otherwise drawn (seeded by ``generator``).
        ``validate=False`` skips the checks of keys, shapes and finiteness: for a caller that owns
        the inputs' specs (a collector's inner loop); the results are the same bits.
        """
        return _batched(td, lambda t: self._full_pass(t, generator, validate))

    def _full_pass(self, td: TensorDict, generator, validate: bool) -> TensorDict:
        batch = td.batch_size[0]
        proprio = self._proprio(td, self._keys["proprio"], validate)
        if validate:
            self._window(td, self._keys["tactile_window"])
        noise = td.get(Keys.NOISE, None)
        if noise is None:
            noise = sample_noise((batch, HORIZON, STATE_DIM), generator).to(proprio.device)
        if validate:
            check_tensor(str(Keys.NOISE), noise, (HORIZON, STATE_DIM), batch_dims=1)
        td.set(Keys.NOISE, noise)
        return self._run("full_pass", td)

    def forward(self, td: TensorDict) -> TensorDict:
        """Same as ``full_pass`` (the start of a chunk)."""
        return self.full_pass(td)

    def refine(self, td: TensorDict, offset: int | torch.Tensor, update_latents: bool = True, *,
               validate: bool = True) -> TensorDict:
        """FAE only, at ``offset`` (int or ``(B,)``), with the newest ``Keys.TACTILE_WINDOW``.

        Writes the regenerated CHUNK (aligned with the chunk start) and, unless the latents are
        fixed (``update_latents=False`` or the ``fixed_latents`` variant), the refined LATENTS.
        ``validate=False``: as in ``full_pass``.
        """
        update = update_latents and self.cfg.switches.refine_latents
        return _batched(td, lambda t: self._refine(t, offset, update, validate))

    def _refine(self, td: TensorDict, offset, update: bool, validate: bool) -> TensorDict:
        batch = td.batch_size[0]
        if validate:
            keys = set(td.keys(True))
            for key in (Keys.CONTEXT, Keys.CHUNK_STATE, Keys.NOISE, Keys.LATENTS):
                if key not in keys:
                    raise ValueError(f"{key}: missing; call full_pass first (refine reads the carried policy state)")
            self._proprio(td, Keys.CHUNK_STATE)
            self._window(td, self._keys["tactile_window"])
        return self._run("refine" if update else "one_shot", td.set(Keys.OFFSET, offsets_tensor(offset, batch)))

    def _run(self, name: str, td: TensorDict) -> TensorDict:
        """One of ``pipelines`` on ``td``, in place; the steps' intermediates never stay in ``td``."""
        device = self.action_mean.device
        dtype = inference_dtype(self.inference.precision, device)
        try:
            with autocast(dtype, device):
                out = self._pipelines[name](td)
            return out if dtype is None else _float32_outputs(out)
        finally:
            for key in INTERMEDIATE_KEYS:
                if key in td.keys(True):
                    td.del_(key)

    def refinement_operator(self) -> RefinementOperator:
        """The FAE-only refinement operator as a tensor-level module (normalized units)."""
        return self._steps["refine"].operator

    # --- carried state for a TorchRL collector -----------------------------------------------------
    def state_spec(self, batch_size: int | tuple[int, ...] = ()):
        """``Composite`` of everything ``refine`` reads under ``Keys.POLICY``, fixed shapes per preset;
        ``batch_size`` is a shape, or an int for ``(batch_size,)``."""
        from torchrl.data import Composite, Unbounded

        c, bs = self.cfg, torch.Size([batch_size] if isinstance(batch_size, int) else batch_size)
        kv = (c.num_layers, c.kv_heads, self.backbone.context_len, c.head_dim)
        context = Composite(
            k=Unbounded(shape=(*bs, *kv)),
            v=Unbounded(shape=(*bs, *kv)),
            valid=Unbounded(shape=(*bs, self.backbone.context_len), dtype=torch.bool),
            shape=bs,
        )
        policy = Composite(
            context=context,
            chunk_state=Unbounded(shape=(*bs, STATE_DIM)),
            noise=Unbounded(shape=(*bs, HORIZON, STATE_DIM)),
            latents=Unbounded(shape=(*bs, self.num_slots, c.expert_dim)),
            chunk=Unbounded(shape=(*bs, HORIZON, STATE_DIM)),
            shape=bs,
        )
        return Composite({Keys.POLICY: policy}, shape=bs)

    def make_tensordict_primer(self, batch_size: tuple[int, ...] = ()):
        """A ``TensorDictPrimer`` holding ``state_spec`` (zeros at reset)."""
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer(self.state_spec(batch_size), reset_key="_reset", expand_specs=None)

    # --- deployable export (policy_export.py) --------------------------------------------------------
    def export_deployable(self, path: str | Path) -> Path:
        """Write backbone + FAE + statistics (no HAE, no projector) to ``path/`` as
        ``model.safetensors`` + ``config.json``, each atomically; ``config.json`` is written last and
        carries the weights file's sha256 and its own (``integrity.seal_json``), so a kill between the
        two, or any later change, is refused by ``load_deployable``."""
        return export_deployable(self, path)

    @classmethod
    def load_deployable(cls, path: str | Path, layout: TactileLayout | None = None) -> ReTouchPolicy:
        """Rebuild the deploy-only policy written by ``export_deployable`` (no pickle is loaded).

        Both files are checked against the sha256 ``config.json`` carries (an export written before
        checksums loads with a warning); every failure is one ``ValueError`` naming the file. The
        tactile layout is the one stored in the export unless ``layout`` is given (it must match).
        """
        return load_deployable(cls, path, layout)


def example_inputs(cfg: PolicyConfig, batch: int = 1, seed: int = 0, layout: TactileLayout | None = None) -> TensorDict:
    """A random ``(B,)`` batch with every key ``full_pass`` and ``ReTouchLoss`` read (smoke tests, benchmarks).

    Taxel forces are in [0, 2) N, so some exceed the contact threshold; images are uint8 noise. The
    tactile shapes are ``layout``'s hand (the built-in one by default).
    """
    frame = tactile_frame(layout)
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    images = {v: torch.randint(0, 256, (batch, s, s, 3), dtype=torch.uint8, generator=g) for v in cfg.views}
    td = TensorDict({Keys.IMAGES: TensorDict(images, batch_size=[batch])}, batch_size=[batch])
    td[Keys.PROPRIO] = torch.randn(batch, STATE_DIM, generator=g)
    td[Keys.TASK_ID] = torch.randint(0, cfg.num_tasks, (batch,), generator=g)
    td.set_non_tensor(Keys.INSTRUCTION, "Press the pipette button with the thumb")
    td[Keys.TACTILE_WINDOW] = torch.rand(batch, HISTORY, *frame, generator=g) * 2
    td[Keys.ACTION_CHUNK] = torch.randn(batch, HORIZON, STATE_DIM, generator=g)
    td[Keys.ACTION_MASK] = torch.ones(batch, HORIZON, dtype=torch.bool)
    td[Keys.FUTURE_TACTILE] = torch.rand(batch, HORIZON, *frame, generator=g) * 2
    td[Keys.OFFSET_TACTILE_WINDOWS] = torch.rand(batch, len(REFINE_OFFSETS), HISTORY, *frame, generator=g) * 2
    return td


def _float32_outputs(td: TensorDict) -> TensorDict:
    """The carried state in float32 after a bf16 call, as ``state_spec`` declares it (and callers
    store it): the context's keys/values, the latents and the chunk."""
    for key in (Keys.CONTEXT, Keys.LATENTS, Keys.CHUNK):
        value = td.get(key, None)
        if value is None:
            continue
        if isinstance(value, torch.Tensor):
            if value.is_floating_point() and value.dtype != torch.float32:
                td.set(key, value.float())
        elif any(x.is_floating_point() and x.dtype != torch.float32 for x in value.values(True, True)):
            td.set(key, value.apply(lambda x: x.float() if x.is_floating_point() else x))
    return td


def _batched(td: TensorDict, fn) -> TensorDict:
    """Run ``fn`` on a ``(B,)`` TensorDict; an unbatched one is given a batch of 1 and back."""
    if td.batch_dims == 1:
        return fn(td)
    if td.batch_dims == 0:
        out = fn(td.unsqueeze(0))
        return td.update(out.squeeze(0))
    raise ValueError(f"td: expected batch_size () or (B,), got {tuple(td.batch_size)}")
