"""How close taskqp's obstacle avoidance is to the least Python the same rows can be (issue 15).

The avoidance part of the bench's real-avoidance cycle (``python -m taskqp.eval.bench_qp
--real-avoidance``: the Panda against one sphere, ρ₀ = 0.6 m, ρ_s = 0.05 m, ξ = 0.5 m/s,
a hard damper served by the QP alone) written out by hand, as
``comparisons/python_floor.py`` does for the plain QP cycle: from the cycle's
kinematics (``robot.update(q)`` done) to the damper rows handed to the QP —

* the distance query: one ``pin.updateGeometryPlacements`` + ``pin.computeDistances``
  over the 12 capsule–sphere pairs of one kept GeometryModel, the results read through
  one numpy view of coal's result vector (:class:`taskqp.geometry.result_table.ResultTable`),
  normals ``(p_r − p_o)/ρ``;
* the rows nᵢᵀ J_Oi = [nᵢᵀ, (pᵢ × nᵢ)ᵀ] J over the columns that move the body
  (one (k, 3) @ (3, 18) product for the blocks [I | −S(pᵢ)], one batched product with
  the normals, one with pinocchio's ``data.J``, one mask);
* the bounds of the discrete-time damper, Eq. (3) of :mod:`taskqp.tasks.avoidance_points`,
  ``−(γ/dt)(ρᵢ − ρ_s) + mᵢ/dt``, with the measured margin of its Eq. (4),
  ``mᵢ = min(¼(ρ₀ − ρ_s), max(0, ρᵢ(k−1) + nᵢᵀJ_i Δq − ρᵢ(k)))``, on plain floats.

It covers the steady state only — every pair within ρ₀ and the horizon, no touching
contact, the obstacle at rest, margins every cycle (some pair in the inner half of the
band) — and raises when a cycle leaves it. No task object, no terms, no caches keyed
by the pairs' order, no checks.

It first checks, at every configuration of a taskqp run (QP mode), that the hand rows
and bounds equal taskqp's damper (rows sorted by pair key, as taskqp emits them), then
times both parts — taskqp's ``ObstacleAvoidance.terms`` and the hand rows, at the same
configurations after the same ``robot.update`` — in turns, min over repeats of the
per-cycle mean, garbage collector off.

Usage: ``python comparisons/python_floor_avoid.py [--cycles 200] [--repeats 10]``.

Instruction counts (callgrind; load-independent): ``--icount PART N`` runs N cycles of
one part (``none``: the kinematics alone, ``taskqp``, ``hand``) after 50 warm-up cycles;
the part's count per cycle is (count at N = 400 − count at N = 100) / 300, less ``none``'s.
Measured so (``PYTHONHASHSEED=0``, BLAS on one thread): the hand rows ~142k instructions a
cycle, taskqp's ``terms`` ~230k (281k before its floor-only cycle in pair order); of the
hand rows, pinocchio and coal ~11k, the rows nᵢᵀJ (the seven numpy calls of taskqp's
``line_rows``) ~60k: at ~5–9k instructions per numpy call on these (12, ·) arrays the
number of calls sets the floor (per-row float arithmetic in Python was slower still).
That floor is above what the goal of issue 15 leaves for this part, so taskqp builds the
rows and bounds with two numba kernels (:mod:`taskqp.geometry.damper_kernels`, the numpy
path their twin): ``terms`` then costs ~119k instructions a cycle (~237k with
``TASKQP_NUMBA=0``; ``none`` ~6k subtracted), of which the call of the damper kernel
alone ~18k (the dispatch: typing and unboxing its 18 arguments); the rest is the cycle's
Python around them (the query's checks and selection, the margin's bookkeeping, the
terms). The check above then holds to rounding (the kernels' sums run in another order).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import math
import time
from collections.abc import Callable

import numpy as np
import pinocchio as pin

import taskqp
from taskqp.eval import bench_qp
from taskqp.geometry.obstacles import Sphere
from taskqp.geometry.result_table import ResultTable
from taskqp.geometry.robot_geometry import RobotGeometry
from taskqp.tasks.avoidance import ObstacleAvoidance
from taskqp.terms import Constraint, Use

DT = 0.01
RHO0, RHO_S, XI, MU = 0.6, 0.05, 0.5, 1e-4


def scene(robot: taskqp.Robot) -> tuple[taskqp.Controller, ObstacleAvoidance, Callable[[float],
                                                                                      None]]:
    """taskqp's real-avoidance bench stack (QP mode) and its target setter."""
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = taskqp.PoseTask("panda_hand", p0, quat0, kv=bench_qp.KV, kw=bench_qp.KV)
    center = p0 + np.array([0.0, 0.15, -0.1])
    avoid = ObstacleAvoidance([Sphere(center + np.array([0.0, 0.10, 0.0]), 0.08)], RHO0, MU,
                              hard=True, rho_s=RHO_S, xi=XI, capacity=10)
    ctrl = taskqp.Controller(robot, [pose, taskqp.PostureTask(q.copy(), gain=1.0,
                                                              weight=bench_qp.POSTURE_WEIGHT),
                                     taskqp.JointLimits(), avoid],
                             solver="qp", damping=0.01, dt=DT)
    return ctrl, avoid, lambda t: pose.set_target(bench_qp.target(p0, t))


