"""Print a tactile layout's fingers, pad grid, patch sizes and fingerprint.

``retouch-rl layout-info layout=<name or file>``: ``layout`` is a built-in layout name or the path to
a ``.yaml``/``.json`` layout of another hand (see ``retouch_rl/layouts/retouch_sim_hand.yaml``).
"""
from __future__ import annotations

from pathlib import Path

from omegaconf import DictConfig

from retouch_rl.layout import TactileLayout, builtin_layout


def load_layout(spec: str) -> TactileLayout:
    """A built-in layout by name, or a layout file by path."""
    path = Path(spec)
    if path.suffix in (".yaml", ".yml", ".json"):
        if not path.is_file():
            raise ValueError(f"layout: file {spec!r} does not exist")
        return TactileLayout.from_file(path)
    return builtin_layout(spec)


def describe(layout: TactileLayout) -> str:
    sizes = layout.patch_sizes()
    rows, cols = layout.grid
    lines = [
        f"layout       {layout.name}",
        f"fingerprint  {layout.fingerprint()}",
        f"grid         {rows} x {cols} = {layout.taxels_per_finger} taxels per finger, pitch {layout.pitch_mm} mm",
        f"{'finger':<8} {'map':<6} " + " ".join(f"{p:>6}" for p in layout.patches),
    ]
    for i, (finger, patch_map) in enumerate(zip(layout.fingers, layout.finger_maps)):
        lines.append(f"{finger:<8} {patch_map:<6} " + " ".join(f"{int(n):>6}" for n in sizes[i]))
    return "\n".join(lines)


def main(cfg: DictConfig) -> None:
    print(describe(load_layout(str(cfg.layout))))
