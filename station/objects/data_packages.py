"""Data folders inside installed packages (the YCB scans, pybullet's random URDFs), found without importing them."""

import importlib.util
from pathlib import Path


def package_folder(module: str, subfolder: str, requirement: str, error: type[Exception]) -> Path:
    """`subfolder` of the installed package `module`; raises `error` saying what to install when it is missing."""
    spec = importlib.util.find_spec(module)
    if spec is None or not spec.submodule_search_locations:
        raise error(f"this needs the package {requirement}: pip install {requirement} (or make setup)")
    folder = Path(next(iter(spec.submodule_search_locations))) / subfolder
    if not folder.is_dir():
        raise error(f"{folder}: {module} has no {subfolder} folder; reinstall {requirement}")
    return folder
