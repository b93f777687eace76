"""Hydra finds the configs through the module ``retouch_rl.configs``, wherever the process runs."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import retouch_rl

ROOT = Path(__file__).resolve().parents[1]

COMPOSE = (
    "import retouch_rl, sys\n"
    "from hydra import compose, initialize_config_module\n"
    "with initialize_config_module('retouch_rl.configs', version_base='1.3'):\n"
    "    cfg = compose('layout_info', overrides=['+pretrain_tpe_loss=single_head'])\n"
    "    train = compose('train', overrides=['model=paper', 'variant=pi0'])\n"  # the groups kept in ConfigStore
    "print(cfg.layout, cfg.pretrain_tpe_loss.heads, train.model.num_layers, train.variant.name, retouch_rl.__file__)\n"
)


def run_python(code: str, cwd: Path, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, env=env, capture_output=True, text=True)


def test_config_module_resolves_to_the_repository_configs_folder():
    from importlib import resources

    names = {p.name for p in resources.files("retouch_rl.configs").iterdir()}
    assert {"layout_info.yaml", "pretrain_tpe_loss"} <= names


def test_composing_does_not_depend_on_the_working_directory(tmp_path):
    result = run_python(COMPOSE, cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[:2] == ["retouch_sim_hand", "single_head"]


def test_every_config_ships_in_the_wheel_and_composes_from_it(tmp_path):
    """Build a wheel from a copy of the sources (nothing installed), then import from the unpacked wheel."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "setup.py", "README.md"):
        shutil.copy(ROOT / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in ("retouch_rl", "configs"):
        shutil.copytree(ROOT / name, src / name, ignore=ignore)
    build = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", ".", "--no-deps", "--no-build-isolation", "-q", "-w", str(tmp_path / "dist")],
        cwd=src, capture_output=True, text=True,
    )
    assert build.returncode == 0, build.stderr
    (wheel,) = (tmp_path / "dist").glob("retouch_rl-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    metadata = zipfile.ZipFile(wheel).read(f"retouch_rl-{retouch_rl.__version__}.dist-info/METADATA").decode()
    assert f"\nVersion: {retouch_rl.__version__}\n" in metadata  # one source: retouch_rl.__version__
    configs = {p.relative_to(ROOT / "configs").as_posix() for p in (ROOT / "configs").rglob("*.yaml")}
    assert configs and {f"retouch_rl/configs/{c}" for c in configs} <= names

    site = tmp_path / "site"
    zipfile.ZipFile(wheel).extractall(site)
    env = {**os.environ, "PYTHONPATH": str(site)}
    result = run_python(COMPOSE, cwd=tmp_path, env=env)
    assert result.returncode == 0, result.stderr
    layout, heads, layers, variant, package_file = result.stdout.split()
    assert (layout, heads, layers, variant) == ("retouch_sim_hand", "single_head", "18", "pi0")
    assert Path(package_file).is_relative_to(site)  # the wheel's copy, not the checkout
