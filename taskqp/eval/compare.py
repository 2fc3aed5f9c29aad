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
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import io
import json
import math
import os
import platform
import sys
import time
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from taskqp.errors import InputError, NotApplicableError, TaskqpError
from taskqp.eval.peers import (
    MinkController,
    PeerUnavailableError,
    PeerUnsupportedError,
    PinkController,
    flatten_weights,
    peer_available,
)
from taskqp.jsonable import jsonable
from taskqp.sim.scenario import PathFollower, Scenario, Waypoints, load_scenario
from taskqp.sim.simulate import simulate
from taskqp.spatial import rotate_quaternion
from taskqp.tasks.pose import PoseTask

__all__ = [
    "DEFAULT_SOLVERS",
    "SOLVERS",
    "NotApplicableError",
    "SolverSpec",
    "compare_main",
    "default_task_files",
    "make_controller",
    "randomise",
    "run_one",
    "sweep",
    "trajectory_metrics",
    "write_report",
]

PRIORITY_WEIGHT = 1e-4  #: weight factor per priority level for the weighted variants


# ---------------------------------------------------------------- variants
def _avoidance_tasks(scen: Scenario) -> list[Any]:
    from taskqp.tasks.avoidance import ObstacleAvoidance

    return [t for t in scen.tasks if isinstance(t, ObstacleAvoidance)]


def _set_hard(scen: Scenario, hard: bool) -> None:
    for t in _avoidance_tasks(scen):
        t.hard = hard


def _flatten(scen: Scenario, priority_weight: float) -> None:
    weights = flatten_weights(scen.tasks, priority_weight)
    for t in scen.tasks:
        if id(t) in weights:
            t.weight = weights[id(t)]
            t.priority = 0


def _build_reference(scen: Scenario, law: str) -> Any:
    _set_hard(scen, False)
    return scen.controller("reference", law=law)


def _build_qp(scen: Scenario, mode: str, priority_weight: float) -> Any:
    if mode == "hard":
        if not _avoidance_tasks(scen):
            raise NotApplicableError("no obstacle avoidance task (same as qp-strict)")
        _set_hard(scen, True)
    else:
        _set_hard(scen, False)
    if mode == "weighted":
        _flatten(scen, priority_weight)
    return scen.controller("qp")


def _build_peer(scen: Scenario, peer: str, backend: str, priority_weight: float) -> Any:
    cls = PinkController if peer == "pink" else MinkController
    try:
        return cls(scen, solver=backend, priority_weight=priority_weight)
    except PeerUnsupportedError as exc:
        raise NotApplicableError(str(exc)) from None


@dataclass(frozen=True)
class SolverSpec:
    """A named solver variant: ``build(scenario, priority_weight) -> controller``."""

    name: str
    description: str
    build: Callable[[Scenario, float], Any]
    peer: str | None = None


SOLVERS: dict[str, SolverSpec] = {
    "reference": SolverSpec("reference", "Eq. 3.18 (closed form, damped)",
                            lambda s, pw: _build_reference(s, "eq318")),
    "reference-tp": SolverSpec("reference-tp", "classical task-priority form (closed form)",
                               lambda s, pw: _build_reference(s, "task_priority")),
    "qp-weighted": SolverSpec("qp-weighted", "QP, one level, priorities as weights",
                              lambda s, pw: _build_qp(s, "weighted", pw)),
    "qp-strict": SolverSpec("qp-strict", "QP, strict priorities (cascade)",
                            lambda s, pw: _build_qp(s, "strict", pw)),
    "qp-hard": SolverSpec("qp-hard", "QP, strict priorities, hard obstacle constraints",
                          lambda s, pw: _build_qp(s, "hard", pw)),
    "pink": SolverSpec("pink", "pink.solve_ik (daqp), SelfCollisionBarrier",
                       lambda s, pw: _build_peer(s, "pink", "daqp", pw), peer="pink"),
    "mink": SolverSpec("mink", "mink.solve_ik (daqp), CollisionAvoidanceLimit",
                       lambda s, pw: _build_peer(s, "mink", "daqp", pw), peer="mink"),
}

DEFAULT_SOLVERS = tuple(SOLVERS)


def solver_spec(name: str) -> SolverSpec:
    """The spec of ``name``; ``pink:<backend>`` / ``mink:<backend>`` pick the QP back-end."""
    if name in SOLVERS:
        return SOLVERS[name]
    peer, _, backend = name.partition(":")
    if peer in ("pink", "mink") and backend:
        return SolverSpec(name, f"{peer}.solve_ik ({backend})",
                          lambda s, pw: _build_peer(s, peer, backend, pw), peer=peer)
    raise InputError(f"solver {name!r}: expected one of {', '.join(SOLVERS)} "
                     "(or pink:<qp backend>, mink:<qp backend>)")


