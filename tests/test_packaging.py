"""The wheel ships every subpackage: pyproject's package list matches the tree."""

from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_subpackage_is_listed_in_pyproject() -> None:
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
                 ["packages"])
    tree = {".".join(p.parent.relative_to(ROOT).parts) for p in (ROOT / "taskqp").rglob(
        "__init__.py")}
    assert tree - listed == set(), "add these to [tool.setuptools] packages"
