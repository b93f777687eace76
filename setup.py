"""Package discovery that pyproject.toml cannot express: the root ``configs/`` folder ships as
the Hydra config module ``retouch_rl.configs`` (editable installs and wheels alike).
Everything else about the package lives in pyproject.toml."""
from setuptools import find_namespace_packages, setup

packages = find_namespace_packages(include=["retouch_rl*"], exclude=["*__pycache__*"])
setup(packages=[*packages, "retouch_rl.configs"], package_dir={"retouch_rl.configs": "configs"})
