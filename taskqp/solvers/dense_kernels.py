"""Small dense steps shared by the solvers' compiled kernels (numba, optional).

Plain Python loops that numba compiles (the kernels' modules bind them as their own
globals and jit them, inlined, before compiling the kernels that call them); they are
never called from Python in a cycle. The numpy paths use LAPACK's ``dpotrf``/``dpotrs``
for the same steps.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["cho_solve", "cholesky"]


def cholesky(A: Any, L: Any, n: int) -> bool:
    """``L`` (lower) with ``A = L Lᵀ`` from A's lower triangle (``L`` may be ``A``: in
    place); False when a pivot is not > 0 or is NaN (LAPACK ``dpotrf``'s info > 0)."""
    for j in range(n):
        s = A[j, j]
        for t in range(j):
            s -= L[j, t] * L[j, t]
        if not s > 0.0:
            return False
        ljj = math.sqrt(s)
        L[j, j] = ljj
        for i in range(j + 1, n):
            s = A[i, j]
            for t in range(j):
                s -= L[i, t] * L[j, t]
            L[i, j] = s / ljj
    return True


def cho_solve(L: Any, n: int, y: Any) -> None:
    """``y ← (L Lᵀ)⁻¹ y`` in place (two triangular solves; LAPACK ``dpotrs``)."""
    for i in range(n):
        s = y[i]
        for t in range(i):
            s -= L[i, t] * y[t]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = y[i]
        for t in range(i + 1, n):
            s -= L[t, i] * y[t]
        y[i] = s / L[i, i]