def make_controller(name: str, scenario: Scenario, *,
                    priority_weight: float = PRIORITY_WEIGHT) -> Any:
    """The controller of solver variant ``name`` for ``scenario`` (mutates its tasks).

    Raises :class:`NotApplicableError` or :class:`taskqp.eval.peers.PeerUnavailableError`.
    """
    return solver_spec(name).build(scenario, priority_weight)


# ------------------------------------------------------------ randomising
def _ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    v = rng.normal(size=3)
    n = float(np.linalg.norm(v))
    v = v / n if n > 0 else np.zeros(3)
    return v * radius * rng.uniform() ** (1.0 / 3.0)


def _range_projector(J: np.ndarray) -> np.ndarray:
    """Orthogonal projector onto the column space of J (3, nv) — the directions a frame can move."""
    U, sv, _ = np.linalg.svd(J, full_matrices=False)
    keep = sv > 1e-6 * max(float(sv[0]) if sv.size else 0.0, 1e-12)
    Uk = U[:, keep]
    return Uk @ Uk.T


def _scenario_obstacles(scen: Scenario) -> list[Any]:
    out: list[Any] = []
    seen: set[int] = set()
    for o in [*scen.obstacles, *(o for t in _avoidance_tasks(scen) for o in t.obstacles)]:
        if id(o) not in seen:
            seen.add(id(o))
            out.append(o)
    return out


def _offset_obstacle(obstacle: Any, delta: np.ndarray) -> None:
    """Shift the obstacle by ``delta`` now and in every later ``set_pose``."""
    set_pose = type(obstacle).set_pose

    def shifted(position: Any, quaternion: Any = None) -> None:
        set_pose(obstacle, np.asarray(position, dtype=float) + delta, quaternion)

    obstacle.set_pose = shifted
    set_pose(obstacle, obstacle.position + delta, None)


def _start_clearance(scen: Scenario, q: np.ndarray) -> float:
    tasks = _avoidance_tasks(scen)
    if not tasks:
        return math.inf
    robot = scen.robot
    robot.update(q)
    out = math.inf
    for t in tasks:
        t.bind(robot)
        assert t.query is not None
        out = min(out, float(t.query.compute(robot).clearance))
    return out