def trajectory(robot: taskqp.Robot, cycles: int) -> tuple[list[np.ndarray], list[Constraint]]:
    """The configurations of a taskqp run (after 50 warm-up cycles) and its damper terms."""
    ctrl, avoid, aim = scene(robot)
    q = robot.neutral()
    qs: list[np.ndarray] = []
    dampers: list[Constraint] = []
    for k in range(50 + cycles):
        t = k * DT
        aim(t)
        qdot = ctrl.step(q, t)
        if k >= 50:
            qs.append(q.copy())
            got = next(x for x in ctrl.last_terms if isinstance(x, Constraint)
                       and x.name == f"{avoid.name}.damper")
            # copies: a term's arrays may be views of the QP plan's rows (Feed), valid until
            # the task's next cycle
            assert got.C is not None
            dampers.append(dataclasses.replace(got, C=got.C.copy(), lower=got.lower.copy(),
                                               upper=got.upper.copy()))
        q = robot.integrate(q, qdot, DT)
    return qs, dampers


class HandAvoid:
    """The damper rows of the module docstring by hand."""

    def __init__(self, robot: taskqp.Robot, center: np.ndarray, radius: float) -> None:
        model = robot.model
        self.model, self.data = model, robot.data  # the cycle's kinematics
        geom = RobotGeometry(robot)  # the shapes taskqp uses (capsules on their joints)
        gm = pin.GeometryModel()
        shapes = [s for s in geom.shapes_view if s.enabled]
        for s in shapes:
            gm.addGeometryObject(pin.GeometryObject(s.name, s.joint_id, pin.SE3(s.placement),
                                                    s.geometry))
        sphere = Sphere(center, radius)
        gm.addGeometryObject(pin.GeometryObject("sphere", 0, pin.SE3(sphere.rotation,
                                                                     sphere.position),
                                                sphere.geometry))
        n_s = len(shapes)
        for i in range(n_s):  # robot first: witness points come back as (robot, sphere)
            gm.addCollisionPair(pin.CollisionPair(i, n_s))
        gd = gm.createData()
        for req in gd.distanceRequests:
            req.enable_signed_distance = True
        self.gm, self.gd = gm, gd
        self.table = ResultTable(gd)
        jid = [s.joint_id for s in shapes]
        mask = np.zeros((model.njoints, model.nv))  # 1.0 where velocity k moves joint j
        for j in range(1, model.njoints):
            for anc in model.supports[j]:
                if anc > 0:
                    joint = model.joints[anc]
                    mask[j, joint.idx_v:joint.idx_v + joint.nv] = 1.0
        self.mask = mask[jid]  # (k, nv), rows in pair order (= key order: one obstacle)
        # p @ A + b: the block [I | −S(p)] (3, 6) flattened row-major, S(p) w = p × w
        A = np.zeros((3, 18))
        for r, c, j in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):  # −S(p)[r, c] = p_j, [c, r] = −p_j
            A[j, 6 * r + 3 + c] = 1.0
            A[j, 6 * c + 3 + r] = -1.0
        self.A = A
        self.b = np.zeros(18)
        self.b[[0, 7, 14]] = 1.0
        self.k = n_s
        self.rate = -min(XI / (RHO0 - RHO_S), 1.0 / DT)  # −γ/dt, 1/s
        self.cap = 0.25 * (RHO0 - RHO_S)
        self.inv_dt = 1.0 / DT
        self.prev: tuple[np.ndarray, list[float], np.ndarray] | None = None  # q, ρ, C

    def rows(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(C (k, nv), lower (k,) m/s) of the damper at ``q`` (``robot.update(q)`` done)."""
        pin.updateGeometryPlacements(self.model, self.data, self.gm, self.gd)
        pin.computeDistances(self.gm, self.gd)
        W = self.table.view  # (k, 10): ρ, coal's normal, p_robot, p_sphere (read in place)
        d = W[:, 0].tolist()
        if max(d) > RHO0 or min(d) < 1e-6:
            raise RuntimeError("the hand rows cover every pair within rho0, none touching")
        pr = W[:, 4:7]
        n = pr - W[:, 7:10]
        n /= W[:, :1]
        k = self.k
        blocks = np.matmul(pr, self.A)
        blocks += self.b
        C = np.matmul(n[:, None, :], blocks.reshape(k, 3, 6)).reshape(k, 6) @ self.data.J
        C *= self.mask
        prev, rate, rho_s = self.prev, self.rate, RHO_S
        if prev is None:
            lower = [(x - rho_s) * rate for x in d]
        else:  # Eq. (4): the remainder the pair showed over the last step, then Eq. (3)
            q0, d0, C0 = prev
            cap, inv = self.cap, self.inv_dt
            lower = []
            for x, p, s in zip(d, d0, C0.dot(q - q0).tolist(), strict=True):
                m = s + p - x
                m = 0.0 if m <= 0.0 else (cap if m > cap else m)
                lower.append((x - rho_s) * rate + m * inv)
        if min(d) >= RHO_S + 0.5 * (RHO0 - RHO_S):
            raise RuntimeError("the hand rows cover the inner half of the band (margins on)")
        self.prev = (q.copy(), d, C)
        return C, np.array(lower)


def check_same_rows(robot: taskqp.Robot, cycles: int) -> tuple[float, float]:
    """Largest |ΔC| and |Δlower| between the hand rows and taskqp's damper over a run."""
    qs, dampers = trajectory(robot, cycles)
    hand = _hand(robot)
    worst_C = worst_l = 0.0
    robot.update(qs[0])
    hand.rows(qs[0])  # the margins' previous cycle
    for q, want in zip(qs[1:], dampers[1:], strict=True):
        robot.update(q)
        C, lower = hand.rows(q)
        if C.shape != want.C.shape:
            raise SystemExit(f"hand rows {C.shape}, taskqp's {want.C.shape}: not comparable")
        worst_C = max(worst_C, float(np.abs(C - want.C).max()))
        worst_l = max(worst_l, float(np.abs(lower - want.lower).max()))
    return worst_C, worst_l


def _hand(robot: taskqp.Robot) -> HandAvoid:
    p0, _ = robot.frame_pose(robot.neutral(), "panda_hand")
    return HandAvoid(robot, p0 + np.array([0.0, 0.25, -0.1]), 0.08)


def parts(robot: taskqp.Robot, qs: list[np.ndarray]) -> dict[str, Callable[[], None]]:
    """One cycle of each part at the run's configurations in turn (kinematics included)."""
    _, avoid, _ = scene(robot)
    avoid.serve(Use.QP)  # as the QP controller tells it
    avoid.bind(robot)
    hand = _hand(robot)
    update, terms = robot.update, avoid.terms
    state = {"k": 0}
    n = len(qs)

    def none() -> None:
        k = state["k"]
        update(qs[k])
        state["k"] = (k + 1) % n

    def task() -> None:
        k = state["k"]
        q = qs[k]
        update(q)
        terms(robot, q, k * DT, DT)
        state["k"] = (k + 1) % n

    def by_hand() -> None:
        k = state["k"]
        q = qs[k]
        update(q)
        hand.rows(q)
        state["k"] = (k + 1) % n

    return {"none": none, "taskqp": task, "hand": by_hand}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", type=int, default=200, help="cycles per timed batch")
    ap.add_argument("--repeats", type=int, default=10, help="rounds (the best kept)")
    ap.add_argument("--icount", nargs=2, metavar=("PART", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    robot = taskqp.load_robot("panda")
    if args.icount:  # callgrind: N cycles of one part after 50 warm-up cycles
        qs, _ = trajectory(robot, 1000)
        f = parts(robot, qs)[args.icount[0]]
        for _ in range(50 + int(args.icount[1])):
            f()
        return
    worst_C, worst_l = check_same_rows(robot, 1000)
    print(f"hand rows vs taskqp's damper over 1000 cycles: max |ΔC| = {worst_C:.2e}, "
          f"max |Δlower| = {worst_l:.2e} m/s")
    if worst_C > 1e-12 or worst_l > 1e-12:
        raise SystemExit("the hand rows are not taskqp's: no comparison")
    qs, _ = trajectory(robot, 1000)
    loops = parts(robot, qs)
    for f in loops.values():  # warm up
        for _ in range(300):
            f()
    best = dict.fromkeys(loops, math.inf)
    gc.disable()
    try:
        for _ in range(args.repeats):
            for name, f in loops.items():
                t0 = time.perf_counter()
                for _ in range(args.cycles):
                    f()
                best[name] = min(best[name], (time.perf_counter() - t0) / args.cycles * 1e6)
    finally:
        gc.enable()
    base = best.pop("none")
    print(f"kinematics alone (robot.update)      {base:7.1f} µs")
    for name, label in (("taskqp", "taskqp ObstacleAvoidance.terms"),
                        ("hand", "hand-written rows")):
        print(f"{label:<36} {best[name] - base:7.1f} µs (+ kinematics)")
    print(f"taskqp / hand: {(best['taskqp'] - base) / (best['hand'] - base):.2f}")


if __name__ == "__main__":
    main()
