"""numpy ufuncs reached without the Python wrappers around them (hot-path helpers).

``clip(x, lower, upper, out=...)`` is min(max(x, lower), upper) in one pass: the ufunc
behind ``np.clip``, which reaches it through two Python-level wrappers that cost more
than the clip of a few joints.
"""

from __future__ import annotations

import importlib

import numpy as np

__all__ = ["clip"]


def _clip_ufunc() -> np.ufunc:
    for name in ("numpy._core.umath", "numpy.core.umath"):  # numpy >= 2, numpy 1.x
        try:
            found: np.ufunc = importlib.import_module(name).clip
        except (ImportError, AttributeError):  # pragma: no cover - the other numpy
            continue
        return found
    raise ImportError("numpy's clip ufunc not found")  # pragma: no cover


clip = _clip_ufunc()
