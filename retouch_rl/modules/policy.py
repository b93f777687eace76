"""The ReTouch policy: context backbone -> action experts -> refinement operator [SPEC 3-5].

``ReTouchPolicy`` holds the backbone, the deployed FAE and, for training only, the HAE and the
alignment projector. Inference is two calls, carried through the TensorDict under ``Keys.POLICY``:

- ``full_pass(td)``: backbone (once per chunk, cached as ``Keys.CONTEXT``) + FAE at offset 0;
- ``refine(td, offset)``: FAE only, with the newest tactile window and the carried latents.

Normalization: actions and proprio are normalized with dataset statistics held as buffers;
``Keys.CHUNK`` is always denormalized (absolute joint commands, rad). ``Keys.CHUNK_STATE`` is the raw
proprio at the chunk start. With ``actions="delta"`` the experts model the chunk minus that state
on the joints of ``delta_mask`` (``action_mean``/``action_std`` then hold those deltas' statistics):
a reach is a small motion from where the arm is, and a position servo's force is its target minus
its measured angle, so both are resolved finely. The training losses live in ``objectives/policy_loss.py``.
"""
from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any, Mapping

import torch
from safetensors.torch import save_file
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from retouch_rl.atomic import atomic_path
from retouch_rl.integrity import IntegrityError, load_state_checked, read_safetensors, seal_json, verify_json
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.modules.action_expert import ActionExpert
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.context_backbone import ContextBackbone, ScratchContextBackbone, instruction_strings
from retouch_rl.modules.flow_matching import sample_noise
from retouch_rl.modules.refinement import RefinementOperator, offsets_tensor, refine_chunk
from retouch_rl.schema import HISTORY, HORIZON, REFINE_OFFSETS, STATE_DIM, TACTILE_FRAME, Keys, check_tensor

