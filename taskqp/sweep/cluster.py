"""The cluster backend: items as tasks of a Dask ``distributed`` cluster.

``DaskBackend(address="tcp://HOST:PORT")`` (``--cluster tcp://HOST:PORT``)
connects to a running scheduler (``dask scheduler`` on one node, ``dask
worker tcp://HOST:PORT --nthreads 1`` on each of the others);
``DaskBackend(workers=N)`` (``--cluster local --workers N``) starts a
``LocalCluster`` of N single-threaded worker processes on this machine. Each item is one
Dask task calling :func:`taskqp.sweep.outcome.call`; the results come back
as they finish. What the cluster adds, and how it is reported:

* **a worker that dies** (killed, out of memory, its node gone): the
  scheduler runs its task again on another worker (up to
  ``distributed.scheduler.allowed-failures``, 3 by default); the outcome
  carries ``retries`` (the task's ``suspicious`` count on the scheduler) and
  the progress says so; past the limit the item is "lost";
* **a per-item timeout**: a task seen processing for longer than the timeout
  + :data:`KILL_GRACE` is cancelled and the worker process running it ended
  (a thread cannot be interrupted; the worker's nanny starts a fresh one —
  a worker started with ``--no-nanny`` is gone for good), the item reported
  "timeout";
* **progress**: the tasks processing on the scheduler are polled with each
  batch of results; the dashboard link is printed above the bar.

Workers need taskqp and the same task files at the same paths (a shared
file system or the same checkout on every node); ``docs/sweeps.md``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from taskqp.errors import InputError
from taskqp.sweep.outcome import Outcome, call
from taskqp.sweep.progress import SweepProgress
from taskqp.sweep.timeout import timeout_reason

__all__ = ["KILL_GRACE", "DaskBackend", "check_address", "import_distributed"]

log = logging.getLogger("taskqp.sweep")

#: Seconds past the timeout before a running task is cancelled and its worker restarted.
KILL_GRACE = 5.0
#: Seconds between two looks at the scheduler while nothing finishes.
POLL = 0.05
#: How long a task whose finished result was lost with its worker may take to be computed
#: again (s) before it counts as lost.
LOST_GRACE = 60.0

_ADDRESS = re.compile(r"^(tcp|tls|ws|wss|inproc)://\S+$")


def check_address(option: str, address: str) -> str:
    """``address`` as a Dask scheduler address such as ``tcp://10.0.0.1:8786``."""
    if not isinstance(address, str) or not _ADDRESS.match(address):
        raise InputError(f"{option}: {address!r} is not a Dask scheduler address such as "
                         "tcp://10.0.0.1:8786 (what `dask scheduler` prints)")
    return address


def import_distributed() -> Any:
    """``distributed``, or an InputError naming the extra that installs it."""
    try:
        import distributed
    except ImportError:
        raise InputError("the cluster backend needs Dask distributed: pip install "
                         "'taskqp[cluster]' (or leave out --cluster and --workers above 1 "
                         "for local processes)") from None
    return distributed


def _scheduler_state(dask_scheduler: Any, prefix: str, keys: list[str]
                     ) -> tuple[dict[str, str], dict[str, int]]:
    """On the scheduler: {key: worker} of this sweep's processing tasks, and the
    ``suspicious`` count (runs lost with a dead worker) of ``keys``."""
    processing = {}
    for ws in dask_scheduler.workers.values():  # O(running tasks), not O(all tasks)
        for ts in ws.processing:
            if isinstance(ts.key, str) and ts.key.startswith(prefix):
                processing[ts.key] = ws.address
    suspicious = {}
    for key in keys:
        ts = dask_scheduler.tasks.get(key)
        if ts is not None and ts.suspicious:
            suspicious[key] = int(ts.suspicious)
    return processing, suspicious


