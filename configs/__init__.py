"""Hydra configs of retouch-rl, importable as the config module ``retouch_rl.configs``.

The repository keeps them at its root in ``configs/``; ``setup.py`` maps this folder to the package
``retouch_rl.configs`` so that a checkout (editable install) and a built wheel find the same files.
Recipe ``foo_bar`` reads ``foo_bar.yaml``; config groups are sub-folders (``model/tiny.yaml``, ...).
"""
