"""The benchmark recipe: its intervals and tables, resumable cells, both launchers, the smoke suite end to end."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from retouch_rl.benchmark import tables as T
from retouch_rl.benchmark.cells import Cell, Plan, finished, mark_finished
from retouch_rl.benchmark.launcher import run_local
from retouch_rl.benchmark.methods import PAPER_ABLATION_DELTA, resolve_methods

CLI = [sys.executable, "-m", "retouch_rl.cli"]


# ---- intervals ----------------------------------------------------------------------------------
def test_estimate_is_the_macro_mean_and_its_interval_widens_with_seed_to_seed_spread():
    one = T.estimate({0: {"A": [0.0, 1.0] * 10, "B": [1.0] * 20}}, ["A", "B"])
    assert one.mean == pytest.approx(0.75) and one.low < 0.75 < one.high and one.rollouts == 40
    same = T.estimate({0: {"A": [0.0, 1.0] * 10}, 1: {"A": [0.0, 1.0] * 10}}, ["A"])
    spread = T.estimate({0: {"A": [0.0] * 20}, 1: {"A": [1.0] * 20}}, ["A"])
    # Constant rollouts within each seed: only the seed level can produce this interval.
    assert spread.mean == pytest.approx(0.5) and spread.low == 0.0 and spread.high == 1.0
    assert same.seeds == 2 and same.high - same.low < spread.high - spread.low


def test_paired_delta_resamples_the_same_rollouts_of_both_methods():
    base = {0: {"A": list(np.linspace(0, 1, 20))}}
    shifted = {0: {"A": [x - 0.25 for x in base[0]["A"]]}}
    d = T.paired_delta(shifted, base, ["A"])
    assert d.mean == pytest.approx(-0.25) and d.low == pytest.approx(-0.25) and d.high == pytest.approx(-0.25)
    assert T.paired_delta(base, base, ["A"]).high == 0.0
    with pytest.raises(ValueError, match="share no training seed"):
        T.paired_delta({1: base[0]}, base, ["A"])


def test_the_ablation_table_has_the_deltas_from_full_and_the_papers_beside_them():
    def scores(p):
        return {"standard": {"A": [1.0] * p + [0.0] * (20 - p), "B": [1.0] * 10 + [0.0] * 10}}

    results = {"full": {0: scores(16)}, "no_intra_chunk": {0: scores(2)}, "nonblocking": {0: scores(15)}}
    table = T.score_table(results, ["full", "no_intra_chunk", "nonblocking"], "ablation", [("standard", "A"), ("standard", "B")],
                          "paper_standard")
    rows = {r[0]: dict(zip(table.header, r)) for r in table.rows}
    assert rows["full"]["Avg [95% CI]"].startswith("65.0 ") and rows["full"]["paper Avg"] == "83.6"
    assert rows["no_intra_chunk"]["delta vs full (pp)"].startswith("-35.0 ")
    assert rows["no_intra_chunk"]["paper delta"] == "-23.6" and rows["no_intra_chunk"]["overlaps full"] == "no"
    assert rows["nonblocking"]["paper delta"] == "-7.8" and rows["nonblocking"]["overlaps full"] == "yes"
    assert PAPER_ABLATION_DELTA == {"no_intra_chunk": -23.6, "fixed_latents": -15.2, "no_future_tactile": -16.0,
                                    "nonblocking": -7.8, "no_tpe": -14.5}
    avg = [r for r in table.records if r["method"] == "no_intra_chunk" and r["column"] == "Avg"][0]
    assert avg["mean"] == pytest.approx(30.0) and avg["rollouts"] == 40


def test_methods_put_full_first_and_name_the_valid_ones():
    assert [m.name for m in resolve_methods("pi0,full")] == ["full", "pi0"]
    with pytest.raises(ValueError, match="methods: unknown method.*vitac.*valid: all, full"):
        resolve_methods(["vitac"])


# ---- cells and the local launcher -----------------------------------------------------------------
def test_a_finished_cell_with_another_spec_is_refused_naming_what_changed(tmp_path):
    cell = Cell("eval/full/seed0/standard/A", "eval", {"rollouts": 20, "seed": 0})
    assert not finished(cell, tmp_path)
    mark_finished(cell, tmp_path, 1.0)
    assert finished(cell, tmp_path)
    with pytest.raises(ValueError, match=r"cell eval/full/seed0/standard/A: finished with another config \(changed: rollouts\)"):
        finished(Cell(cell.name, "eval", {"rollouts": 5, "seed": 0}), tmp_path)
    with pytest.raises(ValueError, match="depends on unplanned"):
        Plan().add(Cell("b", "eval", {}, deps=("a",)))


def write_name(cell: Cell, work: Path) -> None:
    """A runner for the launcher tests: fails where the spec says so, else leaves a file."""
    if cell.spec.get("fail"):
        raise RuntimeError(f"planted failure in {cell.name}")
    cell.out(work).mkdir(parents=True, exist_ok=True)
    (cell.out(work) / "ran").write_text(cell.name)


def test_local_launcher_runs_what_it_can_reports_the_failures_and_resumes(tmp_path):
    plan = Plan()
    for cell in (Cell("a", "train", {}, cpus=2), Cell("b", "eval", {"fail": True}, deps=("a",)),
                 Cell("c", "eval", {}, deps=("a",)), Cell("d", "eval", {}, deps=("b",))):
        plan.add(cell)
    with pytest.raises(RuntimeError, match=r"2 cell\(s\) did not finish.*b: RuntimeError: planted failure in b.*d: skipped"):
        run_local(plan.todo(tmp_path), write_name, tmp_path, workers=2, report=lambda _: None)
    assert [c.name for c in plan.todo(tmp_path)] == ["b", "d"]
    before = (tmp_path / "cells" / "a" / "cell.json").read_text()
    fixed = Plan()
    for cell in plan.cells.values():
        fixed.add(Cell(cell.name, cell.stage, {}, cell.deps, cell.cpus) if cell.name == "b" else cell)
    run_local(fixed.todo(tmp_path), write_name, tmp_path, workers=2, report=lambda _: None)
    assert fixed.todo(tmp_path) == [] and (tmp_path / "cells" / "a" / "cell.json").read_text() == before


def test_the_plan_gives_a_family_its_own_steps_and_the_execution_rows_their_settings(tmp_path):
    from retouch_rl.recipes import benchmark as B
    from retouch_rl.recipes.quickstart import compose

    s = B.check_config(compose("benchmark", ["suite=smoke", "suite.policy_steps={rdp:8}",
                                             "suite.execution_settings=[standard,height]",
                                             "suite.execution_tasks=[SpongeWipe]"]))
    plan = B.plan_cells(s, tmp_path, {m: s["seeds"] for m in s["methods"]})
    steps = {n: c.spec["steps"] for n, c in plan.cells.items() if c.stage == "train"}
    assert steps["train/rdp/SpongeWipe/seed0"] == 8 and steps["train/vitacformer/SpongeWipe/seed0"] == 6
    assert {v for n, v in steps.items() if "/rdp/" not in n} == {s["train_steps"]}
    # The execution table's rows are all evaluated where it is (height: SpongeWipe's), the other ablations are not.
    for method in ("full", "nonblocking", "no_intra_chunk", "rtc"):
        assert f"eval/{method}/seed0/height/SpongeWipe" in plan.cells
    assert "eval/fixed_latents/seed0/height/SpongeWipe" not in plan.cells
    assert "eval/rtc/seed0/standard/ButtonPress" not in plan.cells  # not among the execution_tasks


# ---- the recipe, end to end at smoke size -----------------------------------------------------------
def benchmark(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CLI, "benchmark", "suite=smoke", f"work_dir={tmp_path / 'work'}",
                           f"results_dir={tmp_path / 'results'}", *overrides],
                          capture_output=True, text=True, cwd=tmp_path, timeout=900)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """The smoke suite, every cell a Ray task on a local 2-core Ray cluster."""
    root = tmp_path_factory.mktemp("bench")
    run = benchmark(root, "launcher=ray")
    assert run.returncode == 0, run.stderr[-3000:]
    return root, run


def markers(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): p.read_text() for p in sorted((root / "work").rglob("cell.json"))}


def test_smoke_suite_on_a_local_ray_cluster_writes_the_three_tables_the_probes_and_provenance(smoke):
    root, run = smoke
    res = root / "results"
    for name in ("main", "challenging", "ablation", "execution", "reliance"):
        assert (res / f"{name}.md").is_file() and (res / f"{name}.png").stat().st_size > 0
    main = (res / "main.md").read_text()
    assert all(m in main for m in ("| full |", "| pi0 |", "| pi0_tactile |", "| tactile_vla |", "| vitacformer |", "| rdp |",
                                   "83.6"))
    assert "| SpongeWipe (height) |" in (res / "challenging.md").read_text()
    ablation = (res / "ablation.md").read_text()
    assert all(f"| {m} |" in ablation for m in ("no_intra_chunk", "fixed_latents", "no_future_tactile", "nonblocking", "no_tpe"))
    execution = (res / "execution.md").read_text()
    assert all(f"| {m} |" in execution for m in ("full", "nonblocking", "no_intra_chunk", "temporal_ensemble", "rtc",
                                                 "async_blend"))
    assert "| ButtonPress |" in execution and "SpongeWipe" not in execution  # the suite's execution_tasks only
    assert all(f"| {p} |" in (res / "reliance.md").read_text()
               for p in ("zero_taxels", "shuffle_fingers", "mask_finger", "blank_images"))
    cells = json.loads((res / "cells.json").read_text())
    # full and the strongest baseline get the extra training seed; the schedule-only ablations share full's checkpoint
    assert "train/full/seed1" in cells and "train/no_intra_chunk/seed0" not in cells
    assert "eval/rtc/seed0/standard/ButtonPress" in cells and "train/rtc/seed0" not in cells
    # ViTacFormer is trained per task, by its own family, and keeps its lowest validation loss
    assert {"train/vitacformer/ButtonPress/seed0", "train/vitacformer/SpongeWipe/seed0"} <= set(cells)
    assert cells["train/vitacformer/ButtonPress/seed0"]["spec"]["policy"] == "vitacformer"
    assert cells["train/rdp/SpongeWipe/seed0"]["spec"]["policy"] == "rdp"
    assert not any(n.startswith("eval/rtc/") and "SpongeWipe" in n for n in cells)
    assert sum(1 for n in cells if n.startswith("train/") and n.endswith("seed1")) == 2
    assert all(c["commit"] and "seed" in c["spec"] or "overrides" in c["spec"] for c in cells.values())
    header = next(iter(cells.values()))
    assert set(header) >= {"spec", "fingerprint", "commit", "seconds"}


def test_a_rerun_repeats_no_finished_cell_and_a_killed_cell_reruns_alone_to_the_same_scores(smoke):
    root, _ = smoke
    before = markers(root)
    again = benchmark(root, "launcher=local")
    assert again.returncode == 0, again.stderr[-3000:]
    assert "cell(s) to run" not in again.stdout and markers(root) == before
    victim = root / "work" / "cells" / "eval" / "pi0" / "seed0" / "standard" / "ButtonPress"
    scores = (victim / "out" / "scores.json").read_text()
    (victim / "cell.json").unlink()  # as if killed before it finished
    resumed = benchmark(root, "launcher=local")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "benchmark: 1 cell(s) to run: eval/pi0/seed0/standard/ButtonPress" in resumed.stdout
    assert json.loads((victim / "out" / "scores.json").read_text())["scores"] == json.loads(scores)["scores"]
    assert {k: v for k, v in markers(root).items() if "pi0/seed0/standard/ButtonPress" not in k} == \
        {k: v for k, v in before.items() if "pi0/seed0/standard/ButtonPress" not in k}


def test_a_changed_suite_on_the_same_work_dir_is_refused_in_one_line(smoke):
    root, _ = smoke
    run = benchmark(root, "suite.rollouts=3")
    assert run.returncode == 2 and run.stderr.count("\n") == 1
    assert "finished with another config (changed: " in run.stderr


def test_report_only_tabulates_the_finished_cells_and_runs_none(smoke, tmp_path):
    import shutil

    root, _ = smoke
    shutil.copytree(root / "work", tmp_path / "work")
    victim = tmp_path / "work" / "cells" / "eval" / "full" / "seed1" / "standard" / "ButtonPress" / "cell.json"
    victim.unlink()  # a run cut short before this cell finished
    run = benchmark(tmp_path, "report_only=true")
    assert run.returncode == 0, run.stderr[-3000:]
    assert "cell(s) to run" not in run.stdout and not victim.exists()
    tables = (tmp_path / "results" / "tables.md").read_text()
    assert "Partial: " in tables and "eval/full/seed1/standard/ButtonPress" in tables
    (tmp_path / "empty").mkdir()
    empty = benchmark(tmp_path / "empty", "report_only=true")
    assert empty.returncode == 2 and "report_only: no evaluation of full has finished" in empty.stderr


@pytest.mark.parametrize("override, message", [
    ("methods=[full,vitac]", "methods: unknown method"),
    ("launcher=slurm", "launcher: expected one of local, ray"),
    ("seeds=[-1]", "seeds: expected a non-empty list"),
    ("suite.probes=[zero]", "suite.probes: unknown probe"),
    ("suite.settings=[height]", "suite.settings: must include standard"),
    ("tasks=[Nope]", "tasks: unknown task"),
    ("~suite.rollouts", "suite: missing key(s) ['rollouts']"),
    ("suite.execution_settings=[pull]", "suite.execution_settings: ['pull'] not among the evaluated settings"),
    ("suite.execution_tasks=[BottleGrasp]", "suite.execution_tasks: ['BottleGrasp'] not among the suite's tasks"),
    ("suite.policy_steps={rdp:0}", "suite.policy_steps: expected null or {family: integer >= 1}"),
    ("suite.policy_steps={ppo:10}", "suite.policy_steps: expected null or {family: integer >= 1}"),
])
def test_bad_benchmark_config_fails_in_one_line_before_anything_is_written(tmp_path, monkeypatch, capsys, override,
                                                                          message):
    from retouch_rl.cli import main

    monkeypatch.chdir(tmp_path)  # in this process: the smoke runs above cover the console script
    code = main(["benchmark", "suite=smoke", f"work_dir={tmp_path / 'work'}", f"results_dir={tmp_path / 'results'}",
                 override])
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.count("\n") == 1, err
    assert not (tmp_path / "work").exists() and not (tmp_path / "results").exists()
