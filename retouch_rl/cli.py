"""``retouch-rl <recipe> [hydra overrides...]``: one console script for every recipe.

Recipes are found by convention, not by a registry: the recipe ``foo-bar`` (or ``foo_bar``) is the
module ``retouch_rl/recipes/foo_bar.py``, whose docstring's first line is its help text (read with
``ast``, so listing imports nothing) and whose ``main(cfg)`` runs it; its Hydra config is
``foo_bar.yaml`` in the config module ``retouch_rl.configs`` (the repository's ``configs/``).

Overrides are checked with Hydra's compose API before the run, so an unknown recipe or a bad
override is one line on stderr and exit status 2, and so is a ``ValueError`` raised by the recipe
(the project's convention for bad input). The run itself goes through ``hydra.main``, so
``-m``/``--multirun`` sweeps and Hydra's flags (``--cfg job``, ...) work; run folders go under
``runs/`` in the working directory, and under ``torchrun`` only rank 0 creates one (the recipes
share rank 0's folder with the other ranks). ``retouch-rl <recipe> --help`` is the recipe's own
help (``cli_help``). A recipe's ``main(cfg)`` returns the folder or file it wrote, which is printed
last.
"""
from __future__ import annotations

import ast
import functools
import importlib
import os
import sys
from collections.abc import Sequence
from importlib import resources
from types import ModuleType

from retouch_rl.cli_help import is_group, recipe_groups, recipe_help

CONFIG_MODULE = "retouch_rl.configs"
RECIPE_PACKAGE = "retouch_rl.recipes"
RUNS_DIR = "runs"
EXIT_USAGE = 2


class UsageError(Exception):
    """A one-line user error: printed without a traceback, exit status 2."""


def recipe_module_name(name: str) -> str:
    """``show-env`` and ``show_env`` both name the module ``show_env``."""
    return name.replace("-", "_")


def discover_recipes() -> dict[str, str]:
    """``{recipe name (with dashes): first docstring line}`` of every module in ``retouch_rl/recipes``."""
    found = {}
    for entry in sorted(resources.files(RECIPE_PACKAGE).iterdir(), key=lambda p: p.name):
        stem, _, ext = entry.name.rpartition(".")
        if ext != "py" or not stem or stem.startswith("_"):
            continue
        doc = ast.get_docstring(ast.parse(entry.read_text(encoding="utf-8"))) or ""
        found[stem.replace("_", "-")] = doc.strip().splitlines()[0] if doc.strip() else ""
    return found


def usage(recipes: dict[str, str]) -> str:
    width = max((len(n) for n in recipes), default=0)
    lines = [
        "usage: retouch-rl <recipe> [hydra overrides...]   (e.g. retouch-rl layout-info layout=<file>)",
        "       retouch-rl <recipe> -m key=a,b             (Hydra multirun sweep)",
        "       retouch-rl <recipe> --cfg job              (print the composed config)",
        "       retouch-rl <recipe> --help                 (the recipe's options, with their comments)",
        "",
        "recipes:",
    ]
    lines += [f"  {name.ljust(width)}  {text}" for name, text in recipes.items()]
    return "\n".join(lines)


def _split_args(args: Sequence[str]) -> tuple[list[str], list[str]]:
    """Separate Hydra's flags from the overrides; flags first, as Hydra's own parser expects."""
    from hydra._internal.utils import get_args_parser

    parsed, unknown = get_args_parser().parse_known_intermixed_args(list(args))
    if unknown:
        raise UsageError(f"unknown option {unknown[0]!r} (see retouch-rl --help)")
    flags = list(args)
    for override in parsed.overrides:
        flags.remove(override)
    return flags, list(parsed.overrides)