def randomise(
    scen: Scenario,
    seed: int,
    run: int,
    *,
    key: str = "",
    q0_spread: float = 0.1,
    goal_shift: float = 0.05,
    goal_rotation: float = 0.05,
    obstacle_shift: float = 0.05,
) -> dict[str, Any]:
    """Perturb a fresh scenario in place (run 0: unchanged); returns what was done.

    See the module docstring. ``key`` (the file name) enters the seed, so two
    files with the same seed get different variants.
    """
    if run == 0:
        return {"nominal": True}
    from taskqp.geometry.obstacles import Plane

    rng = np.random.default_rng([int(seed), int(run), zlib.crc32(key.encode())])
    info: dict[str, Any] = {"nominal": False}
    robot = scen.robot
    q_nominal = np.array(scen.q0, dtype=float)
    shifts = []
    robot.update(q_nominal)
    # the directions the robot's links can move in (a planar arm's plane)
    J_all = np.hstack([robot.point_jacobians(None, [j], robot.data.oMi[j].translation)[0]
                       for j in range(1, robot.model.njoints)])
    workspace = _range_projector(J_all)
    for o in _scenario_obstacles(scen):
        d = workspace @ _ball(rng, obstacle_shift)
        if isinstance(o, Plane):
            continue
        _offset_obstacle(o, d)
        shifts.append([round(float(v), 5) for v in d])
    info["obstacle_shifts"] = shifts
    # goals: callbacks first (they own their tasks' targets), then fixed targets
    driven: set[int] = set()

    def shift_for(task: PoseTask) -> tuple[np.ndarray, np.ndarray]:
        J = robot.frame_jacobian(q_nominal, task.frame or robot.ee_frame)
        d = _range_projector(J[:3]) @ _ball(rng, goal_shift)
        phi = _range_projector(J[3:]) @ _ball(rng, goal_rotation)
        return d, phi

    goal_shifts = []
    for cb in scen.callbacks:
        if isinstance(cb, Waypoints):
            task = cb.task
            new = []
            for p, quat in cb.targets:
                d, phi = shift_for(task)
                new.append((p + d, None if quat is None else rotate_quaternion(quat, phi)))
                goal_shifts.append(float(np.linalg.norm(d)))
            cb.targets = new
            if cb.index < len(new):
                task.set_target(*new[cb.index])
            driven.add(id(task))
        elif isinstance(cb, PathFollower):
            d, _ = shift_for(cb.task)
            path = cb.path

            def moved(t: float, path: Callable[..., Any] = path, d: np.ndarray = d) -> Any:
                out = path(t)
                return (np.asarray(out[0], dtype=float) + d, *out[1:])

            cb.path = moved
            goal_shifts.append(float(np.linalg.norm(d)))
            driven.add(id(cb.task))
    for task in scen.tasks:
        if isinstance(task, PoseTask) and id(task) not in driven:
            d, phi = shift_for(task)
            quat = None if task.quaternion is None else rotate_quaternion(task.quaternion, phi)
            task.set_target(task.position + d, quat)
            goal_shifts.append(float(np.linalg.norm(d)))
    info["goal_shifts"] = [round(v, 5) for v in goal_shifts]
    # start configuration, collision-free
    lo, hi = robot.lower, robot.upper
    finite = np.isfinite(lo) & np.isfinite(hi)
    half = np.where(finite, 0.5 * (hi - lo), np.pi)
    inner_lo = np.where(finite, lo + 0.02 * (hi - lo), -np.inf)
    inner_hi = np.where(finite, hi - 0.02 * (hi - lo), np.inf)
    # start collision-free and outside the security distance of the damper
    margin = max([scen.clearance_margin or 0.0, *(t.rho_s for t in _avoidance_tasks(scen))])
    q0 = q_nominal
    for _ in range(30):
        cand = np.clip(q_nominal + rng.uniform(-1, 1, robot.nq) * q0_spread * half,
                       inner_lo, inner_hi)
        if _start_clearance(scen, cand) > margin:
            q0 = cand
            break
    else:
        info["q0_note"] = "no collision-free perturbed start found: nominal start kept"
    scen.q0 = q0
    info["q0"] = [round(float(v), 6) for v in q0]
    return info


# ----------------------------------------------------------------- metrics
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


# -------------------------------------------------------------------- runs
def _decimate(log: dict[str, np.ndarray], max_points: int) -> dict[str, list[Any]]:
    n = len(log["t"])
    step = max(1, math.ceil(n / max_points))
    keys = ("t", "q", "position_error", "orientation_error", "clearance")
    out: dict[str, Any] = {k: np.asarray(log[k])[::step].tolist() for k in keys}
    out["cycle_us"] = np.asarray(log["cycle_us"]).tolist()
    return jsonable(out)


_SIM_KEYS = ("reached", "time_to_reach", "final_position_error", "final_orientation_error",
             "fallbacks", "waypoints_reached", "waypoints_total", "statuses")


