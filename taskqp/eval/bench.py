"""``taskqp bench``: per-cycle cost of the solvers and the peers, and how it scales.

Four parts, all in one run on one pinned core (the machine is noisy: compare
figures *within* one run — the ratios — not across runs):

1. ``panda`` — the QP issue's benchmark (Franka Panda, pose task on a moving
   target + posture + joint position and velocity limits; taskqp's QP mode,
   with 10 synthetic and 10 real obstacle avoidance points, against
   ``pink.solve_ik`` and ``mink.solve_ik`` with daqp and proxqp). One
   implementation: :mod:`taskqp.eval.bench_qp`, run through its own command line
   with ``--json``.
2. ``dof`` — cycle time against the number of joints: planar chains of 3 to
   60 links, a position task on a moving target at the top priority, a
   posture task below, joint limits; taskqp reference (Eq. 3.18), taskqp QP
   (strict cascade), pink and mink (through :mod:`taskqp.eval.peers`).
3. ``points`` — cycle time against the number of obstacle avoidance points
   (1 to 100) on the Panda: k points fixed on the links (exact k, no
   distance query, so this is the law's/QP's own scaling), for Eq. 3.18
   (one damped 3×n pseudo-inverse per point), the QP with the points as a
   least-squares objective and the QP with them as hard damper rows.
4. ``cloud`` — cycle time against point-cloud size (10³ to 10⁶ points, a
   noisy wall in front of the Panda's hand): the full cycle of the QP with
   hard avoidance, taskqp's distance query included (voxel grid, exact point
   distances), with the cloud static and with the cloud replaced every cycle
   (up to 10⁵ points), and pink's SelfCollisionBarrier on coal's OcTree of
   the same points (mink has no point-cloud geom); then the drill boom in a
   scanned tunnel (~10⁵ points), static and replaced every cycle (its
   ``set_points`` inside the timed cycle).
5. ``selfcol`` — self-collision avoidance on the Panda (the hand folded back
   past the shoulder, as ``tasks/panda_self_collision.py``; all non-adjacent
   link pairs of taskqp's capsules but link1–link3, which always overlap):
   taskqp's QP with ``SelfCollisionAvoidance(hard=True)``, pink's
   SelfCollisionBarrier (through :mod:`taskqp.eval.peers`) and roboplan's
   SelfCollisionBarrier (:mod:`taskqp.eval.roboplan_adapter`) on the same
   capsules and pairs, whole closed loops in turn (``--repeats`` rounds, the
   best kept); each row's ratio to pink and to roboplan. A peer that is not
   installed is a row with a one-line note.

``--json`` prints one JSON object (every figure and a description of the
machine) — anything else printed meanwhile goes to stderr; ``--out DIR``
writes ``DIR/bench.json`` and the plot ``DIR/bench.png``.

Checked before anything runs (one-line error, exit code 2): ``--core`` is
one of the CPUs this process may use, ``--cycles``/``--scaling-cycles`` ≥ 1,
``--out`` a folder that can be written; a non-empty ``--out`` that holds no
previous ``taskqp bench`` output (``.taskqp-bench.json`` or a bench.json) is
refused unless ``--force``, and only bench.json/bench.png are replaced there.
Ctrl-C: "interrupted", exit code 130, the CPU affinity restored.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from taskqp.boundary import OutputDir, StdoutToStderr, check_number, guarded
from taskqp.controller import Controller
from taskqp.errors import InputError, TaskqpError
from taskqp.eval import bench_qp
from taskqp.eval.machine import cpu_affinity, machine_description, pin_to_cores, quiet_runtime
from taskqp.eval.peer_common import PeerController
from taskqp.eval.plots import save_png
from taskqp.jsonable import jsonable
from taskqp.limits.joint_limits import JointLimits
from taskqp.model.loading import load_robot
from taskqp.model.robot import Robot
from taskqp.progress import Progress
from taskqp.stack import StackItem
from taskqp.tasks.base import Task
from taskqp.tasks.pose import PoseTask
from taskqp.tasks.posture import PostureTask
from taskqp.terms import Constraint, Objective, Role, Term, Use

__all__ = ["PARTS", "bench_cloud", "bench_cloud_boom", "bench_dof", "bench_main", "bench_panda",
           "bench_points", "bench_self_collision"]

PARTS = ("panda", "dof", "points", "cloud", "selfcol")
DOFS = (3, 5, 10, 20, 30, 45, 60)
POINTS = (1, 2, 5, 10, 20, 50, 100)
CLOUDS = (1_000, 10_000, 100_000, 1_000_000)


def _stats(us: np.ndarray, cpu_us: np.ndarray | None = None) -> dict[str, float]:
    """Median, p99 and mean of wall times ``us`` (µs); with ``cpu_us``, the same cycles'
    thread CPU time (µs: the host's preemption of the process left out) as ``cpu_median_us``
    and ``cpu_p99_us``."""
    out = {"median_us": float(np.median(us)), "p99_us": float(np.percentile(us, 99)),
           "mean_us": float(np.mean(us))}
    if cpu_us is not None:
        out["cpu_median_us"] = float(np.median(cpu_us))
        out["cpu_p99_us"] = float(np.percentile(cpu_us, 99))
    return out


def _loop(ctrl: Controller | PeerController, q0: np.ndarray, cycles: int, warmup: int,
          dt: float, before: Callable[[int, float], None] | None = None) -> dict[str, Any]:
    """Closed loop; times ``ctrl.step`` (or the peer's own ``last_cycle_us``)."""
    robot = ctrl.robot
    q = q0.copy()
    times = np.empty(cycles)
    cpu = np.empty(cycles)  # thread CPU time (µs) of the same calls
    statuses: dict[str, int] = {}
    perf, thread = time.perf_counter, time.thread_time
    with quiet_runtime():
        for k in range(cycles):
            t = k * dt
            if before is not None:
                before(k, t)
            c0 = thread()
            t0 = perf()
            qdot = ctrl.step(q, t)
            el = (perf() - t0) * 1e6
            cpu[k] = (thread() - c0) * 1e6
            own = ctrl.last_cycle_us if isinstance(ctrl, PeerController) else None
            times[k] = own or el
            st = ctrl.last_status
            statuses[st] = statuses.get(st, 0) + 1
            q = robot.integrate(q, qdot, dt)
    # a peer's own cycle time leaves its adapter out; its CPU time would not: not reported
    own_time = isinstance(ctrl, PeerController) and bool(ctrl.last_cycle_us)
    out: dict[str, Any] = _stats(times[warmup:], None if own_time else cpu[warmup:])
    out["statuses"] = statuses
    return out


# ------------------------------------------------------------------ panda
def bench_panda(cycles: int = 3000, warmup: int = 200, core: int | None = None,
                real_avoidance: bool = True, repeats: int = 1) -> dict[str, Any]:
    """Part 1: the QP issue's Panda benchmark (its JSON report; ``repeats`` interleaved
    rounds, the lowest-median round of each variant kept)."""
    argv = ["--cycles", str(cycles), "--warmup", str(warmup), "--repeats", str(repeats),
            "--json"]
    if core is not None:
        argv += ["--core", str(core)]
    if real_avoidance:
        argv.append("--real-avoidance")
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = bench_qp.main(argv)
    if code:
        raise InputError(f"bench_qp exited with {code}")
    text = buf.getvalue().strip().splitlines()
    return json.loads(text[-1])


# -------------------------------------------------------------------- dof
def _planar_setup(n: int, dt: float
                  ) -> tuple[Robot, list[StackItem], np.ndarray, Callable[..., Any]]:
    robot = load_robot(f"planar:{n}")
    k = np.arange(n)
    q0 = 0.9 * np.pi / n * np.cos(0.7 * k) + 0.1  # a bent arm, away from the straight singularity
    q0 = np.clip(q0, robot.lower + 0.1, robot.upper - 0.1)
    p0, _ = robot.frame_pose(q0, robot.ee_frame)
    pose = PoseTask(robot.ee_frame, p0, kv=10.0, name="tool")
    posture = PostureTask(q0.copy(), gain=1.0, priority=1)
    tasks: list[StackItem] = [pose, posture, JointLimits()]

    def move(_k: int, t: float) -> None:
        w = 2 * np.pi * 0.5
        pose.set_target(p0 + 0.05 * np.array([np.sin(w * t), np.cos(w * t) - 1.0, 0.0]))

    return robot, tasks, q0, move


def _controllers(kind: str, robot: Robot, tasks: list[StackItem], dt: float
                 ) -> Controller | PeerController:
    from taskqp.eval.peers import MinkController, PinkController

    if kind in ("reference", "qp"):
        return Controller(robot, tasks, solver=kind, damping=0.01, dt=dt)
    if kind == "pink":
        return PinkController(robot, tasks, dt=dt, damping=0.01)
    if kind == "mink":
        return MinkController(robot, tasks, dt=dt, damping=0.01)
    raise InputError(kind)


def bench_dof(dofs: Sequence[int] = DOFS, cycles: int = 400, warmup: int = 50,
              dt: float = 0.01, solvers: Sequence[str] = ("reference", "qp", "pink", "mink")
              ) -> list[dict[str, Any]]:
    """Part 2: cycle time against the number of joints (planar chains)."""
    rows = []
    for n in dofs:
        for kind in solvers:
            robot, tasks, q0, move = _planar_setup(n, dt)
            row: dict[str, Any] = {"dof": n, "solver": kind}
            try:
                ctrl = _controllers(kind, robot, tasks, dt)
                row.update(_loop(ctrl, q0, cycles, warmup, dt, move))
            except TaskqpError as exc:
                row["error"] = str(exc)
            rows.append(row)
    return rows


# ----------------------------------------------------------------- points
class SyntheticAvoidance(Task):
    """k obstacle avoidance points fixed on the robot's links (no distance query).

    Point i sits on the body of joint ``2 + i mod (njoints − 2)`` at an offset
    drawn once; its collision-line direction nᵢ and distance ρᵢ ∈ (ρ_s, ρ₀)
    are fixed. Each cycle: J_Oi from ``robot.point_jacobians``, the Eq. 3.17
    repulsion as an avoidance objective (3 rows per point) and, with
    ``hard=True``, the velocity damper rows nᵢᵀJ_Oi q̇ ≥ −ξ(ρᵢ − ρ_s)/(ρ₀ − ρ_s)
    for the QP — the rows :class:`taskqp.ObstacleAvoidance` emits.
    """

    def __init__(self, k: int, *, hard: bool, rho0: float = 0.2, rho_s: float = 0.03,
                 xi: float = 0.3, mu: float = 1e-4, seed: int = 0) -> None:
        super().__init__(name="synthetic_avoidance", priority=0)
        self.k, self.hard = int(k), bool(hard)
        self.rho0, self.rho_s, self.xi, self.mu = rho0, rho_s, xi, mu
        self.rng = np.random.default_rng(seed)

    def bind(self, robot: Robot) -> None:
        nj = robot.model.njoints
        self.joint_ids = 2 + np.arange(self.k) % max(1, nj - 2)
        self.offsets = self.rng.uniform(-0.05, 0.05, (self.k, 3))
        n = self.rng.normal(size=(self.k, 3))
        self.normals = n / np.linalg.norm(n, axis=1, keepdims=True)
        self.rho = self.rng.uniform(self.rho_s + 0.02, self.rho0 - 0.01, self.k)

    def terms(self, robot: Robot, q: np.ndarray, t: float, dt: float) -> list[Term]:
        from taskqp import laws

        oMi = robot.data.oMi
        pts = np.array([oMi[int(j)].act(o) for j, o in zip(self.joint_ids, self.offsets,
                                                                strict=True)])
        J3 = robot.point_jacobians(None, self.joint_ids, pts)
        speed = np.asarray(laws.repulsive_speed(self.rho, self.rho0, self.mu), dtype=float)
        out: list[Term] = [Objective(self.name, J3.reshape(3 * self.k, robot.nv),
                                     (speed[:, None] * self.normals).reshape(-1), 1.0, 0,
                                     role=Role.AVOIDANCE, block=3,
                                     use=Use.REFERENCE if self.hard else Use.BOTH)]
        if self.hard:
            C = np.einsum("ki,kin->kn", self.normals, J3)
            lower = -self.xi * (self.rho - self.rho_s) / (self.rho0 - self.rho_s)
            out.append(Constraint(f"{self.name}.damper", C, lower, np.full(self.k, np.inf), 0,
                                  capacity=self.k, use=Use.QP))
        return out


def _panda_setup(dt: float
                 ) -> tuple[Robot, PoseTask, list[StackItem], np.ndarray, Callable[..., Any]]:
    robot = load_robot("panda")
    q0 = robot.neutral()
    p0, quat0 = robot.frame_pose(q0, "panda_hand")
    pose = PoseTask("panda_hand", p0, quat0, kv=10.0, kw=10.0)
    tasks: list[StackItem] = [pose, PostureTask(q0.copy(), gain=1.0, priority=1),
                              JointLimits()]

    def move(_k: int, t: float) -> None:
        w = 2 * np.pi * 0.5
        pose.set_target(p0 + 0.1 * np.array([0.0, np.sin(w * t), np.cos(w * t) - 1.0]))

    return robot, pose, tasks, q0, move


def bench_points(points: Sequence[int] = POINTS, cycles: int = 400, warmup: int = 50,
                 dt: float = 0.01) -> list[dict[str, Any]]:
    """Part 3: cycle time against the number of obstacle avoidance points (Panda)."""
    rows = []
    for k in points:
        for kind in ("reference", "qp", "qp-hard"):
            robot, _, tasks, q0, move = _panda_setup(dt)
            tasks.append(SyntheticAvoidance(k, hard=kind == "qp-hard"))
            solver = "reference" if kind == "reference" else "qp"
            ctrl = Controller(robot, tasks, solver=solver, damping=0.01, dt=dt)
            row: dict[str, Any] = {"points": k, "solver": kind}
            row.update(_loop(ctrl, q0, cycles, warmup, dt, move))
            rows.append(row)
    return rows


# ------------------------------------------------------------------ cloud
def _wall(n: int, center: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """n points on a 1 m × 1 m wall (plane x = const) around ``center``, 1 cm noise."""
    pts = np.empty((n, 3))
    pts[:, 0] = center[0] + rng.normal(0.0, 0.01, n)
    pts[:, 1] = center[1] + rng.uniform(-0.5, 0.5, n)
    pts[:, 2] = center[2] + rng.uniform(-0.5, 0.5, n)
    return pts


def _tunnel(spacing: float = 0.04, noise: float = 0.01, seed: int = 7) -> np.ndarray:
    """Walls (y = ±3 m), roof (z = 5.5 m) and face (x = 7 m) of a scanned tunnel around the
    drill boom, as ``tasks/drill_tunnel.py`` builds it: ~10⁵ points, m."""
    rng = np.random.default_rng(seed)
    xs = np.arange(0.0, 7.0, spacing)
    ys = np.arange(-3.0, 3.0 + 1e-9, spacing)
    zs = np.arange(0.0, 5.5 + 1e-9, spacing)
    X, Z = np.meshgrid(xs, zs)
    walls = [np.column_stack([X.ravel(), np.full(X.size, y), Z.ravel()]) for y in (-3.0, 3.0)]
    X, Y = np.meshgrid(xs, ys)
    roof = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 5.5)])
    Y, Z = np.meshgrid(ys, zs)
    face = np.column_stack([np.full(Y.size, 7.0), Y.ravel(), Z.ravel()])
    P = np.vstack([*walls, roof, face])
    return P + rng.normal(scale=noise, size=P.shape)


