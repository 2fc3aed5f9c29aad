"""Running the comparison: one job (:func:`run_one`) and a sweep of them (:func:`sweep`).

A job is one (task file, run, solver variant); :func:`sweep` runs every job of
a set of files, serially or in ``workers`` spawned processes, each pinned to
its own core when there are enough cores. :func:`run_one` is the boundary of
a worker: it never raises, its errors are reported in the row it returns.

Guards:

* ``timeout`` (s, default :data:`DEFAULT_TIMEOUT`) bounds each run: a run
  still going after it (a ``scenario()`` that loops, a controller that hangs)
  is reported with status ``"timeout"`` and the sweep goes on. Inside the run
  a SIGALRM interrupts Python code; with ``workers >= 2`` the parent also kills
  a worker that has not answered :data:`KILL_GRACE` s after the timeout (code
  stuck in C) and starts a fresh one. Serially, a run stuck in C code cannot be
  interrupted (use two workers).
* ``workers`` above the cores this process may use are capped, with a warning.
* Workers die with the sweep: each asks Linux for SIGKILL when its parent dies
  (``PR_SET_PDEATHSIG``), ignores SIGINT (Ctrl-C is the parent's to handle) and
  is killed by the parent when the sweep ends by any exception (Ctrl-C, the
  SIGTERM the command line turns into one); once the workers are gone,
  multiprocessing's resource tracker sees its pipe close and exits too.
* ``duration``/``dt`` overrides must be finite and > 0 (0 used to mean "the
  file's value").
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import logging
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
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
from taskqp.validation import as_float

log = logging.getLogger("taskqp.eval.runs")

__all__ = ["DEFAULT_TIMEOUT", "Job", "default_task_files", "run_one", "sweep", "usable_cores"]

#: Seconds one run of a sweep may take before it is reported as "timeout".
DEFAULT_TIMEOUT = 600.0
#: Seconds after the timeout before the parent kills a worker that did not answer.
KILL_GRACE = 5.0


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
    timeout: NotRequired[float | None]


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


class _RunTimeout(BaseException):
    """Raised by SIGALRM in a run past its timeout (a BaseException: a task file's
    ``except Exception`` does not swallow it)."""


@contextlib.contextmanager
def _alarm(seconds: float | None) -> Iterator[None]:
    """Raise :class:`_RunTimeout` in this thread after ``seconds`` (main thread of
    a POSIX process only; elsewhere, or with None, no limit)."""
    if (not seconds or not hasattr(signal, "setitimer")
            or threading.current_thread() is not threading.main_thread()):
        yield
        return

    def expired(_signum: int, _frame: Any) -> None:
        raise _RunTimeout

    previous = signal.signal(signal.SIGALRM, expired)
    signal.setitimer(signal.ITIMER_REAL, float(seconds))
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(signal.SIGALRM, previous)


def _timeout_reason(seconds: float) -> str:
    return f"the run took longer than {seconds:g} s (--timeout)"


def run_one(job: Job) -> dict[str, Any]:
    """Run one (file, run, solver) job; never raises (errors are reported in the result).

    ``job`` keys: ``file``, ``run``, ``solver``, ``seed`` and optionally
    ``duration``, ``dt``, ``keep_log`` (bool), ``randomise`` (dict of
    :func:`randomise` magnitudes), ``priority_weight``, ``timeout`` (s: past
    it the run stops and is reported with status ``"timeout"``; on the main
    thread only).
    """
    timeout = job.get("timeout")
    t_wall = time.perf_counter()
    try:
        with _alarm(timeout):
            row = _run_job(job)
    except _RunTimeout:
        row = _row(job, "timeout", _timeout_reason(float(timeout or 0.0)))
    row["wall_s"] = time.perf_counter() - t_wall
    return row


def _run_job(job: Job) -> dict[str, Any]:
    """:func:`run_one` without the timeout."""
    path = Path(job["file"])
    row = _row(job, "ok", "")
    try:
        scen = load_scenario(path)()
        row.update(scenario=scen.name, robot=scen.robot.name, description=scen.description)
        row["variant"] = randomise(scen, job["seed"], job["run"], key=path.name,
                                   **job.get("randomise", {}))
        ctrl = make_controller(job["solver"], scen,
                               priority_weight=job.get("priority_weight", PRIORITY_WEIGHT))
        row["solver_name"] = ctrl.solver_name
        override_duration, override_dt = job.get("duration"), job.get("dt")
        duration = scen.duration if override_duration is None else override_duration
        dt = scen.dt if override_dt is None else override_dt  # 0 is refused, not "the file's"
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


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent(parent_pid: int) -> None:
    """Linux: have the kernel SIGKILL this process when its parent dies (and exit
    now if it already has). Elsewhere nothing: the parent's own cleanup remains."""
    if sys.platform != "linux":
        return
    with contextlib.suppress(OSError, AttributeError):  # no libc prctl: best effort
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def _worker_main(conn: Any, core: int | None, parent_pid: int) -> None:
    """A sweep worker: pinned to ``core``, runs the jobs sent on ``conn`` until None or EOF."""
    _die_with_parent(parent_pid)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the parent stops us
    if core is not None and sys.platform == "linux":
        with contextlib.suppress(OSError):  # a core taken away meanwhile: run unpinned
            os.sched_setaffinity(0, {core})
    while True:
        try:
            job = conn.recv()
        except (EOFError, OSError):  # the parent is gone
            return
        if job is None:
            return
        conn.send(run_one(job))