class DaskBackend:
    """Items as Dask tasks, on a running cluster (``address``) or a LocalCluster."""

    kind = "cluster"

    def __init__(self, address: str | None = None, workers: int = 2) -> None:
        distributed = import_distributed()
        for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
            os.environ.setdefault(var, "1")  # inherited by LocalCluster's workers
        self.cluster: Any = None
        self.address = address
        try:
            if address is not None:
                self.client = distributed.Client(check_address("--cluster", address),
                                                 timeout="10s")
            else:
                import dask

                # one task processing per worker thread: "processing" then means running,
                # which the progress counts and the timeout measures
                with dask.config.set({"distributed.scheduler.worker-saturation": 1.0}):
                    self.cluster = distributed.LocalCluster(
                        n_workers=int(workers), threads_per_worker=1, processes=True,
                        dashboard_address=":0", silence_logs=logging.ERROR)
                self.client = distributed.Client(self.cluster)
        except (OSError, TimeoutError) as exc:
            if self.cluster is not None:
                self.cluster.close()
            raise InputError(f"--cluster {address}: cannot reach the scheduler "
                             f"({type(exc).__name__}: {exc})") from None
        self._state_ok = True

    @property
    def dashboard_link(self) -> str | None:
        with contextlib.suppress(Exception):  # no dashboard (bokeh missing): no link
            return str(self.client.dashboard_link)
        return None

    def n_workers(self) -> int:
        return len(self.client.scheduler_info().get("workers", {}))

    def describe(self) -> str:
        where = self.address or "a local Dask cluster"
        return f"{where} ({self.n_workers()} workers)"

    def worker_pids(self) -> dict[str, int]:
        """{worker address: pid} (the tests kill one)."""
        pids: dict[str, int] = self.client.run(os.getpid)
        return pids

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.client.close()
        if self.cluster is not None:
            with contextlib.suppress(Exception):
                self.cluster.close()

    def _state(self, prefix: str, keys: list[str]) -> tuple[dict[str, str], dict[str, int]]:
        if not self._state_ok:
            return {}, {}
        try:
            state: tuple[dict[str, str], dict[str, int]] = self.client.run_on_scheduler(
                _scheduler_state, prefix=prefix, keys=keys)
            return state
        except Exception as exc:  # a scheduler without taskqp: no running counts, no retries
            self._state_ok = False
            log.warning("cluster: cannot read the scheduler's task states (%s); retries "
                        "and running counts are not reported", exc)
            return {}, {}

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any], *,
            timeout: float | None = None, progress: SweepProgress | None = None
            ) -> Iterator[Outcome]:
        """``fn`` over ``items`` as Dask tasks, each :class:`Outcome` as it finishes."""
        prefix = f"taskqp-{uuid.uuid4().hex[:12]}-"
        keys = [f"{prefix}{i}" for i in range(len(items))]
        futures = self.client.map(call, [fn] * len(items), list(items),
                                  [None] * len(items), key=keys, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        pending = {f.key: f for f in futures}
        since: dict[str, float] = {}
        where: dict[str, str] = {}
        limit = None if timeout is None else timeout + KILL_GRACE
        reported: dict[str, int] = {}
        relost: dict[str, float] = {}  # keys whose finished result was lost, since when
        try:
            while pending:
                finished = [k for k, f in pending.items() if f.status != "pending"]
                processing, suspicious = self._state(prefix, finished)
                now = time.monotonic()
                for k, w in processing.items():
                    if where.get(k) != w:
                        since[k], where[k] = now, w
                for k, n in suspicious.items():
                    if n > reported.get(k, 0) and progress is not None:
                        progress.retried(index[k], f"its worker died ({n} time(s))")
                    reported[k] = max(n, reported.get(k, 0))
                if progress is not None:
                    progress.set_running(len(processing))
                done = [pending[k] for k in finished if pending[k].status == "finished"]
                values = dict(zip([f.key for f in done], self.client.gather(done),
                                  strict=True)) if done else {}  # one round trip for all
                for k in finished:
                    f = pending[k]
                    value = values.get(k)
                    # a result lost with its worker after it finished: Dask runs the task
                    # again; it is reported lost only if it does not come back in time
                    if (value is None and f.status in ("pending", "lost")
                            and now - relost.setdefault(k, now) < LOST_GRACE):
                        continue
                    del pending[k]
                    yield self._outcome(f, index[k], suspicious.get(k, 0), where.get(k), value)
                    f.release()
                if limit is not None:
                    for k, t in list(since.items()):
                        if k in pending and k in processing and now - t >= limit:
                            f = pending.pop(k)
                            self._stop(f, processing[k])
                            yield Outcome(index[k], "timeout", None,
                                          timeout_reason(float(timeout or 0.0))
                                          + "; its worker was stopped",
                                          retries=reported.get(k, 0), worker=processing[k])
                if not finished or all(k in pending for k in finished):  # none came in
                    time.sleep(POLL)
        finally:
            for f in pending.values():
                with contextlib.suppress(Exception):
                    f.cancel()

    def _outcome(self, f: Any, i: int, retries: int, worker: str | None,
                 result: Any = None) -> Outcome:
        if result is not None or f.status == "finished":  # (a gathered result stands)
            status, value, reason, messages = f.result() if result is None else result
            return Outcome(i, status, value, reason, retries=retries, worker=worker,
                           messages=messages)
        try:
            exc = f.exception(timeout=5)
        except Exception as err:  # cancelled or lost
            exc = err
        return Outcome(i, "lost", None, f"{type(exc).__name__}: {exc}", retries=retries,
                       worker=worker)

    def _stop(self, f: Any, worker: str) -> None:
        """Cancel a runaway task and end the worker process running it (a thread cannot
        be interrupted): its nanny starts a fresh one."""
        with contextlib.suppress(Exception):
            f.cancel()
        # runs in the worker's event loop, beside the busy task thread; the worker dies
        # before it answers, so the call reports a closed connection
        with contextlib.suppress(Exception):
            self.client.run(os._exit, 1, workers=[worker], on_error="ignore")