def bench_cloud_boom(cycles: int = 200, warmup: int = 30, dt: float = 0.02,
                     repeats: int = 3) -> list[dict[str, Any]]:
    """The drill boom in the scanned tunnel (~10⁵ points, the speed issue's cloud
    benchmark): tool pose on a moving target + posture + joint limits + the hard
    damper on the cloud (ρ₀ = 0.4 m, as ``tasks/drill_tunnel.py``), QP mode. Rows
    ``boom static`` (the cloud built once) and ``boom replaced`` (a new scan every
    cycle: ``set_points`` *inside* the timed cycle, ``set_points_us`` its share).
    The two take turns, ``repeats`` rounds of fresh loops; per row the round with the
    lowest median is kept, and the per-cycle minimum over the rounds is added
    (:func:`~taskqp.eval.bench_qp.minimum_over_rounds`)."""
    frames = [_tunnel(seed=s) for s in range(4)]
    kinds = ("boom static", "boom replaced")
    best: dict[str, dict[str, Any]] = {}
    cycle_us: dict[str, list[np.ndarray]] = {kind: [] for kind in kinds}
    for _ in range(repeats):
        for kind in kinds:
            if "error" in best.get(kind, {}):
                continue
            row = _boom_round(kind, frames, cycles, warmup, dt)
            total = row.pop("cycle_us", None)
            if total is not None:
                cycle_us[kind].append(total)
            if kind not in best or ("median_us" in row
                                    and row["median_us"] < best[kind]["median_us"]):
                best[kind] = row
    rows = [best[kind] for kind in kinds]
    for r in rows:
        if cycle_us[r["solver"]]:
            r.update(bench_qp.minimum_over_rounds(cycle_us[r["solver"]]))
    return rows


