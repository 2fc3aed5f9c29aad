"""Command line: ``taskqp run FILE``, ``taskqp design PATTERN`` (and, below, compare/bench).

``taskqp run FILE [--solver reference|qp] [--dt S] [--duration S] [--json] [--profile]``
(``--profile``: where each cycle's time goes, :mod:`taskqp.sim.profile`).

``taskqp robots [--json] [--all] [--check]`` lists the robots loadable by
name: DOF (nq/nv, fixed base and with ``floating_base=True``), default
end-effector frame, source. It reads the URDF text only (quick); ``--check``
loads every robot (slow: tens of seconds) and reports the ones that fail;
``--all`` also lists the names the installed example-robot-data lacks.

``--json`` prints exactly one JSON object (the run metrics) on stdout; the
default is a readable table. Anything else written to stdout during the run —
a ``print`` in the task file, a QP back-end's own messages (OSQP's "Polishing
not needed"), at the C level too — goes to stderr (:mod:`taskqp.boundary`).

Errors are one line on stderr, never a traceback (:func:`taskqp.boundary.guarded`):
exit code 2 for a taskqp error — an argument refused before anything runs
(``--backend`` without ``--solver qp``, ``--law`` with it, a non-positive
``--dt``/``--duration``/``--realtime``, a ``--record`` path that is a folder or
cannot be written, a ``--zmq-url`` that is not ``tcp://HOST:PORT``), or an
exception raised by the task file's code during the run (a callback, a custom
task), reported as that file's error with its line; 130 after Ctrl-C
("interrupted"), 143 after SIGTERM, the meshcat server stopped either way.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any

from taskqp.boundary import (
    StdoutToStderr,
    check_number,
    check_output_file,
    check_zmq_url,
    guarded,
)
from taskqp.errors import InputError, TaskqpError
from taskqp.jsonable import jsonable
from taskqp.progress import Progress, SimulationProgress

#: Seconds ``--viz`` waits for a browser to open the page before the run starts anyway.
VIZ_TIMEOUT = 120.0


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--solver", choices=("reference", "qp"), default="reference",
                   help="reference: Eq. 3.18 closed form; qp: strict-priority QP (proxsuite)")
    p.add_argument("--law", choices=("eq318", "task_priority"), default=None,
                   help="reference mode: the seed's Eq. 3.18 or the classical task-priority form")
    p.add_argument("--backend", default=None,
                   help="QP back-end: proxsuite (default), daqp, osqp, quadprog, proxqp")
    p.add_argument("--dt", type=float, default=None, help="control period (s)")
    p.add_argument("--duration", type=float, default=None, help="simulated time (s)")
    p.add_argument("--json", action="store_true", help="print one JSON object of metrics")
    p.add_argument("--profile", action="store_true",
                   help="also print where each cycle's time goes: kinematics, each task, "
                   "distance queries, the solver (median/p99/mean µs; with --json under "
                   "\"profile\")")
    p.add_argument("--viz", action="store_true",
                   help="show the run live in meshcat: starts a server, prints its URL, waits "
                   "for a browser (--viz-timeout), runs in real time (--realtime) and keeps "
                   "the last frame up until Ctrl-C (--no-hold)")
    p.add_argument("--zmq-url", default=None,
                   help="attach to a running meshcat server instead of starting one")
    p.add_argument("--record", metavar="OUT.html", default=None,
                   help="write a self-contained HTML animation of the run")
    p.add_argument("--ghost", choices=("reference", "qp"), default=None,
                   help="also show this solver's run on the same task as a ghost robot")
    p.add_argument("--realtime", type=float, default=None, metavar="FACTOR",
                   help="live view: pace the simulation at FACTOR x real time (default 1 = "
                   "real time; e.g. 10 runs ten times faster)")
    p.add_argument("--viz-timeout", type=float, default=None, metavar="S",
                   help="live view: wait up to S seconds for a browser before the run starts "
                   f"(default {VIZ_TIMEOUT:g}; 0 = do not wait)")
    p.add_argument("--viz-wait", action="store_true",
                   help="live view: wait for a browser without a time limit")
    p.add_argument("--no-hold", action="store_true",
                   help="live view: stop the server as soon as the run ends (default: keep "
                   "the last frame up until Ctrl-C)")


def _check_run_options(args: argparse.Namespace) -> None:
    """Refuse contradictory or impossible options before anything is loaded or run."""
    if args.backend is not None and args.solver != "qp":
        raise InputError(f"--backend {args.backend}: applies to --solver qp only (the "
                         f"{args.solver!r} solver has no QP back-end)")
    if args.law is not None and args.solver != "reference":
        raise InputError(f"--law {args.law}: applies to --solver reference only (the QP has "
                         "no law)")
    for option, value in (("--dt", args.dt), ("--duration", args.duration),
                          ("--realtime", args.realtime)):
        check_number(option, value, low=0.0, strict_low=True)
    check_number("--viz-timeout", args.viz_timeout, low=0.0)
    live = bool(args.viz or args.zmq_url)
    if args.ghost is not None and not (live or args.record):
        raise InputError(f"--ghost {args.ghost}: a ghost is drawn in the live view or the "
                         "recording; add --viz or --record OUT.html")
    live_only = [(opt, given) for opt, given in (
        ("--realtime", args.realtime is not None), ("--viz-timeout", args.viz_timeout is not None),
        ("--viz-wait", args.viz_wait), ("--no-hold", args.no_hold)) if given]
    if live_only and not live:
        raise InputError(f"{live_only[0][0]}: applies to the live view only; add --viz")
    if args.record is not None:
        check_output_file("--record", args.record)
    if args.zmq_url is not None:
        check_zmq_url("--zmq-url", args.zmq_url)


def _task_file_line(tb: TracebackType | None, file: str | None) -> int | None:
    """The line of ``file`` deepest in the traceback ``tb`` (None: not in it)."""
    if file is None:
        return None
    target = os.path.realpath(file)
    line = None
    while tb is not None:
        name = tb.tb_frame.f_code.co_filename
        if name == file or os.path.realpath(name) == target:
            line = tb.tb_lineno
        tb = tb.tb_next
    return line


def _as_task_file_error(exc: BaseException, file: str | None) -> InputError | None:
    """``exc`` raised through the task file's code, as an InputError naming the file and
    line; None when the task file is not in its traceback (then it is taskqp's own)."""
    line = _task_file_line(exc.__traceback__, file)
    if line is None:
        return None
    what = str(exc) if isinstance(exc, TaskqpError) else f"{type(exc).__name__}: {exc}"
    when = "; ".join(getattr(exc, "__notes__", [])) or "during the run"  # simulate's note
    return InputError(f"task file {file!r} line {line}: {what} (raised {when})")


def _simulate(scen: Any, args: argparse.Namespace, file: str | None,
              options: dict[str, Any], viewer: Any = None, solver: str | None = None) -> Any:
    try:
        return scen.run(solver or args.solver, dt=args.dt, duration=args.duration,
                        viewer=viewer, **options)
    except Exception as exc:  # user code runs in here: its failure is the task file's
        mapped = _as_task_file_error(exc, file)
        if mapped is None:
            raise
        raise mapped from exc


def _run(get_factory: Callable[[], Callable[[], Any]], args: argparse.Namespace,
         file: str | None = None) -> int:
    """Run the scenario ``get_factory()`` as the options say; ``file`` is the task file
    (to report its errors). With ``--json`` stdout carries the JSON object alone."""
    _check_run_options(args)
    options: dict[str, Any] = {}
    if args.law is not None:
        options["law"] = args.law
    if args.backend is not None:
        options["backend"] = args.backend
    profile = None
    if args.profile:
        from taskqp.sim.profile import CycleProfile

        profile = options["profile"] = CycleProfile()
    viewer = None
    try:
        with StdoutToStderr(args.json):
            factory = get_factory()
            scen = factory()
            _warn_few_cycles(scen, args)
            if args.viz or args.record or args.zmq_url:
                from taskqp.viz.viewer import Viewer

                live = bool(args.viz or args.zmq_url)
                timeout = VIZ_TIMEOUT if args.viz_timeout is None else args.viz_timeout
                viewer = Viewer(
                    zmq_url=args.zmq_url,
                    live=live,
                    record=args.record,
                    label=args.solver,
                    announce=sys.stderr if args.json else sys.stdout,
                    realtime=(1.0 if args.realtime is None else args.realtime) if live else None,
                    wait_for_browser=live and (args.viz_wait or timeout > 0),
                    wait_timeout=None if args.viz_wait else timeout,
                    hold=live and not args.no_hold,
                )
                if args.ghost is not None:
                    ghost = _simulate(factory(), args, file, {}, solver=args.ghost)
                    viewer.add_ghost(ghost.log, label=args.ghost)
            bar = Progress(scen.duration if args.duration is None else args.duration,
                           f"{scen.name} ({args.solver})", unit="s",
                           enabled=None if not args.json else False)
            scen.callbacks = [*scen.callbacks, SimulationProgress(bar)]
            try:
                result = _simulate(scen, args, file, options, viewer)
            finally:
                bar.close()
        _print_result(scen, result, args, profile)
        if viewer is not None:
            viewer.hold_open()  # live: the last frame stays up until Ctrl-C (not --no-hold)
    finally:
        if viewer is not None:
            viewer.stop()  # idempotent: stops the server after a failure too
    return 0


def _warn_few_cycles(scen: Any, args: argparse.Namespace) -> None:
    """A warning on stderr when --dt/--duration leave the run fewer than 10 cycles."""
    dt = scen.dt if args.dt is None else args.dt
    duration = scen.duration if args.duration is None else args.duration
    cycles = max(1, round(duration / dt))
    if cycles < 10:
        print(f"taskqp: warning: dt = {dt:g} s over {duration:g} s is {cycles} control "
              f"cycle(s); the run cannot show much (the file's dt is {scen.dt:g} s)",
              file=sys.stderr, flush=True)


def _tidy_floats(value: Any) -> Any:
    """Floats at 12 significant digits, so that the JSON carries no binary noise
    (``22.900000000000002`` → ``22.9``); containers walked, the rest unchanged."""
    if isinstance(value, float):
        return float(f"{value:.12g}")
    if isinstance(value, dict):
        return {k: _tidy_floats(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_tidy_floats(v) for v in value]
    return value


def _print_result(scen: Any, result: Any, args: argparse.Namespace,
                  profile: Any = None) -> None:
    """The run's metrics on stdout: one JSON object (``--json``) or a table; with
    ``--profile`` the cycle profile too (:mod:`taskqp.sim.profile`)."""
    report = None
    if profile is not None:
        try:
            report = profile.report()
        except InputError as exc:  # a run shorter than the profile's warm-up
            print(f"taskqp: --profile: {exc}", file=sys.stderr, flush=True)
    if args.json:
        metrics = dict(result.metrics)
        if report is not None:
            metrics["profile"] = report
        print(json.dumps(_tidy_floats(jsonable(metrics))), flush=True)
    else:
        print(f"{scen.name} — {scen.robot.name}, solver={args.solver}")
        if scen.description:
            print(scen.description)
        print(result.summary(), flush=True)
        if report is not None:
            print("\n" + profile.table(report), flush=True)


def _dof(nq: int | None, nv: int | None, n: str) -> str:
    return f"{n}/{n}" if nq is None or nv is None else f"{nq}/{nv}"


def robots_main(args: argparse.Namespace) -> int:
    """``taskqp robots``: the catalogue of :mod:`taskqp.model.catalog`."""
    from taskqp.model import catalog
    from taskqp.model.loading import load_robot
    from taskqp.model.robot import robots_dir

    with StdoutToStderr(args.json):  # what loading prints is not the JSON
        rows = catalog.list_robots(robots_dir(), include_unavailable=args.all)
        statuses = [r.status for r in rows]
        if args.check:
            print(f"taskqp robots --check: loading {len(rows)} robots (tens of seconds) ...",
                  file=sys.stderr)
            for i, r in enumerate(rows):
                if r.status.startswith("unavailable"):
                    continue
                name = "planar:3" if r.name == "planar:N" else r.name
                try:
                    load_robot(name, floating_base=r.status == "floating base only")
                except TaskqpError as exc:
                    statuses[i] = f"fails: {exc}"
    if args.json:
        out = [{**r.as_dict(), "status": st} for r, st in zip(rows, statuses, strict=True)]
        print(json.dumps({"example_robot_data": catalog.erd_version(), "robots": out}))
        return 0
    table = [("name", "nq/nv", "floating", "ee frame", "source")]
    for r, st in zip(rows, statuses, strict=True):
        source = r.source if st == "ok" else f"{r.source}  [{st}]"
        floating = ("N+7/N+6" if r.name == "planar:N"
                    else _dof(r.nq_floating, r.nv_floating, "-"))
        table.append((r.name, _dof(r.nq, r.nv, "N" if r.name == "planar:N" else "-"),
                      floating, r.ee_frame or "-", source))
    widths = [max(len(row[k]) for row in table) for k in range(4)]
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=False)) + "  " + row[4])
    ok = sum(st == "ok" for st in statuses)
    free = sum(st == "floating base only" for st in statuses)
    print(f"\n{len(rows)} robots: {ok} loadable with a fixed base, {free} with "
          "floating_base=True only, the others unavailable here. floating = the DOF of "
          f"load_robot(name, floating_base=True). example-robot-data {catalog.erd_version()}"
          + ("" if args.check else "; DOF read from the URDFs (--check loads each one)."))
    return 0


