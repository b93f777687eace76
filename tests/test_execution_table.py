"""examples/execution_table.py: the execution table of one checkpoint from evaluate runs, one per schedule."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "examples" / "execution_table.py"


def evaluate_run(root: Path, schedule: str, scores: list[float], setting: str = "pull") -> Path:
    """A folder as `retouch-rl evaluate` leaves it: scores.json with the label and per-rollout scores."""
    folder = root / f"{schedule}_{setting}"
    folder.mkdir(parents=True)
    (folder / "scores.json").write_text(json.dumps({"label": f"full-{schedule}",
                                                    "scores": {setting: {"BottleGrasp": scores}}}))
    return folder


def table(*folders: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, folders)], capture_output=True, text=True)


def test_each_schedule_is_a_row_with_its_paired_delta_from_blocking(tmp_path):
    runs = [evaluate_run(tmp_path, "rtc", [1.0, 1.0, 1.0, 0.0]), evaluate_run(tmp_path, "blocking", [1.0, 1.0, 0.0, 0.0]),
            evaluate_run(tmp_path, "nonblocking", [0.0, 0.0, 0.0, 0.0])]
    done = table(*runs)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert lines[0] == "| method | seeds | BottleGrasp (pull) | Avg [95% CI] | delta vs full (pp) | overlaps full |"
    rows = {line.split(" | ")[0].strip("| "): line.split(" | ") for line in lines[2:]}
    assert list(rows) == ["full", "nonblocking", "rtc"]  # the benchmark's row order, blocking as full
    assert rows["full"][2] == "50.0" and rows["rtc"][2] == "75.0" and rows["nonblocking"][2] == "0.0"
    # paired over the same four episodes: rtc wins exactly one, nonblocking loses exactly two
    assert rows["rtc"][4].startswith("25.0 [0.0, ") and rows["nonblocking"][4].startswith("-50.0 [-100.0, ")


@pytest.mark.parametrize("make, message", [
    (lambda r: [evaluate_run(r, "rtc", [1.0])], "no blocking run"),
    (lambda r: [evaluate_run(r, "blocking", [1.0, 0.0]), evaluate_run(r, "rtc", [1.0])], "rtc: scored"),
    (lambda r: [evaluate_run(r, "blocking", [1.0]), evaluate_run(r, "fixed_latents", [1.0])],
     "schedule 'fixed_latents' is not a row"),
    (lambda r: [evaluate_run(r, "blocking", [1.0]), r], "no scores.json"),
    (lambda r: [evaluate_run(r, "blocking", [1.0]), evaluate_run(r / "again", "blocking", [0.0])],
     "a second run of schedule 'full' on pull"),
])
def test_runs_that_do_not_pair_are_refused_in_one_line(tmp_path, make, message):
    done = table(*make(tmp_path))
    assert done.returncode == 2 and done.stdout == ""
    assert message in done.stderr.splitlines()[-1]


def test_runs_of_one_schedule_on_two_settings_make_one_row_with_both_columns(tmp_path):
    runs = [evaluate_run(tmp_path, "blocking", [1.0, 0.0]), evaluate_run(tmp_path, "blocking", [1.0, 1.0], "standard"),
            evaluate_run(tmp_path, "rtc", [0.0, 0.0]), evaluate_run(tmp_path, "rtc", [1.0, 1.0], "standard")]
    done = table(*runs)
    assert done.returncode == 0, done.stderr
    lines = done.stdout.splitlines()
    assert "| BottleGrasp (pull) | BottleGrasp |" in lines[0] and len(lines) == 4
    full, rtc = (line.split(" | ") for line in lines[2:])
    assert full[2:4] == ["50.0", "100.0"] and full[4].startswith("75.0 ")  # the macro over both columns
    assert rtc[2:4] == ["0.0", "100.0"] and rtc[5].startswith("-25.0 ")
    refused = table(*runs[:3])  # rtc lacks the standard column: its rollouts cannot pair with blocking's
    assert refused.returncode == 2 and "rtc: scored" in refused.stderr
