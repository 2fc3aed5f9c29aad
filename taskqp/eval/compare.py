"""The comparison harness: every solver on every task file, nominal and randomised.

``taskqp compare [FILES...] [--solvers ...] [--runs N] [--workers N] --out DIR``
runs each task definition (default: every ``*.py`` file in ``tasks/``) with
each solver variant, ``N`` times — run 0 as the file defines it, runs 1..N−1
randomised from a seed — and writes ``DIR/report.md`` (tables and PNG plots
under ``DIR/plots/``), ``DIR/results.json`` and ``DIR/results.csv``.

Solver variants (:data:`SOLVERS`)
---------------------------------
=================  ==============================================================
``reference``      Eq. 3.18 exactly (``Controller(solver="reference")``)
``reference-tp``   the classical task-priority form (``law="task_priority"``)
``qp-weighted``    QP, every level flattened into one with weights
                   ``w · priority_weight**k`` (k = rank of the level; what pink and
                   mink are given); obstacle avoidance as the Eq. 3.17 objective
``qp-strict``      QP with the file's strict priorities; avoidance as an objective
``qp-hard``        QP with strict priorities and the obstacle avoidance as hard
                   velocity-damper constraints (n/a without an avoidance task)
``pink``           :class:`taskqp.eval.peers.PinkController` (``pink:proxqp`` etc. pick
                   the QP back-end; default daqp)
``mink``           :class:`taskqp.eval.peers.MinkController` (``mink:proxqp`` ...)
=================  ==============================================================

A variant that cannot pose a file's tasks is reported "n/a" with the reason;
a peer that is not installed is reported "unavailable".

Randomised variants (:func:`randomise`)
---------------------------------------
From ``numpy.random.default_rng([seed, run, crc32(file name)])``, so every
solver sees the same variant: obstacles (except planes) shifted by a vector
uniform in a ball of radius ``obstacle_shift`` (m) — also when a callback
moves them later: the offset is applied to every ``set_pose``; goals
(waypoints, path offsets, fixed pose targets) shifted by up to
``goal_shift`` (m) within the directions the frame can move at the start
(a planar arm's goals stay in its plane) and rotated by up to
``goal_rotation`` (rad); the start configuration moved by up to
``q0_spread`` of each joint's half range, inside the limits and resampled
until it is collision-free.

Metrics (:func:`trajectory_metrics`, on the simulation log)
------------------------------------------------------------
``reached``, ``time_to_reach``, ``final_position_error``,
``final_orientation_error`` (from :func:`taskqp.sim.simulate`), and from the
log: ``tracking_error_rms`` (m, RMS position error after the path
follower's settle time; None when the file has no path), ``min_clearance``
(m), ``collisions`` (cycles with clearance < 0), ``joint_limit_violations``
(cycles beyond a position limit by > 1e-9), ``max_limit_overshoot``,
``velocity_limit_violations`` (cycles with |q̇| above its limit by > 1e-6
relative), ``qdot_peak`` (max |q̇ᵢ|), ``qdot_peak_ratio`` (max |q̇ᵢ|/limit),
``jerk_rms`` and ``jerk_peak`` (‖Δ²q̇‖/dt², the third derivative of the
trajectory, per cycle), ``cycle_us_median`` and ``cycle_us_p99``.

Cycle times are measured inside each run; sweeps run in ``--workers``
processes, each pinned to its own core when there are enough cores. The
machine is noisy: compare cycle times within one report, and use
``taskqp bench`` for timing.

Where it lives
--------------
This module is the command line and gathers the harness's names. The solver
variants are in :mod:`taskqp.eval.variants`, the randomisation in
:mod:`taskqp.eval.randomisation`, the metrics in :mod:`taskqp.eval.metrics`,
the jobs and sweeps in :mod:`taskqp.eval.runs`, the report in
:mod:`taskqp.eval.report` (plots: :mod:`taskqp.eval.plots`; the machine:
:mod:`taskqp.eval.machine`).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from taskqp.errors import InputError, NotApplicableError, TaskqpError
from taskqp.eval.machine import machine_description
from taskqp.eval.metrics import summarise, trajectory_metrics
from taskqp.eval.randomisation import randomise, start_clearance
from taskqp.eval.report import write_report
from taskqp.eval.runs import Job, default_task_files, run_one, sweep
from taskqp.eval.variants import (
    DEFAULT_SOLVERS,
    PRIORITY_WEIGHT,
    SOLVERS,
    SolverSpec,
    make_controller,
    solver_spec,
)

__all__ = [
    "DEFAULT_SOLVERS",
    "PRIORITY_WEIGHT",
    "SOLVERS",
    "Job",
    "NotApplicableError",
    "SolverSpec",
    "build_parser",
    "compare_main",
    "default_task_files",
    "machine_description",
    "make_controller",
    "randomise",
    "run_one",
    "solver_spec",
    "start_clearance",
    "summarise",
    "sweep",
    "trajectory_metrics",
    "write_report",
]


# --------------------------------------------------------------------- CLI
def _split(values: Sequence[str] | None) -> list[str]:
    out: list[str] = []
    for v in values or []:
        out.extend(x for x in v.split(",") if x)
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="taskqp compare",
        description="run every solver on task files (nominal and randomised) and write a "
                    "markdown report with plots and the raw results")
    p.add_argument("files", nargs="*", help="task definition files (default: every tasks/*.py)")
    p.add_argument("--solvers", nargs="+", default=None,
                   help=f"solver variants, comma or space separated (default: all: "
                        f"{','.join(DEFAULT_SOLVERS)}; also pink:<qp>, mink:<qp>)")
    p.add_argument("--runs", type=int, default=1,
                   help="runs per file and solver: run 0 nominal, the rest randomised")
    p.add_argument("--workers", type=int, default=1, help="parallel processes (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of the randomised variants")
    p.add_argument("--out", required=True, help="output folder (report.md, plots/, results.*)")
    p.add_argument("--duration", type=float, default=None, help="override each file's duration")
    p.add_argument("--dt", type=float, default=None, help="override each file's period (s)")
    p.add_argument("--q0-spread", type=float, default=0.1,
                   help="start perturbation, fraction of each joint's half range")
    p.add_argument("--goal-shift", type=float, default=0.05, help="goal perturbation (m)")
    p.add_argument("--goal-rotation", type=float, default=0.05, help="goal rotation (rad)")
    p.add_argument("--obstacle-shift", type=float, default=0.05,
                   help="obstacle perturbation (m)")
    p.add_argument("--priority-weight", type=float, default=PRIORITY_WEIGHT,
                   help="weight factor per priority level for qp-weighted, pink and mink")
    p.add_argument("--no-plots", action="store_true", help="tables and raw results only")
    p.add_argument("--dpi", type=int, default=80, help="PNG resolution (default 80)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def compare_main(argv: Sequence[str] | None = None) -> int:
    """``taskqp compare``; returns the exit code (2 on a taskqp error)."""
    args = build_parser().parse_args(None if argv is None else list(argv))
    try:
        files = [Path(f) for f in args.files] or default_task_files()
        if not files:
            raise InputError("no task files given and none found in tasks/")
        for f in files:
            if not f.is_file():
                raise InputError(f"task file {str(f)!r} does not exist")
        solvers = _split(args.solvers) or list(DEFAULT_SOLVERS)
        rand = {"q0_spread": args.q0_spread, "goal_shift": args.goal_shift,
                "goal_rotation": args.goal_rotation, "obstacle_shift": args.obstacle_shift}
        t0 = time.perf_counter()
        results = sweep(files, solvers, runs=args.runs, seed=args.seed, workers=args.workers,
                        duration=args.duration, dt=args.dt, randomise_options=rand,
                        priority_weight=args.priority_weight, progress=not args.quiet)
        meta = {
            "command": "taskqp compare " + " ".join(sys.argv[1:] if argv is None else argv),
            "files": [f.name for f in files], "solvers": solvers, "runs": args.runs,
            "seed": args.seed, "workers": args.workers, "randomise": rand,
            "priority_weight": args.priority_weight, "wall_s": time.perf_counter() - t0,
        }
        report = write_report(results, args.out, meta=meta, plots=not args.no_plots,
                              dpi=args.dpi)
    except TaskqpError as exc:
        print(f"taskqp: error: {exc}", file=sys.stderr)
        return 2
    counts: dict[str, int] = {}
    for r in results:
        counts[r["status"]] = counts.get(r["status"], 0) + 1
    print(f"{len(results)} runs ({', '.join(f'{v} {k}' for k, v in counts.items())}); "
          f"report: {report}")
    return 0


if __name__ == "__main__":
    raise SystemExit(compare_main())
