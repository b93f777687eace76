"""Reliance probes: how much a policy's score drops when one of its senses is taken away.

A probe changes only what the policy sees. ``RelianceProbe`` wraps a policy module (the multi-rate
policy) and hands it a probed view of each step's TensorDict: a shallow copy whose probed
observation entries are new tensors. The env, its rubric and everything a rollout records keep the
true observations; only the policy's outputs (the action and its carried state) are written back.
Every probe is deterministic: a rollout's seed fixes its scene and noise, and the probe adds none.

| probe | what the policy sees |
|---|---|
| ``zero_taxels`` | every taxel force of every finger 0 (``TACTILE_KEYS``: the window and the current frame) |
| ``shuffle_fingers`` | finger ``f`` reads the pad of finger ``(f + 1) % F`` (``derangement``) |
| ``mask_finger`` | the pad of one finger (``probe_finger``, by the layout's name) 0 |
| ``blank_images`` | every camera view 0 (black), in the dtype the env emits |

``evaluate_probes`` scores a policy unprobed and once per probe on the same seeds, and
``save_reliance`` writes the table of drops (``reliance.md`` / ``reliance.json``).
"""
from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import replace
from functools import partial
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from retouch_rl.atomic import write_text_atomic
from retouch_rl.collectors.evaluation import EvalPlan, ScoreTable, evaluate
from retouch_rl.layout import TactileLayout, builtin_layout
from retouch_rl.schema import Keys

PROBES = ("zero_taxels", "shuffle_fingers", "mask_finger", "blank_images")
# The tactile observations a policy may read; each ends in a (F, N, 3) frame, fingers at dim -3.
TACTILE_KEYS = (Keys.TACTILE_WINDOW, Keys.TACTILE)
FINGER_DIM = -3
# What the policy needs of the module it is handed, besides being called on a step (evaluate(), collectors).
_INTERFACE = ("state_spec", "make_tensordict_primer", "reset_rng")


def resolve_probes(probes: str | Sequence[str] | None) -> list[str]:
    """A list or a comma-separated string of probe names -> the names, checked against ``PROBES``."""
    if probes is None:
        return []
    names = probes.split(",") if isinstance(probes, str) else [str(p) for p in probes]
    names = [n.strip() for n in names if n.strip()]
    bad = [n for n in names if n not in PROBES]
    if bad:
        raise ValueError(f"probes: unknown probe(s) {bad}; valid: {', '.join(PROBES)}")
    return list(dict.fromkeys(names))


def derangement(layout: TactileLayout) -> torch.Tensor:
    """``(F,)`` long: finger ``f`` reads pad ``perm[f] = (f + 1) % F``.

    A cyclic shift by one is a derangement for any ``F >= 2``: no finger keeps its own pad, so every
    finger's touch is wrong, and (unlike a random one) it is the same permutation on every hand.
    Pads are swapped whole, so they must hold the same number of taxels.
    """
    sizes = {len(layout.patch_maps[m]) for m in layout.finger_maps}
    if len(sizes) != 1:
        raise ValueError(f"probes: shuffle_fingers needs pads of equal taxel counts; layout {layout.name!r} has "
                         f"{[len(layout.patch_maps[m]) for m in layout.finger_maps]} for fingers {list(layout.fingers)}")
    if len(layout.fingers) < 2:
        raise ValueError(f"probes: shuffle_fingers needs >= 2 fingers to permute; layout {layout.name!r} has "
                         f"{list(layout.fingers)}")
    return (torch.arange(len(layout.fingers)) + 1) % len(layout.fingers)


def finger_index(layout: TactileLayout, finger: str | None) -> int:
    """The tensor index of ``finger`` (a layout finger name); None: the layout's first finger (the
    built-in hand's thumb, which opposes the other fingers in every grasp)."""
    if finger is None:
        return 0
    if finger not in layout.fingers:
        raise ValueError(f"probe_finger: {finger!r} is not a finger of layout {layout.name!r}; "
                         f"valid: {', '.join(layout.fingers)}")
    return layout.fingers.index(finger)


def layout_of(policy) -> TactileLayout:
    """The hand a policy (or the model it wraps in ``.policy``) reads; the built-in one if it names none."""
    model = getattr(policy, "policy", policy)
    return getattr(model, "layout", None) or builtin_layout()


