"""Benchmark: the per-cycle cost of self-collision avoidance on the Panda, taskqp against pink.

Same robot, same run, same configurations: the joint trajectory of
``tasks/panda_self_collision.py`` (the hand folded back past the shoulder, QP
solver), replayed cycle by cycle. In each cycle every variant is timed once,
in turn, so they share the machine's state:

* **taskqp** — :class:`taskqp.SelfCollisionAvoidance` (``hard=True``) over
  all non-adjacent link pairs of the Panda's capsules (30 link pairs, 43 shape
  pairs, nothing excluded): the task's ``terms`` (distance query, relative
  Jacobians, Eq. 3.17 rows and the damper) after ``robot.update(q)``, and a
  whole QP cycle ``Controller.step`` of [hand position task, self-collision,
  JointLimits] (strict-priority QP, proxsuite), against the same cycle
  without the self-collision task (the difference is the task's marginal
  cost in a QP cycle). ``per="link"`` (one row per link pair) and
  ``per="shape"`` (one per shape pair, as pink's rows);
* **pink** — ``pink.barriers.SelfCollisionBarrier`` (pink 4.x) over the same
  43 shape pairs of the same capsules (a pinocchio GeometryModel built from
  taskqp's RobotGeometry, the pairs of its SelfPairSet), one barrier row per
  pair: the barrier's own cost (``pin.computeCollisions`` +
  ``pin.computeDistances`` as ``Configuration.update`` runs them, then the
  barrier's objective and inequalities), and a whole ``solve_ik`` cycle
  (``Configuration.update`` + ``solve_ik`` with a position-only FrameTask)
  against the same cycle without a collision model. Also pink's own way of
  building the pairs: the URDF's collision model with
  ``addAllCollisionPairs`` and the SRDF's ``disable_collisions`` removed
  (``pink.utils.process_collision_pairs``).

``rho0`` (default 1 m) is taskqp's influence distance: at 1 m every pair of
the Panda is active every cycle, so taskqp and pink emit a row per pair (the
fair like-for-like); ``--rho0 0.1`` is the task file's setting (a few active
pairs). Timings are wall-clock medians and 90th percentiles (µs) over
``--cycles`` cycles, on one core (``--cpu``).

Usage::

    python comparisons/bench_self_collision.py [--cycles 800] [--rho0 1.0]
        [--solver daqp] [--cpu 0] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import logging  # noqa: E402

import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402
from bench_distance import pin_core  # noqa: E402  (this folder: run as a script)

import taskqp  # noqa: E402
from taskqp.geometry import SelfDistanceQuery  # noqa: E402
from taskqp.geometry.obstacle_pairs import add_shapes  # noqa: E402

HERE = Path(__file__).resolve().parent
TASK_FILE = HERE.parent / "tasks" / "panda_self_collision.py"
DT = 0.01
RHO_S, XI, MU = 0.02, 0.3, 2e-5
#: Franka's link1/link3 capsules overlap in every posture: no solver can separate them
#: (pink's barrier makes the QP infeasible), so every variant leaves that pair out
EXCLUDE = [("panda_link1", "panda_link3")]
#: pink's d_min (m): below the replayed run's smallest distance (taskqp's damper holds
#: ρ_s = 2 cm), so the barrier starts every cycle feasible
PINK_D_MIN = 0.01
Per = Literal["link", "shape"]
PERS: tuple[Per, ...] = ("link", "shape")


def trajectory(cycles: int) -> tuple[taskqp.Robot, np.ndarray, np.ndarray]:
    """The task file's QP run: its robot, ``cycles`` configurations (replayed back and
    forth when the run is shorter) and the hand's goal."""
    scen = taskqp.load_scenario(TASK_FILE)()
    res = scen.run("qp")
    Q = np.asarray(res.log["q"])
    order = np.concatenate([np.arange(len(Q)), np.arange(len(Q) - 1, -1, -1)])
    hand = next(t for t in scen.tasks if isinstance(t, taskqp.PoseTask))
    return scen.robot, Q[np.resize(order, cycles)], np.asarray(hand.position)


