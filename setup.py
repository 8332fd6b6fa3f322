"""The package list, computed: every folder pyproject's package-dir maps that is present here, with
its subfolders. A full checkout installs every package; the serving image, built from a context
without training/, export/ and loadtest/, installs what it copied (see the Dockerfile)."""

import tomllib
from pathlib import Path

from setuptools import find_namespace_packages, setup

ROOT = Path(__file__).resolve().parent
PACKAGE_DIR = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]


def present_packages() -> list[str]:
    packages = []
    for name, folder in PACKAGE_DIR.items():
        if (ROOT / folder / "__init__.py").is_file():
            subpackages = find_namespace_packages(where=str(ROOT / folder), exclude=["__pycache__", "*.__pycache__"])
            packages += [name, *(f"{name}.{sub}" for sub in subpackages)]
    return packages


setup(packages=present_packages())