STD_FLOOR = 1e-4  # joints that never move in the demos keep a finite scale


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
    """

    def __init__(
        self,
        cfg: PolicyConfig | None = None,
        layout: TactileLayout | None = None,
        deploy: bool = False,
        backbone: ContextBackbone | None = None,
    ) -> None:
        super().__init__()
        self.cfg = cfg = cfg if cfg is not None else PolicyConfig.preset("small")
        self.in_keys = [(Keys.IMAGES, v) for v in cfg.views] + [
            Keys.INSTRUCTION, Keys.TASK_ID, Keys.PROPRIO, Keys.TACTILE_WINDOW, Keys.NOISE,
        ]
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

    def tactile_encoders(self) -> list[nn.Module]:
        """Each expert's own tactile encoder (for freezing, pretrained loading, statistics)."""
        return [e.tactile for e in (self.fae, self.hae) if e is not None and e.tactile is not None]

    def load_pretrained_tpe(self, path: str | Path) -> None:
        """Initialize both experts' TPE copies from stage-1 weights (``TPEPretrainLoss.export_encoder``),
        after checking the sha256 in its header (a file without one, e.g. from
        ``TactilePatchEncoder.save``, loads with a warning)."""
        for enc in self.tactile_encoders():
            if not hasattr(enc, "load_pretrained") or self.cfg.switches.tactile != "tpe":
                raise ValueError(f"variant {self.cfg.variant!r}: has no Tactile-Patch Encoder to load")
        for enc in self.tactile_encoders():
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
        images = {}
        for view in self.cfg.views:
            if validate and (Keys.IMAGES, view) not in td.keys(True):
                raise ValueError(f"images: missing ({Keys.IMAGES!r}, {view!r}), expected (B, H, W, 3) uint8")
            images[view] = td.get((Keys.IMAGES, view))
        batch = td.batch_size[0]
        texts = instruction_strings(td.get(Keys.INSTRUCTION, None), batch)
        task_id = td.get(Keys.TASK_ID, None)
        if texts is None and task_id is None:
            raise ValueError(f"td: needs {Keys.INSTRUCTION!r} (B strings) or {Keys.TASK_ID!r} (B,)")
        return self.backbone.encode(images, texts, task_id)

    def _proprio(self, td: TensorDict, key=Keys.PROPRIO, validate: bool = True) -> torch.Tensor:
        x = td.get(key)
        return check_tensor(str(key), x, (STATE_DIM,), batch_dims=1) if validate else x

    def _window(self, td: TensorDict, key=Keys.TACTILE_WINDOW, validate: bool = True) -> torch.Tensor | None:
        if not self.uses_tactile:
            return None
        if not validate:
            return td.get(key)
        if key not in td.keys(True):
            raise ValueError(f"{key}: missing, expected (B, {HISTORY}, {', '.join(map(str, TACTILE_FRAME))})")
        return check_tensor(str(key), td.get(key), (HISTORY, *TACTILE_FRAME), batch_dims=1)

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
        proprio = self._proprio(td, validate=validate)
        context = self.encode_context(td, validate)
        noise = td.get(Keys.NOISE, None)
        if noise is None:
            noise = sample_noise((batch, HORIZON, STATE_DIM), generator).to(proprio.device)
        if validate:
            check_tensor(str(Keys.NOISE), noise, (HORIZON, STATE_DIM), batch_dims=1)
        offset = offsets_tensor(0, batch)
        latents, chunk = refine_chunk(
            self.fae, context, self.normalize_state(proprio), self._window(td, validate=validate), None, offset, noise,
            self.cfg.flow_steps,
        )
        td.set(Keys.CONTEXT, context)
        td.set(Keys.CHUNK_STATE, proprio)
        td.set(Keys.NOISE, noise)
        td.set(Keys.LATENTS, latents)
        td.set(Keys.CHUNK, self.denormalize_actions(chunk, proprio))
        return td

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
        raw_state = self._proprio(td, Keys.CHUNK_STATE, validate)
        state = self.normalize_state(raw_state)
        latents, chunk = refine_chunk(
            self.fae, td.get(Keys.CONTEXT), state, self._window(td, validate=validate), td.get(Keys.LATENTS),
            offsets_tensor(offset, batch), td.get(Keys.NOISE), self.cfg.flow_steps, update,
        )
        td.set(Keys.LATENTS, latents)
        td.set(Keys.CHUNK, self.denormalize_actions(chunk, raw_state))
        return td

    def refinement_operator(self) -> RefinementOperator:
        """The FAE-only refinement operator as a tensor-level module (normalized units)."""
        return RefinementOperator(self.fae, self.cfg.flow_steps)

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
            latents=Unbounded(shape=(*bs, c.num_slots, c.expert_dim)),
            chunk=Unbounded(shape=(*bs, HORIZON, STATE_DIM)),
            shape=bs,
        )
        return Composite({Keys.POLICY: policy}, shape=bs)

    def make_tensordict_primer(self, batch_size: tuple[int, ...] = ()):
        """A ``TensorDictPrimer`` holding ``state_spec`` (zeros at reset)."""
        from torchrl.envs import TensorDictPrimer

        return TensorDictPrimer(self.state_spec(batch_size), reset_key="_reset", expand_specs=None)

    # --- deployable export -------------------------------------------------------------------------
    def export_deployable(self, path: str | Path) -> Path:
        """Write backbone + FAE + statistics (no HAE, no projector) to ``path/`` as
        ``model.safetensors`` + ``config.json``, each atomically; ``config.json`` is written last and
        carries the weights file's sha256 and its own (``integrity.seal_json``), so a kill between the
        two, or any later change, is refused by ``load_deployable``."""
        if not isinstance(self.backbone, ScratchContextBackbone):
            raise ValueError("export_deployable: only the built-in backbone is exported; save an adapter's weights itself")
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        keep = ("backbone.", "fae.", "action_", "proprio_", "delta_mask")
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items() if k.startswith(keep)}
        meta = {
            "config": self.cfg.to_dict(),
            "layout": self.layout.name,
            "layout_fingerprint": self.layout.fingerprint(),
            "layout_spec": self.layout.to_dict(),  # the hand travels with the weights
        }
        _atomic(path / "model.safetensors", lambda tmp: save_file(tensors, tmp))
        meta = seal_json(meta, {"model.safetensors": path / "model.safetensors"})
        _atomic(path / "config.json", lambda tmp: Path(tmp).write_text(json.dumps(meta, indent=2, sort_keys=True)))
        return path

    @classmethod
    def load_deployable(cls, path: str | Path, layout: TactileLayout | None = None) -> "ReTouchPolicy":
        """Rebuild the deploy-only policy written by ``export_deployable`` (no pickle is loaded).

        Both files are checked against the sha256 ``config.json`` carries (an export written before
        checksums loads with a warning); every failure is one ``ValueError`` naming the file. The
        tactile layout is the one stored in the export unless ``layout`` is given (it must match).
        """
        path = Path(path)
        meta_path, weights_path = path / "config.json", path / "model.safetensors"
        meta = _read_export_meta(meta_path)
        if not verify_json(meta, meta_path, path):
            warnings.warn(f"{meta_path}: no sha256 (an export written before checksums); loaded unverified",
                          stacklevel=2)
        try:
            stored_layout = TactileLayout.from_dict(meta["layout_spec"]) if "layout_spec" in meta else builtin_layout()
            cfg = PolicyConfig.from_stored(meta["config"])
            fingerprint = meta["layout_fingerprint"]
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{meta_path}: not a policy export's config ({type(e).__name__}: {e})") from e
        layout = layout if layout is not None else stored_layout
        if fingerprint != layout.fingerprint():
            raise ValueError(f"{meta_path}: the export's tactile layout differs from the given one "
                             f"({stored_layout.difference(layout)})")
        tensors, _ = read_safetensors(weights_path)
        policy = cls(cfg, layout, deploy=True)
        load_state_checked(policy, tensors, weights_path)
        return policy.eval()