class RelianceProbe(TensorDictModuleBase):
    """``policy`` run on a probed view of each step; its outputs land in the true step TensorDict.

    ``policy`` is a multi-rate policy (or any module with its interface: ``state_spec``,
    ``make_tensordict_primer``, ``reset_rng``); ``.policy`` is the model it wraps, so ``evaluate``
    finds the model's task list through a probe as through the policy. Picklable, for collectors.
    """

    def __init__(self, policy: TensorDictModuleBase, probe: str, *, finger: str | None = None,
                 layout: TactileLayout | None = None) -> None:
        super().__init__()
        resolve_probes([probe])
        missing = [m for m in _INTERFACE if not callable(getattr(policy, m, None))]
        if missing:
            raise ValueError(f"policy: a reliance probe wraps a multi-rate policy; {type(policy).__name__} "
                             f"lacks {', '.join(missing)}()")
        layout = layout or layout_of(policy)
        self.wrapped, self.probe = policy, probe
        self.in_keys, self.out_keys = list(policy.in_keys), list(policy.out_keys)
        self.finger = finger_index(layout, finger) if probe == "mask_finger" else None
        self.perm = derangement(layout) if probe == "shuffle_fingers" else None

    @property
    def policy(self):
        """The model the wrapped policy runs (what ``evaluation._task_names_of`` reads)."""
        return getattr(self.wrapped, "policy", self.wrapped)

    def state_spec(self):
        return self.wrapped.state_spec()

    def make_tensordict_primer(self):
        return self.wrapped.make_tensordict_primer()

    def reset_rng(self, seed: int | None = None) -> None:
        self.wrapped.reset_rng(seed)

    def probed_view(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``tensordict`` with the probed entries replaced by new tensors."""
        view = tensordict.copy()
        if self.probe == "blank_images":
            if Keys.IMAGES in view.keys():
                view.set(Keys.IMAGES, view.get(Keys.IMAGES).apply(torch.zeros_like))
            return view
        for key in TACTILE_KEYS:
            if key in view.keys():
                view.set(key, self._touch(view.get(key)))
        return view

    def _touch(self, x: torch.Tensor) -> torch.Tensor:
        """The probed ``(..., F, N, 3)`` taxel forces, out of place."""
        if self.probe == "zero_taxels":
            return torch.zeros_like(x)
        if self.probe == "shuffle_fingers":
            return x.index_select(FINGER_DIM, self.perm)
        return x.index_fill(FINGER_DIM, torch.tensor([self.finger]), 0.0)  # mask_finger

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        out = self.wrapped(self.probed_view(tensordict))
        for key in self.out_keys:
            tensordict.set(key, out.get(key))
        return tensordict


def _build_probe(make_policy: Callable[[], TensorDictModuleBase], probe: str, options: dict) -> RelianceProbe:
    return RelianceProbe(make_policy(), probe, **options)


def probed_factory(make_policy: Callable[[], TensorDictModuleBase], probe: str, **options) -> Callable[[], RelianceProbe]:
    """A zero-argument factory of ``RelianceProbe(make_policy(), probe, **options)`` (picklable
    when ``make_policy`` is)."""
    resolve_probes([probe])
    return partial(_build_probe, make_policy, probe, options)


# --- the reliance table ------------------------------------------------------------------------
def reliance_rows(base: ScoreTable, probed: dict[str, ScoreTable]) -> list[dict]:
    """One row per probe, setting and task, then the setting's macro average: scores in %, drop in pp."""
    rows = []
    means = base.means()
    for probe, table in probed.items():
        theirs = table.means()
        for setting, row in means.items():
            if set(theirs.get(setting, {})) != set(row):
                raise ValueError(f"probes: {probe}'s scores cover {sorted(theirs.get(setting, {}))} in setting "
                                 f"{setting!r}, expected the unprobed run's {sorted(row)}")
            cells = [(t, row[t], theirs[setting][t]) for t in row]
            cells.append(("macro", base.macro(setting), table.macro(setting)))
            for task, ours, probed_score in cells:
                rows.append({"probe": probe, "setting": setting, "task": task, "unprobed_pct": 100 * ours,
                             "probed_pct": 100 * probed_score, "drop_pp": 100 * (ours - probed_score)})
    return rows


def reliance_table(base: ScoreTable, probed: dict[str, ScoreTable]) -> str:
    """Markdown: policy, probe, setting, task (``macro``: the setting's average), unprobed and probed
    mean score in %, and the drop in percentage points (positive: the probe hurts)."""
    lines = ["| policy | probe | setting | task | unprobed % | probed % | drop (pp) |", "|" + "---|" * 7]
    for r in reliance_rows(base, probed):
        lines.append(f"| {base.label} | {r['probe']} | {r['setting']} | {r['task']} | {r['unprobed_pct']:.1f} | "
                     f"{r['probed_pct']:.1f} | {r['drop_pp']:+.1f} |")
    return "\n".join(lines)


def save_reliance(out_dir: str | Path, base: ScoreTable, probed: dict[str, ScoreTable]) -> tuple[Path, Path]:
    """Write ``reliance.md`` (the table) and ``reliance.json`` (``{probe: {setting: {task | "macro":
    {unprobed_pct, probed_pct, drop_pp}}}}``), atomically."""
    out_dir = Path(out_dir)
    nested: dict = {}
    for r in reliance_rows(base, probed):
        cell = {k: r[k] for k in ("unprobed_pct", "probed_pct", "drop_pp")}
        nested.setdefault(r["probe"], {}).setdefault(r["setting"], {})[r["task"]] = cell
    payload = {"label": base.label, "probes": nested}
    md = write_text_atomic(out_dir / "reliance.md", reliance_table(base, probed) + "\n")
    return md, write_text_atomic(out_dir / "reliance.json", json.dumps(payload, indent=2))


def evaluate_probes(
    make_policy: Callable[[], TensorDictModuleBase],
    plan: EvalPlan,
    *,
    label: str,
    probes: Sequence[str],
    probe_finger: str | None = None,
    base: ScoreTable | None = None,
    progress: Callable[[str], None] | None = None,
) -> tuple[ScoreTable, dict[str, ScoreTable]]:
    """Score ``make_policy()`` unprobed (unless ``base`` is that run's table) and under each probe.

    Each probe's run uses ``plan``'s seeds and rollouts, without videos, into
    ``<plan.out_dir>/probes/<probe>/``; the reliance table goes to ``<plan.out_dir>/reliance.md|json``.
    Every probe is built once first, so a bad ``probe_finger`` or layout fails before any rollout.
    """
    probes = resolve_probes(probes)
    if probe_finger is not None:  # named, so checked, whichever probes use it
        finger_index(layout_of(make_policy()), probe_finger)
    factories = {p: probed_factory(make_policy, p, finger=probe_finger) for p in probes}
    for make in factories.values():
        make()
    if base is None:
        base = evaluate(make_policy, plan, label=label, progress=progress)
    probed = {}
    for probe, make in factories.items():
        sub = replace(plan, out_dir=Path(plan.out_dir) / "probes" / probe, videos=0)
        probed[probe] = evaluate(make, sub, label=f"{label}+{probe}", progress=progress)
    save_reliance(plan.out_dir, base, probed)
    return base, probed
