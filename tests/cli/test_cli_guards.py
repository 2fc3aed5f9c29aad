"""The command line's guards (issue 12): one-line errors before anything runs, stdout
kept for the JSON, Ctrl-C/SIGTERM, outputs that stay inside --out and are not clobbered."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import popen_sigint

from taskqp.cli.main import main
from taskqp.design.structure import design_main
from taskqp.eval.bench import bench_main
from taskqp.eval.compare import compare_main

ROOT = Path(__file__).resolve().parents[2]
LINE = ROOT / "tasks" / "planar_line.py"

# a planar arm whose file, scenario() and callback all print to stdout
CHATTY = '''
import sys
import numpy as np
import taskqp

print("chatty: imported")


def scenario():
    robot = taskqp.load_robot("planar:3")
    q0 = np.array([0.8, -0.7, -0.6])
    p0, _ = robot.frame_pose(q0, "tool")
    tool = taskqp.PoseTask("tool", p0 + np.array([0.05, -0.15, 0.0]), kv=4.0)
    print("chatty: scenario built")

    def talk(t, q):
        if t == 0.0:
            print("chatty: first cycle")
            print("chatty: running", file=sys.stderr, flush=True)

    return taskqp.Scenario("chatty", robot, [tool, taskqp.JointLimits()], q0,
                           {duration}, 0.01, callbacks=[talk])
'''

# a callback that fails at t = 0.05 s (line 17 of the file)
FAILING = '''
import numpy as np
import taskqp


def scenario():
    robot = taskqp.load_robot("planar:3")
    q0 = np.array([0.8, -0.7, -0.6])
    p0, _ = robot.frame_pose(q0, "tool")
    tool = taskqp.PoseTask("tool", p0 + np.array([0.05, -0.15, 0.0]), kv=4.0)

    def boom(t, q):
        if t > 0.05:
            {error}

    return taskqp.Scenario("failing", robot, [tool], q0, 0.3, 0.01, callbacks=[boom])
'''


def _chatty(folder: Path, duration: float = 0.2) -> Path:
    path = folder / "chatty.py"
    path.write_text(CHATTY.format(duration=duration))
    return path


def _cli(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    # (the first runs on a fresh machine compile the numba kernels: over 2 minutes seen on
    # a loaded 2-core host for the QP's, before their cache exists)
    return subprocess.run([sys.executable, "-m", "taskqp", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def _one_error(err: str) -> str:
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    assert lines[0].startswith("taskqp: error: ")
    return lines[0]


# ------------------------------------------------------------------ --json
def test_json_stdout_is_one_object_when_the_task_file_prints(tmp_path: Path) -> None:
    res = _cli("run", str(_chatty(tmp_path)), "--json")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 1 and "reached" in json.loads(lines[0])
    for said in ("imported", "scenario built", "first cycle"):
        assert f"chatty: {said}" in res.stderr


def test_json_stdout_is_one_object_with_osqp_printing_from_c(tmp_path: Path) -> None:
    pytest.importorskip("osqp")
    res = _cli("run", str(LINE), "--solver", "qp", "--backend", "osqp", "--json",
               "--duration", "0.3")
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert len(lines) == 1 and "reached" in json.loads(lines[0])
    assert "Polishing" not in res.stdout


# --------------------------------------------------------- one-line errors
@pytest.mark.parametrize(("command", "args", "needle"), [
    ("run", ["--record", "{tmp}"], "--record: .* is a folder"),
    ("run", ["--record", "{tmp}/no/such/folder/run.html"],
     "--record: the folder .* does not exist"),
    ("run", ["--record", "/proc/taskqp-run.html"], "--record: cannot write"),
    ("run", ["--zmq-url", "not a url"], "--zmq-url: 'not a url' is not a ZeroMQ address"),
    ("run", ["--zmq-url", "tcp://127.0.0.1:99999"], "is not a ZeroMQ address"),
    ("run", ["--backend", "osqp"], "--backend osqp: applies to --solver qp only"),
    ("run", ["--solver", "qp", "--law", "eq318"],
     "--law eq318: applies to --solver reference only"),
    ("run", ["--dt", "0"], "--dt: expected a finite number > 0"),
    ("run", ["--duration", "-1"], "--duration: expected a finite number > 0"),
    ("run", ["--realtime", "nan"], "--realtime: expected a finite number > 0"),
    ("compare", ["--dpi", "0"], "--dpi: expected a finite number from 20 to 600"),
    ("compare", ["--dpi", "100000"], "--dpi: expected a finite number from 20 to 600"),
    ("compare", ["--duration", "0", "--dt", "0"], "--duration: expected a finite number > 0"),
    ("compare", ["--dt", "0"], "--dt: expected a finite number > 0"),
    ("compare", ["--timeout", "0"], "--timeout: expected a finite number > 0"),
    ("compare", ["--workers", "0"], "--workers: expected a finite number >= 1"),
    ("compare", ["--solvers", "nope"], "nope"),
])
def test_bad_options_are_refused_before_anything_runs(
        command: str, args: list[str], needle: str, tmp_path: Path,
        capsys: pytest.CaptureFixture[str]) -> None:
    # a task file that must never be imported: the options are refused first
    never = tmp_path / "never.py"
    never.write_text("raise SystemExit('imported')\n")
    out = tmp_path / "out"
    head = {"run": ["run", str(never)],
            "compare": ["compare", str(never), "--quiet", "--out", str(out)]}[command]
    assert main([*head, *(a.replace("{tmp}", str(tmp_path)) for a in args)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert re.search(needle, _one_error(captured.err))
    assert set(tmp_path.iterdir()) == {never}  # no --out made, --record probes leave nothing


@pytest.mark.parametrize(("error", "needle"), [
    ("raise RuntimeError('callback exploded')", "RuntimeError: callback exploded"),
    ("tool.set_target([float('nan'), 0.0, 0.0])", "position"),
])
def test_a_raising_callback_is_the_task_files_error(
        error: str, needle: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "failing.py"
    path.write_text(FAILING.format(error=error))
    assert main(["run", str(path)]) == 2
    line = _one_error(capsys.readouterr().err)
    assert f"task file {str(path)!r} line 14" in line and needle in line


def test_bench_core_and_cycles_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    assert bench_main(["--quick", "--only", "dof", "--core", "99999"]) == 2
    assert "--core 99999: not a CPU this process may run on" in _one_error(
        capsys.readouterr().err)
    assert bench_main(["--quick", "--only", "dof", "--scaling-cycles", "0"]) == 2
    assert "--scaling-cycles" in _one_error(capsys.readouterr().err)


@pytest.mark.parametrize("command", ["compare", "bench", "design"])
def test_an_unwritable_out_is_refused_before_the_work(
        command: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("a file, not a folder")
    marker = tmp_path / "imported"
    task = tmp_path / "marker.py"  # a sweep would import it (and leave the marker)
    task.write_text(f"open({str(marker)!r}, 'w').close()\n" + LINE.read_text())
    for out in (str(blocker), str(blocker / "sub"), "/proc/taskqp-out"):
        argv = {"compare": [str(task), "--quiet"], "bench": ["--quick", "--only", "dof"],
                "design": ["tunnel_5x5", "--max-nfev", "1"]}[command]
        assert main([command, *argv, "--out", out]) == 2
        assert "--out" in _one_error(capsys.readouterr().err)
    assert not marker.exists()


def test_design_options_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert design_main(["tunnel_5x5", "--max-nfev", "0"]) == 2
    assert "--max-nfev: expected a finite number >= 1" in _one_error(capsys.readouterr().err)
    out = tmp_path / "a" / "b"
    for name in ("../../escaped", str(tmp_path / "abs"), "x/y", "..", ""):
        assert design_main(["tunnel_5x5", "--max-nfev", "1", "--out", str(out),
                            "--name", name]) == 2
        assert "--name" in _one_error(capsys.readouterr().err)
    assert list(tmp_path.rglob("*")) == []  # nothing written, no folder made


# ------------------------------------------------------------------- --out
def test_design_out_is_not_clobbered(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.toml").write_text("# the user's own robot\n")
    base = ["tunnel_5x5", "--max-nfev", "2", "--no-plot", "--out", str(out)]
    assert design_main([*base, "--name", "first"]) == 2  # not empty, not a design output
    assert "--force" in _one_error(capsys.readouterr().err)
    assert design_main([*base, "--name", "first", "--force"]) == 0
    assert {p.name for p in out.iterdir()} == {"mine.toml", "first.toml", "design.json",
                                               ".taskqp-design.json"}
    # its own previous output: replaced without --force, the stale table removed
    assert design_main([*base, "--name", "second"]) == 0
    capsys.readouterr()
    assert {p.name for p in out.iterdir()} == {"mine.toml", "second.toml", "design.json",
                                               ".taskqp-design.json"}
    assert (out / "mine.toml").read_text() == "# the user's own robot\n"


def test_compare_out_is_not_clobbered_and_keeps_no_stale_plot(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    task = _chatty(tmp_path, duration=0.1)
    other = tmp_path / "other.py"
    other.write_text(task.read_text())
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.md").write_text("mine")
    (out / "report.md").write_text("my own report")
    base = ["--solvers", "reference", "--quiet", "--out", str(out), "--dpi", "20"]
    assert compare_main([str(task), *base]) == 2
    assert "is not empty" in _one_error(capsys.readouterr().err)
    assert (out / "report.md").read_text() == "my own report"
    assert compare_main([str(task), *base, "--force"]) == 0
    assert (out / "plots" / "chatty_errors.png").is_file()
    assert compare_main([str(other), *base]) == 0  # its own output: no --force needed
    capsys.readouterr()
    plots = {p.name for p in (out / "plots").iterdir()}
    assert "other_errors.png" in plots and "chatty_errors.png" not in plots
    assert (out / "notes.md").read_text() == "mine"
    manifest = json.loads((out / ".taskqp-compare.json").read_text())
    assert manifest["command"] == "taskqp compare" and "report.md" in manifest["files"]


def test_compare_exits_1_when_every_run_fails(tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("def scenario():\n    raise RuntimeError('no robot today')\n")
    code = compare_main([str(bad), "--solvers", "reference,qp-strict", "--quiet", "--out",
                         str(tmp_path / "out"), "--no-plots"])
    assert code == 1
    err = capsys.readouterr().err
    assert "no run succeeded: 2 of 2 failed (2 error, 0 timeout)" in err
    assert "no robot today" in err
    assert (tmp_path / "out" / "report.md").is_file()  # the report says what failed


# ------------------------------------------------------- Ctrl-C and SIGTERM
@pytest.mark.parametrize(("sig", "code", "said"), [
    (signal.SIGINT, 130, "taskqp: interrupted"),
    (signal.SIGTERM, 143, "taskqp: terminated (SIGTERM)"),
])
def test_a_signal_ends_a_run_with_one_line(sig: int, code: int, said: str,
                                           tmp_path: Path) -> None:
    task = _chatty(tmp_path, duration=3600.0)
    proc = popen_sigint([sys.executable, "-m", "taskqp", "run", str(task)],
                        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        assert proc.stderr is not None
        line = proc.stderr.readline()  # blocks until the first cycle ran (or EOF)
        assert "chatty: running" in line
        os.kill(proc.pid, sig)
        _, err = proc.communicate(timeout=60)
        assert proc.returncode == code, err[-3000:]
        assert err.strip() == said and "Traceback" not in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)


def test_a_closed_pipe_ends_quietly() -> None:
    """`taskqp robots | head -1`: a reader that goes away ends the command quietly (exit 141),
    not with a BrokenPipeError traceback."""
    import subprocess
    import sys

    code = ("import sys\nfrom taskqp.boundary import guarded\n"
            "def body():\n    raise BrokenPipeError(32, 'Broken pipe')\n"
            "sys.exit(guarded(body))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert b"Traceback" not in out.stderr, out.stderr.decode()[-2000:]
    assert out.returncode == 141


def test_version_is_printed() -> None:
    """``taskqp --version`` and ``python -m taskqp --version`` (shared/API.md)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "taskqp", "--version"], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0 and out.stdout.startswith("taskqp "), out.stderr
