"""Benchmark: task-based structure optimisation of the drill boom (taskqp.design.structure).

Problems with hundreds of unknowns — one 8-joint configuration per hole plus
the free structure parameters — solved by scipy's least_squares (trf, sparse
analytic Jacobian, lsmr). Printed as a table: unknowns, residuals, Jacobian
non-zeros, iterations (Jacobian evaluations), residual evaluations, solve
time, the time with the before/after checks, and holes reached before/after.

    python comparisons/bench_design.py            # the table
    python comparisons/bench_design.py --json     # one JSON object
    python comparisons/bench_design.py --compare  # also: dense exact trust region,
                                                  # and finite differences (with
                                                  # jac_sparsity) on the largest case

Times are wall-clock seconds of one run on this machine (median of --repeat).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from typing import Any

import numpy as np
from scipy.optimize import least_squares

from taskqp.design import structure as design
from taskqp.design.solve import solver_options
from taskqp.model.patterns import DrillPattern, load_pattern

FREE_6 = ["boom_extension.d", "boom_swing.a", "feed_tilt.a", "feed_roll.d",
          "feed_extension.a", "base.z"]
FREE_20 = ["*.a", "*.d", "base.x", "base.y", "base.z", "base.yaw"]


def _two_faces() -> DrillPattern:
    """102 holes: the far face and the same face 0.4 m nearer (two set-ups)."""
    far = load_pattern("tunnel_5x5_far")
    near = far.translated([-0.4, 0.0, 0.0])
    holes = far.holes + tuple(
        type(h)(h.name + "n", h.position, h.direction, h.rotation, h.kind) for h in near.holes
    )
    return DrillPattern("tunnel_5x5_far_x2", holes, far.orientation)


def cases() -> list[tuple[str, DrillPattern, list[str]]]:
    far = load_pattern("tunnel_5x5_far")
    half = DrillPattern("tunnel_5x5_far_half", far.holes[::2], far.orientation)
    return [
        ("26 holes, 6 params", half, FREE_6),
        ("51 holes, 6 params", far, FREE_6),
        ("51 holes, 20 params", far, FREE_20),
        ("102 holes, 20 params", _two_faces(), FREE_20),
    ]


def run_case(label: str, pattern: DrillPattern, free: list[str],
             repeat: int) -> dict[str, Any]:
    times, totals = [], []
    res = None
    for _ in range(repeat):
        res = design.optimize_structure("drill_boom", pattern, free)
        times.append(res.solver["time_s"])
        totals.append(res.solver["total_time_s"])
    assert res is not None
    s = res.solver
    return {
        "case": label,
        "holes": len(pattern),
        "structure_params": s["structure_unknowns"],
        "unknowns": s["unknowns"],
        "residuals": s["residuals"],
        "nnz": s["nnz"],
        "density": s["nnz"] / (s["unknowns"] * s["residuals"]),
        "iterations": s["njev"],
        "nfev": s["nfev"],
        "status": s["message"],
        "solve_s": statistics.median(times),
        "total_s": statistics.median(totals),
        "reached_before": res.before.n_reached,
        "reached_after": res.after.n_reached,
    }


def compare(pattern: DrillPattern, free: list[str]) -> list[dict[str, Any]]:
    """The same joint problem (taskqp.design.solve.solver_options) with a dense exact trust
    region and with finite differences grouped by the sparsity pattern."""
    table = design.load_table("drill_boom")
    free_list = design.free_parameters(table, free)
    weights = design.Weights()
    Q0, _ = design.solve_configurations(
        table, pattern, weights=design.Weights(joint_margin=1e-3)
    )
    problem = design.DesignProblem(table, pattern, free_list, weights)
    x0 = problem.pack(None, Q0)
    sparse = solver_options(problem, 1e-8, 500, dense=False)
    variants = {
        "analytic sparse (lsmr)": sparse,
        "analytic dense (exact)": solver_options(problem, 1e-8, 500, dense=True),
        "finite differences + jac_sparsity (lsmr)": {
            **sparse, "jac": "2-point", "jac_sparsity": problem.sparsity()},
    }
    out = []
    for name, kw in variants.items():
        t0 = time.perf_counter()
        r = least_squares(problem.residuals, x0, **kw)
        dt = time.perf_counter() - t0
        pos, _ = problem.hole_errors(r.x)
        out.append({"variant": name, "unknowns": problem.n_unknowns, "time_s": dt,
                    "iterations": int(r.njev) if r.njev is not None else None,
                    "nfev": int(r.nfev), "cost": float(r.cost),
                    "max_position_error": float(pos.max()), "status": r.message})
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--repeat", type=int, default=1, help="runs per case (median)")
    parser.add_argument("--compare", action="store_true",
                        help="also solve the 51-hole, 20-parameter case dense and by "
                        "finite differences")
    args = parser.parse_args(argv)
    rows = [run_case(label, pat, free, args.repeat) for label, pat, free in cases()]
    extra = compare(load_pattern("tunnel_5x5_far"), FREE_20) if args.compare else []
    if args.json:
        print(json.dumps({"cases": rows, "compare": extra}))
        return 0
    head = (f"{'case':22s}{'unknowns':>9s}{'resid':>7s}{'nnz':>7s}{'iters':>7s}{'nfev':>6s}"
            f"{'solve s':>9s}{'total s':>9s}{'reached':>12s}")
    print("drill boom structure optimisation: least_squares(trf), analytic sparse Jacobian")
    print(head)
    print("-" * len(head))
    for r in rows:
        reached = f"{r['reached_before']}->{r['reached_after']}/{r['holes']}"
        print(f"{r['case']:22s}{r['unknowns']:>9d}{r['residuals']:>7d}{r['nnz']:>7d}"
              f"{r['iterations']:>7d}{r['nfev']:>6d}{r['solve_s']:>9.2f}{r['total_s']:>9.2f}"
              f"{reached:>12s}")
    print("solve = the joint optimisation; total = with the before/after checks "
          "(bounded IK of every hole, restarts for holes not reached)")
    if extra:
        print()
        print(f"51 holes, 20 params ({extra[0]['unknowns']} unknowns), same start:")
        print(f"{'variant':44s}{'time s':>8s}{'iters':>7s}{'nfev':>6s}{'cost':>12s}"
              f"{'max pos err m':>15s}")
        for e in extra:
            print(f"{e['variant']:44s}{e['time_s']:>8.2f}{e['iterations'] or 0:>7d}"
                  f"{e['nfev']:>6d}{e['cost']:>12.4g}{e['max_position_error']:>15.2e}")
    return 0


if __name__ == "__main__":
    np.set_printoptions(precision=4)
    sys.exit(main())