def _boom_round(kind: str, frames: list[np.ndarray], cycles: int, warmup: int, dt: float
                ) -> dict[str, Any]:
    """One fresh loop of :func:`bench_cloud_boom`'s row ``kind``: its statistics, and its
    cycle times (µs, after the warm-up) as ``cycle_us``; or ``error``."""
    from taskqp.geometry.obstacles import PointCloud
    from taskqp.tasks.avoidance import ObstacleAvoidance

    robot = load_robot("drill_boom")
    q0 = robot.neutral()
    p0, quat0 = robot.frame_pose(q0, "tool")
    pose = PoseTask("tool", p0, quat0, kv=1.5, kw=1.5, v_max=0.5, w_max=0.25)
    cloud = PointCloud(frames[0], name="tunnel_scan")
    avoid = ObstacleAvoidance([cloud], rho0=0.4, mu=2e-2, form="line", hard=True,
                              rho_s=0.1, xi=0.3)
    tasks: list[StackItem] = [pose, avoid, PostureTask(q0.copy(), gain=0.5, priority=2),
                              JointLimits()]
    row: dict[str, Any] = {"points": int(frames[0].shape[0]), "solver": kind}
    try:
        ctrl = Controller(robot, tasks, solver="qp", damping=0.02, dt=dt)
        replaced = kind.endswith("replaced")
        q = q0.copy()
        total = np.empty(cycles + warmup)
        share = np.empty(cycles + warmup)
        cpu = np.empty(cycles + warmup)  # thread CPU time (µs) of the same calls
        statuses: dict[str, int] = {}
        perf, thread = time.perf_counter, time.thread_time
        with quiet_runtime():  # as every other timed loop (_loop)
            for k in range(cycles + warmup):
                t = k * dt
                w = 2 * np.pi * 0.2
                pose.set_target(p0 + 0.15 * np.array([0.0, np.sin(w * t), np.cos(w * t) - 1.0]))
                c0 = thread()
                t0 = perf()
                if replaced:
                    cloud.set_points(frames[k % len(frames)])
                t1 = perf()
                qdot = ctrl.step(q, t)
                t2 = perf()
                cpu[k] = (thread() - c0) * 1e6
                total[k], share[k] = (t2 - t0) * 1e6, (t1 - t0) * 1e6
                statuses[ctrl.last_status] = statuses.get(ctrl.last_status, 0) + 1
                q = robot.integrate(q, qdot, dt)
        row.update(_stats(total[warmup:], cpu[warmup:]))
        row["set_points_us"] = float(np.median(share[warmup:]))
        row["statuses"] = statuses
        row["index"] = cloud.index_info.get("index")
        row["min_clearance"] = float(avoid.errors().get("clearance", np.inf))
        row["cycle_us"] = total[warmup:]
    except TaskqpError as exc:
        row["error"] = str(exc)
    return row