def _candidates(overrides: list[str], multirun: bool = True) -> list[tuple[str, list[str]]]:
    """Every override with each of its sweep values spelled out: ``[(original, [concrete...])]``.
    Without ``multirun`` a sweep is refused: Hydra would fail on it later with "Ambiguous value"."""
    from hydra.core.override_parser.overrides_parser import OverridesParser
    from hydra.errors import OverrideParseException

    parser = OverridesParser.create()
    out = []
    for text in overrides:
        try:
            (override,) = parser.parse_overrides([text])
        except OverrideParseException as err:
            raise UsageError(f"bad override {text!r}: {str(err).splitlines()[0]}") from None
        if override.is_sweep_override():
            key = override.get_key_element()
            values = list(override.sweep_string_iterator())
            if not multirun:
                raise UsageError(f"bad override {text!r}: a comma list is a sweep (add -m for one run per value); "
                                 f"for a list write {key}=[{','.join(values)}]")
            out.append((text, [f"{key}={value}" for value in values]))
        else:
            out.append((text, [text]))
    return out


def _check_groups(config_name: str, overrides: list[str]) -> None:
    """A config group the recipe does not use (``collect model=tiny``) is named, with the ones it does;
    Hydra's own message ("Could not override 'model'. No match in the defaults list") does not say which."""
    used = recipe_groups(CONFIG_MODULE, config_name)
    for text in overrides:
        key = text.split("=", 1)[0].lstrip("+~")
        if "=" in text and "." not in key and "/" not in key and key not in used and is_group(CONFIG_MODULE, key):
            groups = ", ".join(used) or "none"
            raise UsageError(f"bad override {text!r}: {config_name.replace('_', '-')} has no config group {key!r} "
                             f"(its groups: {groups}; see retouch-rl {config_name.replace('_', '-')} --help)")


def validate(config_name: str, overrides: list[str], multirun: bool = False) -> None:
    """Compose the config with the overrides (each sweep value in turn); name the first bad one.

    One composition checks a good command line; only a failing one is retried override by
    override, to name the culprit (each composition costs about 0.3 s).
    """
    from hydra import compose, initialize_config_module
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    errors = (HydraException, OmegaConfBaseException, ValueError)
    _check_groups(config_name, overrides)
    candidates = _candidates(overrides, multirun)
    first = [concrete[0] for _, concrete in candidates]
    variants = [first] + [first[:i] + [value] + first[i + 1:]
                          for i, (_, concrete) in enumerate(candidates) for value in concrete[1:]]
    with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
        try:
            for chosen in variants:
                compose(config_name=config_name, overrides=chosen, return_hydra_config=True)
            return
        except errors:
            pass
        try:
            compose(config_name=config_name)
        except (HydraException, OmegaConfBaseException) as err:
            raise UsageError(f"config {config_name}.yaml: {str(err).splitlines()[0]}") from None
        accepted: list[str] = []
        for text, concrete in candidates:
            for value in concrete:
                try:
                    compose(config_name=config_name, overrides=accepted + [value], return_hydra_config=True)
                except errors as err:
                    raise UsageError(f"bad override {text!r}: {_first_line(err)}") from None
            accepted.append(concrete[0])
        # each override alone composes, yet all together do not: name the whole line
        raise UsageError(f"bad overrides {' '.join(overrides)!r}: they compose one by one but not together")


def _first_line(err: Exception) -> str:
    lines = [line.strip() for line in str(err).splitlines() if line.strip()]
    if len(lines) > 2 and lines[1].endswith(":"):  # Hydra's "Available options in 'group':", one per line
        end = lines.index("Config search path:") if "Config search path:" in lines else len(lines)
        options = lines[2:end]
        return f"{lines[0]} {lines[1]} {', '.join(options)}"
    return " ".join(lines[:2]) if lines else type(err).__name__


def _rank() -> int:
    """This process's torchrun rank (0 outside torchrun)."""
    return int(os.environ.get("RANK", "0"))


def _run_dir_overrides(recipe: str, overrides: list[str]) -> list[str]:
    """Put Hydra's run and sweep folders under ``runs/`` unless the user chose them.

    The stamp has microseconds: two runs started within one second (a script, a loop) get two
    folders. A torchrun rank other than 0 gets no folder of its own: Hydra runs it in ``.`` with
    no ``.hydra/`` and logs to stdout only, and the recipe takes rank 0's folder
    (``runtime.resolve_run_dir``).
    """
    if _rank() > 0:
        return ["hydra.run.dir=.", "hydra.output_subdir=null", "hydra/job_logging=stdout"]
    stamp = "${now:%Y-%m-%d}/${now:%H-%M-%S-%f}"
    extra = []
    if not any(o.startswith("hydra.run.dir=") for o in overrides):
        extra.append(f"hydra.run.dir={RUNS_DIR}/{recipe}/{stamp}")
    if not any(o.startswith("hydra.sweep.dir=") for o in overrides):
        extra.append(f"hydra.sweep.dir={RUNS_DIR}/multirun/{recipe}/{stamp}")
    return extra


