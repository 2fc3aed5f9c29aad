"""docs/architecture.md lists every module of the package (one line each)."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_architecture_doc_lists_every_module() -> None:
    doc = (ROOT / "docs" / "architecture.md").read_text()
    missing = [str(p.relative_to(ROOT)) for p in sorted((ROOT / "taskqp").rglob("*.py"))
               if f"`{p.relative_to(ROOT)}`" not in doc]
    assert not missing, f"add to docs/architecture.md: {missing}"
