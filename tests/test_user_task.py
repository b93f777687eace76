"""A task of your own: registered from a file outside the package, by entry point or by
``task_modules``, numbered by the data's task list, and run through collect, train and evaluate
as the tutorial in ``docs/envs.md`` does."""
from __future__ import annotations

import json
import os
import re
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_module
from omegaconf import OmegaConf

from retouch_rl.envs import task as registry

REPO = Path(__file__).resolve().parents[1]
TUTORIAL = REPO / "examples" / "tutorial_task.py"
ENVS_DOC = REPO / "docs" / "envs.md"


@pytest.fixture
def clean_registry(monkeypatch):
    """The task registry, the exported task sources and the user-task modules as they were:
    a task registered here does not leak into other tests' ``task=all``."""
    import gymnasium as gym

    registry._load_tasks()
    saved = dict(registry._REGISTRY), dict(registry._BROKEN)
    env_ids = set(gym.registry)
    modules = set(sys.modules)
    monkeypatch.delenv(registry.TASK_MODULES_ENV, raising=False)
    yield registry
    registry._REGISTRY.clear()
    registry._REGISTRY.update(saved[0])
    registry._BROKEN.clear()
    registry._BROKEN.update(saved[1])
    registry._LOADED = True
    for env_id in set(gym.registry) - env_ids:
        del gym.registry[env_id]
    for name in set(sys.modules) - modules:
        if name.startswith("retouch_rl_user_tasks") or name.startswith("plugin_tasks"):
            del sys.modules[name]


def write_task(folder: Path, name: str, cls: str = "Mine") -> Path:
    """A task file outside the package: the tutorial's task under another name."""
    src = TUTORIAL.read_text().replace('name = "GentlePress"', f'name = "{name}"').replace("class GentlePress", f"class {cls}")
    path = folder / f"{name.lower()}.py"
    path.write_text(src)
    return path


# ---- the registry --------------------------------------------------------------------------------
def test_a_task_file_outside_the_package_runs_in_make_env_and_gymnasium(clean_registry, tmp_path):
    import gymnasium as gym

    from retouch_rl.envs import expert_policy, load_task_modules, make_env, registered_tasks

    path = write_task(tmp_path, "MyPress")
    assert load_task_modules([str(path)]) == [str(path.resolve())]
    assert registered_tasks()[-1] == "MyPress"
    assert os.environ[registry.TASK_MODULES_ENV] == str(path.resolve())  # for spawned workers
    env = make_env("MyPress", render=False, expert_labels=True, seed=0)
    td = env.rollout(300, expert_policy(), break_when_any_done=True)
    assert float(td["next", "score"][-1]) == 1.0
    assert int(td["task_id"][0]) == len(registry.TASKS)  # default list: the seven, then this one
    obs, _ = gym.make("retouch_rl/MyPress-v0", render=False).reset(seed=0)
    assert obs["task_id"] == len(registry.TASKS)
    load_task_modules([str(path)])  # the same file again is the same module: no clash


@pytest.mark.parametrize("name, why", [("my-task", "identifier"), ("ButtonPress", "built-in")])
def test_register_task_refuses_bad_or_built_in_names(clean_registry, tmp_path, name, why):
    from retouch_rl.envs import load_task_modules

    with pytest.raises(ValueError, match=why) as err:
        load_task_modules([str(_renamed(tmp_path, name))])
    assert "\n" not in str(err.value)


def _renamed(folder: Path, name: str) -> Path:
    path = folder / "renamed.py"
    path.write_text(TUTORIAL.read_text().replace('name = "GentlePress"', f'name = "{name}"'))
    return path


def test_two_classes_may_not_share_a_task_name(clean_registry, tmp_path):
    from retouch_rl.envs import load_task_modules

    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    load_task_modules([str(write_task(tmp_path / "a", "Twin"))])
    with pytest.raises(ValueError, match="already registered"):
        load_task_modules([str(write_task(tmp_path / "b", "Twin"))])


def test_an_installed_entry_point_registers_its_task_on_first_use(clean_registry, tmp_path, monkeypatch):
    (tmp_path / "plugin_tasks.py").write_text(TUTORIAL.read_text().replace('name = "GentlePress"', 'name = "PluginPress"'))
    dist = tmp_path / "plugin_tasks-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: plugin-tasks\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(f"[{registry.ENTRY_POINT_GROUP}]\nplugin_press = plugin_tasks\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry._LOADED = False  # a fresh process: nothing loaded yet
    assert "PluginPress" in registry.registered_tasks()
    assert registry.task_class("PluginPress").name == "PluginPress"


def test_bad_task_modules_are_one_line_errors_naming_the_field(clean_registry, tmp_path):
    from retouch_rl.envs import load_task_modules

    broken = tmp_path / "broken.py"
    broken.write_text("raise RuntimeError('no\\nluck')\n")
    for sources, match in (([str(tmp_path / "none.py")], "no such task file"), (["no_such_module_xyz"], "cannot import"),
                           ([str(broken)], "RuntimeError: no luck"), ([3], "expected a list")):
        with pytest.raises(ValueError, match=match) as err:
            load_task_modules(sources)
        assert str(err.value).startswith("task_modules: ") and "\n" not in str(err.value)