def bench_cloud(sizes: Sequence[int] = CLOUDS, cycles: int = 200, warmup: int = 30,
                dt: float = 0.01, replace_max: int = 100_000, pink_max: int = 100_000,
                boom: bool = True, repeats: int = 3) -> list[dict[str, Any]]:
    """Part 4: cycle time against point-cloud size (QP with hard avoidance; pink), and
    the drill boom in a scanned tunnel (:func:`bench_cloud_boom`, ``repeats`` rounds;
    ``boom=False`` skips it).
    In ``replaced`` rows ``set_points_us`` is the median time of the ``set_points`` call
    made before each (timed) step."""
    from taskqp.geometry.obstacles import PointCloud
    from taskqp.tasks.avoidance import ObstacleAvoidance

    rows = []
    for n in sizes:
        variants = ["qp-hard static"]
        if n <= replace_max:
            variants.append("qp-hard replaced")
        if n <= pink_max:
            variants.append("pink static")
        for kind in variants:
            robot, _, tasks, q0, move = _panda_setup(dt)
            p0, _ = robot.frame_pose(q0, "panda_hand")
            rng = np.random.default_rng(n)
            pts = _wall(n, p0 + np.array([0.22, 0.0, 0.0]), rng)
            cloud = PointCloud(pts, resolution=0.02)
            avoid = ObstacleAvoidance([cloud], rho0=0.2, mu=1e-4, hard=True, rho_s=0.05,
                                      xi=0.3)
            tasks.append(avoid)
            seen = {"min": np.inf, "active": 0.0}
            put: list[float] = []
            row: dict[str, Any] = {"points": n, "solver": kind}
            frames = [_wall(n, p0 + np.array([0.22, 0.0, 0.0]), rng) for _ in range(3)] \
                if kind.endswith("replaced") else []

            def before(k: int, t: float, frames: list[np.ndarray] = frames,
                       cloud: PointCloud = cloud, move: Callable[..., Any] = move,
                       avoid: Any = avoid, seen: dict[str, float] = seen,
                       put: list[float] = put) -> None:
                err = avoid.errors()
                if k:
                    seen["min"] = min(seen["min"], err.get("clearance", np.inf))
                    seen["active"] = max(seen["active"], err.get("active_points", 0.0))
                move(k, t)
                if frames:
                    t0 = time.perf_counter()
                    cloud.set_points(frames[k % len(frames)])
                    put.append((time.perf_counter() - t0) * 1e6)

            try:
                t_build = time.perf_counter()
                if kind.startswith("pink"):
                    from taskqp.eval.peers import PinkController

                    ctrl: Controller | PeerController = PinkController(robot, tasks, dt=dt,
                                                                       damping=0.01)
                else:
                    ctrl = Controller(robot, tasks, solver="qp", damping=0.01, dt=dt)
                row["setup_ms"] = (time.perf_counter() - t_build) * 1e3
                row.update(_loop(ctrl, q0, cycles, warmup, dt, before))
                row["index"] = cloud.index_info.get("index")
                row["min_clearance"] = seen["min"]
                row["max_active_points"] = seen["active"]
                if put:
                    row["set_points_us"] = float(np.median(put[warmup:] or put))
            except TaskqpError as exc:
                row["error"] = str(exc)
            rows.append(row)
    if boom:
        rows += bench_cloud_boom(cycles, warmup, repeats=repeats)
    return rows


