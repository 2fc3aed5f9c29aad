"""Where a control cycle's time goes: per-part timing of a Controller's steps.

``taskqp run FILE --profile`` (and ``python tasks/FILE.py --profile``) attaches a
:class:`CycleProfile` to the run's controller and prints, after the metrics,
the median, p99 and mean of each part of :meth:`Controller.step
<taskqp.controller.Controller.step>` in µs:

* ``kinematics`` — :meth:`Robot.update <taskqp.model.robot.Robot.update>`
  (FK, joint Jacobians, frame placements);
* ``task NAME`` — each stack item's ``terms`` (its error, Jacobian, rows), and
  inside it ``task NAME: distances`` for a task with a distance query (obstacle
  and self-collision avoidance; in a hard obstacle task's held cycle, pinocchio's
  distances of its steady pairs, the tests on them being part of the task's one
  kernel call; in a replayed cycle, below, they are inside ``replayed cycle``);
* ``solver`` — the solver's ``solve`` (assembly and solution);
* ``replayed cycle`` — in a cycle replayed by :mod:`taskqp.replay` (the fed cycle of an
  unchanged stack, either solver), the tasks' writes and the solver's answer together;
  the task and solver parts count nothing in such a cycle;
* ``other`` — the rest of the step: argument checks, the output guard, the
  per-cycle glue (the step's time minus the parts above).

For the QP it also counts how the cycles were answered: by the unconstrained
shortcut, by last cycle's binding rows (the active-set shortcut of
:mod:`taskqp.solvers.qp_shortcut`), or by the back-end.

The parts are timed with ``time.perf_counter_ns`` by wrappers set on the
instances (the classes are untouched, so other controllers are unaffected);
each wrapper adds ~0.2 µs to its part, measured and reported as
``overhead_us_per_part``. The first ``warmup`` cycles (plan building, first
distance queries) are left out. This is a view of one run on one machine, not
a benchmark: ``taskqp bench`` compares libraries.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from taskqp.controller import Controller
from taskqp.errors import InputError

__all__ = ["CycleProfile"]

_clock = time.perf_counter_ns


class _Part:
    """One timed part: its per-cycle time (ns) accumulated over the calls in a cycle."""

    __slots__ = ("calls", "name", "now", "times")

    def __init__(self, name: str) -> None:
        self.name = name
        self.now = 0  # ns spent in this part during the current cycle
        self.calls = 0
        self.times: list[int] = []

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        part = self

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = _clock()
            try:
                return fn(*args, **kwargs)
            finally:
                part.now += _clock() - t0
                part.calls += 1

        timed.__wrapped__ = fn  # type: ignore[attr-defined]
        return timed

    def close_cycle(self) -> None:
        self.times.append(self.now)
        self.now = 0


class CycleProfile:
    """Per-part timing of ``ctrl``'s cycles (module docstring). ``attach`` before the
    run, ``report``/``table`` after it, ``detach`` to remove the wrappers."""

    def __init__(self, warmup: int = 10) -> None:
        if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
            raise InputError(f"warmup: expected a number of cycles >= 0, got {warmup!r}")
        self.warmup = warmup
        self.ctrl: Controller | None = None
        self._step = _Part("cycle")
        self._parts: list[_Part] = []
        self._by_name: dict[str, _Part] = {}
        self._wrapped: list[tuple[Any, str]] = []  # (object, attribute) set on instances
        self._queries: dict[int, Any] = {}  # id(task) -> the distance query wrapped
        self._backend_cycles = 0
        self._start: tuple[int, int] | None = None  # solver counters after the warmup

    # ------------------------------------------------------------ attaching
    def attach(self, ctrl: Controller) -> CycleProfile:
        """Time ``ctrl``'s parts from its next step on; returns self."""
        if self.ctrl is not None:
            raise InputError("CycleProfile: already attached to a controller")
        for attr in ("step", "robot", "tasks", "solver"):
            if not hasattr(ctrl, attr):
                raise InputError(f"ctrl: expected a taskqp Controller, got {type(ctrl).__name__}")
        self.ctrl = ctrl
        self._set(ctrl.robot, "update", self._part("kinematics"))
        for task in ctrl.tasks:
            self._set(task, "terms", self._part(f"task {task.name}"))
        self._set(ctrl.solver, "solve", self._part("solver"))
        replay = getattr(ctrl, "_replay", None)  # (taskqp.replay: its cycles in one part)
        if replay is not None:
            self._set(replay, "run", self._part("replayed cycle"))
        step = ctrl.step

        def cycle(q: Any, t: float = 0.0) -> np.ndarray:
            t0 = _clock()
            try:
                return step(q, t)
            finally:
                self._step.now += _clock() - t0
                self._end_cycle()

        ctrl.step = cycle  # type: ignore[method-assign]
        self._wrapped.append((ctrl, "step"))
        if self.warmup == 0:
            self._start = self._solver_counts()
        return self

    def detach(self) -> None:
        """Remove every wrapper (the instances use their classes' methods again)."""
        for obj, attr in reversed(self._wrapped):
            with contextlib.suppress(AttributeError):  # removed by someone else
                delattr(obj, attr)
        self._wrapped.clear()
        self.ctrl = None

    def _part(self, name: str) -> _Part:
        base, k = name, 2
        while name in self._by_name:  # two tasks of one name: number the second
            name, k = f"{base} ({k})", k + 1
        part = _Part(name)
        self._parts.append(part)
        self._by_name[name] = part
        return part

    def _set(self, obj: Any, attr: str, part: _Part) -> None:
        try:
            setattr(obj, attr, part.wrap(getattr(obj, attr)))
        except AttributeError as exc:  # __slots__ without the attribute
            raise InputError(f"CycleProfile: cannot time {type(obj).__name__}.{attr} "
                             f"({exc})") from exc
        self._wrapped.append((obj, attr))

    def _end_cycle(self) -> None:
        ctrl = self.ctrl
        assert ctrl is not None
        for task in ctrl.tasks:  # a distance query exists once the task is bound
            query = getattr(task, "query", None)
            if query is not None and self._queries.get(id(task)) is not query \
                    and hasattr(query, "compute"):
                self._queries[id(task)] = query
                name = f"task {task.name}: distances"
                part = self._by_name.get(name) or self._part(name)
                self._set(query, "compute", part)
                # the QP-only damper's cycle asks for its rows in pair order (the one pass
                # without compute(), so the two never nest), and its held cycle for the
                # steady pairs' distances alone (ObstacleAvoidance._held_cycle: the rows'
                # tests are in the task's one kernel call; a cycle handed back adds the
                # pair-order call to the same part)
                for attr in ("compute_in_pair_order", "steady_pairs"):
                    if hasattr(query, attr):
                        self._set(query, attr, part)
        n = len(self._step.times)  # this cycle's index
        if n == self.warmup - 1:  # the solver's counters before the first counted cycle
            self._start = self._solver_counts()
        elif n >= self.warmup:
            result = ctrl.last_result
            info = result.info if result is not None else None
            if info and int(info.get("iterations", 0) or 0) > 0:
                self._backend_cycles += 1
        self._step.close_cycle()
        for part in self._parts:
            # parts created during the run (distance queries) start with zeros
            while len(part.times) < n:
                part.times.append(0)
            part.close_cycle()

    def _solver_counts(self) -> tuple[int, int]:
        solver = self.ctrl.solver if self.ctrl is not None else None
        return (int(getattr(solver, "shortcuts", 0)),
                int(getattr(solver, "active_set_shortcuts", 0)))

    # ------------------------------------------------------------ reporting
    @staticmethod
    def overhead_us() -> float:
        """The time one wrapper adds to its part (µs, the median of 2000 empty calls)."""
        part = _Part("probe")
        f = part.wrap(lambda: None)
        samples = np.empty(2000)
        for i in range(samples.size):
            t0 = _clock()
            f()
            samples[i] = _clock() - t0
        bare = np.empty(2000)
        g: Callable[[], None] = lambda: None  # noqa: E731
        for i in range(bare.size):
            t0 = _clock()
            g()
            bare[i] = _clock() - t0
        return max(float(np.median(samples) - np.median(bare)), 0.0) * 1e-3

    def report(self) -> dict[str, Any]:
        """``{"cycles", "warmup", "parts": [{name, median_us, p99_us, mean_us, share}],
        "solver_paths", "overhead_us_per_part"}``; ``share`` is each part's fraction of
        the mean cycle. Raises InputError before any cycle past the warmup."""
        w = self.warmup
        total = np.asarray(self._step.times[w:], dtype=float) * 1e-3
        if total.size == 0:
            raise InputError(f"CycleProfile: no cycle past the {w} warm-up cycle(s) was timed")
        mean_total = float(total.mean())
        rows = [self._row("cycle", total, mean_total)]
        inner = np.zeros_like(total)
        inside = {p.name: p for p in self._parts if p.name.endswith(": distances")}
        for part in self._parts:
            if part.name in inside:
                continue  # listed under its task, and inside its task's own time
            times = np.asarray(part.times[w:], dtype=float) * 1e-3
            rows.append(self._row(part.name, times, mean_total))
            inner += times
            sub = inside.get(f"{part.name}: distances")
            if sub is not None:
                rows.append(self._row(sub.name, np.asarray(sub.times[w:], dtype=float) * 1e-3,
                                      mean_total))
        rows.append(self._row("other", np.maximum(total - inner, 0.0), mean_total))
        out: dict[str, Any] = {"cycles": int(total.size), "warmup": w, "parts": rows,
                               "overhead_us_per_part": self.overhead_us()}
        start = self._start
        if start is not None and self.ctrl is not None and hasattr(self.ctrl.solver, "shortcuts"):
            shortcuts, active = self._solver_counts()
            out["solver_paths"] = {
                "unconstrained_shortcut_qps": shortcuts - active - (start[0] - start[1]),
                "active_set_shortcut_qps": active - start[1],
                "cycles_reaching_backend": self._backend_cycles,
            }
        return out

    @staticmethod
    def _row(name: str, times: np.ndarray, mean_total: float) -> dict[str, Any]:
        mean = float(times.mean())
        return {"name": name, "median_us": float(np.median(times)),
                "p99_us": float(np.percentile(times, 99)), "mean_us": mean,
                "share": mean / mean_total if mean_total > 0 else 0.0}

    def table(self, report: dict[str, Any] | None = None) -> str:
        """The report as a readable table."""
        r = self.report() if report is None else report
        lines = [f"cycle profile ({r['cycles']} cycles after {r['warmup']} warm-up; µs; "
                 f"each part includes ~{r['overhead_us_per_part']:.2f} µs of timing)",
                 f"  {'part':<40}{'median':>9}{'p99':>9}{'mean':>9}{'share':>8}"]
        for row in r["parts"]:
            indent = "    " if row["name"].endswith(": distances") else "  "
            lines.append(f"{indent}{row['name']:<{42 - len(indent)}}{row['median_us']:>9.1f}"
                         f"{row['p99_us']:>9.1f}{row['mean_us']:>9.1f}{row['share']:>8.0%}")
        paths = r.get("solver_paths")
        if paths:
            lines.append(f"  QP answers: {paths['unconstrained_shortcut_qps']} by the "
                         f"unconstrained shortcut, {paths['active_set_shortcut_qps']} by last "
                         f"cycle's binding rows; {paths['cycles_reaching_backend']} of "
                         f"{r['cycles']} cycles reached the back-end")
        return "\n".join(lines)