def example_inputs(cfg: PolicyConfig, batch: int = 1, seed: int = 0) -> TensorDict:
    """A random ``(B,)`` batch with every key ``full_pass`` and ``ReTouchLoss`` read (smoke tests, benchmarks).

    Taxel forces are in [0, 2) N, so some exceed the contact threshold; images are uint8 noise.
    """
    g = torch.Generator().manual_seed(seed)
    s = cfg.image_size
    images = {v: torch.randint(0, 256, (batch, s, s, 3), dtype=torch.uint8, generator=g) for v in cfg.views}
    td = TensorDict({Keys.IMAGES: TensorDict(images, batch_size=[batch])}, batch_size=[batch])
    td[Keys.PROPRIO] = torch.randn(batch, STATE_DIM, generator=g)
    td[Keys.TASK_ID] = torch.randint(0, cfg.num_tasks, (batch,), generator=g)
    td.set_non_tensor(Keys.INSTRUCTION, "Press the pipette button with the thumb")
    td[Keys.TACTILE_WINDOW] = torch.rand(batch, HISTORY, *TACTILE_FRAME, generator=g) * 2
    td[Keys.ACTION_CHUNK] = torch.randn(batch, HORIZON, STATE_DIM, generator=g)
    td[Keys.ACTION_MASK] = torch.ones(batch, HORIZON, dtype=torch.bool)
    td[Keys.FUTURE_TACTILE] = torch.rand(batch, HORIZON, *TACTILE_FRAME, generator=g) * 2
    td[Keys.OFFSET_TACTILE_WINDOWS] = torch.rand(batch, len(REFINE_OFFSETS), HISTORY, *TACTILE_FRAME, generator=g) * 2
    return td


def _batched(td: TensorDict, fn) -> TensorDict:
    """Run ``fn`` on a ``(B,)`` TensorDict; an unbatched one is given a batch of 1 and back."""
    if td.batch_dims == 1:
        return fn(td)
    if td.batch_dims == 0:
        out = fn(td.unsqueeze(0))
        return td.update(out.squeeze(0))
    raise ValueError(f"td: expected batch_size () or (B,), got {tuple(td.batch_size)}")


def _read_export_meta(path: Path) -> dict:
    """An export's ``config.json`` as a dict; a missing or malformed file is named."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file; expected a policy export folder (config.json + model.safetensors)")
    try:
        meta = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise IntegrityError(f"{path}: not valid JSON ({e})") from e
    if not isinstance(meta, dict):
        raise IntegrityError(f"{path}: expected a JSON object, got {type(meta).__name__}")
    return meta


def _atomic(path: Path, write) -> None:
    with atomic_path(path, sole_writer=True) as tmp:  # a killed export's temp file goes first
        write(str(tmp))
