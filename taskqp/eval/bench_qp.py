"""Benchmark: one full control cycle of taskqp's QP mode vs pink and mink, same problem, same run.

The problem (Franka Panda, 7 DOF, fingers locked):

* a pose task on ``panda_hand`` following a moving target (a 10 cm circle in
  a vertical plane, 0.5 Hz, fixed orientation);
* posture regularisation towards the ready pose (low weight);
* joint position limits and joint velocity limits.

One cycle = set the target, kinematics (FK + Jacobians), assemble the QP,
solve, integrate ``q ← q ⊕ q̇ dt``. Measured for

* ``taskqp`` — ``Controller(robot, tasks, solver="qp")`` with the persistent,
  warm-started proxsuite cascade (one level here);
* ``taskqp/reference`` — the same tasks with ``solver="reference"``: Eq. 3.18
  (damped least squares, the posture in the null space), the limits by
  uniform scaling;
* ``taskqp+avoid`` (``--real-avoidance``) — the same with
  ``taskqp.ObstacleAvoidance(hard=True)``: coal distances between the links
  and the sphere, one point per link (10), the velocity damper as hard rows;
* ``taskqp+10obs`` — the same plus 10 obstacle avoidance points as hard
  inequality rows ``nᵢᵀ J_Oi q̇ ≥ −ξ (ρᵢ − ρ_s)/(ρ₀ − ρ_s)`` (points fixed on the
  links, a sphere obstacle near the path; Jacobians from ``robot.point_jacobians``);
* ``pink/daqp``, ``pink/proxqp`` — ``pink.solve_ik`` with FrameTask,
  PostureTask, ConfigurationLimit, VelocityLimit, on the same pinocchio model;
* ``mink/daqp``, ``mink/proxqp`` — ``mink.solve_ik``, the same URDF loaded into
  MuJoCo (meshes stripped, finger joints fixed, ``fusestatic="false"`` so the
  hand body stays), ConfigurationLimit, VelocityLimit;
* ``roboplan`` — roboplan 0.7's OInK (C++, ProxQP, warm start): FrameTask,
  ConfigurationTask, PositionLimit, VelocityLimit on the same URDF
  (:mod:`taskqp.eval.roboplan_adapter`; the ``roboplan`` extra; skipped with a
  note when it is missing).

``--repeats N`` runs the whole list N times in turn (interleaved: every variant
once per round, so slow phases of a loaded machine hit all of them) and keeps,
per variant, the round with the lowest median. Each row's ratio is given to
taskqp, to pink/daqp and to roboplan of the same run. ``min p99/med`` is the
p99 over median of the per-cycle minimum over the rounds
(:func:`minimum_over_rounds`: the code's own tail, the host's left out).

The process is pinned to one core. Times are wall-clock per cycle (µs):
median and 99th percentile after a warm-up; the ratio is peer / taskqp.

Usage::

    python -m taskqp.eval.bench_qp [--cycles 3000] [--dt 0.01] [--core N] [--json]
                                   [--only taskqp,pink,mink,roboplan] [--repeats 1]
                                   [--real-avoidance] [--profile]
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import re
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from taskqp.controller import Controller
from taskqp.eval.machine import quiet_runtime
from taskqp.limits import JointLimits
from taskqp.model.loading import load_robot
from taskqp.model.robot import Robot
from taskqp.solvers.qp import QPSolver
from taskqp.stack import StackItem
from taskqp.tasks import PoseTask, PostureTask, Task
from taskqp.terms import Constraint, Term

KV = 10.0  # 1/s, position and orientation gains of the pose task
POSTURE_WEIGHT = 1e-4  # taskqp weight; pink/mink cost = sqrt(weight) (their cost multiplies e)
RADIUS, FREQ = 0.10, 0.5  # target circle (m, Hz)
#: the thread's CPU time (ns), read around every timed cycle beside perf_counter_ns (outside
#: its window): a p99 the host's preemption of the process does not enter
_cpu_ns = time.thread_time_ns
_LEVI_CIVITA = np.zeros((3, 3, 3))
_LEVI_CIVITA[0, 1, 2] = _LEVI_CIVITA[1, 2, 0] = _LEVI_CIVITA[2, 0, 1] = 1.0
_LEVI_CIVITA[0, 2, 1] = _LEVI_CIVITA[2, 1, 0] = _LEVI_CIVITA[1, 0, 2] = -1.0


def target(p0: np.ndarray, t: float) -> np.ndarray:
    w = 2.0 * math.pi * FREQ
    return p0 + RADIUS * np.array([0.0, math.sin(w * t), math.cos(w * t) - 1.0])


# ------------------------------------------------------------------ taskqp
class PointObstacleRows(Task):
    """10 obstacle avoidance points as hard rows (synthetic stand-in for ObstacleAvoidance).

    Points are fixed on the bodies of joints 3..7 (two per body, offsets in
    the joint frame); the obstacle is a sphere. Row i: ``nᵢᵀ J_Oi q̇ ≥
    −ξ (ρᵢ − ρ_s)/(ρ₀ − ρ_s)`` with nᵢ the unit vector from the sphere to the
    point and ρᵢ its clearance, for the points with ρᵢ < ρ₀; the solver pads
    the rows left out to the 10 reserved. ``nᵢᵀ J_Oi`` is formed directly
    from the world-frame joint Jacobian ``robot.data.J`` (the formula of
    ``robot.point_jacobians``: ``J_p = J_v − S(p) J_ω`` on the columns that move
    the body, so ``nᵀJ_p = nᵀJ_v − (n × p)ᵀJ_ω``), vectorised over the points.
    What this measures is the QP side of obstacle avoidance plus a minimal
    row computation, not coal distance queries.
    """

    def __init__(
        self,
        center: np.ndarray,
        radius: float,
        *,
        rho0: float = 0.4,
        rho_s: float = 0.05,
        xi: float = 0.5,
    ) -> None:
        super().__init__(name="obstacle_rows")
        self.center = np.asarray(center, dtype=float)
        self.radius = radius
        self.rho0, self.rho_s, self.xi = rho0, rho_s, xi
        self.bodies = np.arange(3, 8)  # pinocchio joint ids
        self.offsets = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.08]])  # per body, joint frame
        self.min_clearance = np.inf
        self.mask = np.empty((0, 0))

    def bind(self, robot: Robot) -> None:
        sup = np.zeros((len(self.bodies), robot.nv))
        for r, jid in enumerate(self.bodies):
            for anc in robot.model.supports[int(jid)]:
                if anc > 0:
                    j0 = robot.model.joints[anc].idx_v
                    sup[r, j0 : j0 + robot.model.joints[anc].nv] = 1.0
        self.mask = np.repeat(sup, len(self.offsets), axis=0)  # (10, nv)

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        oMi = robot.data.oMi
        M = np.array([oMi[int(j)].homogeneous for j in self.bodies])  # (5, 4, 4)
        pts = M[:, None, :3, 3] + np.einsum("bij,oj->boi", M[:, :3, :3], self.offsets)
        pts = pts.reshape(-1, 3)
        d = pts - self.center
        dist = np.sqrt(np.einsum("ki,ki->k", d, d))
        n = d / dist[:, None]
        rho = dist - self.radius
        self.min_clearance = min(self.min_clearance, float(rho.min()))
        active = rho < self.rho0
        n, pts = n[active], pts[active]
        nxp = np.einsum("ijk,aj,ak->ai", _LEVI_CIVITA, n, pts)  # n × p
        J = robot.data.J  # (6, nv) world-frame spatial Jacobian columns
        C = (n @ J[:3] - nxp @ J[3:]) * self.mask[active]
        lower = -self.xi * (rho[active] - self.rho_s) / (self.rho0 - self.rho_s)
        return [
            Constraint(
                "obstacle_rows",
                C,
                lower,
                np.full(lower.shape, np.inf),
                capacity=10,
            )
        ]


def bench_taskqp(
    robot: Robot, cycles: int, dt: float, obstacles: bool, real: bool = False,
    solver: str = "qp",
) -> dict[str, Any]:
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=KV, kw=KV)
    tasks: list[StackItem] = [
        pose,
        PostureTask(q.copy(), gain=1.0, weight=POSTURE_WEIGHT),
        JointLimits(),
    ]
    obs: PointObstacleRows | None = None
    avoid = None
    center = p0 + np.array([0.0, 0.15, -0.1])
    if obstacles and not real:
        # a sphere in the way of the wrist: without the rows the arm goes through it
        # (clearance -23 mm); with them several rows are active along the circle
        obs = PointObstacleRows(center, 0.08)
        tasks.append(obs)
    elif obstacles:
        from taskqp.geometry.obstacles import Sphere
        from taskqp.tasks.avoidance import ObstacleAvoidance

        # the real task: coal distances link-sphere, one point per link within rho0
        # (10 here), the velocity damper as hard rows (capacity 10). With the real
        # link geometry the synthetic sphere's place overlaps the arm at q0
        # (clearance -27 mm), so it sits 10 cm further out: 58 mm clear at q0,
        # and the target circle brings the hand towards it.
        avoid = ObstacleAvoidance(
            [Sphere(center + np.array([0.0, 0.10, 0.0]), 0.08)], 0.6, 1e-4, hard=True,
            rho_s=0.05, xi=0.5, capacity=10,
        )
        tasks.append(avoid)
    ctrl = Controller(robot, tasks, solver=solver, damping=0.01, dt=dt)
    integrate = robot.integrate
    times = np.empty(cycles)
    cpu = np.empty(cycles)  # the thread's CPU time (ns): host preemption left out
    solve = np.empty(cycles)
    err = np.empty(cycles)
    statuses: dict[str, int] = {}
    for k in range(cycles):
        t = k * dt
        c0 = _cpu_ns()
        t0 = time.perf_counter_ns()
        pose.set_target(target(p0, t))
        qdot = ctrl.step(q, t)
        q = integrate(q, qdot, dt)
        times[k] = time.perf_counter_ns() - t0
        cpu[k] = _cpu_ns() - c0
        err[k] = float(np.linalg.norm(pose.current_position - pose.position))
        info = ctrl.last_result.info if ctrl.last_result is not None else None
        solve[k] = 1e3 * float(info["solve_us"]) if info and "solve_us" in info else np.nan
        st = ctrl.last_status
        statuses[st] = statuses.get(st, 0) + 1
    out: dict[str, Any] = {
        "times": times,
        "cpu": cpu,
        "solve": solve,
        "err": err,
        "statuses": statuses,
        "rebuilds": ctrl.solver.rebuilds if isinstance(ctrl.solver, QPSolver) else None,
    }
    if obs is not None:
        out["min_clearance"] = obs.min_clearance
    if avoid is not None:
        out["active_points"] = avoid.errors().get("active_points")
    return out


#: calls of ``PoseTask.set_target`` per timed batch (:func:`time_set_target`)
SET_TARGET_BATCH = 50


def time_set_target(robot: Robot, cycles: int, dt: float) -> dict[str, Any]:
    """``PoseTask.set_target`` alone (the issue's goal: <= 2 µs), with the loop's targets.

    The pose task of :func:`bench_taskqp`, bound to ``robot``, is given the moving targets of
    ``cycles`` cycles (made beforehand: the target's own arithmetic is not timed), in batches
    of :data:`SET_TARGET_BATCH` calls each timed as a whole (a clock read per call would cost
    a tenth of the call); the median and p99 over the batches of the time per call (µs)."""
    q = robot.neutral()
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=KV, kw=KV)
    pose.bind(robot)
    batches = max(cycles // SET_TARGET_BATCH, 1)
    goals = [target(p0, k * dt) for k in range(batches * SET_TARGET_BATCH)]
    per_call = np.empty(batches)
    set_target, clock = pose.set_target, time.perf_counter_ns
    with quiet_runtime():
        for b in range(batches):
            chunk = goals[b * SET_TARGET_BATCH : (b + 1) * SET_TARGET_BATCH]
            t0 = clock()
            for goal in chunk:
                set_target(goal)
            per_call[b] = (clock() - t0) * 1e-3 / SET_TARGET_BATCH
    if not np.array_equal(pose.position, goals[-1]):  # (the calls did what is timed)
        raise RuntimeError("set_target did not take the last target")
    return {"median_us": float(np.median(per_call)), "p99_us": float(np.percentile(per_call, 99)),
            "calls": batches * SET_TARGET_BATCH, "batch": SET_TARGET_BATCH}


# ------------------------------------------------------------------ pink
def bench_pink(robot: Robot, cycles: int, dt: float, solver: str) -> dict[str, Any]:
    import pink
    import pinocchio as pin
    from pink.limits import ConfigurationLimit, VelocityLimit
    from pink.tasks import FrameTask
    from pink.tasks import PostureTask as PinkPosture

    model = robot.model
    q = robot.neutral()
    conf = pink.Configuration(model, model.createData(), q)
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    rot = pin.Quaternion(quat0[0], quat0[1], quat0[2], quat0[3]).toRotationMatrix()
    frame = FrameTask("panda_hand", position_cost=1.0, orientation_cost=1.0, gain=KV * dt)
    posture = PinkPosture(cost=math.sqrt(POSTURE_WEIGHT), gain=dt)
    posture.set_target(q.copy())
    tasks = [frame, posture]
    limits = [ConfigurationLimit(model), VelocityLimit(model)]
    fid = model.getFrameId("panda_hand")
    times = np.empty(cycles)
    cpu = np.empty(cycles)  # the thread's CPU time (ns): host preemption left out
    err = np.empty(cycles)
    for k in range(cycles):
        t = k * dt
        c0 = _cpu_ns()
        t0 = time.perf_counter_ns()
        goal = target(p0, t)
        frame.set_target(pin.SE3(rot, goal))
        v = pink.solve_ik(
            conf, tasks, dt, solver=solver, damping=1e-4, limits=limits, safety_break=False
        )
        conf.integrate_inplace(v, dt)
        times[k] = time.perf_counter_ns() - t0
        cpu[k] = _cpu_ns() - c0
        err[k] = float(np.linalg.norm(conf.data.oMf[fid].translation - goal))
    return {"times": times, "cpu": cpu, "err": err}


# ------------------------------------------------------------------ mink
def mujoco_panda(robot: Robot) -> Any:
    """The Panda URDF taskqp loads, as a MuJoCo model (meshes stripped, fingers fixed)."""
    import mujoco

    text = Path(robot.source).read_text()
    text = re.sub(r"<visual>.*?</visual>", "", text, flags=re.S)
    text = re.sub(r"<collision>.*?</collision>", "", text, flags=re.S)
    for finger in ("panda_finger_joint1", "panda_finger_joint2"):
        text = text.replace(
            f'<joint name="{finger}" type="prismatic">', f'<joint name="{finger}" type="fixed">'
        )
    text = re.sub(r'<mimic joint="[^"]*"/>', "", text)
    text = re.sub(
        r"(<robot[^>]*>)", r'\1<mujoco><compiler fusestatic="false"/></mujoco>', text, count=1
    )
    with tempfile.NamedTemporaryFile("w", suffix=".urdf", delete=False) as f:
        f.write(text)
        path = f.name
    try:
        return mujoco.MjModel.from_xml_path(path)
    finally:
        os.unlink(path)


def bench_mink(robot: Robot, cycles: int, dt: float, solver: str) -> dict[str, Any]:
    import mink

    model = mujoco_panda(robot)
    q = robot.neutral()
    conf = mink.Configuration(model, q.copy())
    p0, quat0 = robot.frame_pose(q, "panda_hand")
    frame = mink.FrameTask(
        "panda_hand", "body", position_cost=1.0, orientation_cost=1.0, gain=KV * dt
    )
    posture = mink.PostureTask(model, cost=math.sqrt(POSTURE_WEIGHT), gain=dt)
    posture.set_target(q.copy())
    tasks = [frame, posture]
    velocities = {
        name: float(v) for name, v in zip(robot.joint_names, robot.velocity_limit, strict=True)
    }
    limits = [mink.ConfigurationLimit(model), mink.VelocityLimit(model, velocities)]
    rot = mink.SO3(np.asarray(quat0, dtype=float))
    times = np.empty(cycles)
    cpu = np.empty(cycles)  # the thread's CPU time (ns): host preemption left out
    err = np.empty(cycles)
    for k in range(cycles):
        t = k * dt
        c0 = _cpu_ns()
        t0 = time.perf_counter_ns()
        goal = target(p0, t)
        frame.set_target(mink.SE3.from_rotation_and_translation(rot, goal))
        v = mink.solve_ik(conf, tasks, dt, solver=solver, damping=1e-4, limits=limits)
        conf.integrate_inplace(v, dt)
        times[k] = time.perf_counter_ns() - t0
        cpu[k] = _cpu_ns() - c0
        err[k] = float(
            np.linalg.norm(
                conf.get_transform_frame_to_world("panda_hand", "body").translation() - goal
            )
        )
    return {"times": times, "cpu": cpu, "err": err}


# -------------------------------------------------------------- roboplan
def bench_roboplan(robot: Robot, cycles: int, dt: float) -> dict[str, Any]:
    """roboplan's OInK on the same problem (PeerUnavailableError when not installed)."""
    from taskqp.eval.roboplan_adapter import RoboplanIK

    q = robot.neutral()
    p0, _ = robot.frame_pose(q, "panda_hand")
    ik = RoboplanIK(robot, "panda_hand", dt, kv=KV, posture_weight=POSTURE_WEIGHT,
                    regularization=1e-4)
    step, set_target, integrate = ik.step, ik.set_target, robot.integrate
    times = np.empty(cycles)
    cpu = np.empty(cycles)  # the thread's CPU time (ns): host preemption left out
    err = np.empty(cycles)
    for k in range(cycles):
        t = k * dt
        c0 = _cpu_ns()
        t0 = time.perf_counter_ns()
        goal = target(p0, t)
        set_target(goal)
        q = integrate(q, step(q), dt)
        times[k] = time.perf_counter_ns() - t0
        cpu[k] = _cpu_ns() - c0
        err[k] = float(np.linalg.norm(ik.frame_position(q) - goal))
    return {"times": times, "cpu": cpu, "err": err}


def add_ratios(rows: list[dict[str, Any]], bases: dict[str, str]) -> None:
    """``ratio_to_<key>`` = row median / the named row's median, for every base present."""
    for key, name in bases.items():
        base = next((r["median_us"] for r in rows if r["name"] == name and "median_us" in r),
                    None)
        for r in rows:
            if base and "median_us" in r:
                r[f"ratio_to_{key}"] = r["median_us"] / base


#: The rows each row's median is divided by (key of ``ratio_to_<key>``: row name).
BASES = {"taskqp": "taskqp", "pink": "pink/daqp", "roboplan": "roboplan"}


# ------------------------------------------------------------------ main
def summarise(name: str, res: dict[str, Any], warmup: int) -> dict[str, Any]:
    us = res["times"][warmup:] * 1e-3
    row: dict[str, Any] = {
        "name": name,
        "median_us": float(np.median(us)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_tracking_error_mm": float(np.mean(res["err"][warmup:]) * 1e3),
    }
    if "cpu" in res:  # the same cycles in the thread's CPU time: the p99 without preemption
        cpu = res["cpu"][warmup:] * 1e-3
        row["cpu_median_us"] = float(np.median(cpu))
        row["cpu_p99_us"] = float(np.percentile(cpu, 99))
    if "solve" in res and np.isfinite(res["solve"][warmup:]).all():  # the QP's own time
        row["solve_median_us"] = float(np.median(res["solve"][warmup:]) * 1e-3)
    for key in ("statuses", "rebuilds", "min_clearance", "active_points"):
        if key in res:
            row[key] = res[key]
    return row


def minimum_over_rounds(rounds: list[np.ndarray]) -> dict[str, float]:
    """The tail of the code without the host's: cycle by cycle, the least time (µs) of
    that cycle over the rounds, and the median and 99th percentile of those minima.

    Every round replays the same loop from the same start (a fresh controller, the
    same targets), so cycle ``k`` does the same work in each round; what the host adds
    (preemption, another process flushing the caches, a timer interrupt) lands on
    cycles that differ from round to round, and the minimum drops it. A cycle that is
    slow in every round (a replan, a fallback, the QP backend called where the
    shortcut declines) stays slow. With one round the minima are that round's times.
    Rounds of different lengths are cut to the shortest. The p99 ≤ 2 × median goal of
    a quiet pinned core is judged on these (``min_rounds_p99_us`` /
    ``min_rounds_median_us``) where the machine is shared."""
    n = min(len(r) for r in rounds)
    low = np.min(np.stack([np.asarray(r[:n], dtype=float) for r in rounds]), axis=0)
    return {"min_rounds_median_us": float(np.median(low)),
            "min_rounds_p99_us": float(np.percentile(low, 99)),
            "min_rounds": len(rounds)}


def run_interleaved(runs: list[tuple[str, Callable[[], dict[str, Any]]]], repeats: int,
                    warmup: int) -> list[dict[str, Any]]:
    """Every run once per round, ``repeats`` rounds; per run the round with the lowest
    median (``rounds_median_us`` lists them all) and, over all rounds, the
    :func:`minimum_over_rounds` of its cycle times. A peer that is not installed gives
    a row with ``error`` (one line) and is not retried."""
    from taskqp.errors import PeerUnavailableError

    best: dict[str, dict[str, Any]] = {}
    medians: dict[str, list[float]] = {name: [] for name, _ in runs}
    cycle_us: dict[str, list[np.ndarray]] = {name: [] for name, _ in runs}
    for _ in range(repeats):
        for name, fn in runs:
            if "error" in best.get(name, {}):
                continue
            try:
                with quiet_runtime():
                    raw = fn()
                row = summarise(name, raw, warmup)
            except (ImportError, PeerUnavailableError) as exc:
                best[name] = {"name": name, "error": f"skipped, not installed: {exc}"}
                continue
            medians[name].append(row["median_us"])
            cycle_us[name].append(raw["times"][warmup:] * 1e-3)
            if name not in best or row["median_us"] < best[name]["median_us"]:
                best[name] = row
    rows = [best[name] for name, _ in runs]
    for r in rows:
        if cycle_us.get(r["name"]):
            r.update(minimum_over_rounds(cycle_us[r["name"]]))
    if repeats > 1:
        for r in rows:
            if "median_us" in r:
                r["rounds_median_us"] = medians[r["name"]]
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cycles", type=int, default=3000, help="cycles per run (default 3000)")
    ap.add_argument("--warmup", type=int, default=200, help="cycles not counted (default 200)")
    ap.add_argument("--dt", type=float, default=0.01, help="control period, s (default 0.01)")
    ap.add_argument("--core", type=int, default=None, help="CPU to pin to (default: the last)")
    ap.add_argument(
        "--only", default="taskqp,pink,mink,roboplan",
        help="comma-separated subset of taskqp,pink,mink,roboplan",
    )
    ap.add_argument(
        "--repeats", type=int, default=1,
        help="rounds of the whole list, interleaved; the lowest-median round is kept",
    )
    ap.add_argument("--json", action="store_true", help="print one JSON object instead")
    ap.add_argument(
        "--real-avoidance",
        action="store_true",
        help="also run taskqp.ObstacleAvoidance(hard=True) (coal distance queries, "
        "10 points) instead of the synthetic rows",
    )
    ap.add_argument(
        "--profile",
        action="store_true",
        help="cProfile the taskqp cycle (top 25 by own time) and exit",
    )
    args = ap.parse_args(argv)
    if args.cycles <= args.warmup:
        ap.error("--cycles must exceed --warmup")
    if args.repeats < 1:
        ap.error("--repeats must be >= 1")

    cores = sorted(os.sched_getaffinity(0))
    core = cores[-1] if args.core is None else args.core
    if core not in cores:
        print(f"taskqp: error: --core {core}: not a CPU this process may run on (usable: "
              f"{', '.join(map(str, cores))})", file=sys.stderr)
        return 2
    os.sched_setaffinity(0, {core})  # the caller's affinity comes back on the way out
    try:
        return _pinned(args)
    finally:
        os.sched_setaffinity(0, set(cores))


def _pinned(args: argparse.Namespace) -> int:
    """The body of :func:`main` on the pinned core."""
    core = sorted(os.sched_getaffinity(0))[0]
    robot = load_robot("panda")
    which = {s.strip() for s in args.only.split(",")}

    if args.profile:
        import cProfile
        import pstats

        prof = cProfile.Profile()
        prof.enable()
        bench_taskqp(robot, args.cycles, args.dt, obstacles=True)
        prof.disable()
        pstats.Stats(prof).sort_stats("tottime").print_stats(25)
        return 0

    runs: list[tuple[str, Callable[[], dict[str, Any]]]] = []
    if "taskqp" in which:
        runs.append(("taskqp", lambda: bench_taskqp(robot, args.cycles, args.dt, False)))
        runs.append(("taskqp/reference",
                     lambda: bench_taskqp(robot, args.cycles, args.dt, False,
                                          solver="reference")))
        runs.append(("taskqp+10obs", lambda: bench_taskqp(robot, args.cycles, args.dt, True)))
        if args.real_avoidance:
            runs.append(
                ("taskqp+avoid", lambda: bench_taskqp(robot, args.cycles, args.dt, True, real=True))
            )
    if "pink" in which:
        for s in ("daqp", "proxqp"):
            run = functools.partial(bench_pink, robot, args.cycles, args.dt, s)
            runs.append((f"pink/{s}", run))
    if "mink" in which:
        for s in ("daqp", "proxqp"):
            run = functools.partial(bench_mink, robot, args.cycles, args.dt, s)
            runs.append((f"mink/{s}", run))
    if "roboplan" in which:
        runs.append(("roboplan", lambda: bench_roboplan(robot, args.cycles, args.dt)))

    rows = run_interleaved(runs, args.repeats, args.warmup)
    add_ratios(rows, BASES)
    report = {
        "problem": "panda: pose task on panda_hand (moving target) + posture + joint position "
        "and velocity limits",
        "cycles": args.cycles,
        "warmup": args.warmup,
        "dt": args.dt,
        "core": core,
        "repeats": args.repeats,
        "python": sys.version.split()[0],
        "results": rows,
    }
    if "taskqp" in which:
        report["set_target"] = time_set_target(robot, args.cycles, args.dt)
    if args.json:
        print(json.dumps(report))
        return 0
    print(
        f"{report['problem']}; {args.cycles} cycles (first {args.warmup} not counted), "
        f"dt={args.dt} s, pinned to CPU {core}"
        + (f"; best of {args.repeats} interleaved rounds" if args.repeats > 1 else "")
    )
    print(f"{'run':<17}{'median µs':>11}{'p99 µs':>10}{'cpu p99/med':>12}{'min p99/med':>12}"
          f"{'× taskqp':>10}"
          f"{'× pink':>8}{'× roboplan':>11}{'track err mm':>14}  notes")
    for r in rows:
        if "error" in r:
            print(f"{r['name']:<17}  {r['error']}")
            continue
        notes = []
        if "solve_median_us" in r:
            notes.append(f"QPSolver.solve {r['solve_median_us']:.1f} µs")
        if "statuses" in r:
            notes.append(", ".join(f"{k}: {v}" for k, v in r["statuses"].items()))
        if "min_clearance" in r:
            notes.append(f"min clearance {r['min_clearance'] * 1e3:.1f} mm")
        if r.get("active_points") is not None:
            notes.append(f"{r['active_points']:.0f} avoidance points")
        print(
            f"{r['name']:<17}{r['median_us']:>11.1f}{r['p99_us']:>10.1f}"
            f"{r.get('cpu_p99_us', math.nan) / r.get('cpu_median_us', math.nan):>12.2f}"
            f"{r.get('min_rounds_p99_us', math.nan) / r.get('min_rounds_median_us', 1.0):>12.2f}"
            f"{r.get('ratio_to_taskqp', float('nan')):>10.2f}"
            f"{r.get('ratio_to_pink', float('nan')):>8.2f}"
            f"{r.get('ratio_to_roboplan', float('nan')):>11.2f}"
            f"{r['mean_tracking_error_mm']:>14.2f}  {'; '.join(notes)}"
        )
    if "set_target" in report:
        st = report["set_target"]
        print(f"PoseTask.set_target alone: {st['median_us']:.2f} µs a call (median of "
              f"batches of {st['batch']}; p99 {st['p99_us']:.2f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