def usable_cores() -> int:
    """The number of CPUs this process may run on."""
    cores = cpu_affinity()
    return len(cores) if cores else (os.cpu_count() or 1)


def default_task_files() -> list[Path]:
    """Every ``*.py`` in the repository's ``tasks/`` folder (run from a checkout)."""
    here = Path(__file__).resolve().parents[2] / "tasks"
    cwd = Path.cwd() / "tasks"
    folder = cwd if cwd.is_dir() else here
    return sorted(p for p in folder.glob("*.py") if not p.name.startswith("_"))


def _label(job: Job) -> str:
    return f"{Path(job['file']).stem} {job['solver']}"


class _Worker:
    """One spawned worker process and the job it is running."""

    def __init__(self, ctx: Any, core: int | None) -> None:
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_worker_main, args=(child, core, os.getpid()),
                                daemon=True, name="taskqp-compare-worker")
        self.core = core
        self.proc.start()
        child.close()
        self.job: int | None = None
        self.started = 0.0

    def kill(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            if self.proc.is_alive():
                self.proc.kill()
            self.proc.join(5.0)
        with contextlib.suppress(OSError):
            self.conn.close()

    def stop(self) -> None:
        """Ask the worker to exit; kill it if it does not within a few seconds."""
        with contextlib.suppress(OSError, ValueError):
            self.conn.send(None)
            self.proc.join(5.0)
        self.kill()


def _run_parallel(jobs: list[Job], todo: list[int], workers: int,
                  results: list[dict[str, Any] | None], bar: _Progress,
                  timeout: float | None) -> None:
    """The jobs ``todo`` in ``workers`` spawned processes, one core each when there are enough.

    A worker that dies is reported in its job's row and replaced; one that has
    not answered ``timeout + KILL_GRACE`` s after its job started is killed,
    the job reported as "timeout", and replaced. Every worker is stopped when
    this returns or raises.
    """
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    cores: list[int] = cpu_affinity() or []
    if workers > len(cores):
        cores = []
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    pending = collections.deque(todo)
    limit = None if timeout is None else timeout + KILL_GRACE
    pool: list[_Worker] = []
    finished = False

    def core_of(slot: int) -> int | None:
        return cores[slot % len(cores)] if cores else None

    def replace(w: _Worker, status: str, reason: str) -> None:
        i = w.job
        assert i is not None
        results[i] = _row(jobs[i], status, reason)
        bar.update(_label(jobs[i]))
        w.kill()
        k = pool.index(w)
        if pending:
            pool[k] = _Worker(ctx, w.core)
        else:
            pool.pop(k)

    try:
        pool.extend(_Worker(ctx, core_of(k)) for k in range(min(workers, len(pending))))
        while pool and (pending or any(w.job is not None for w in pool)):
            for w in list(pool):
                if w.job is None and pending:
                    i = pending.popleft()
                    w.job, w.started = i, time.monotonic()
                    try:
                        w.conn.send(jobs[i])
                    except OSError:  # died before it could take the job
                        replace(w, "error", f"worker died (exit code {w.proc.exitcode})")
            busy = [w for w in pool if w.job is not None]
            if not busy:
                continue
            wait_s = None if limit is None else max(
                0.0, min(w.started for w in busy) + limit - time.monotonic())
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=wait_s)
            now = time.monotonic()
            for w in busy:
                done = w.job
                assert done is not None
                row = None
                died = False
                try:
                    if w.conn.poll():
                        row = w.conn.recv()
                except (EOFError, OSError):
                    died = True
                if row is not None:
                    results[done] = row
                    w.job = None
                    bar.update(_label(jobs[done]))
                elif died or not w.proc.is_alive():
                    w.proc.join(1.0)
                    replace(w, "error", f"worker died (exit code {w.proc.exitcode}) running "
                                        "this job")
                elif limit is not None and now - w.started >= limit:
                    replace(w, "timeout", _timeout_reason(float(timeout or 0.0))
                            + "; the worker did not answer and was killed")
        finished = True
    finally:
        for w in pool:
            if finished:
                w.stop()
            else:  # Ctrl-C, SIGTERM, an error here: no job is worth waiting for
                w.kill()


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
    timeout: float | None = DEFAULT_TIMEOUT,
) -> list[dict[str, Any]]:
    """Run every (file, run, solver) job; results in job order (see :func:`run_one`).

    ``duration``/``dt`` (s) override each file's values (finite and > 0);
    ``timeout`` (s, None: none) bounds each run (module docstring); ``workers``
    beyond :func:`usable_cores` are capped with a warning.
    """
    if isinstance(runs, bool) or not isinstance(runs, int) or runs < 1:
        raise InputError(f"runs: expected an integer >= 1, got {runs!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InputError(f"workers: expected an integer >= 1, got {workers!r}")
    for arg, value in (("duration", duration), ("dt", dt), ("timeout", timeout)):
        if value is not None:
            as_float(arg, value, minimum=0.0, strict=True)
    for name in solvers:
        solver_spec(name)
    usable = usable_cores()
    if workers > usable:
        log.warning("workers: %d requested but this process may use %d core(s); using %d",
                    workers, usable, usable)
        workers = usable
    jobs: list[Job] = [
        {"file": str(Path(f).resolve()), "run": r, "solver": s, "seed": seed,
         "duration": duration, "dt": dt, "keep_log": r == 0,
         "randomise": dict(randomise_options or {}), "priority_weight": priority_weight,
         "timeout": timeout}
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
            _run_parallel(jobs, todo, workers, results, bar, timeout)
    finally:
        bar.close()
    return [r for r in results if r is not None]
