"""The ``retouch-rl`` console script: recipe discovery, Hydra runs, one-line usage errors."""
from __future__ import annotations

import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest
import yaml

from retouch_rl.cli import discover_recipes, main

SCRIPT = Path(sys.executable).parent / "retouch-rl"


@pytest.fixture(autouse=True)
def in_tmp(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    return tmp_path


def recipe_files() -> list[str]:
    files = resources.files("retouch_rl.recipes").iterdir()
    return sorted(p.name[:-3] for p in files if p.name.endswith(".py") and not p.name.startswith("_"))


def test_help_lists_every_recipe_with_its_docstring_first_line(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "usage: retouch-rl <recipe>" in out
    assert sorted(n.replace("-", "_") for n in discover_recipes()) == recipe_files()
    for name in recipe_files():
        assert name.replace("_", "-") in out
    assert "Print a tactile layout's fingers, pad grid, patch sizes and fingerprint." in out


def test_listing_recipes_imports_no_recipe():
    sys.modules.pop("retouch_rl.recipes.layout_info", None)
    discover_recipes()
    assert "retouch_rl.recipes.layout_info" not in sys.modules


def test_dashes_and_underscores_name_the_same_recipe(capsys):
    assert main(["layout-info"]) == 0
    dashed = capsys.readouterr().out
    assert main(["layout_info"]) == 0
    assert capsys.readouterr().out == dashed
    assert "fingerprint" in dashed and "thumb    T30" in dashed


def one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def test_unknown_recipe_is_one_line_naming_it_with_exit_2(capsys):
    assert main(["no-such-recipe", "x=1"]) == 2
    line = one_line_error(capsys)
    assert "'no-such-recipe'" in line and "layout-info" in line


@pytest.mark.parametrize(
    "args, named",
    [
        (["nosuch=1"], "'nosuch=1'"),
        (["layout=[1,"], "'layout=[1,'"),
        (["-m", "+pretrain_tpe_loss=three_head,bogus"], "'+pretrain_tpe_loss=three_head,bogus'"),
        (["--bogus-flag"], "'--bogus-flag'"),
    ],
)
def test_bad_override_is_one_line_naming_it_with_exit_2(capsys, args, named):
    assert main(["layout-info", *args]) == 2
    assert named in one_line_error(capsys)


def test_a_comma_list_without_multirun_is_refused_with_the_list_form(capsys):
    assert main(["evaluate", "policy=expert", "settings=standard,pull"]) == 2
    line = one_line_error(capsys)
    assert "'settings=standard,pull'" in line and "settings=[standard,pull]" in line and "-m" in line


def test_run_folders_go_under_runs_not_outputs(in_tmp):
    assert main(["layout-info"]) == 0
    configs = list((in_tmp / "runs" / "layout_info").glob("*/*/.hydra/config.yaml"))
    assert len(configs) == 1
    assert yaml.safe_load(configs[0].read_text()) == {"layout": "retouch_sim_hand"}
    assert not (in_tmp / "outputs").exists()


def other_hand_file(folder: Path) -> Path:
    """A 3-finger hand with a 4 x 4 pad: a new hand is a layout file, not new code."""
    grid = "ttll\nccll\nccrr\nbbrr\n"
    layout = {
        "name": "three_finger_test_hand",
        "fingers": ["thumb", "index", "middle"],
        "grid": [4, 4],
        "pitch_mm": [3.0, 3.0],
        "patch_maps": {"A": grid},
        "finger_maps": ["A", "A", "A"],
    }
    path = folder / "hand.yaml"
    path.write_text(yaml.safe_dump(layout))
    return path


def test_multirun_sweep_runs_each_value(capsys, in_tmp):
    hand = other_hand_file(in_tmp)
    assert main(["layout-info", "-m", f"layout=retouch_sim_hand,{hand}"]) == 0
    out = capsys.readouterr().out
    assert "retouch_sim_hand" in out and "three_finger_test_hand" in out
    jobs = sorted(p.parent.name for p in (in_tmp / "runs" / "multirun" / "layout_info").glob("*/*/*/.hydra"))
    assert jobs == ["0", "1"]


def test_layout_of_another_hand_loads_from_a_file(capsys, in_tmp):
    assert main(["layout-info", f"layout={other_hand_file(in_tmp)}"]) == 0
    out = capsys.readouterr().out
    assert "4 x 4 = 16 taxels" in out and "middle" in out and "little" not in out


def test_console_script_exits_2_with_one_stderr_line(in_tmp):
    bad = subprocess.run([str(SCRIPT), "layout-info", "nosuch=1"], capture_output=True, text=True, cwd=in_tmp)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1
    ok = subprocess.run([str(SCRIPT), "layout_info", "--cfg", "job"], capture_output=True, text=True, cwd=in_tmp)
    assert ok.returncode == 0 and "layout: retouch_sim_hand" in ok.stdout


def test_a_recipe_value_error_is_one_line_with_exit_2(capsys):
    assert main(["layout-info", "layout=missing_hand.yaml"]) == 2
    line = one_line_error(capsys)
    assert "layout-info" in line and "missing_hand.yaml" in line and "does not exist" in line


@pytest.mark.parametrize("recipe", recipe_files())
def test_each_recipe_has_its_own_help_with_its_options_and_their_comments(capsys, recipe):
    assert main([recipe.replace("_", "-"), "--help"]) == 0
    text = capsys.readouterr().out
    assert text.startswith(f"usage: retouch-rl {recipe.replace('_', '-')} ")
    assert discover_recipes()[recipe.replace("_", "-")] in text  # the docstring
    config = (resources.files("retouch_rl.configs") / f"{recipe}.yaml").read_text()
    options = [line for line in config.splitlines() if line[:1].isalpha() and not line.startswith("defaults:")]
    assert all(line in text for line in options) and (options or "config groups (" in text)
    assert [line for line in options if "#" not in line] == []  # every option has its comment
    assert not list(Path(".").iterdir())  # help runs nothing and writes nothing


def test_help_lists_only_the_config_groups_the_recipe_uses(capsys):
    assert main(["collect", "--help"]) == 0
    collect = capsys.readouterr().out
    assert "  sensor:\n    default" in collect and "    ideal" in collect
    assert "  model:" not in collect and "  optim:" not in collect
    assert main(["train", "--help"]) == 0
    train = capsys.readouterr().out
    groups = [line.strip(" :") for line in train.split("config groups")[1].splitlines() if line.startswith("  ") and not line.startswith("    ")]
    assert groups == ["model", "variant", "data", "optim", "logger"]
    assert "    small " in train.split("  model:")[1].split("  variant:")[0]  # the default option first
    assert main(["layout-info", "--help"]) == 0
    assert "config groups: none" in capsys.readouterr().out


def test_a_config_group_the_recipe_does_not_use_is_named_with_the_ones_it_does(capsys):
    assert main(["collect", "model=tiny"]) == 2
    line = one_line_error(capsys)
    assert "'model=tiny'" in line and "no config group 'model'" in line and "its groups: sensor" in line


def test_two_runs_in_one_second_get_two_run_folders(in_tmp):
    assert main(["layout-info"]) == 0 and main(["layout-info"]) == 0
    assert len(list((in_tmp / "runs" / "layout_info").glob("*/*/.hydra"))) == 2


def test_a_recipe_prints_the_folder_it_wrote_last(capsys, in_tmp):
    from retouch_rl.data.synthetic import write_synthetic_dataset

    write_synthetic_dataset(in_tmp / "demos", num_episodes=4, min_length=10, max_length=12, image_size=16)
    assert main(["dataset-plot", "data.dir=demos", "out_dir=plots", "episodes_per_task=1"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[-1] == "retouch-rl dataset-plot: wrote plots" and list((in_tmp / "plots").glob("*_tactile.png"))
