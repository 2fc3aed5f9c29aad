"""Writing the TOML files taskqp reads back (DH tables, drilling patterns).

Numbers are written as Python's ``repr`` (the shortest text that reads back
to the same float), ``-0.0`` as ``0.0``; strings as JSON strings (valid TOML
basic strings). Reading is :func:`taskqp.validation.read_toml`.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path

from taskqp.errors import InputError

__all__ = ["toml_float", "toml_list", "toml_preamble", "toml_string", "write_text"]


def toml_float(x: float, digits: int | None = None) -> str:
    """``x`` as a TOML float, rounded to ``digits`` decimals (None: full precision)."""
    x = float(x)
    if not math.isfinite(x):
        raise InputError(f"cannot write a non-finite number {x} to a TOML file")
    if digits is not None:
        x = round(x, digits)
    return repr(x + 0.0)


def toml_list(values: Iterable[float], digits: int | None = None) -> str:
    """``[a, b, ...]`` of :func:`toml_float` numbers."""
    return "[" + ", ".join(toml_float(x, digits) for x in values) + "]"


def toml_string(text: str) -> str:
    return json.dumps(text, ensure_ascii=False)


def toml_preamble(header: str, name: str, description: str) -> list[str]:
    """The first lines of a file: ``header`` as comment lines (then a blank
    line), ``name`` and ``description``."""
    lines = [f"# {line}".rstrip() for line in header.splitlines()]
    if lines:
        lines.append("")
    return [*lines, f"name = {toml_string(name)}", f"description = {toml_string(description)}"]


def write_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path``, creating its folder; returns the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text, encoding="utf-8")
    return out
