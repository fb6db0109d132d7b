"""What the wheel installs: every package folder, and no top-level name another distribution owns."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

tomllib = pytest.importorskip("tomllib")

ROOT = Path(__file__).resolve().parents[1]


def _setuptools_table() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as file:
        return tomllib.load(file)["tool"]["setuptools"]


def _package_folders(folder: Path, name: str) -> set[str]:
    """Dotted names of the folders with an ``__init__.py`` (``_shipped``, a link, holds data)."""
    packages = set()
    for here, subfolders, files in os.walk(folder, followlinks=True):
        parts = Path(here).relative_to(folder).parts
        if "_shipped" in parts:
            subfolders.clear()
        if "__init__.py" in files and "__pycache__" not in parts:
            packages.add(".".join([name, *parts]))
    return packages


def test_every_package_folder_is_installed_under_its_import_name():
    table = _setuptools_table()
    folders = {name: ROOT / path for name, path in table.get("package-dir", {}).items()}
    folders.setdefault("transfusor_env", ROOT / "transfusor_env")
    found = set().union(*(_package_folders(folder, name) for name, folder in folders.items()))
    assert set(table["packages"]) == found


def test_the_agents_folder_installs_as_transfusor_agents():
    # ``agents`` is also the import name of other PyPI packages (openai-agents): installing both
    # must not let one overwrite the other's files.
    table = _setuptools_table()
    assert table["package-dir"] == {"transfusor_agents": "agents"}
    assert not any(name == "agents" or name.startswith("agents.") for name in table["packages"])
