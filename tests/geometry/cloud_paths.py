"""Which path the point clouds of a test take: the compiled kernels
(:mod:`taskqp.geometry.cloud_kernels`, with numba installed) or the numpy path."""

from __future__ import annotations

import pytest

import taskqp.geometry.point_cloud as point_cloud
from taskqp.geometry.cloud_kernels import Kernels, kernels


def numpy_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """Point clouds made from here on take the numpy path (for tests of its parts: block
    culls, slab tests, buffer reuse, thinning)."""
    monkeypatch.setattr(point_cloud, "kernels", lambda: None)


def compiled() -> Kernels:
    """The compiled kernels; skips the test when numba is absent or TASKQP_NUMBA=0."""
    k = kernels()
    if k is None:
        pytest.skip("numba is not installed (or TASKQP_NUMBA=0): the compiled kernels are "
                    "not in use; the numpy path is tested alone")
    return k
