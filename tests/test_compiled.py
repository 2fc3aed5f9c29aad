"""The switch of the optional compiled kernels (taskqp.compiled)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys

import pytest

from taskqp import compiled


def test_taskqp_numba_0_gives_the_numpy_path() -> None:
    env = dict(os.environ, TASKQP_NUMBA="0")
    code = ("from taskqp import compiled; "
            "print(compiled.numba_module() is None, compiled.build('k', lambda nb: 1) is None)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["True", "True"]


def test_build_is_made_once_and_a_failure_is_logged(caplog: pytest.LogCaptureFixture,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compiled, "_BUILT", {})
    monkeypatch.setattr(compiled, "_NUMBA", {"numba": sys})  # a module standing for numba
    calls: list[int] = []

    def make(_nb: object) -> int:
        calls.append(1)
        return 7

    assert compiled.build("seven", make) == 7
    assert compiled.build("seven", make) == 7
    assert calls == [1]

    def broken(_nb: object) -> int:
        raise TypeError("cannot compile")

    with caplog.at_level(logging.WARNING, logger="taskqp.compiled"):
        assert compiled.build("broken", broken) is None
    assert "broken" in caplog.text and "cannot compile" in caplog.text
    assert compiled.build("broken", make) is None  # decided once


def test_without_numba_build_makes_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(compiled, "_BUILT", {})
    monkeypatch.setattr(compiled, "_NUMBA", {"numba": None})
    assert compiled.build("any", lambda nb: 1) is None


def _twice(x: float) -> float:
    return 2.0 * x


def test_inline_helpers_jit_a_modules_helpers_once() -> None:
    """A kernel module's helper is replaced under its name by a jitted function that a
    kernel compiled afterwards calls (the same value), and a second build keeps it."""
    numba = pytest.importorskip("numba")
    from numba.extending import is_jitted

    space = {"_twice": _twice}
    compiled.inline_helpers(numba, space, ("_twice",))
    helper = space["_twice"]
    assert is_jitted(helper) and helper.py_func is _twice
    compiled.inline_helpers(numba, space, ("_twice",))
    assert space["_twice"] is helper

    def kernel(x: float) -> float:
        return helper(x) + 1.0

    assert numba.njit(kernel)(3.0) == 7.0
