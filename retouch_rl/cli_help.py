"""``retouch-rl <recipe> --help``: the recipe's own options, with their comments.

Hydra's ``--help`` prints the composed config without its YAML comments (where every option is
documented) and lists every config group of the package, including groups the recipe does not
use. This help prints the recipe's docstring, its YAML file as written, and only the groups in
its defaults list, each option with the first comment line of its file (or, for the groups that
come from dataclasses, ``model`` and ``variant``, the line the config package keeps for it).
"""
from __future__ import annotations

import ast
import importlib
from importlib import resources

import yaml

HYDRA_FLAGS = (
    "Hydra flags: -m/--multirun (a sweep: key=a,b), --cfg job (the composed config), "
    "--hydra-help (Hydra's own options)"
)


def config_groups(config_text: str) -> dict[str, str]:
    """``{group: default option}`` from a config's ``defaults`` list (``_self_`` and Hydra's own skipped)."""
    defaults = (yaml.safe_load(config_text) or {}).get("defaults") or []
    groups = {}
    for entry in defaults:
        if isinstance(entry, dict):
            for key, option in entry.items():
                group = key.removeprefix("optional ").split("@")[0].strip()
                if not group.startswith(("hydra", "override")):
                    groups[group] = option
    return groups


def group_options(config_module: str, group: str) -> dict[str, str]:
    """``{option: first comment line of its file}`` for every ``<group>/<option>.yaml``, or the
    stored group's own lines."""
    stored = getattr(importlib.import_module(config_module), "STORED_GROUPS", {})
    if group in stored:
        return dict(stored[group])
    folder = resources.files(config_module) / group
    options = {}
    for entry in sorted(folder.iterdir(), key=lambda p: p.name):
        if entry.name.endswith(".yaml"):
            first = entry.read_text(encoding="utf-8").splitlines()[:1]
            comment = first[0].lstrip("# ").strip() if first and first[0].startswith("#") else ""
            options[entry.name.removesuffix(".yaml")] = comment
    return options


def is_group(config_module: str, name: str) -> bool:
    """Whether ``name`` is a config group of the package: a folder, or a stored group."""
    stored = getattr(importlib.import_module(config_module), "STORED_GROUPS", {})
    return name in stored or (resources.files(config_module) / name).is_dir()


def recipe_groups(config_module: str, config_name: str) -> dict[str, str]:
    return config_groups(_config_text(config_module, config_name))


def _config_text(config_module: str, config_name: str) -> str:
    return (resources.files(config_module) / f"{config_name}.yaml").read_text(encoding="utf-8")


def _docstring(recipe_package: str, module_name: str) -> str:
    source = (resources.files(recipe_package) / f"{module_name}.py").read_text(encoding="utf-8")
    return (ast.get_docstring(ast.parse(source)) or "").strip()


def _options_block(text: str) -> list[str]:
    """The config file without its defaults list (shown as groups instead)."""
    lines, skipping = [], False
    for line in text.splitlines():
        if line.startswith("defaults:"):
            skipping = True
            continue
        if skipping and (line.startswith((" ", "-")) or not line.strip()):
            continue
        skipping = False
        lines.append(line)
    return lines


def recipe_help(config_module: str, recipe_package: str, module_name: str) -> str:
    """The full ``--help`` text of recipe ``module_name``."""
    name = module_name.replace("_", "-")
    text = _config_text(config_module, module_name)
    out = [f"usage: retouch-rl {name} [key=value ...]", "", _docstring(recipe_package, module_name), "",
           f"options (retouch_rl/configs/{module_name}.yaml, key=value on the command line):"]
    out += ["  " + line for line in _options_block(text)]
    groups = config_groups(text)
    if groups:
        out += ["", "config groups (group=option; the default first):"]
        for group, default in groups.items():
            options = group_options(config_module, group)
            ordered = [default, *(o for o in options if o != default)]
            width = max(map(len, ordered))
            out.append(f"  {group}:")
            out += [f"    {option:<{width}}  {options.get(option, '')}" for option in ordered]
    else:
        out += ["", "config groups: none (this recipe takes key=value options only)"]
    return "\n".join(out + ["", HYDRA_FLAGS])