class Stat:
    """Per-cycle timings of one variant (µs)."""

    def __init__(self) -> None:
        self.us: list[float] = []

    def time(self, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = time.perf_counter()
        out = fn(*args)
        self.us.append((time.perf_counter() - t0) * 1e6)
        return out

    def median(self) -> float:
        return float(np.median(self.us))

    def p90(self) -> float:
        return float(np.percentile(self.us, 90))


def taskqp_variants(robot: taskqp.Robot, goal: np.ndarray, rho0: float, per: Per
                    ) -> tuple[taskqp.SelfCollisionAvoidance, taskqp.Controller,
                               taskqp.Controller]:
    task = taskqp.SelfCollisionAvoidance(rho0, MU, hard=True, rho_s=RHO_S, xi=XI, per=per,
                                         capacity=64, exclude=EXCLUDE)
    task.bind(robot)

    def stack(with_self: bool) -> taskqp.Controller:
        hand = taskqp.PoseTask("panda_hand", goal, None, kv=1.5, v_max=0.3)
        items: list[taskqp.StackItem] = [hand, taskqp.JointLimits()]
        if with_self:
            items.insert(1, taskqp.SelfCollisionAvoidance(
                rho0, MU, hard=True, rho_s=RHO_S, xi=XI, per=per, capacity=64, exclude=EXCLUDE))
        return taskqp.Controller(robot, items, solver="qp", dt=DT)

    return task, stack(True), stack(False)


def same_pairs_model(robot: taskqp.Robot) -> tuple[pin.GeometryModel, int]:
    """A pinocchio GeometryModel of taskqp's capsules with taskqp's shape pairs."""
    geometry = taskqp.RobotGeometry(robot)
    pairs = SelfDistanceQuery(geometry, 1.0, exclude=EXCLUDE).pairs
    gm = pin.GeometryModel()
    add_shapes(gm, list(geometry.shapes_view))
    for a, b in zip(pairs.a.tolist(), pairs.b.tolist(), strict=True):
        gm.addCollisionPair(pin.CollisionPair(a, b))
    return gm, len(pairs)


def srdf_model(robot: taskqp.Robot) -> tuple[pin.GeometryModel, int]:
    """pink's own recipe: the URDF collision model, all pairs, the SRDF's removed."""
    import pink.utils

    srdf = Path(robot.source).parents[1] / "srdf" / "panda.srdf"  # next to the URDF
    assert robot.collision_model is not None, "the Panda URDF has collision elements"
    gm = robot.collision_model.copy()
    pink.utils.process_collision_pairs(robot.model, gm, str(srdf))
    return gm, len(gm.collisionPairs)


class PinkVariant:
    """pink's SelfCollisionBarrier on a given GeometryModel."""

    def __init__(self, robot: taskqp.Robot, gm: pin.GeometryModel, goal: np.ndarray,
                 solver: str) -> None:
        import pink
        from pink.barriers import SelfCollisionBarrier

        self.pink, self.model, self.solver = pink, robot.model, solver
        self.data = robot.model.createData()
        self.gm, self.gd = gm, pin.GeometryData(gm)
        self.gd.enable_contact = True  # as pink.utils.process_collision_pairs
        def barrier() -> Any:
            return SelfCollisionBarrier(len(gm.collisionPairs), gain=1.0,
                                        safe_displacement_gain=1.0, d_min=PINK_D_MIN)

        # two barriers: each caches its rows per configuration, and the cycle's must
        # not find the ones barrier_only computed for the same q
        self.barrier, self.alone = barrier(), barrier()
        q0 = robot.neutral()
        self.conf = pink.Configuration(robot.model, self.data, q0, collision_model=gm,
                                       collision_data=self.gd)
        self.plain = pink.Configuration(robot.model, robot.model.createData(), q0)
        task = pink.tasks.FrameTask("panda_hand", position_cost=1.0, orientation_cost=0.0)
        task.set_target(pin.SE3(np.eye(3), goal))
        self.tasks = [task]
        self.failures = 0

    def kinematics(self, q: np.ndarray) -> None:
        """Joint Jacobians and frames at ``q`` and ``conf.q = q`` (not timed)."""
        q_ro = q.copy()
        q_ro.setflags(write=False)
        self.conf.q = q_ro
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)

    def barrier_only(self, q: np.ndarray) -> None:
        """What the barrier adds to a pink cycle: the pair distances (as
        Configuration.update computes them) and the barrier's rows (the kinematics
        they read were updated beforehand, untimed, as taskqp's robot.update)."""
        pin.computeCollisions(self.model, self.data, self.gm, self.gd, q, False)
        pin.computeDistances(self.model, self.data, self.gm, self.gd, q)
        self.alone.compute_qp_objective(self.conf)
        self.alone.compute_qp_inequalities(self.conf, DT)

    def cycle(self, q: np.ndarray, with_barrier: bool) -> np.ndarray | None:
        """One pink cycle; None (counted in ``failures``) when its QP has no solution."""
        conf = self.conf if with_barrier else self.plain
        conf.update(q)
        try:
            v: np.ndarray = self.pink.solve_ik(
                conf, self.tasks, DT, solver=self.solver, damping=1e-4,
                barriers=[self.barrier] if with_barrier else None, safety_break=False)
        except self.pink.exceptions.NoSolutionFound:
            self.failures += 1
            return None
        return v


