"""End-of-run PNGs: loss curves (train + held-out) and the Fig. 5 patch reconstruction panel."""
from __future__ import annotations

import pytest
import torch
from PIL import Image

from retouch_rl.layout import builtin_layout
from retouch_rl.training.logging import MetricHistory
from retouch_rl.training.plots import plot_loss_curves, plot_patch_reconstruction


def test_loss_curves_png_has_a_panel_per_term(tmp_path):
    h = MetricHistory()
    for step in range(1, 21):
        h.add({"loss": 2.0 / step, "loss_act_fore": 1.0 / step, "grad_norm": 1.0}, step)
    h.add({"eval/loss": 1.5, "eval/loss_act_fore": 0.7}, 20)
    path = plot_loss_curves(h, tmp_path / "curves.png")
    w, _ = Image.open(path).size
    assert w > 600  # two panels side by side
    with pytest.raises(ValueError, match="no metric starting with 'loss'"):
        plot_loss_curves(MetricHistory(), tmp_path / "none.png")


def test_patch_reconstruction_needs_one_value_per_finger_and_patch(tmp_path):
    layout = builtin_layout()
    truth = torch.rand(layout.num_fingers, layout.num_patches)
    path = plot_patch_reconstruction(truth, truth * 0.9, tmp_path / "fig5.png", layout.fingers, layout.patches)
    assert Image.open(path).format == "PNG"
    with pytest.raises(ValueError, match=r"predicted expected shape \(5, 5\), got \(5, 4\)"):
        plot_patch_reconstruction(truth, truth[:, :4], tmp_path / "bad.png", layout.fingers, layout.patches)