# ---- task ids ------------------------------------------------------------------------------------
def tiny_train_cfg(data_dir: Path):
    with initialize_config_module("retouch_rl.configs", version_base="1.3"):
        model = compose("model_info", overrides=["model=tiny"]).model
    return OmegaConf.create({"model": OmegaConf.to_container(model), "variant": "full", "data": {"dir": str(data_dir)}})


def test_the_policy_numbers_tasks_by_its_dataset_and_evaluate_maps_them(clean_registry, tmp_path):
    from retouch_rl.collectors.policy_loading import evaluable_tasks, policy_task_names
    from retouch_rl.data.synthetic import write_synthetic_dataset
    from retouch_rl.envs import load_task_modules, make_env
    from retouch_rl.modules.policy import ReTouchPolicy
    from retouch_rl.recipes.train import dataset_policy_config

    load_task_modules([str(TUTORIAL)])
    names = ["ButtonPress", "GentlePress"]
    ds = write_synthetic_dataset(tmp_path / "data", num_episodes=4, tasks=names)
    cfg = dataset_policy_config(tiny_train_cfg(ds.root), ds)
    assert (cfg.num_tasks, cfg.task_names) == (2, tuple(names))
    policy = ReTouchPolicy(cfg, layout=ds.layout)
    assert policy.backbone.text.task.num_embeddings == 3  # two tasks + "unknown"
    export = policy.export_deployable(tmp_path / "policy.safetensors")
    assert policy_task_names(export) == tuple(names)
    assert ReTouchPolicy.load_deployable(export).cfg.task_names == tuple(names)
    # The env hands the policy its own id of GentlePress (1), not the default list's (7).
    assert int(make_env("GentlePress", render=False, task_names=cfg.task_names).reset()["task_id"]) == 1
    ask = OmegaConf.create({"policy": "retouch", "checkpoint": str(export), "task_modules": None, "tasks": "all"})
    assert evaluable_tasks(ask) == names
    ask.tasks = ["GentlePress", "CobGrasp"]
    with pytest.raises(ValueError, match=r"not trained on \['CobGrasp'\]") as err:
        evaluable_tasks(ask)
    assert "\n" not in str(err.value)
    # and `evaluate` gives its envs the policy's list (the default list's id 7 is out of range)
    from retouch_rl.cli import main

    assert main(["evaluate", f"checkpoint={export}", "tasks=GentlePress", "rollouts=1", "max_steps=3", "image_size=32",
                 "videos=0", f"task_modules=[{TUTORIAL}]", f"out_dir={tmp_path / 'eval'}"]) == 0
    assert "GentlePress" in (tmp_path / "eval" / "scores.md").read_text()


def test_a_built_in_dataset_keeps_the_seven_task_config_of_older_checkpoints(tmp_path):
    from retouch_rl.data.synthetic import write_synthetic_dataset
    from retouch_rl.modules.configuration import PolicyConfig
    from retouch_rl.recipes.train import dataset_policy_config

    ds = write_synthetic_dataset(tmp_path / "data", num_episodes=3, tasks=registry.TASKS)
    cfg = dataset_policy_config(tiny_train_cfg(ds.root), ds)
    assert cfg.num_tasks == 7 and "tasks" not in cfg.to_dict()  # stored as before names were
    old = {k: v for k, v in PolicyConfig.preset("tiny").to_dict().items()}
    assert PolicyConfig.from_stored(old).task_names == registry.TASKS


def test_a_resumed_collection_of_a_new_task_appends_it_to_the_task_list(tmp_path):
    from retouch_rl.data import EpisodeWriter

    EpisodeWriter(tmp_path, tasks=["A", "B"], control_dt=0.02)
    EpisodeWriter(tmp_path, tasks=["A", "B", "C"], control_dt=0.02)
    assert json.loads((tmp_path / "meta.json").read_text())["tasks"] == ["A", "B", "C"]
    with pytest.raises(ValueError, match="different configuration"):
        EpisodeWriter(tmp_path, tasks=["B", "A", "C"], control_dt=0.02)  # reordered ids are refused


# ---- the tutorial --------------------------------------------------------------------------------
def tutorial_blocks() -> list[tuple[str, str]]:
    """``(language, body)`` of the fenced blocks of the tutorial section of docs/envs.md."""
    text = ENVS_DOC.read_text()
    section = text[text.index("## Tutorial: a task of your own"):]
    section = section[: section.index("\n## ", 1)] if "\n## " in section[1:] else section
    return re.findall(r"```(\w+)\n(.*?)```", section, flags=re.S)


def test_the_tutorial_task_block_is_the_example_file():
    first = next(body for lang, body in tutorial_blocks() if lang == "python")
    head, _, rest = first.partition("\n")
    assert head == "# file: gentle_press.py" and rest == TUTORIAL.read_text()