def _one_line_value_errors(recipe_main, name: str):
    """Bad input raises ``ValueError``, ``FileNotFoundError`` or ``FileExistsError`` (a fresh run into
    a folder that holds one): report it in one line, exit status 2.

    ``SystemExit`` passes through Hydra's job runner untouched. ``HYDRA_FULL_ERROR=1`` keeps the
    traceback instead.
    """

    @functools.wraps(recipe_main)  # Hydra reads the recipe's module through __wrapped__
    def run(cfg):
        try:
            wrote = recipe_main(cfg)
            if wrote is not None and _rank() == 0:
                print(f"retouch-rl {name}: wrote {wrote}")
            return wrote
        except (ValueError, FileNotFoundError, FileExistsError) as err:
            if os.environ.get("HYDRA_FULL_ERROR") == "1":
                raise
            if _rank() == 0:  # the other torchrun ranks meet the same input
                print(f"retouch-rl {name}: {' '.join(str(err).split())}", file=sys.stderr)
            raise SystemExit(EXIT_USAGE) from None

    return run


def check_command(name: str, args: Sequence[str]) -> tuple[ModuleType, list[str], list[str]]:
    """Everything ``retouch-rl name args...`` checks before it runs anything: the recipe exists and
    defines ``main(cfg)``, the flags are Hydra's, and the overrides compose (each sweep value too).
    Returns ``(recipe module, flags, overrides)``; raises ``UsageError`` naming what is wrong."""
    recipes = discover_recipes()
    module_name = recipe_module_name(name)
    if module_name.replace("_", "-") not in recipes:
        raise UsageError(f"unknown recipe {name!r}; available: {', '.join(recipes) or '(none)'}")
    flags, overrides = _split_args(args)
    if not {"--help", "-h", "--hydra-help", "--info", "-i"} & set(flags):
        validate(module_name, overrides, multirun=bool({"-m", "--multirun"} & set(flags)))
    recipe = importlib.import_module(f"{RECIPE_PACKAGE}.{module_name}")
    if not callable(getattr(recipe, "main", None)):
        raise UsageError(f"recipe {name!r} defines no main(cfg)")
    return recipe, flags, overrides


def run_recipe(name: str, args: Sequence[str]) -> None:
    """Check (``check_command``), then run recipe ``name`` through ``hydra.main`` with ``args`` as its
    command line."""
    import hydra

    module_name = recipe_module_name(name)
    if {"--help", "-h"} & set(args) and module_name.replace("_", "-") in discover_recipes():
        print(recipe_help(CONFIG_MODULE, RECIPE_PACKAGE, module_name))  # before the recipe's imports
        return
    recipe, flags, overrides = check_command(name, args)
    task = hydra.main(config_path=f"pkg://{CONFIG_MODULE}", config_name=module_name, version_base="1.3")(
        _one_line_value_errors(recipe.main, name)
    )
    saved = sys.argv
    sys.argv = [f"retouch-rl {module_name.replace('_', '-')}", *flags, *_run_dir_overrides(module_name, overrides), *overrides]
    try:
        task()
    finally:
        sys.argv = saved


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``retouch-rl`` console script; returns the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(usage(discover_recipes()))
        return 0 if argv else EXIT_USAGE
    try:
        run_recipe(argv[0], argv[1:])
    except UsageError as err:
        print(f"retouch-rl: {err}", file=sys.stderr)
        return EXIT_USAGE
    except SystemExit as done:  # Hydra exits 1 after a recipe's traceback; ours exit 2
        return done.code if isinstance(done.code, int) else (0 if done.code is None else 1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