# ---------------------------------------------------------------- selfcol
#: The self-collision part's goal (m): behind the base, to its left, low
#: (``tasks/panda_self_collision.py``), and its damper (m, m, m/s).
SELF_GOAL = (-0.35, 0.25, 0.35)
SELF_RHO0, SELF_RHO_S, SELF_XI = 0.10, 0.02, 0.3
SELF_EXCLUDE = (("panda_link1", "panda_link3"),)  # overlap in every posture


def _self_collision_stack() -> tuple[Robot, list[StackItem], Any]:
    """A fresh Panda and [hand position task, posture, self-collision (hard), limits]."""
    from taskqp.tasks.self_collision import SelfCollisionAvoidance

    robot = load_robot("panda")
    q0 = robot.neutral()
    sc = SelfCollisionAvoidance(SELF_RHO0, 2e-5, hard=True, rho_s=SELF_RHO_S, xi=SELF_XI,
                                exclude=SELF_EXCLUDE, capacity=64)
    tasks: list[StackItem] = [
        PoseTask("panda_hand", np.array(SELF_GOAL), None, kv=1.5, v_max=0.3),
        PostureTask(q0.copy(), gain=1.0, weight=bench_qp.POSTURE_WEIGHT), sc, JointLimits()]
    return robot, tasks, sc


def _self_collision_roboplan(dt: float, meshes: bool = False) -> Any:
    """roboplan's OInK on the same problem (PeerUnavailableError when not installed);
    ``meshes``: on the STL collision meshes of the Panda's ``panda.urdf`` instead of
    taskqp's capsules (same link pairs)."""
    from pathlib import Path

    from taskqp.eval.roboplan_adapter import RoboplanIK

    robot, _, sc = _self_collision_stack()
    sc.bind(robot)
    ik = RoboplanIK(robot, "panda_hand", dt, kv=1.5, orientation=False, v_max=0.3,
                    posture_weight=bench_qp.POSTURE_WEIGHT, regularization=1e-4,
                    self_collision=sc,
                    collision_urdf=Path(robot.source).with_name("panda.urdf") if meshes
                    else None)
    ik.set_target(np.array(SELF_GOAL))
    return ik