def run(cycles: int, rho0: float, solver: str) -> dict[str, Any]:
    logging.disable(logging.WARNING)  # the trajectory's overlap messages
    robot, Q, goal = trajectory(cycles)
    variants: dict[str, dict[str, Any]] = {}
    tq = {per: taskqp_variants(robot, goal, rho0, per) for per in PERS}
    same_gm, n_same = same_pairs_model(robot)
    srdf_gm, n_srdf = srdf_model(robot)
    pinks = {"same pairs": PinkVariant(robot, same_gm, goal, solver),
             "URDF + SRDF pairs": PinkVariant(robot, srdf_gm, goal, solver)}
    stats = {name: (Stat(), Stat(), Stat()) for name in
             [f"taskqp per={p}" for p in tq] + [f"pink {k}" for k in pinks]}
    rows: dict[str, list[int]] = {name: [] for name in stats}
    failed = dict.fromkeys(stats, 0)  # cycles whose QP fell back / found no solution
    t = 0.0
    for q in Q:
        for per, (task, full, bare) in tq.items():
            name = f"taskqp per={per}"
            own, whole, without = stats[name]
            robot.update(q)
            terms = own.time(task.terms, robot, q, t, DT)
            rows[name].append(int(terms[-1].rows))
            whole.time(full.step, q, t)
            failed[name] += full.last_status != "ok"
            without.time(bare.step, q, t)
        for key, pv in pinks.items():
            name = f"pink {key}"
            own, whole, without = stats[name]
            pv.kinematics(q)
            own.time(pv.barrier_only, q)
            rows[name].append(pv.barrier.dim)
            failed[name] += whole.time(pv.cycle, q, True) is None
            without.time(pv.cycle, q, False)
        t += DT
    pairs = {f"taskqp per={per}": len(task.query.pairs) for per, (task, _, _) in tq.items()
             if task.query is not None}
    pairs |= {"pink same pairs": n_same, "pink URDF + SRDF pairs": n_srdf}
    for name, (own, whole, without) in stats.items():
        variants[name] = {
            "shape_pairs": pairs[name],
            "rows_median": float(np.median(rows[name])),
            "own_us_median": own.median(), "own_us_p90": own.p90(),
            "cycle_us_median": whole.median(), "cycle_us_p90": whole.p90(),
            "cycle_without_us_median": without.median(),
            "marginal_us_median": whole.median() - without.median(),
            "failed_cycles": failed[name],
        }
    return {"cycles": len(Q), "rho0": rho0, "pink_solver": solver, "variants": variants}


def table(result: dict[str, Any], core: str) -> str:
    head = (f"Panda self-collision, {result['cycles']} cycles of tasks/panda_self_collision.py "
            f"(QP run), rho0 = {result['rho0']:g} m, pink solver {result['pink_solver']}, "
            f"{core}; µs, median (p90)")
    cols = ("variant", "shape pairs", "rows", "task/barrier", "whole cycle", "cycle without",
            "marginal", "failed")
    lines = [head, "", " | ".join(cols), " | ".join("---" for _ in cols)]
    for name, v in result["variants"].items():
        lines.append(" | ".join([
            name, str(v["shape_pairs"]), f"{v['rows_median']:g}",
            f"{v['own_us_median']:.0f} ({v['own_us_p90']:.0f})",
            f"{v['cycle_us_median']:.0f} ({v['cycle_us_p90']:.0f})",
            f"{v['cycle_without_us_median']:.0f}", f"{v['marginal_us_median']:.0f}",
            str(v["failed_cycles"])]))
    lines += ["", "task/barrier: taskqp's SelfCollisionAvoidance.terms after robot.update(q); "
              "pink's computeCollisions + computeDistances + the barrier's objective and "
              "inequalities. whole cycle: Controller.step / Configuration.update + solve_ik; "
              "marginal = whole cycle - the same cycle without self-collision. failed: cycles "
              "whose QP took a fallback (taskqp) or found no solution (pink)."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=800, help="control cycles to time")
    ap.add_argument("--rho0", type=float, default=1.0,
                    help="taskqp's influence distance, m (1.0: every pair active)")
    ap.add_argument("--solver", default="daqp",
                    help="pink's QP solver (a qpsolvers name; daqp as taskqp's pink adapter)")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    args = ap.parse_args(argv)
    if args.cycles < 1:
        ap.error("--cycles must be >= 1")
    core = pin_core(None if args.cpu < 0 else args.cpu)
    result = run(args.cycles, args.rho0, args.solver)
    print(json.dumps(result, indent=2) if args.json else table(result, core))
    return 0


if __name__ == "__main__":
    sys.exit(main())
