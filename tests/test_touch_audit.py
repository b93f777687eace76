"""The touch audit: on each task, touch decides the outcome (SPEC 10).

The default test audits two tasks on three seeds through the CLI; the full 20-seed audit of every
task and setting is ``slow``.
"""
import json

import numpy as np
import pytest

from retouch_rl.cli import main as cli
from retouch_rl.envs.task import TASKS, task_class
from retouch_rl.envs.touch_audit import THRESHOLDS, audit, shear_counts


def test_shear_counts_flag_a_rank_one_pad_and_pass_a_sheared_one():
    frame = np.zeros((5, 120, 3))
    depth = np.linspace(0.1, 1.0, 120)
    frame[0] = depth[:, None] * np.array([0.2, 0.0, 1.0])  # one vector times a depth map
    frame[1] = frame[0]
    frame[1, :60, 0] += 0.3  # half the pad sheared differently
    assert shear_counts(frame) == (2, 1)


def test_the_cli_audits_two_tasks_on_three_seeds(tmp_path):
    assert cli(["touch-audit", "tasks=[ButtonPress,CobGrasp]", "settings=standard", "seeds=3", "workers=1",
                f"out_dir={tmp_path}", "progress=false"]) == 0
    rows = json.loads((tmp_path / "touch_audit.json").read_text())
    assert [r["task"] for r in rows] == ["ButtonPress", "CobGrasp"]
    md = (tmp_path / "touch_audit.md").read_text()
    for r in rows:
        sweep = task_class(r["task"]).blind
        assert len(sweep.values) >= 8 and set(r["blind"]) == {f"{float(v):g}" for v in sweep.values}
        assert r["hidden"] and r["vision_max_px"] == 0
        assert r["full"] >= 2 / 3 and r["full"] > r["best_blind"]  # touch wins, even on three seeds
        assert r["parallel_share"] <= THRESHOLDS["parallel_max"]
        assert f"| {r['task']} | standard | {r['full']:.2f} |" in md


def test_a_bad_audit_request_is_one_line():
    assert cli(["touch-audit", "tasks=Juggling"]) == 2
    assert cli(["touch-audit", "tasks=ButtonPress", "settings=pull"]) == 2


@pytest.mark.slow
@pytest.mark.parametrize("task, setting", [(t, s) for t in TASKS for s in task_class(t).settings])
def test_touch_decides_the_outcome_over_20_seeds(task, setting):
    row = audit(task, setting, range(20), workers=2)
    print(f"\n{task}/{setting}: full {row.full:.2f}, blind {row.blind}, probe {row.vision_max_px} px, "
          f"parallel {row.parallel_share:.3f}")
    full_min = THRESHOLDS["full_min"] if setting == "standard" else 0.9
    assert row.full >= full_min
    assert row.best_blind <= row.full - THRESHOLDS["gap_min"]
    assert row.vision_max_px <= THRESHOLDS["vision_max_px"]
    assert row.parallel_share <= THRESHOLDS["parallel_max"]
