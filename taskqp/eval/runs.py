"""Running the comparison: one job (:func:`run_one`) and a sweep of them (:func:`sweep`).

A job is one (task file, run, solver variant); :func:`sweep` runs every job of
a set of files, serially or in ``workers`` spawned processes, each pinned to
its own core when there are enough cores. :func:`run_one` is the boundary of
a worker: it never raises, its errors are reported in the row it returns.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any, NotRequired, TextIO, TypedDict

import numpy as np

from taskqp.errors import InputError, NotApplicableError, PeerUnavailableError
from taskqp.eval.machine import cpu_affinity
from taskqp.eval.metrics import trajectory_metrics
from taskqp.eval.peer_common import peer_available
from taskqp.eval.randomisation import randomise
from taskqp.eval.variants import DEFAULT_SOLVERS, PRIORITY_WEIGHT, make_controller, solver_spec
from taskqp.jsonable import jsonable
from taskqp.sim.scenario import PathFollower, load_scenario
from taskqp.sim.simulate import simulate

__all__ = ["Job", "default_task_files", "run_one", "sweep"]


class Job(TypedDict):
    """One (file, run, solver) of a sweep (see :func:`run_one`)."""

    file: str
    run: int
    solver: str
    seed: int
    duration: NotRequired[float | None]
    dt: NotRequired[float | None]
    keep_log: NotRequired[bool]
    randomise: NotRequired[dict[str, float]]
    priority_weight: NotRequired[float]


def _decimate(log: dict[str, np.ndarray], max_points: int) -> dict[str, Any]:
    n = len(log["t"])
    step = max(1, math.ceil(n / max_points))
    keys = ("t", "q", "position_error", "orientation_error", "clearance")
    out: dict[str, Any] = {k: np.asarray(log[k])[::step].tolist() for k in keys}
    out["cycle_us"] = np.asarray(log["cycle_us"]).tolist()
    decimated: dict[str, Any] = jsonable(out)
    return decimated


_SIM_KEYS = ("reached", "time_to_reach", "final_position_error", "final_orientation_error",
             "fallbacks", "waypoints_reached", "waypoints_total", "statuses")


def _row(job: Job, status: str, reason: str) -> dict[str, Any]:
    return {"file": Path(job["file"]).name, "run": int(job["run"]), "solver": job["solver"],
            "seed": int(job["seed"]), "status": status, "reason": reason}


def run_one(job: Job) -> dict[str, Any]:
    """Run one (file, run, solver) job; never raises (errors are reported in the result).

    ``job`` keys: ``file``, ``run``, ``solver``, ``seed`` and optionally
    ``duration``, ``dt``, ``keep_log`` (bool), ``randomise`` (dict of
    :func:`randomise` magnitudes), ``priority_weight``.
    """
    path = Path(job["file"])
    row = _row(job, "ok", "")
    t_wall = time.perf_counter()
    try:
        scen = load_scenario(path)()
        row.update(scenario=scen.name, robot=scen.robot.name, description=scen.description)
        row["variant"] = randomise(scen, job["seed"], job["run"], key=path.name,
                                   **job.get("randomise", {}))
        ctrl = make_controller(job["solver"], scen,
                               priority_weight=job.get("priority_weight", PRIORITY_WEIGHT))
        row["solver_name"] = ctrl.solver_name
        duration = job.get("duration") or scen.duration
        dt = job.get("dt") or scen.dt
        # simulate is annotated with Controller but takes any object with its protocol
        # (robot, tasks, dt, step, last_status), which the peer adapters implement
        res = simulate(ctrl, scen.q0, duration, dt, scen.callbacks,  # type: ignore[arg-type]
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
    except Exception as exc:  # the worker's boundary: whatever failed is reported in the row
        row.update(status="error", reason=f"{type(exc).__name__}: {exc}")
    row["wall_s"] = time.perf_counter() - t_wall
    return row


# ------------------------------------------------------------------ sweeps
class _Progress:
    """A small progress bar on stderr (tqdm is used when installed)."""

    def __init__(self, total: int, enabled: bool = True, stream: TextIO | None = None) -> None:
        self.total, self.done, self.enabled = total, 0, enabled and total > 0
        self.stream = stream or sys.stderr
        self.t0 = time.perf_counter()
        self._tqdm: Any = None
        self._last = -1.0
        self._tty = self.stream.isatty()
        if self.enabled:
            try:
                from tqdm import tqdm

                self._tqdm = tqdm(total=total, file=self.stream, unit="run", desc="compare")
            except ImportError:  # no tqdm: the plain bar below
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
    if cores and sys.platform == "linux":
        with contextlib.suppress(OSError):  # a core taken away meanwhile: run unpinned
            os.sched_setaffinity(0, {cores[k % len(cores)]})


def default_task_files() -> list[Path]:
    """Every ``*.py`` in the repository's ``tasks/`` folder (run from a checkout)."""
    here = Path(__file__).resolve().parents[2] / "tasks"
    cwd = Path.cwd() / "tasks"
    folder = cwd if cwd.is_dir() else here
    return sorted(p for p in folder.glob("*.py") if not p.name.startswith("_"))


def _label(job: Job) -> str:
    return f"{Path(job['file']).stem} {job['solver']}"


def _run_parallel(jobs: list[Job], todo: list[int], workers: int,
                  results: list[dict[str, Any] | None], bar: _Progress) -> None:
    """The jobs ``todo`` in ``workers`` spawned processes, one core each when there are enough."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    cores = cpu_affinity() or []
    if workers > len(cores):
        cores = []
    counter = ctx.Value("i", 0)
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(counter, cores)) as pool:
        futures = {pool.submit(run_one, jobs[i]): i for i in todo}
        for fut in as_completed(futures):
            i = futures[fut]
            try:
                results[i] = fut.result()
            except Exception as exc:  # a crashed worker (the pool's boundary): reported
                results[i] = _row(jobs[i], "error", f"worker failed: {exc!r}")
            bar.update(_label(jobs[i]))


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
    jobs: list[Job] = [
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
            results[i] = _row(job, "unavailable", missing[peer])
            bar.update(job["solver"])
        else:
            todo.append(i)
    try:
        if workers <= 1 or len(todo) <= 1:
            for i in todo:
                results[i] = run_one(jobs[i])
                bar.update(_label(jobs[i]))
        else:
            _run_parallel(jobs, todo, workers, results, bar)
    finally:
        bar.close()
    return [r for r in results if r is not None]
