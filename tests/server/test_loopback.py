"""Server and MuJoCo stand-in in closed loop over loopback zenoh, both started here.

Every check is on what the processes report (status stream, commands, the
report), counted in control cycles; time only bounds how long we wait (generous:
the machine is busy). The server and the stand-in run at 100 Hz, the stand-in in
lockstep (one period of physics per command answered), so the closed loop does
not depend on how busy the machine is.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

pytest.importorskip("zenoh")
pytest.importorskip("loop_rate_limiters")
pytest.importorskip("mujoco")
pytest.importorskip("rosbags")

from conftest import popen_sigint

from taskqp.server.messages import decode_joint_state, decode_status
from taskqp.server.transport import Keys, Link

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[2]
RATE = 100.0
STALE = 10
RAMP = 0.1  # s: accel limit = v_max / RAMP


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


class Loop:
    """A server on a fresh port, sim-robots on demand, and a listener on both streams."""

    def __init__(self, task: str, robot: str, tmp: Path, extra: list[str]) -> None:
        self.logs: list[Any] = []
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.task, self.robot, self.tmp = str(ROOT / "tasks" / task), robot, tmp
        self.report = tmp / "report"
        self.keys = Keys(f"t{self.port}")
        self.server = popen_sigint(
            [sys.executable, "-m", "taskqp", "serve", self.task, "--rate", str(RATE),
             "--stale-cycles", str(STALE), "--ramp-time", str(RAMP), "--listen",
             self.endpoint, "--prefix", self.keys.prefix, "--status-every", "5",
             "--report", str(self.report), "--json", *extra],
            stdout=subprocess.PIPE, stderr=self._log("server.err"), env=_env())
        self.sims: list[subprocess.Popen[bytes]] = []
        self.link = Link(connect=[self.endpoint])
        self.status_sub = self.link.subscribe(self.keys.status)
        self.command_sub = self.link.subscribe(self.keys.command)
        self.statuses: list[dict[str, Any]] = []
        self.commands: list[np.ndarray] = []

    def _log(self, name: str) -> Any:
        f = (self.tmp / name).open("w")  # closed in close()
        self.logs.append(f)
        return f

    def start_sim(self, *extra: str) -> None:
        log = self._log(f"sim{len(self.sims)}.err")
        self.sims.append(subprocess.Popen(
            [sys.executable, "-m", "taskqp", "sim-robot", self.robot, "--scenario", self.task,
             "--rate", str(RATE), "--lockstep", "--connect", self.endpoint, "--prefix",
             self.keys.prefix, *extra],
            stdout=subprocess.DEVNULL, stderr=log, env=_env()))

    def poll(self) -> None:
        for _, payload in Link.drain(self.status_sub):
            self.statuses.append(decode_status(payload))
        for _, payload in Link.drain(self.command_sub):
            self.commands.append(decode_joint_state(payload, "command").velocity)

    def wait_for(self, what: str, cond: Callable[[dict[str, Any]], bool],
                 timeout: float = 60.0) -> dict[str, Any]:
        """The first new status meeting ``cond`` (polling; fails after ``timeout`` s)."""
        seen = len(self.statuses)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            self.poll()
            for st in self.statuses[seen:]:
                if cond(st):
                    return st
            seen = len(self.statuses)
            if self.server.poll() is not None:
                break
            time.sleep(0.02)
        last = self.statuses[-1] if self.statuses else None
        err = (self.tmp / "server.err").read_text()[-2000:]
        raise AssertionError(f"no status with {what} (last: {last}); server stderr: {err}")

    def stop_server(self, sig: int = signal.SIGTERM) -> tuple[int, dict[str, Any]]:
        self.server.send_signal(sig)
        out, _ = self.server.communicate(timeout=60)
        self.poll()
        return self.server.returncode, json.loads(out.decode().strip().splitlines()[-1])

    def close(self) -> None:
        for p in [self.server, *self.sims]:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=30)
        self.link.close()
        for f in self.logs:
            f.close()


@pytest.fixture()
def loop(tmp_path: Path) -> Iterator[Callable[..., Loop]]:
    made: list[Loop] = []

    def make(task: str, robot: str, *extra: str) -> Loop:
        made.append(Loop(task, robot, tmp_path, list(extra)))
        return made[-1]

    yield make
    for lp in made:
        lp.close()


def _scenario(task: str) -> Any:
    from taskqp.sim.scenario import load_scenario

    return load_scenario(ROOT / "tasks" / task)()


def test_panda_shelf_reaches_under_physics_then_stops_with_zero_command(loop) -> None:
    scen = _scenario("panda_shelf.py")
    lp = loop("panda_shelf.py", "panda")
    lp.start_sim()
    lp.wait_for("mode ok", lambda s: s["mode"] == "ok")
    st = lp.wait_for("the goal reached", lambda s: s["reached"], timeout=60)
    assert st["position_error"] <= scen.position_tolerance
    # held for a while (the physics settles, it does not just pass through the goal)
    lp.wait_for("the goal held 100 cycles", lambda s: s["reached"] and
                s["cycle"] >= st["cycle"] + 100, timeout=30)
    code, metrics = lp.stop_server()
    assert code == 143  # SIGTERM
    assert lp.statuses[-1]["mode"] == "stopped"
    assert np.all(lp.commands[-1] == 0.0)  # the last command sent is a zero command
    assert metrics["reached"]
    assert metrics["min_clearance"] >= scen.clearance_margin
    assert metrics["collisions"] == 0
    assert metrics["guard"]["non_finite"] == 0
    report = json.loads((lp.report / "report.json").read_text())
    assert report["kinematic"]["reached"]
    assert report["physics"]["latency_ms"]["n"] > 100
    assert "state-to-command latency" in (lp.report / "report.md").read_text()


def test_moving_obstacle_under_physics_keeps_clearance_and_tool(loop) -> None:
    scen = _scenario("planar_moving.py")
    lp = loop("planar_moving.py", "planar:5")
    # the stand-in runs the file's duration (14 s simulated: the obstacle drifts at 5 cm/s
    # across the arm) and exits; the server then sees the state go stale
    lp.start_sim("--duration", str(scen.duration))
    lp.wait_for("mode ok", lambda s: s["mode"] == "ok")
    lp.wait_for("the stand-in done", lambda s: s["mode"] == "stale", timeout=150)
    code, metrics = lp.stop_server(signal.SIGINT)
    assert code == 130  # Ctrl-C
    assert lp.statuses[-1]["mode"] == "stopped" and np.all(lp.commands[-1] == 0.0)
    assert metrics["min_clearance"] is not None
    assert metrics["min_clearance"] >= scen.clearance_margin
    assert metrics["collisions"] == 0
    assert metrics["reached"], metrics  # the tool holds its point at the end
    assert metrics["final_position_error"] <= scen.position_tolerance
    assert lp.statuses[-1]["rejected_total"] == 0


def test_killed_robot_ramps_to_zero_reports_stale_and_restart_resumes(loop) -> None:
    lp = loop("panda_shelf.py", "panda")
    lp.start_sim()
    lp.wait_for("moving", lambda s: s["mode"] == "ok" and s["command_max_abs"] > 0.05)
    lp.poll()
    n_before = len(lp.commands)
    lp.sims[0].kill()  # SIGKILL: the robot is gone without a word
    lp.sims[0].wait(timeout=30)
    stale = lp.wait_for("mode stale", lambda s: s["mode"] == "stale")
    assert stale["state_age_cycles"] == STALE + 1  # reported in the first cycle past N
    assert "stale" in stale["reason"]
    zero_status = lp.wait_for("command zero",
                              lambda s: s["mode"] == "stale" and s["command_max_abs"] == 0)
    # the ramp from at most v_max takes RAMP * RATE cycles; statuses come every 5 cycles
    assert zero_status["cycle"] - stale["cycle"] <= math.ceil(RAMP * RATE) + 5
    lp.poll()
    after = np.array(lp.commands[n_before:])
    v_max = _scenario("panda_shelf.py").robot.velocity_limit
    steps = np.abs(np.diff(after, axis=0))
    assert np.all(steps <= v_max / RAMP / RATE * (1 + 1e-9))  # within the accel limit
    assert np.all(np.abs(after) <= v_max)
    zero = int(np.flatnonzero(np.all(after == 0.0, axis=1))[0])
    assert np.all(after[zero:] == 0.0)  # and it stays stopped while the robot is gone
    lp.start_sim()  # a new robot process, at q0 again
    resumed = lp.wait_for("mode ok again", lambda s: s["mode"] == "ok")
    assert resumed["resumes"] >= 1
    lp.wait_for("the goal reached after the restart", lambda s: s["reached"], timeout=60)
    _, metrics = lp.stop_server()
    assert metrics["stale_events"] >= 1 and metrics["reached"]