def run_one(job: dict[str, Any]) -> dict[str, Any]:
    """Run one (file, run, solver) job; never raises (errors are reported in the result).

    ``job`` keys: ``file``, ``run``, ``solver``, ``seed`` and optionally
    ``duration``, ``dt``, ``keep_log`` (bool), ``randomise`` (dict of
    :func:`randomise` magnitudes), ``priority_weight``.
    """
    path = Path(job["file"])
    row: dict[str, Any] = {"file": path.name, "run": int(job["run"]), "solver": job["solver"],
                           "seed": int(job["seed"]), "status": "ok", "reason": ""}
    t_wall = time.perf_counter()
    try:
        scen = load_scenario(path)()
        row.update(scenario=scen.name, robot=scen.robot.name, description=scen.description)
        row["variant"] = randomise(scen, job["seed"], job["run"], key=path.name,
                                   **job.get("randomise", {}))
        ctrl = make_controller(job["solver"], scen,
                               priority_weight=job.get("priority_weight", PRIORITY_WEIGHT))
        row["solver_name"] = str(getattr(ctrl, "solver_name", job["solver"]))
        duration = job.get("duration") or scen.duration
        dt = job.get("dt") or scen.dt
        res = simulate(ctrl, scen.q0, duration, dt, scen.callbacks,
                       position_tolerance=scen.position_tolerance,
                       orientation_tolerance=scen.orientation_tolerance)
        follower = next((cb for cb in scen.callbacks if isinstance(cb, PathFollower)), None)
        robot = scen.robot
        metrics = {k: res.metrics[k] for k in _SIM_KEYS if k in res.metrics}
        metrics.update(trajectory_metrics(res.log, lower=robot.lower, upper=robot.upper,
                                          velocity_limit=robot.velocity_limit, dt=dt,
                                          settle=None if follower is None else follower.settle))
        metrics["duration"] = float(duration)
        metrics["dt"] = float(dt)
        row["metrics"] = jsonable(metrics)
        if job.get("keep_log"):
            row["log"] = _decimate(res.log, 1500)
            row["log"]["lower"] = jsonable(robot.lower)
            row["log"]["upper"] = jsonable(robot.upper)
    except NotApplicableError as exc:
        row.update(status="n/a", reason=str(exc))
    except PeerUnavailableError as exc:
        row.update(status="unavailable", reason=str(exc))
    except Exception as exc:
        row.update(status="error", reason=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = time.perf_counter() - t_wall
    return row


# ------------------------------------------------------------------ sweeps
class _Progress:
    """A small progress bar on stderr (tqdm is used when installed)."""

    def __init__(self, total: int, enabled: bool = True, stream: Any = None) -> None:
        self.total, self.done, self.enabled = total, 0, enabled and total > 0
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self._tqdm: Any = None
        self._last = -1.0
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        if self.enabled:
            try:
                from tqdm import tqdm  # type: ignore[import-untyped]

                self._tqdm = tqdm(total=total, file=self.stream, unit="run", desc="compare")
            except ImportError:
                pass

    def update(self, label: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        if self._tqdm is not None:
            self._tqdm.set_postfix_str(label[:40])
            self._tqdm.update(1)
            return
        elapsed = time.perf_counter() - self.t0
        frac = self.done / self.total
        if not self._tty and self.done < self.total and frac - self._last < 0.1:
            return
        self._last = frac
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        bar = "#" * int(24 * frac) + "-" * (24 - int(24 * frac))
        text = (f"compare [{bar}] {self.done}/{self.total}  {elapsed:5.0f} s elapsed, "
                f"ETA {eta:4.0f} s  {label[:40]}")
        if self._tty:
            self.stream.write("\r" + text.ljust(100))
            if self.done == self.total:
                self.stream.write("\n")
        else:
            self.stream.write(text + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self._tqdm is not None:
            self._tqdm.close()


def _init_worker(counter: Any, cores: list[int]) -> None:
    """Pin this worker to its own core (round robin) and keep BLAS single-threaded."""
    with counter.get_lock():
        k = counter.value
        counter.value += 1
    if cores and hasattr(os, "sched_setaffinity"):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, {cores[k % len(cores)]})


def default_task_files() -> list[Path]:
    """Every ``*.py`` in the repository's ``tasks/`` folder (run from a checkout)."""
    here = Path(__file__).resolve().parents[2] / "tasks"
    cwd = Path.cwd() / "tasks"
    folder = cwd if cwd.is_dir() else here
    return sorted(p for p in folder.glob("*.py") if not p.name.startswith("_"))


def sweep(
    files: Sequence[str | Path],
    solvers: Sequence[str] = DEFAULT_SOLVERS,
    *,
    runs: int = 1,
    seed: int = 0,
    workers: int = 1,
    duration: float | None = None,
    dt: float | None = None,
    randomise_options: dict[str, float] | None = None,
    priority_weight: float = PRIORITY_WEIGHT,
    progress: bool = True,
) -> list[dict[str, Any]]:
    """Run every (file, run, solver) job; results in job order (see :func:`run_one`)."""
    if runs < 1:
        raise InputError(f"runs: expected >= 1, got {runs}")
    for name in solvers:
        solver_spec(name)
    jobs = [
        {"file": str(Path(f).resolve()), "run": r, "solver": s, "seed": seed,
         "duration": duration, "dt": dt, "keep_log": r == 0,
         "randomise": dict(randomise_options or {}), "priority_weight": priority_weight}
        for f in files for r in range(runs) for s in solvers
    ]
    # peers that are missing: no process needs to try
    missing: dict[str, str] = {}
    for name in solvers:
        peer = solver_spec(name).peer
        if peer and peer not in missing:
            ok, why = peer_available(peer)
            if not ok:
                missing[peer] = why
    bar = _Progress(len(jobs), progress)
    results: list[dict[str, Any] | None] = [None] * len(jobs)
    todo = []
    for i, job in enumerate(jobs):
        peer = solver_spec(job["solver"]).peer
        if peer in missing:
            results[i] = {"file": Path(job["file"]).name, "run": job["run"],
                          "solver": job["solver"], "seed": seed, "status": "unavailable",
                          "reason": missing[peer]}
            bar.update(job["solver"])
        else:
            todo.append(i)
    try:
        if workers <= 1 or len(todo) <= 1:
            for i in todo:
                results[i] = run_one(jobs[i])
                bar.update(f"{Path(jobs[i]['file']).stem} {jobs[i]['solver']}")
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
            if workers > len(cores):
                cores = []
            counter = ctx.Value("i", 0)
            for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
                os.environ.setdefault(var, "1")
            with ProcessPoolExecutor(max_workers=workers, mp_context=ctx,
                                     initializer=_init_worker,
                                     initargs=(counter, cores)) as pool:
                futures = {pool.submit(run_one, jobs[i]): i for i in todo}
                for fut in as_completed(futures):
                    i = futures[fut]
                    try:
                        results[i] = fut.result()
                    except Exception as exc:  # a crashed worker
                        results[i] = {"file": Path(jobs[i]["file"]).name, "run": jobs[i]["run"],
                                      "solver": jobs[i]["solver"], "seed": seed,
                                      "status": "error", "reason": f"worker failed: {exc!r}"}
                    bar.update(f"{Path(jobs[i]['file']).stem} {jobs[i]['solver']}")
    finally:
        bar.close()
    return [r for r in results if r is not None]


# ------------------------------------------------------------------ report
def machine_description() -> dict[str, Any]:
    """CPU model, cores, OS and the versions of the numerical packages."""
    from importlib import metadata

    cpu = platform.processor() or "?"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions: dict[str, str | None] = {}
    for dist in ("numpy", "scipy", "pin", "coal", "proxsuite", "qpsolvers", "daqp", "pin-pink",
                 "mink", "mujoco", "matplotlib", "taskqp"):
        try:
            versions[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            versions[dist] = None
    try:
        load = list(os.getloadavg())
    except OSError:
        load = None
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "affinity": sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "versions": versions,
        "loadavg": load,
        "date": time.strftime("%Y-%m-%d %H:%M:%S %Z"),
    }


def _fmt(value: Any, scale: float = 1.0, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    v = float(value) * scale
    if v == 0:
        return "0"
    if abs(v) >= 1000:
        return f"{v:.0f}"
    return f"{v:.{digits}g}"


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


_COLORS = {"reference": "#1f77b4", "reference-tp": "#17becf", "qp-weighted": "#bcbd22",
           "qp-strict": "#2ca02c", "qp-hard": "#d62728", "pink": "#9467bd", "mink": "#ff7f0e"}


def _color(solver: str, i: int) -> str:
    import matplotlib

    return _COLORS.get(solver, matplotlib.colormaps["tab10"](i % 10))


def _plot_file(stem: str, logs: dict[str, dict[str, Any]], robot_limits: tuple[Any, Any] | None,
               folder: Path, dpi: int) -> list[str]:
    """Task error and clearance over time, and joint trajectories, of run 0."""
    import matplotlib.pyplot as plt

    written = []
    have_ori = any(np.isfinite(np.asarray(lg["orientation_error"], dtype=float)).any()
                   for lg in logs.values())
    have_clear = any(np.isfinite(np.asarray(lg["clearance"], dtype=float)).any()
                     for lg in logs.values())
    panels = 1 + int(have_ori) + int(have_clear)
    fig, axes = plt.subplots(panels, 1, figsize=(7.5, 1.9 * panels + 0.6), sharex=True,
                             squeeze=False)
    ax_list = list(axes[:, 0])
    for i, (solver, lg) in enumerate(logs.items()):
        t = np.asarray(lg["t"], dtype=float)
        kw = {"color": _color(solver, i), "lw": 1.0, "label": solver}
        ax_list[0].semilogy(t, np.maximum(np.asarray(lg["position_error"], dtype=float), 1e-7),
                            **kw)
        k = 1
        if have_ori:
            ax_list[k].semilogy(t, np.maximum(np.asarray(lg["orientation_error"], dtype=float),
                                              1e-7), **kw)
            k += 1
        if have_clear:
            ax_list[k].plot(t, 1e3 * np.asarray(lg["clearance"], dtype=float), **kw)
    ax_list[0].set_ylabel("position error [m]")
    k = 1
    if have_ori:
        ax_list[k].set_ylabel("orientation error [rad]")
        k += 1
    if have_clear:
        ax_list[k].axhline(0.0, color="k", lw=0.8)
        ax_list[k].set_ylabel("clearance [mm]")
        # the interesting part is near the obstacles: cap at twice the start clearance
        starts = [float(lg["clearance"][0]) for lg in logs.values()
                  if len(lg["clearance"]) and lg["clearance"][0] is not None
                  and math.isfinite(float(lg["clearance"][0]))]
        lows = [float(np.nanmin(np.asarray(lg["clearance"], dtype=float)))
                for lg in logs.values()
                if np.isfinite(np.asarray(lg["clearance"], dtype=float)).any()]
        if starts and lows:
            ax_list[k].set_ylim(min(0.0, 1.1e3 * min(lows)) - 5.0, 2e3 * max(starts))
    ax_list[-1].set_xlabel("t [s]")
    ax_list[0].legend(fontsize=7, ncol=4, loc="upper right")
    ax_list[0].set_title(f"{stem}: task error and clearance (nominal run)", fontsize=9)
    for ax in ax_list:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
    fig.tight_layout()
    name = f"{stem}_errors.png"
    _save(fig, folder / name, dpi)
    written.append(name)
    # joints, normalised to their limits (0 = lower, 1 = upper)
    n = len(logs)
    cols = min(n, 4)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(1.9 * cols + 0.6, 1.6 * rows + 0.5),
                             sharex=True, sharey=True, squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (solver, lg) in zip(axes.flat, logs.items(), strict=False):
        t = np.asarray(lg["t"], dtype=float)
        q = np.asarray(lg["q"], dtype=float)
        if robot_limits is not None:
            lo, hi = (np.asarray(a, dtype=float) for a in robot_limits)
            span = np.where(np.isfinite(hi - lo) & (hi > lo), hi - lo, 1.0)
            q = (q - np.where(np.isfinite(lo), lo, 0.0)) / span
            ax.axhline(0.0, color="k", lw=0.6)
            ax.axhline(1.0, color="k", lw=0.6)
        ax.plot(t, q, lw=0.8)
        ax.set_title(solver, fontsize=8)
        ax.tick_params(labelsize=6)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{stem}: joints (0 = lower limit, 1 = upper limit), nominal run", fontsize=9)
    fig.supxlabel("t [s]", fontsize=8)
    fig.tight_layout()
    name = f"{stem}_joints.png"
    _save(fig, folder / name, dpi)
    written.append(name)
    return written


def _save(fig: Any, path: Path, dpi: int) -> None:
    """Save a figure as a small PNG (palette-quantised when Pillow is there)."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, dpi=dpi, format="png")
    plt.close(fig)
    try:
        from PIL import Image

        buf.seek(0)
        with Image.open(buf) as img:
            img.convert("RGB").quantize(colors=96).save(path, optimize=True)
    except ImportError:
        path.write_bytes(buf.getvalue())


def _plot_cycles(per_file: dict[str, dict[str, list[float]]], folder: Path, dpi: int) -> str:
    import matplotlib.pyplot as plt

    n = len(per_file)
    cols = 1 if n == 1 else 2
    rows = math.ceil(n / cols)
    height = max(len(v) for v in per_file.values())
    fig, axes = plt.subplots(rows, cols, figsize=(5.2 * cols, rows * (0.28 * height + 0.9)),
                             squeeze=False)
    for ax in axes.flat[n:]:
        ax.set_visible(False)
    for ax, (stem, data) in zip(axes.flat, per_file.items(), strict=False):
        labels = list(data)
        ax.boxplot([np.asarray(data[k], dtype=float) for k in labels], orientation="horizontal",
                   whis=(1, 99), showfliers=False, widths=0.6)
        ax.set_yticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_xscale("log")
        ax.set_title(f"{stem}: cycle time [µs]", fontsize=8)
        ax.tick_params(axis="x", labelsize=7)
        ax.grid(alpha=0.3, axis="x", which="both")
    fig.suptitle("cycle time per solver, nominal runs (box 25–75 %, whiskers 1–99 %)",
                 fontsize=9)
    fig.tight_layout()
    name = "cycle_times.png"
    _save(fig, folder / name, dpi)
    return name


_COLUMNS = [
    ("reached", "reached"),
    ("time_to_reach", "time to reach [s]"),
    ("final_position_error", "final pos. err [mm]"),
    ("final_orientation_error", "final ori. err [mrad]"),
    ("tracking_error_rms", "tracking RMS [mm]"),
    ("min_clearance", "min clearance [mm]"),
    ("collisions", "collisions runs (cycles)"),
    ("violation_runs", "joint-limit viol. runs"),
    ("qdot_peak", "q̇ peak"),
    ("jerk_rms", "jerk RMS"),
    ("cycle_us_median", "cycle median [µs]"),
    ("cycle_us_p99", "cycle p99 [µs]"),
]


def _table_row(solver: str, s: dict[str, Any], runs: int) -> list[str]:
    cells = [solver]
    for key, _ in _COLUMNS:
        if key == "reached":
            text = f"{s['reached']}/{s['runs']}"
            if "waypoints" in s:
                text += f" (wp {s['waypoints']})"
        elif key == "collisions":
            text = f"{s['collision_runs']}/{s['runs']} ({s['collision_cycles']})"
        elif key == "violation_runs":
            text = f"{s['violation_runs']}/{s['runs']}"
        elif key in ("final_position_error", "final_orientation_error", "tracking_error_rms",
                     "min_clearance"):
            text = _fmt(s.get(key), 1e3)
        elif key in ("cycle_us_median", "cycle_us_p99"):
            text = _fmt(s.get(key), 1.0, 3)
        else:
            text = _fmt(s.get(key))
        cells.append(text)
    return cells


def write_report(
    results: list[dict[str, Any]],
    out: str | Path,
    *,
    meta: dict[str, Any] | None = None,
    plots: bool = True,
    dpi: int = 80,
) -> Path:
    """Write ``report.md``, ``plots/*.png``, ``results.json`` and ``results.csv`` to ``out``."""
    out = Path(out)
    plot_dir = out / "plots"
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(meta or {})
    meta.setdefault("machine", machine_description())
    files = list(dict.fromkeys(r["file"] for r in results))
    solvers = list(dict.fromkeys(r["solver"] for r in results))
    # raw results (logs go to the plots, not to the JSON)
    slim = [{k: v for k, v in r.items() if k != "log"} for r in results]
    (out / "results.json").write_text(json.dumps(jsonable({"meta": meta, "runs": slim}),
                                                 indent=1))
    keys: list[str] = []
    for r in slim:
        for k in r.get("metrics", {}):
            if k not in keys and k != "statuses":
                keys.append(k)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["file", "run", "solver", "status", "reason", *keys])
    for r in slim:
        m = r.get("metrics", {})
        writer.writerow([r["file"], r["run"], r["solver"], r["status"], r.get("reason", ""),
                         *(jsonable(m.get(k)) for k in keys)])
    (out / "results.csv").write_text(buf.getvalue())

    lines = ["# taskqp comparison report", ""]
    mach = meta["machine"]
    lines += [
        f"Generated {mach.get('date', '')} on {mach.get('cpu', '?')} "
        f"({mach.get('cores', '?')} cores, {mach.get('platform', '')}), Python "
        f"{mach.get('python', '')}; " + ", ".join(
            f"{k} {v}" for k, v in mach.get("versions", {}).items() if v) + ".",
        "",
    ]
    if meta.get("command"):
        lines += [f"Command: `{meta['command']}`", ""]
    runs = meta.get("runs", max((r["run"] for r in results), default=0) + 1)
    lines += [
        f"Runs per (file, solver): {runs} — run 0 as the file defines it, the others "
        f"randomised from seed {meta.get('seed', 0)} (start configuration, goals, obstacle "
        "placements; every solver sees the same variants). Cells: medians over the runs, "
        "except *reached* (runs reaching the goal), *min clearance* (smallest over the runs), "
        "*collisions* (runs with a collision, and colliding cycles in all), *q̇ peak* "
        "(largest). Cycle times are measured inside the runs on a noisy shared machine: "
        "compare them within this report only (see `taskqp bench`).",
        "",
        "pink and mink are given the same problem through `taskqp.eval.peers`: the same model and "
        "frame, FrameTask targets one step along taskqp's desired task velocity (gain 1, cost "
        "√w), damping λ², lower priority levels as weights × "
        f"{meta.get('priority_weight', PRIORITY_WEIGHT):g} per level (as `qp-weighted`), and "
        "obstacle avoidance as taskqp's hard velocity damper (pink: SelfCollisionBarrier, "
        "mink: CollisionAvoidanceLimit with its gain corrected for its division by dt) — "
        "compare them with `qp-hard` on files with obstacles.",
        "",
        "| solver | what it is |",
        "| --- | --- |",
    ]
    for s in solvers:
        try:
            desc = solver_spec(s).description
        except InputError:
            desc = s
        lines.append(f"| {s} | {desc} |")
    lines.append("")

    # overview across files
    lines += ["## Overview", "",
              "| solver | files run | reached runs | runs with collisions | runs with "
              "joint-limit violations | runs with fallbacks | n/a files |",
              "| --- | --- | --- | --- | --- | --- | --- |"]
    for s in solvers:
        rs = [r for r in results if r["solver"] == s]
        ok = [r for r in rs if r["status"] == "ok"]
        na = sorted({r["file"] for r in rs if r["status"] != "ok"})
        reached = sum(bool(r["metrics"].get("reached")) for r in ok)
        coll = sum(int(r["metrics"].get("collisions") or 0) > 0 for r in ok)
        viol = sum(int(r["metrics"].get("joint_limit_violations") or 0) > 0 for r in ok)
        fb = sum(int(r["metrics"].get("fallbacks") or 0) > 0 for r in ok)
        nfiles = len({r["file"] for r in ok})
        lines.append(f"| {s} | {nfiles} | {reached}/{len(ok)} | {coll}/{len(ok)} | "
                     f"{viol}/{len(ok)} | {fb}/{len(ok)} | {', '.join(na) or '–'} |")
    lines.append("")

    cycle_data: dict[str, dict[str, list[float]]] = {}
    plot_names: dict[str, list[str]] = {}
    if plots:
        import matplotlib

        matplotlib.use("Agg")
        plot_dir.mkdir(parents=True, exist_ok=True)
    for f in files:
        rs = [r for r in results if r["file"] == f]
        first = next((r for r in rs if r.get("scenario")), rs[0])
        stem = Path(f).stem
        lines += [f"## {stem} (`tasks/{f}`)", ""]
        if first.get("description"):
            lines += [f"{first['description']} — robot `{first.get('robot', '?')}`.", ""]
        header = ["solver", *(label for _, label in _COLUMNS)]
        lines += ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
        notes = []
        logs: dict[str, dict[str, Any]] = {}
        for s in solvers:
            srs = [r for r in rs if r["solver"] == s]
            if not srs:
                continue
            bad = [r for r in srs if r["status"] != "ok"]
            if len(bad) == len(srs):
                status = bad[0]["status"]
                lines.append(f"| {s} | {status} |" + " |" * (len(header) - 2))
                notes.append(f"- **{s}** {status}: {bad[0]['reason']}")
                continue
            for r in bad:
                notes.append(f"- **{s}** run {r['run']} {r['status']}: {r['reason']}")
            summary = summarise(srs)
            lines.append("| " + " | ".join(_table_row(s, summary, runs)) + " |")
            lg = next((r.get("log") for r in srs if r["run"] == 0 and r.get("log")), None)
            if lg is not None:
                logs[s] = lg
            cyc = [c for r in srs if r.get("log") for c in r["log"]["cycle_us"]]
            if cyc:
                cycle_data.setdefault(stem, {})[s] = cyc
        lines.append("")
        if notes:
            lines += [*notes, ""]
        if plots and logs:
            lg0 = next(iter(logs.values()))
            limits = (lg0["lower"], lg0["upper"]) if "lower" in lg0 else None
            names = _plot_file(stem, logs, limits, plot_dir, dpi)
            plot_names[stem] = names
            lines += [f"![{n}](plots/{n})" for n in names] + [""]
    if plots and cycle_data:
        name = _plot_cycles(cycle_data, plot_dir, dpi)
        lines += ["## Cycle time distributions (nominal runs)", "", f"![{name}](plots/{name})",
                  ""]
    lines += [
        "## Metric definitions", "",
        "*time to reach*: first time the final goal is met and stays met (s); *final errors*: "
        "after the last cycle; *tracking RMS*: RMS position error along a path after the "
        "settle time; *min clearance*: smallest signed robot–obstacle distance measured by "
        "taskqp's distance query (the same for every solver); *collisions*: cycles with "
        "clearance < 0; *joint-limit violations*: cycles with a joint beyond its position "
        "limit by more than 1e-9; *q̇ peak*: largest |q̇ᵢ| (rad/s or m/s); *jerk RMS*: RMS "
        "over cycles of ‖Δ²q̇‖/dt² (rad/s³, the smoothness of the command); *cycle*: wall "
        "time of one controller step (for pink/mink: their own kinematics update, target "
        "update and solve_ik).", "",
    ]
    (out / "report.md").write_text("\n".join(lines))
    return out / "report.md"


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
