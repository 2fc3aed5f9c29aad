"""Metrics of one run (:func:`trajectory_metrics`) and of one (file, solver)'s runs
(:func:`summarise`).

The definitions are in :mod:`taskqp.eval.compare` ("Metrics").
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["summarise", "trajectory_metrics"]


def trajectory_metrics(
    log: dict[str, np.ndarray],
    *,
    lower: np.ndarray,
    upper: np.ndarray,
    velocity_limit: np.ndarray | None = None,
    dt: float,
    settle: float | None = None,
) -> dict[str, Any]:
    """Metrics of one run from its per-cycle log (see the module docstring).

    ``log`` needs ``t`` (n,), ``q`` (n, nq), ``qdot`` (n, nv) and optionally
    ``clearance`` (n,, NaN = no obstacle), ``position_error`` (n,) and
    ``cycle_us`` (n,). ``settle`` (s): the tracking error is the RMS of the
    position error for ``t >= settle``; None = no path, no tracking error.
    """
    t = np.asarray(log["t"], dtype=float)
    q = np.asarray(log["q"], dtype=float)
    qdot = np.asarray(log["qdot"], dtype=float)
    n = t.shape[0]
    lo, hi = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
    out: dict[str, Any] = {"cycles": int(n)}
    over = np.maximum(lo - q, q - hi)
    out["joint_limit_violations"] = int(np.count_nonzero(np.any(over > 1e-9, axis=1)))
    out["max_limit_overshoot"] = float(max(0.0, over.max(initial=0.0)))
    clear = np.asarray(log.get("clearance", np.full(n, np.nan)), dtype=float)
    finite = clear[np.isfinite(clear)]
    out["min_clearance"] = float(finite.min()) if finite.size else None
    out["collisions"] = int(np.count_nonzero(finite < 0.0))
    absq = np.abs(qdot)
    out["qdot_peak"] = float(absq.max(initial=0.0))
    if velocity_limit is not None:
        vl = np.asarray(velocity_limit, dtype=float)
        ok = vl > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(ok, absq / np.where(ok, vl, 1.0), 0.0)
        out["qdot_peak_ratio"] = float(ratio.max(initial=0.0))
        out["velocity_limit_violations"] = int(np.count_nonzero(
            np.any(ratio > 1.0 + 1e-6, axis=1)))
    if n >= 3:
        jerk = np.linalg.norm(qdot[2:] - 2.0 * qdot[1:-1] + qdot[:-2], axis=1) / dt**2
        out["jerk_rms"] = float(np.sqrt(np.mean(jerk**2)))
        out["jerk_peak"] = float(jerk.max())
    else:
        out["jerk_rms"] = out["jerk_peak"] = None
    pos = np.asarray(log.get("position_error", np.full(n, np.nan)), dtype=float)
    if settle is not None:
        sel = pos[(t >= settle - 1e-12) & np.isfinite(pos)]
        out["tracking_error_rms"] = float(np.sqrt(np.mean(sel**2))) if sel.size else None
    else:
        out["tracking_error_rms"] = None
    cyc = np.asarray(log.get("cycle_us", np.zeros(0)), dtype=float)
    if cyc.size:
        out["cycle_us_median"] = float(np.median(cyc))
        out["cycle_us_p99"] = float(np.percentile(cyc, 99))
    return out



def _vals(rows: list[dict[str, Any]], key: str) -> list[float]:
    out = []
    for r in rows:
        v = r["metrics"].get(key)
        if v is not None and not (isinstance(v, float) and not math.isfinite(v)):
            out.append(float(v))
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate the ok runs of one (file, solver): counts, medians, extremes."""
    ok = [r for r in rows if r["status"] == "ok"]
    n = len(ok)
    s: dict[str, Any] = {"runs": n}
    if not n:
        return s
    s["reached"] = sum(bool(r["metrics"].get("reached")) for r in ok)
    reached = [r for r in ok if r["metrics"].get("reached")]
    ttr = _vals(reached, "time_to_reach")
    s["time_to_reach"] = float(np.median(ttr)) if ttr else None
    for key in ("final_position_error", "final_orientation_error", "tracking_error_rms",
                "jerk_rms", "cycle_us_median", "cycle_us_p99"):
        v = _vals(ok, key)
        s[key] = float(np.median(v)) if v else None
    for key in ("qdot_peak", "qdot_peak_ratio", "max_limit_overshoot"):
        v = _vals(ok, key)
        s[key] = float(max(v)) if v else None
    v = _vals(ok, "min_clearance")
    s["min_clearance"] = float(min(v)) if v else None
    s["collision_runs"] = sum(int(r["metrics"].get("collisions") or 0) > 0 for r in ok)
    s["collision_cycles"] = sum(int(r["metrics"].get("collisions") or 0) for r in ok)
    s["violation_runs"] = sum(int(r["metrics"].get("joint_limit_violations") or 0) > 0
                              for r in ok)
    s["fallback_runs"] = sum(int(r["metrics"].get("fallbacks") or 0) > 0 for r in ok)
    wp = _vals(ok, "waypoints_reached")
    if wp:
        s["waypoints"] = f"{np.median(wp):g}/{ok[0]['metrics'].get('waypoints_total')}"
    return s

