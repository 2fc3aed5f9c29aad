"""Soak benchmark: a long closed-loop run in both modes, memory and cycle-time drift.

Runs ``--cycles`` control cycles (default 10⁶) of the Panda following a
moving target (pose task + posture + joint limits, plus a sphere obstacle
with the hard damper) with ``Controller.step`` and ``robot.integrate`` only
— no per-cycle logging — once with ``solver="reference"`` and once with
``solver="qp"``. Reports, per mode, the resident memory growth (MiB) and the
growth in allocated Python heap blocks between the first and the last tenth of the
run, and the cycle-time median and p99 (µs) of each tenth, so a growth of
either shows. Pinned to one core.

    python comparisons/soak.py [--cycles 1000000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np

import taskqp


def _rss_mib() -> float:
    with open("/proc/self/statm") as fh:
        pages = int(fh.read().split()[1])
    return pages * resource.getpagesize() / 2**20


def soak(solver: str, cycles: int, dt: float = 0.01) -> dict[str, object]:
    robot = taskqp.load_robot("panda")
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = taskqp.PoseTask("panda_hand", p0, quat0, kv=5.0, kw=5.0)
    ball = taskqp.Sphere(p0 + np.array([0.0, 0.3, -0.1]), 0.06)
    tasks = [pose, taskqp.PostureTask(q.copy(), gain=1.0, priority=1), taskqp.JointLimits(),
             taskqp.ObstacleAvoidance([ball], rho0=0.15, mu=1e-4, hard=True, rho_s=0.02)]
    ctrl = taskqp.Controller(robot, tasks, solver=solver, dt=dt)
    chunk = max(1, cycles // 10)
    times = np.empty(chunk)
    report: dict[str, object] = {"solver": solver, "cycles": cycles, "tenths": []}
    rss0 = heap0 = None
    perf = time.perf_counter
    w = 2 * np.pi * 0.2
    statuses: dict[str, int] = {}
    nonfinite = 0
    for k in range(cycles):
        t = k * dt
        pose.set_target(p0 + 0.1 * np.array([0.0, np.sin(w * t), np.cos(w * t) - 1.0]))
        t0 = perf()
        qdot = ctrl.step(q, t)
        times[k % chunk] = perf() - t0
        status = ctrl.last_status
        if status != "ok":
            statuses[status] = statuses.get(status, 0) + 1
        if not np.isfinite(qdot).all():
            nonfinite += 1
        q = robot.integrate(q, qdot, dt)
        if (k + 1) % chunk == 0:
            # statistics first: their temporaries (copies of the 10^5 times) raise the
            # heap once; read after them, every tenth's RSS includes that alike
            median, p99 = np.median(times) * 1e6, np.percentile(times, 99) * 1e6
            rss, heap = _rss_mib(), float(sys.getallocatedblocks())
            if rss0 is None:
                rss0, heap0 = rss, heap
            report["tenths"].append({  # type: ignore[union-attr]
                "median_us": float(median), "p99_us": float(p99),
                "rss_mib": rss, "heap_blocks": heap,
            })
    tenths = report["tenths"]
    report["rss_growth_mib"] = tenths[-1]["rss_mib"] - rss0  # type: ignore[index]
    report["heap_block_growth"] = tenths[-1]["heap_blocks"] - heap0  # type: ignore[index]
    report["p99_first_us"] = tenths[0]["p99_us"]  # type: ignore[index]
    report["p99_last_us"] = tenths[-1]["p99_us"]  # type: ignore[index]
    report["fallback_status"] = ctrl.last_status
    report["non_ok_cycles"] = statuses  # status -> cycles (every cycle not "ok")
    report["nonfinite_commands"] = nonfinite
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=1_000_000)
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--core", type=int, default=None,
                        help="CPU to pin to (default: the last one available)")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        core = sorted(os.sched_getaffinity(0))[-1] if args.core is None else args.core
        os.sched_setaffinity(0, {core})
    results = [soak(s, args.cycles) for s in ("reference", "qp")]
    if args.json:
        print(json.dumps(results))
        return 0
    for r in results:
        print(f"{r['solver']:>9}: {r['cycles']} cycles; RSS growth {r['rss_growth_mib']:.3f} MiB, "
              f"Python heap blocks {r['heap_block_growth']:+.0f}; p99 first tenth "
              f"{r['p99_first_us']:.1f} us, last tenth {r['p99_last_us']:.1f} us; "
              f"non-ok cycles {r['non_ok_cycles'] or 0}, non-finite commands "
              f"{r['nonfinite_commands']}")
        print("           medians per tenth (us): "
              + " ".join(f"{x['median_us']:.0f}" for x in r["tenths"]))  # type: ignore[union-attr]
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