def bench_self_collision(cycles: int = 800, warmup: int = 50, dt: float = 0.01,
                         meshes: bool = False, repeats: int = 3) -> list[dict[str, Any]]:
    """Part 5: self-collision avoidance on the Panda, taskqp vs pink vs roboplan.

    Each variant runs its own closed loop of ``cycles`` cycles from the ready
    pose, freshly built; the variants take turns, ``repeats`` rounds, and per
    variant the round with the lowest median is kept (the Panda part's
    interleaving: whole loops in turn, so no variant's cycle runs on caches
    another library just flushed). Timed: taskqp's ``Controller.step``, pink's
    ``Configuration.update`` + ``solve_ik`` (the adapter's ``last_cycle_us``),
    roboplan's ``solveIk``. The clearance (m, the minimum signed capsule
    distance over the pairs) is measured afterwards on each variant's
    configurations by one taskqp query. ``meshes=True`` adds
    ``roboplan/meshes``: roboplan's barrier on the URDF's STL meshes (≈ 100× its
    capsule cycle, so it runs one round only; ``taskqp bench`` includes it,
    ``--quick`` does not), the barrier the speed issue measured at 3–5 ms.
    """
    from taskqp.errors import PeerUnavailableError
    from taskqp.eval.peers import PinkController
    from taskqp.eval.roboplan_adapter import RoboplanIK

    def build(name: str) -> Controller | PeerController | RoboplanIK:
        if name == "taskqp":
            robot, tasks, _ = _self_collision_stack()
            return Controller(robot, tasks, solver="qp", damping=0.01, dt=dt)
        if name == "pink/daqp":
            robot, tasks, _ = _self_collision_stack()
            return PinkController(robot, tasks, dt=dt, damping=0.01)
        ik: RoboplanIK = _self_collision_roboplan(dt, meshes=name.endswith("meshes"))
        return ik

    names = ("taskqp", "pink/daqp", "roboplan") + (("roboplan/meshes",) if meshes else ())
    probe_robot, _, probe = _self_collision_stack()
    probe.bind(probe_robot)
    q0 = probe_robot.neutral()
    errors: dict[str, str] = {}
    best: dict[str, dict[str, Any]] = {}
    rounds: dict[str, list[float]] = {name: [] for name in names}
    cycle_us: dict[str, list[np.ndarray]] = {name: [] for name in names}
    perf, thread = time.perf_counter, time.thread_time
    for _ in range(repeats):
        for name in names:
            if name in errors or (name == "roboplan/meshes" and rounds[name]):
                continue
            try:
                v = build(name)
            except (ImportError, PeerUnavailableError) as exc:
                errors[name] = f"skipped, not installed: {exc}"
                continue
            q = q0.copy()
            times = np.empty(cycles)
            cpu = np.empty(cycles)  # thread CPU time (µs); NaN where a peer times itself
            Q = np.empty((cycles, q0.size))
            statuses: dict[str, int] = {}
            with quiet_runtime():
                for k in range(cycles):
                    c0 = thread()
                    t0 = perf()
                    if isinstance(v, RoboplanIK):
                        qdot = v.step(q)
                        el, st = (perf() - t0) * 1e6, "ok"
                    else:
                        qdot = v.step(q, k * dt)
                        el, st = (perf() - t0) * 1e6, v.last_status
                    cpu[k] = (thread() - c0) * 1e6
                    if isinstance(v, PeerController) and v.last_cycle_us:
                        el, cpu[k] = v.last_cycle_us, np.nan
                    times[k] = el
                    statuses[st] = statuses.get(st, 0) + 1
                    q = probe_robot.integrate(q, qdot, dt)
                    Q[k] = q
            med = float(np.median(times[warmup:]))
            rounds[name].append(med)
            cycle_us[name].append(times[warmup:])
            if name not in best or med < best[name]["median_us"]:
                best[name] = {"times": times, "cpu": cpu, "Q": Q, "statuses": statuses,
                              "median_us": med}
    goal = np.array(SELF_GOAL)
    rows: list[dict[str, Any]] = []
    pairs = len(probe.query.pairs) if probe.query is not None else 0
    for name in names:
        if name in errors:
            rows.append({"solver": name, "error": errors[name]})
            continue
        b = best[name]
        row: dict[str, Any] = {"solver": name, "shape_pairs": pairs}
        cpu_us = b["cpu"][warmup:]
        row.update(_stats(b["times"][warmup:], cpu_us if np.isfinite(cpu_us).all() else None))
        row["rounds_median_us"] = rounds[name]
        row.update(bench_qp.minimum_over_rounds(cycle_us[name]))
        low = np.inf
        for k, q in enumerate(b["Q"]):
            probe_robot.update(q)
            probe.terms(probe_robot, q, k * dt, dt)
            low = min(low, float(probe.errors().get("self_clearance", np.inf)))
        p, _ = probe_robot.frame_pose(b["Q"][-1], "panda_hand")
        row["final_error_mm"] = float(np.linalg.norm(p - goal) * 1e3)
        row["min_clearance_mm"] = low * 1e3
        row["statuses"] = b["statuses"]
        rows.append(row)
    for key, name in (("pink", "pink/daqp"), ("roboplan", "roboplan"),
                      ("roboplan_meshes", "roboplan/meshes")):
        base = next((r["median_us"] for r in rows if r["solver"] == name and "median_us" in r),
                    None)
        for r in rows:
            if base and "median_us" in r:
                r[f"ratio_to_{key}"] = r["median_us"] / base
    return rows