def run_main(factory: Callable[[], Any], argv: Sequence[str] | None = None) -> int:
    """Entry point for ``python tasks/FILE.py [--solver ...] [--json]``."""
    return run_scenario_cli(factory, list(sys.argv[1:] if argv is None else argv))


def run_scenario_cli(factory: Callable[[], Any], argv: Sequence[str]) -> int:
    """``python tasks/FILE.py`` entry: the options of ``taskqp run``."""
    parser = argparse.ArgumentParser(description="run this task definition")
    _add_run_options(parser)
    args = parser.parse_args(list(argv))
    code = getattr(factory, "__code__", None)
    file = None if code is None else code.co_filename
    raise SystemExit(guarded(lambda: _run(lambda: factory, args, file)))


def _version() -> str:
    """The installed distribution's version (the source tree's when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("taskqp")
    except PackageNotFoundError:
        return "(not installed)"


def main(argv: Sequence[str] | None = None) -> int:
    args_list = sys.argv[1:] if argv is None else list(argv)
    if args_list[:1] == ["design"]:  # these have their own argument parsers
        from taskqp.design.structure import design_main

        return design_main(args_list[1:])
    if args_list[:1] == ["compare"]:
        from taskqp.eval.compare import compare_main

        return compare_main(args_list[1:])
    if args_list[:1] == ["bench"]:
        from taskqp.eval.bench import bench_main

        return bench_main(args_list[1:])
    if args_list[:1] == ["serve"]:
        from taskqp.server.command import serve_main

        return serve_main(args_list[1:])
    if args_list[:1] == ["sim-robot"]:
        from taskqp.server.command import sim_robot_main

        return sim_robot_main(args_list[1:])
    if args_list[:1] == ["tune"]:
        from taskqp.eval.tune import tune_main

        return tune_main(args_list[1:])
    parser = argparse.ArgumentParser(prog="taskqp", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"taskqp {_version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("design", add_help=False,
                   help="optimise a DH robot's structure for a drilling pattern (taskqp design -h)")
    sub.add_parser("compare", add_help=False,
                   help="run solvers and peers (pink, mink) on task files; write a report")
    sub.add_parser("bench", add_help=False,
                   help="per-cycle benchmark against pink and mink, plus scaling sweeps")
    sub.add_parser("serve", add_help=False,
                   help="run a task file as a fixed-rate control server over zenoh")
    sub.add_parser("sim-robot", add_help=False,
                   help="a MuJoCo physics stand-in for the robot (taskqp serve's protocol)")
    sub.add_parser("tune", add_help=False,
                   help="search a task file's parameters for success, clearance and time")
    run = sub.add_parser("run", help="run a task definition file headless and print its metrics")
    run.add_argument("file", help="a task definition file (tasks/*.py)")
    _add_run_options(run)
    robots = sub.add_parser("robots", help="list the robots loadable by name (DOF, ee frame)")
    robots.add_argument("--json", action="store_true", help="print one JSON object")
    robots.add_argument("--all", action="store_true",
                        help="also list the names the installed example-robot-data lacks")
    robots.add_argument("--check", action="store_true",
                        help="load every robot to find the ones that fail (slow)")
    args = parser.parse_args(args_list)

    def body() -> int:
        if args.command == "run":
            from taskqp.sim.scenario import load_scenario

            file = str(Path(args.file))
            return _run(lambda: load_scenario(file), args, file)
        if args.command == "robots":
            return robots_main(args)
        return 1

    return guarded(body)


if __name__ == "__main__":
    sys.exit(main())
