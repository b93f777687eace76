"""Hydra configs of retouch-rl, importable as the config module ``retouch_rl.configs``.

The repository keeps them at its root in ``configs/``; ``setup.py`` maps this folder to the package
``retouch_rl.configs`` so that a checkout (editable install) and a built wheel find the same files.
Recipe ``foo_bar`` reads ``foo_bar.yaml``; config groups are sub-folders (``optim/tiny.yaml``, ...).

Two groups have no files: ``model`` and ``variant`` come from the dataclasses that define them
(``PRESETS`` and ``VARIANTS`` in ``retouch_rl.modules.configuration``), put in Hydra's ConfigStore
when this package is imported. Hydra imports it before it reads a config, so the presets have one
source and ``model=paper`` is exactly ``PolicyConfig.preset("paper")``.
"""
from __future__ import annotations

from hydra.core.config_store import ConfigStore

from retouch_rl.modules.configuration import PRESET_NOTES, PRESETS, VARIANTS

# group -> {option: one line on what it is}; the per-recipe --help lists these
STORED_GROUPS: dict[str, dict[str, str]] = {
    "model": dict(PRESET_NOTES),
    "variant": {name: v.description for name, v in VARIANTS.items()},
}


def _model_node(name: str) -> dict:
    """Every ``PolicyConfig`` field of preset ``name`` but ``variant`` (the variant group picks it)
    and ``tasks`` (train sets it from the dataset)."""
    values = PRESETS[name].to_dict()
    values.pop("variant")
    values.pop("tasks", None)
    return values


def register() -> None:
    store = ConfigStore.instance()
    for name in PRESETS:
        store.store(group="model", name=name, node=_model_node(name))
    for name in VARIANTS:
        store.store(group="variant", name=name, node={"name": name})


register()