# ------------------------------------------------------------------- plot
def plot_bench(report: dict[str, Any], path: str | Path, dpi: int = 90) -> Path:
    """The three scaling sweeps (log–log) and the Panda figures in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(13.0, 3.4))
    panda = report.get("panda") or {}
    ax = axes[0]
    rows = [r for r in panda.get("results", []) if "median_us" in r]
    if rows:
        names = [r["name"] for r in rows]
        y = np.arange(len(rows))
        ax.barh(y, [r["median_us"] for r in rows], color="#4c72b0")
        ax.errorbar([r["p99_us"] for r in rows], y, fmt="|", color="k", ms=10,
                    label="p99")
        ax.set_yticks(y, names, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("µs per cycle (median, p99)", fontsize=8)
        ax.legend(fontsize=7)
    ax.set_title("Panda cycle (QP issue benchmark)", fontsize=9)
    specs = [("dof", "dof", "joints (planar chain)"),
             ("points", "points", "obstacle avoidance points (Panda)"),
             ("cloud", "points", "point-cloud size (Panda, hard avoidance)")]
    for ax, (part, xkey, label) in zip(axes[1:], specs, strict=True):
        data = [r for r in report.get(part) or [] if "median_us" in r]
        for solver in dict.fromkeys(r["solver"] for r in data):
            rs = sorted((r for r in data if r["solver"] == solver), key=lambda r: r[xkey])
            ax.loglog([r[xkey] for r in rs], [r["median_us"] for r in rs], "o-", ms=3,
                      lw=1.2, label=solver)
        xs = sorted({r[xkey] for r in data})
        if xs and part != "cloud":
            from matplotlib.ticker import NullFormatter

            ax.set_xticks(xs, [str(x) for x in xs])
            ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel(label, fontsize=8)
        ax.set_ylabel("median µs per cycle", fontsize=8)
        ax.set_title(f"cycle time vs {label.split(' (')[0]}", fontsize=9)
        if data:
            ax.legend(fontsize=6)
    for ax in axes:
        ax.grid(alpha=0.3, which="both")
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    path = Path(path)
    save_png(fig, path, dpi)
    return path


# -------------------------------------------------------------------- CLI
def _cpu_ratio(r: dict[str, Any]) -> str:
    """`` cpu p99/med X.XX`` of a row timed in thread CPU time too, else empty."""
    if "cpu_p99_us" not in r or not r.get("cpu_median_us"):
        return ""
    return f"  cpu p99/med {r['cpu_p99_us'] / r['cpu_median_us']:4.2f}"


def _print_p99(report: dict[str, Any]) -> None:
    """The issue's p99 goal (p99 <= 2x median) for the headline rows: wall and CPU time."""
    rows = [(r["name"], r) for r in (report.get("panda") or {}).get("results", [])]
    rows += [(f"cloud {r['solver']} {r['points']}", r) for r in report.get("cloud") or []
             if str(r.get("solver", "")).startswith("boom")]
    rows += [(f"selfcol {r['solver']}", r) for r in report.get("selfcol") or []]
    rows = [(n, r) for n, r in rows if "median_us" in r and r["median_us"] > 0]
    if not rows:
        return
    print("\n[p99 / median] wall clock; the thread's CPU time (the host's preemption of "
          "the process left out); the per-cycle minimum over the rounds (the host's share "
          "left out: bench_qp.minimum_over_rounds)")
    for name, r in rows:
        cpu = (f"{r['cpu_p99_us'] / r['cpu_median_us']:6.2f}" if r.get("cpu_median_us")
               else f"{'-':>6}")
        low = (f"{r['min_rounds_p99_us'] / r['min_rounds_median_us']:6.2f} "
               f"({r['min_rounds']} rounds)" if r.get("min_rounds_median_us") else "-")
        print(f"  {name:<28} wall {r['p99_us'] / r['median_us']:6.2f}   cpu {cpu}   "
              f"min over rounds {low}")


def _print_table(report: dict[str, Any]) -> None:
    mach = report["machine"]
    print(f"taskqp bench — {mach['cpu']}, {mach['cores']} cores, pinned to core "
          f"{report['core']}; medians (p99) in µs per cycle")
    panda = report.get("panda")
    if panda:
        print("\n[panda] " + panda.get("problem", ""))
        for r in panda.get("results", []):
            if "median_us" in r:
                print(f"  {r['name']:<17}{r['median_us']:9.1f} ({r['p99_us']:7.1f})  "
                      f"× taskqp {r.get('ratio_to_taskqp', float('nan')):5.2f}  "
                      f"× pink {r.get('ratio_to_pink', float('nan')):5.2f}  "
                      f"× roboplan {r.get('ratio_to_roboplan', float('nan')):5.2f}"
                      f"{_cpu_ratio(r)}")
            else:
                print(f"  {r['name']:<17}{r.get('error', '')}")
        st = panda.get("set_target")
        if st:
            print(f"  PoseTask.set_target alone {st['median_us']:.2f} µs a call "
                  f"(p99 {st['p99_us']:.2f}; batches of {st['batch']})")
    for part, key in (("dof", "dof"), ("points", "points"), ("cloud", "points")):
        rows = report.get(part)
        if not rows:
            continue
        print(f"\n[{part}]")
        solvers = list(dict.fromkeys(r["solver"] for r in rows))
        xs = list(dict.fromkeys(r[key] for r in rows))
        print(f"  {key:>9}" + "".join(f"{s:>20}" for s in solvers))
        for x in xs:
            cells = []
            for s in solvers:
                r = next((r for r in rows if r[key] == x and r["solver"] == s), None)
                if r is None:
                    cells.append(f"{'':>20}")
                elif "median_us" in r:
                    cells.append(f"{r['median_us']:>11.1f} ({r['p99_us']:>6.0f})")
                else:
                    cells.append(f"{'error':>20}")
            print(f"  {x:>9}" + "".join(cells))
    selfcol = report.get("selfcol")
    if selfcol:
        print("\n[selfcol] Panda self-collision (hand folded back past the shoulder), "
              f"{selfcol[0].get('shape_pairs', '?')} capsule pairs, whole loops in turn, "
              "best round (roboplan/meshes: one round, on the URDF's STL meshes)")
        for r in selfcol:
            if "median_us" in r:
                print(f"  {r['solver']:<17}{r['median_us']:9.1f} ({r['p99_us']:7.1f})  "
                      f"× pink {r.get('ratio_to_pink', float('nan')):<6.3g} "
                      f"× roboplan {r.get('ratio_to_roboplan', float('nan')):<6.3g} "
                      f"× roboplan/meshes {r.get('ratio_to_roboplan_meshes', float('nan')):<6.3g} "
                      f"min clearance {r['min_clearance_mm']:.1f} mm, "
                      f"final error {r['final_error_mm']:.1f} mm")
            else:
                print(f"  {r['solver']:<17}{r.get('error', '')}")
    _print_p99(report)


