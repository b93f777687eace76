"""Context backbone: the vision-language prefix whose per-layer keys/values the experts read [SPEC 3].

The paper starts from pi0's PaliGemma. This project keeps its *shape*: a prefix Transformer over
image and language tokens, run once per chunk, whose per-layer keys and values are cached and
attended by the action experts layer by layer (pi0's joint attention). The default,
``ScratchContextBackbone``, is small and trained from scratch; nothing downloads weights.

Pluggable backbones follow the ``ContextBackbone`` protocol below. An adapter for a pretrained
pi0/PaliGemma on a GPU must provide: ``num_layers`` equal to the experts' depth, ``kv_heads`` and
``head_dim`` equal to the policy config's (the experts' attention shares them), ``context_len``
(a fixed number of prefix tokens, padded if needed), and ``encode(images, instruction, task_id)``
returning the cache TensorDict described in ``ContextBackbone.encode``. Its own tokenizer and
image preprocessing live inside the adapter; its weights come from a local file, never a download.

Cache layout (``Keys.CONTEXT``, a sub-TensorDict with batch size ``(B,)``):
    ``k``, ``v``: ``(B, L, kv_heads, Lc, head_dim)`` float, the keys/values of every layer;
    ``valid``: ``(B, Lc)`` bool, False at padded text positions.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Protocol, cast, runtime_checkable

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torch import nn

from retouch_rl.modules.attention_mask import block_mask
from retouch_rl.modules.configuration import PolicyConfig
from retouch_rl.modules.image_tokenizers import image_tokenizer
from retouch_rl.schema import Keys, check_tensor


@runtime_checkable
class ContextBackbone(Protocol):
    """What the policy needs from a vision-language backbone."""

    num_layers: int
    kv_heads: int
    head_dim: int
    context_len: int

    def encode(
        self, images: Mapping[str, torch.Tensor], instruction: Sequence[str] | None, task_id: torch.Tensor | None
    ) -> TensorDict:
        """``images[view]`` ``(B, H, W, 3)`` uint8, ``B`` instruction strings and/or ``(B,)`` task ids
        -> the cache TensorDict (``k``, ``v``, ``valid``; see the module docstring)."""
        ...


# --- shared Transformer layer (used by the backbone and, with an external prefix, the experts) ---
class TransformerLayer(nn.Module):
    """Pre-norm Transformer layer with grouped-query attention over ``[prefix keys, own keys]``.

    ``forward(x (B, N, D), mask (B, 1, N, Lp + N), prefix_kv=((B, Hkv, Lp, hd),)*2 or None)`` returns
    the new ``x`` and this layer's own ``(k, v)``, each ``(B, Hkv, N, hd)``, so a caller can cache them.

    ``kv_only`` builds just the key/value projection: the backbone's last layer, whose outputs no
    one reads (the experts consume only its keys and values).
    """

    def __init__(
        self, dim: int, heads: int, kv_heads: int, head_dim: int, mlp: int, eps: float, kv_only: bool = False
    ) -> None:
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = (0 if kv_only else heads), kv_heads, head_dim
        self.norm1 = nn.LayerNorm(dim, eps=eps)
        self.qkv = nn.Linear(dim, (self.heads + 2 * kv_heads) * head_dim, bias=False)
        if kv_only:
            return
        self.out = nn.Linear(heads * head_dim, dim, bias=False)
        self.norm2 = nn.LayerNorm(dim, eps=eps)
        # Bias-free SiLU MLP: on a CPU, GELU costs 3x SiLU and biases add a pass per matmul.
        self.mlp = nn.Sequential(nn.Linear(dim, mlp, bias=False), nn.SiLU(), nn.Linear(mlp, dim, bias=False))

    def kv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(B, N, D)`` -> q ``(B, H, N, hd)``, k and v ``(B, Hkv, N, hd)``."""
        b, n, _ = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, n, self.heads + 2 * self.kv_heads, self.head_dim).transpose(1, 2)
        return qkv.split([self.heads, self.kv_heads, self.kv_heads], dim=1)

    def forward(
        self,
        x: torch.Tensor,
        mask: torch.Tensor,
        prefix_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        q, k, v = self.kv(x)
        keys, values = (k, v) if prefix_kv is None else (torch.cat([prefix_kv[0], k], 2), torch.cat([prefix_kv[1], v], 2))
        att = F.scaled_dot_product_attention(q, keys, values, attn_mask=mask, enable_gqa=True)
        x = x + self.out(att.transpose(1, 2).flatten(2))  # (B, H, N, hd) -> (B, N, H*hd) -> (B, N, D)
        x = x + self.mlp(self.norm2(x))
        return x, (k, v)


# --- inputs ---------------------------------------------------------------------------------
def instruction_strings(value, batch: int) -> list[str] | None:
    """The ``B`` instruction strings of a TensorDict entry (str, list, NonTensorData/Stack) or None."""
    if value is None:
        return None
    if hasattr(value, "tolist") and not isinstance(value, torch.Tensor):
        value = value.tolist()
    elif hasattr(value, "data") and not isinstance(value, torch.Tensor):
        value = value.data
    if isinstance(value, str):
        return [value] * batch
    value = list(value)
    if len(value) != batch or not all(isinstance(s, str) for s in value):
        raise ValueError(f"instruction: expected {batch} strings, got {value!r:.200}")
    return value


def encode_bytes(texts: Sequence[str], max_bytes: int) -> tuple[torch.Tensor, torch.Tensor]:
    """UTF-8 bytes, truncated/padded to ``max_bytes``: ids ``(B, max_bytes)`` long (256 = pad), valid bool."""
    ids = torch.full((len(texts), max_bytes), 256, dtype=torch.long)
    for i, s in enumerate(texts):
        raw = list(s.encode("utf-8"))[:max_bytes]
        ids[i, : len(raw)] = torch.tensor(raw, dtype=torch.long)
    return ids, ids != 256


class TextTokenizer(nn.Module):
    """Instruction bytes grouped into byte patches, plus one task-id token.

    ``(B strings | None, (B,) task ids | None)`` -> tokens ``(B, Lt + 1, D)`` and valid ``(B, Lt + 1)``.
    A missing instruction leaves only the task token; a missing task id uses the "unknown task" row.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.max_bytes, self.group, self.num_tasks = cfg.max_text_bytes, cfg.text_patch, cfg.num_tasks
        byte_dim = max(cfg.ctx_dim // cfg.text_patch, 8)
        self.byte = nn.Embedding(257, byte_dim)
        self.proj = nn.Linear(byte_dim * cfg.text_patch, cfg.ctx_dim)
        self.pos = nn.Parameter(torch.randn(cfg.text_tokens, cfg.ctx_dim) * 0.02)
        self.task = nn.Embedding(cfg.num_tasks + 1, cfg.ctx_dim)

    def forward(self, texts: Sequence[str] | None, task_id: torch.Tensor | None, batch: int):
        device = self.pos.device
        if texts is None:
            ids = torch.full((batch, self.max_bytes), 256, dtype=torch.long)
        else:
            ids, _ = encode_bytes(texts, self.max_bytes)
        ids = ids.to(device)
        groups = ids.view(batch, -1, self.group)  # (B, Lt, group)
        text = self.proj(self.byte(groups).flatten(2)) + self.pos
        valid = (groups != 256).any(-1)
        if task_id is None:
            task_id = torch.full((batch,), self.num_tasks, dtype=torch.long, device=device)
        else:
            check_tensor("task_id", task_id, (), batch_dims=1)
            if task_id.min() < 0 or task_id.max() >= self.num_tasks:
                raise ValueError(f"task_id: expected values in [0, {self.num_tasks}), got {task_id.tolist()}")
        task = self.task(task_id.long().to(device))[:, None]
        ones = torch.ones(batch, 1, dtype=torch.bool, device=device)
        return torch.cat([text, task], 1), torch.cat([valid, ones], 1)


# --- the default backbone ---------------------------------------------------------------------
class ScratchContextBackbone(TensorDictModuleBase):
    """A small vision-language prefix Transformer trained from scratch (the CPU default).

    Reads ``(Keys.IMAGES, view)`` ``(B, H, W, 3)`` uint8, ``Keys.INSTRUCTION`` (B strings) and/or
    ``Keys.TASK_ID`` ``(B,)``; writes ``Keys.CONTEXT`` (the per-layer K/V cache). Context tokens
    attend to each other bidirectionally (one block, pads masked), as PaliGemma's prefix does.
    """

    def __init__(self, cfg: PolicyConfig) -> None:
        super().__init__()
        self.in_keys = [(Keys.IMAGES, v) for v in cfg.views] + [Keys.INSTRUCTION, Keys.TASK_ID]
        self.out_keys = [Keys.CONTEXT]
        self.num_layers, self.kv_heads, self.head_dim = cfg.num_layers, cfg.kv_heads, cfg.head_dim
        self.context_len, self.views = cfg.context_len, cfg.views
        self.images = image_tokenizer(cfg)
        self.text = TextTokenizer(cfg)
        self.layers = nn.ModuleList(
            TransformerLayer(
                cfg.ctx_dim, cfg.ctx_heads, cfg.kv_heads, cfg.head_dim, cfg.ctx_mlp, cfg.norm_eps,
                kv_only=(i == cfg.num_layers - 1),
            )
            for i in range(cfg.num_layers)
        )

    def encode(self, images, instruction, task_id) -> TensorDict:
        x = self.images(images)
        batch = x.shape[0]
        text, text_valid = self.text(instruction, task_id, batch)
        x = torch.cat([x, text], 1)  # (B, Lc, D)
        images_valid = torch.ones(batch, x.shape[1] - text.shape[1], dtype=torch.bool, device=x.device)
        valid = torch.cat([images_valid, text_valid], 1)
        mask = block_mask(torch.zeros_like(valid, dtype=torch.long), valid)[:, None]  # (B, 1, Lc, Lc)
        ks, vs = [], []
        for layer in self.layers[:-1]:
            x, (k, v) = layer(x, mask)
            ks.append(k)
            vs.append(v)
        last = cast(TransformerLayer, self.layers[-1])
        _, k, v = last.kv(x)  # the last layer's outputs are never read
        ks.append(k)
        vs.append(v)
        return TensorDict({"k": torch.stack(ks, 1), "v": torch.stack(vs, 1), "valid": valid}, batch_size=[batch])

    def forward(self, td: TensorDict) -> TensorDict:
        images = {v: td.get((Keys.IMAGES, v)) for v in self.views if (Keys.IMAGES, v) in td.keys(True)}
        batch = td.batch_size[0] if td.batch_dims else 1
        texts = instruction_strings(td.get(Keys.INSTRUCTION, None), batch)
        td.set(Keys.CONTEXT, self.encode(images, texts, td.get(Keys.TASK_ID, None)))
        return td