#: What ``taskqp bench --out`` writes.
OUTPUTS = ("bench.json", "bench.png")


def previous_outputs(folder: Path) -> list[str] | None:
    """The files of a ``taskqp bench`` output in ``folder`` written before manifests
    (a bench.json with a machine description and the pinned core), or None."""
    try:
        data = json.loads((folder / "bench.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or "machine" not in data or "core" not in data:
        return None
    return list(OUTPUTS)


def bench_main(argv: Sequence[str] | None = None) -> int:
    """``taskqp bench [--json] [--out DIR] [--quick] [--only PARTS]``; returns the exit code."""
    p = argparse.ArgumentParser(prog="taskqp bench", description=__doc__.splitlines()[0])
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--out", default=None, help="write bench.json and bench.png to this folder")
    p.add_argument("--force", action="store_true",
                   help="write into a non-empty --out that holds no previous bench output")
    p.add_argument("--only", default=",".join(PARTS),
                   help=f"comma-separated subset of {','.join(PARTS)}")
    p.add_argument("--cycles", type=int, default=3000, help="Panda benchmark cycles")
    p.add_argument("--scaling-cycles", type=int, default=400, help="cycles per scaling point")
    p.add_argument("--repeats", type=int, default=3,
                   help="interleaved rounds of the panda, selfcol and drill-boom rows (the "
                   "best kept, and the per-cycle minimum over them; default 3)")
    p.add_argument("--quick", action="store_true",
                   help="few cycles and sizes (a smoke test, not a measurement)")
    p.add_argument("--core", type=int, default=None, help="CPU to pin to (default: the last)")
    args = p.parse_args(None if argv is None else list(argv))
    parts = [s.strip() for s in args.only.split(",") if s.strip()]
    for part in parts:
        if part not in PARTS:
            p.error(f"--only: unknown part {part!r} (choose from {', '.join(PARTS)})")
    return guarded(lambda: _bench(args, parts))


def _bench(args: argparse.Namespace, parts: list[str]) -> int:
    check_number("--cycles", args.cycles, low=1)
    check_number("--scaling-cycles", args.scaling_cycles, low=1)
    check_number("--repeats", args.repeats, low=1)
    saved = cpu_affinity()
    if args.core is not None and saved is not None and args.core not in saved:
        raise InputError(f"--core {args.core}: not a CPU this process may run on (usable: "
                         f"{', '.join(map(str, saved))})")
    out = None if args.out is None else OutputDir(args.out, "bench", force=args.force,
                                                  recognise=previous_outputs, forced=OUTPUTS)
    core = args.core if args.core is not None else (saved[-1] if saved else None)
    quick = args.quick
    sc = 60 if quick else args.scaling_cycles
    warm = 10 if quick else 50
    report: dict[str, Any] = {"machine": machine_description(), "core": core,
                              "note": "one core, noisy shared VM: compare ratios within this "
                                      "run, not absolute figures across runs"}
    t0 = time.perf_counter()
    wanted = [p for p in ("panda", "dof", "points", "cloud", "selfcol") if p in parts]
    with StdoutToStderr(args.json), Progress(len(wanted), "taskqp bench", unit="parts",
                                             enabled=False if args.json else None) as bar:
        try:
            if core is not None and saved is not None:
                pin_to_cores({core})
            if "panda" in parts:
                try:
                    report["panda"] = bench_panda(200 if quick else args.cycles,
                                                  50 if quick else 200, core,
                                                  repeats=1 if quick else args.repeats)
                except (InputError, ImportError) as exc:
                    report["panda"] = {"error": str(exc)}
                bar.advance()
            if "dof" in parts:
                report["dof"] = bench_dof((3, 10) if quick else DOFS, sc, warm)
                bar.advance()
            if "points" in parts:
                report["points"] = bench_points((1, 10) if quick else POINTS, sc, warm)
                bar.advance()
            if "cloud" in parts:
                report["cloud"] = bench_cloud((1000,) if quick else CLOUDS, max(30, sc // 2),
                                              warm, repeats=1 if quick else args.repeats)
                bar.advance()
            if "selfcol" in parts:
                report["selfcol"] = bench_self_collision(
                    60 if quick else 2 * args.scaling_cycles, warm,
                    meshes=not quick, repeats=1 if quick else args.repeats)
                bar.advance()
        finally:
            if saved is not None:
                pin_to_cores(set(saved))
        report["wall_s"] = time.perf_counter() - t0
        report = jsonable(report)
        if out is not None:
            out.clear()
            (out.path / "bench.json").write_text(json.dumps(report, indent=1))
            plot_bench(report, out.path / "bench.png")
            out.commit([out.path / name for name in OUTPUTS])
    if args.json:
        print(json.dumps(report), flush=True)
    else:
        _print_table(report)
        if out is not None:
            print(f"\nwrote {out.path / 'bench.json'} and {out.path / 'bench.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(bench_main())

