"""taskqp.viz: a real meshcat server, checked in a real headless Chromium.

The browser tests screenshot the live page (served by the meshcat server
the Viewer starts) and the recorded HTML file (file:// URL), and check
pixel colours where the viewer's camera (``Viewer.camera.project``) says
the robot's links and the obstacles are. They skip only when no Chromium
binary is installed (Debian: ``apt-get install chromium chromium-driver``;
``.ci/run`` does it).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest
from conftest import popen_sigint

import taskqp
from taskqp import viz
from taskqp.errors import VizError

ROOT = Path(__file__).resolve().parents[2]
PLANAR_LINE = ROOT / "tasks" / "planar_line.py"
W, H = 800, 600

CHROMIUM = shutil.which("chromium") or viz.find_chromium()
needs_chromium = pytest.mark.skipif(
    CHROMIUM is None,
    reason="no chromium binary found: install the Debian packages chromium and "
    "chromium-driver (.ci/run does) to run the headless-browser tests",
)


# ----------------------------------------------------------------- helpers
def _png(path: Path) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as img:
        return np.asarray(img.convert("RGB"), dtype=int)


def _is_blue(px: np.ndarray) -> np.ndarray:  # the robot (viz.style.ROBOT_COLOR, shaded)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return (b > r + 45) & (b > g + 15)


def _is_red(px: np.ndarray) -> np.ndarray:  # obstacles (viz.style.OBSTACLE_COLOR)
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return (r > g + 60) & (r > b + 60)


def _is_green(px: np.ndarray) -> np.ndarray:
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return (g > r + 50) & (g > b + 40)


def _is_orange(px: np.ndarray) -> np.ndarray:  # the translucent ghost over the floor
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    return (r > b + 35) & (g > b + 10) & (r >= g)


def _fraction(img: np.ndarray, xy: np.ndarray, pred, half: int = 4) -> float:
    """Fraction of pixels within ``half`` px of xy that satisfy ``pred``."""
    x, y = (round(float(c)) for c in xy)
    assert half <= x < W - half and half <= y < H - half, f"point {x, y} is off screen"
    return float(pred(img[y - half: y + half + 1, x - half: x + half + 1]).mean())


def _link_midpoints(robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
    """World midpoints of the DH link capsules at q."""
    data = robot.model.createData()
    pin.forwardKinematics(robot.model, data, q)
    out = []
    for cap in robot.capsules:
        M = data.oMi[robot.model.getJointId(cap.joint)]
        out.append(M.act(0.5 * (np.asarray(cap.p0) + np.asarray(cap.p1))))
    return np.asarray(out)


def _server_children(pid: int | None = None) -> list[int]:
    """meshcat server processes whose parent is ``pid`` (default: this process)."""
    pid = os.getpid() if pid is None else pid
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ")
            status = Path(f"/proc/{entry}/status").read_text()
        except OSError:
            continue
        ppid = int(status.split("PPid:")[1].split()[0])
        state = status.split("State:")[1].split()[0]
        if b"meshcat.servers.zmqserver" in cmd and ppid == pid and state != "Z":
            found.append(int(entry))
    return found


def _alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return False
    return status.split("State:")[1].split()[0] != "Z"


def _all_gone(pids: list[int], timeout: float = 10.0) -> bool:
    """Whether every process of ``pids`` has ended within ``timeout`` s (zombies count
    as ended: a container's PID 1 may never reap them)."""
    deadline = time.monotonic() + timeout
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.05)
    return not any(_alive(p) for p in pids)


def _scene(box_color=(0.1, 0.75, 0.2)):
    """The planar 5-link line task plus a red ball and a green box near the line."""
    scen = taskqp.load_scenario(PLANAR_LINE)()
    ball = taskqp.Sphere([0.75, 0.20, 0.0], 0.07, name="ball")
    box = taskqp.Box([0.25, -0.45, 0.0], [0.16, 0.12, 0.10], name="crate")
    box.color = box_color  # viz reads an optional colour attribute
    scen.tasks.append(taskqp.ObstacleAvoidance([ball, box], rho0=0.15, mu=0.0005))
    return scen, ball, box


# ------------------------------------------------------------ browser tests
@needs_chromium
@pytest.mark.browser
def test_live_page_draws_robot_and_obstacles_where_the_camera_says(tmp_path):
    scen, ball, box = _scene()
    robot = scen.robot
    ctrl = scen.controller("reference")
    viewer = viz.Viewer(label="reference", announce=None)
    try:
        assert viewer.url and viewer.url.startswith("http://")
        assert viewer.server_pid is not None and _alive(viewer.server_pid)
        viewer.start(ctrl, scen.q0)
        shot = viz.screenshot(viewer.url, tmp_path / "live0.png", width=W, height=H)
        img = _png(shot)
        cam = viewer.camera
        mids = cam.project(_link_midpoints(robot, scen.q0), W, H)
        for i, xy in enumerate(mids):
            assert _fraction(img, xy, _is_blue) > 0.5, f"link {i} not drawn at {xy}"
        assert _fraction(img, cam.project(ball.position, W, H)[0], _is_red) > 0.8
        assert _fraction(img, cam.project(box.position, W, H)[0], _is_green) > 0.8
        # a background pixel far from everything is neither robot nor obstacle
        corner = img[5:25, 5:25]
        assert not _is_blue(corner).any() and not _is_red(corner).any()

        # the robot moves: one simulated second later it is drawn at the new place
        q = scen.q0.copy()
        for k in range(100):
            t = k * scen.dt
            for cb in scen.callbacks:
                cb(t, q)
            qdot = ctrl.step(q, t)
            viewer.update(t, q, qdot, ctrl)
            q = robot.integrate(q, qdot, scen.dt)
        time.sleep(viewer.period)  # past the wall-clock throttle
        t = 100 * scen.dt
        qdot = ctrl.step(q, t)
        viewer.update(t, q, qdot, ctrl)
        assert viewer.shown_t == pytest.approx(t)
        assert any("/taskqp/avoidance/" in p for p in viewer.scene_paths())
        img = _png(viz.screenshot(viewer.url, tmp_path / "live1.png", width=W, height=H))
        for i, xy in enumerate(cam.project(_link_midpoints(robot, q), W, H)):
            assert _fraction(img, xy, _is_blue) > 0.5, f"moved link {i} not drawn at {xy}"
    finally:
        viewer.finish()
    assert not _server_children()


@needs_chromium
@pytest.mark.browser
def test_recording_is_a_self_contained_animation(tmp_path):
    scen, ball, _ = _scene()
    out = tmp_path / "run.html"
    viewer = viz.Viewer(live=False, record=out, label="reference", announce=None)
    res = scen.run("reference", duration=3.0, viewer=viewer)
    assert viewer.server_pid is None  # recording needs no server
    assert viewer.frames_recorded == 90  # 30 Hz over 3 s of simulated time
    html = out.read_text(encoding="utf-8")
    assert "MeshCat.Viewer" in html and "<script src" not in html
    assert "http://" not in html.split("<script>")[0]
    cam = viewer.camera
    q_end = res.log["q"][-1]
    q_start = scen.q0
    end = _png(viz.screenshot(f"{out}#t=end", tmp_path / "end.png", width=W, height=H))
    start = _png(viz.screenshot(f"{out}#t=0", tmp_path / "start.png", width=W, height=H))
    for i, xy in enumerate(cam.project(_link_midpoints(scen.robot, q_end), W, H)):
        assert _fraction(end, xy, _is_blue) > 0.5, f"final link {i} not at {xy}"
    for i, xy in enumerate(cam.project(_link_midpoints(scen.robot, q_start), W, H)):
        assert _fraction(start, xy, _is_blue) > 0.5, f"initial link {i} not at {xy}"
    # the tool moved: where it ended up is empty at t = 0
    tool_end = cam.project(scen.robot.frame_pose(q_end, "tool")[0], W, H)[0]
    assert _fraction(start, tool_end, _is_blue, half=2) < 0.2
    for img in (start, end):
        assert _fraction(img, cam.project(ball.position, W, H)[0], _is_red) > 0.8


@needs_chromium
@pytest.mark.browser
def test_ghost_replays_another_run_in_sync(tmp_path):
    scen, _, _ = _scene()
    # the other run: the same task from a different start, as a ghost
    other = taskqp.load_scenario(PLANAR_LINE)()
    other.q0 = np.array([-0.3, 0.9, 0.6, 0.5, 0.4])
    other.tasks[1].set_target(other.q0)
    ghost = other.run("qp", duration=2.0)
    out = tmp_path / "ghost.html"
    viewer = viz.Viewer(live=False, record=out, label="reference", announce=None)
    viewer.add_ghost(ghost.log, label="qp")
    scen.run("reference", duration=2.0, viewer=viewer)
    assert any(p.startswith("/taskqp/ghost/qp/") for p in viewer.scene_paths())
    cam = viewer.camera
    img = _png(viz.screenshot(f"{out}#t=0", tmp_path / "ghost0.png", width=W, height=H))
    mids = cam.project(_link_midpoints(scen.robot, other.q0), W, H)
    assert max(_fraction(img, xy, _is_orange) for xy in mids) > 0.5


@needs_chromium
@pytest.mark.browser
def test_ghost_shows_through_the_robot_where_the_runs_agree_and_the_clock_reads_t(tmp_path):
    """Both runs start at the same q0: the ghost lies inside the solid robot there and
    must still tint it (drawn as an overlay); the legend's clock reads the #t= time."""
    scen = taskqp.load_scenario(PLANAR_LINE)()
    plain, ghosted = tmp_path / "plain.html", tmp_path / "ghosted.html"
    shots = {}
    for out, with_ghost in ((plain, False), (ghosted, True)):
        viewer = viz.Viewer(live=False, record=out, label="reference", announce=None)
        if with_ghost:
            viewer.add_ghost(taskqp.load_scenario(PLANAR_LINE)().run("qp", duration=1.0).log,
                             label="qp")
        scen_run = taskqp.load_scenario(PLANAR_LINE)()
        scen_run.run("reference", duration=1.0, viewer=viewer)
        img = _png(viz.screenshot(f"{out}#t=0", tmp_path / f"{out.stem}.png", width=W, height=H))
        mids = viewer.camera.project(_link_midpoints(scen.robot, scen.q0), W, H)
        shots[with_ghost] = [img[round(y) - 2: round(y) + 3, round(x) - 2: round(x) + 3]
                             .reshape(-1, 3).mean(axis=0) for x, y in mids]
    for solid, tinted in zip(shots[False], shots[True], strict=True):
        assert _is_blue(solid)  # the robot alone
        assert tinted[0] > solid[0] + 25, (solid, tinted)  # orange over it
    with viz.HeadlessPage(f"{ghosted.resolve().as_uri()}#t=0.5") as page:
        deadline = time.monotonic() + 30
        text = ""
        while time.monotonic() < deadline and text != "0.50":
            time.sleep(0.2)
            reply = page.send("Runtime.evaluate", {"expression":
                              "(document.getElementById('taskqp-t') || {}).textContent"})
            text = reply["result"].get("value") or ""
        assert text == "0.50"


@needs_chromium
@pytest.mark.browser
def test_cli_record_and_render(tmp_path):
    out = tmp_path / "out.html"
    proc = subprocess.run(
        [sys.executable, "-m", "taskqp.cli.main", "run", str(PLANAR_LINE), "--record", str(out),
         "--duration", "1"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and out.stat().st_size > 100_000
    assert "recording written" in proc.stdout
    img = _png(viz.screenshot(f"{out}#t=end", tmp_path / "cli.png", width=W, height=H))
    assert _is_blue(img).mean() > 0.01  # the robot is in the picture
    # --json keeps stdout a single JSON object (the viewer talks on stderr)
    proc = subprocess.run(
        [sys.executable, "-m", "taskqp.cli.main", "run", str(PLANAR_LINE), "--record",
         str(tmp_path / "two.html"), "--duration", "0.5", "--ghost", "qp", "--json"],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["cycles"] == 50
    assert (tmp_path / "two.html").is_file()


@needs_chromium
@pytest.mark.browser
def test_wait_for_a_browser_then_pace_to_real_time(tmp_path):
    scen = taskqp.load_scenario(PLANAR_LINE)()
    viewer = viz.Viewer(announce=None, wait_for_browser=True, realtime=1.0)
    out: dict[str, float] = {}

    def run() -> None:
        t0 = time.monotonic()
        scen.run("reference", duration=1.0, viewer=viewer)
        out["wall"] = time.monotonic() - t0

    thread = threading.Thread(target=run)
    thread.start()
    try:
        time.sleep(0.5)
        assert thread.is_alive() and viewer.frames_drawn == 1  # the first frame, then waiting
        img = _png(viz.screenshot(viewer.url, tmp_path / "wait.png", width=W, height=H))
        assert _is_blue(img).mean() > 0.01
    finally:
        thread.join(60)
    assert out["wall"] >= 1.0  # one simulated second took at least a second
    assert viewer.frames_drawn > 10  # drawn at the display rate while it ran


README_VIZ = "taskqp run tasks/panda_path.py --viz"  # the README's live-view command


def _readline_until(stream, text: str, seen: list[str], limit: int = 60) -> str:
    """Lines of ``stream`` (kept in ``seen``) up to the first containing ``text``."""
    for _ in range(limit):
        line = stream.readline()
        seen.append(line)
        if text in line:
            return line
        if not line:
            break
    raise AssertionError(f"no line with {text!r} in {seen}")


@needs_chromium
@pytest.mark.browser
@pytest.mark.slow
def test_readme_viz_command_shows_the_robot_moving_then_holds(tmp_path):
    """The README's command, from the repository root: it waits for the page, runs in
    real time — two captures a second apart differ where the robot is — keeps the last
    frame up after the run, and Ctrl-C ends it (exit 0) with the server stopped."""
    readme = (ROOT / "README.md").read_text()
    assert README_VIZ in readme
    argv = README_VIZ.split()
    cmd = [sys.executable, "-m", "taskqp", *argv[1:]]
    proc = popen_sigint(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                        text=True)
    seen: list[str] = []
    try:
        url = _readline_until(proc.stdout, "http://", seen).split("open ")[1].split()[0]
        servers = _server_children(proc.pid)
        with viz.HeadlessPage(url, width=W, height=H) as page:
            _readline_until(proc.stdout, "the run starts", seen)  # after the page drew it
            a = _png(page.capture(tmp_path / "a.png"))
            time.sleep(1.0)
            b = _png(page.capture(tmp_path / "b.png"))
            robot = _is_blue(a) | _is_blue(b)
            changed = np.abs(a - b).sum(axis=-1) > 60
            assert robot.mean() > 0.02, "no robot on the page"
            assert changed.sum() > 200, "the page did not change in a second"
            assert (changed & robot).sum() > 0.6 * changed.sum(), "the change is not the robot"
            _readline_until(proc.stdout, "keeps its last frame", seen, limit=200)
            time.sleep(0.5)
            assert proc.poll() is None, "the command ended instead of holding"
            c = _png(page.capture(tmp_path / "c.png"))
            assert _is_blue(c).mean() > 0.02  # the last frame is still up
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
    assert "reached                  True" in "".join(seen)
    assert servers and _all_gone(servers)


def test_viz_gives_up_on_a_browser_after_the_timeout():
    """--viz without a browser: a message, then after --viz-timeout an error (exit 2),
    nothing run, the server stopped."""
    proc = subprocess.run(
        [sys.executable, "-m", "taskqp", "run", str(PLANAR_LINE), "--viz", "--viz-timeout",
         "1"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "waiting for a browser" in proc.stdout
    assert "no browser opened" in proc.stderr and "--viz-timeout" in proc.stderr
    assert "reached" not in proc.stdout


# --------------------------------------------------- server lifetime tests
@pytest.mark.browser
def test_server_stopped_after_finish_and_after_an_exception():
    scen = taskqp.load_scenario(PLANAR_LINE)()
    viewer = viz.Viewer(announce=None)
    pid = viewer.server_pid
    assert pid is not None and _alive(pid)
    scen.run("reference", duration=0.3, viewer=viewer)
    assert not _alive(pid)

    def boom(t, q):
        if t >= 0.2:
            raise RuntimeError("callback failed")

    viewer = viz.Viewer(announce=None)
    pid = viewer.server_pid
    ctrl = scen.controller("reference")
    with pytest.raises(RuntimeError, match="callback failed"):
        taskqp.sim.simulate(ctrl, scen.q0, 1.0, scen.dt, [*scen.callbacks, boom], viewer=viewer)
    assert not _alive(pid)
    viewer.finish()  # idempotent
    assert not _server_children()


@pytest.mark.browser
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_server_stopped_on_ctrl_c_and_when_the_parent_is_killed():
    cmd = [sys.executable, "-m", "taskqp.cli.main", "run", str(PLANAR_LINE), "--viz",
           "--duration", "100000"]
    for how in (signal.SIGINT, signal.SIGKILL):
        proc = popen_sigint(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            line = proc.stdout.readline()
            assert "http://" in line, line
            deadline = time.monotonic() + 10
            servers = _server_children(proc.pid)
            while not servers and time.monotonic() < deadline:
                time.sleep(0.05)
                servers = _server_children(proc.pid)
            assert servers, "no meshcat server child found"
            time.sleep(0.3)  # the run is going
            proc.send_signal(how)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            proc.stdout.close()
            proc.stderr.close()
        assert _all_gone(servers), f"server left running after {how!r}"


@pytest.mark.browser
def test_attach_to_a_running_server_and_leave_it_running():
    owner = viz.Viewer(announce=None)
    try:
        guest = viz.Viewer(zmq_url=owner.zmq_url, announce=None)
        assert guest.server_pid is None and guest.url == owner.url
        scen = taskqp.load_scenario(PLANAR_LINE)()
        scen.run("reference", duration=0.3, viewer=guest)
        assert _alive(owner.server_pid)
    finally:
        owner.finish()
    with pytest.raises(VizError, match="no meshcat server answered"):
        viz.Viewer(zmq_url="tcp://127.0.0.1:5", announce=None, connect_timeout=0.5)


# ----------------------------------------------------------- no browser
def test_update_is_throttled_and_cheap_when_not_drawing():
    scen = taskqp.load_scenario(PLANAR_LINE)()
    viewer = viz.Viewer(live=False, record=None, announce=None, rate=10.0)
    ctrl = scen.controller("reference")
    viewer.start(ctrl, scen.q0)
    q, qdot = scen.q0, np.zeros(scen.robot.nv)
    viewer.update(0.0, q, qdot, ctrl)
    t0 = time.perf_counter()
    n = 20000
    for _ in range(n):
        viewer.update(0.05, q, qdot, ctrl)  # within the same 1/rate interval
    per_call = (time.perf_counter() - t0) / n
    assert per_call < 5e-6, f"{per_call * 1e6:.2f} µs per skipped update"
    viewer.finish()


def test_recorded_frames_follow_simulated_time(tmp_path):
    scen = taskqp.load_scenario(PLANAR_LINE)()
    out = tmp_path / "r.html"
    viewer = viz.Viewer(live=False, record=out, announce=None, rate=20.0)
    scen.run("reference", duration=1.0, viewer=viewer)
    assert viewer.frames_recorded == 20
    assert viewer.frames_drawn == 2  # the first and the final state (no live view)
    assert out.stat().st_size > 100_000


def test_viewer_draws_every_obstacle_kind(tmp_path):
    robot = taskqp.load_robot("panda")
    q0 = robot.neutral()
    rng = np.random.default_rng(0)
    cloud = taskqp.PointCloud(rng.uniform([0.6, -0.2, 0.0], [0.7, 0.2, 0.4], (300, 3)))
    cloud.colors = rng.uniform(0, 1, (300, 3))
    obstacles = [
        taskqp.Sphere([0.5, 0.3, 0.3], 0.05),
        taskqp.Box([0.5, -0.3, 0.1], [0.1, 0.1, 0.2]),
        taskqp.Capsule([0.3, 0.4, 0.0], [0.3, 0.4, 0.3], 0.03),
        taskqp.Cylinder([0.2, -0.4, 0.0], [0.2, -0.4, 0.2], 0.04),
        taskqp.Plane([0.0, 0.0, -1.0], 0.0),
        taskqp.ConvexMesh(rng.uniform(-0.05, 0.05, (20, 3)), position=[0.4, 0.0, 0.7]),
        taskqp.Mesh([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], [[0, 1, 2]], position=[0.2, 0.2, 0.8]),
        cloud,
    ]
    hand = taskqp.PoseTask("panda_hand", [0.4, 0.0, 0.5], [0.0, 1.0, 0.0, 0.0], kv=2.0, kw=2.0)
    avoid = taskqp.ObstacleAvoidance(obstacles, rho0=0.1, mu=0.001)
    ctrl = taskqp.Controller(robot, [hand, avoid, taskqp.PostureTask(q0, priority=1)])
    viewer = viz.Viewer(live=False, record=tmp_path / "all.html", announce=None)

    def move(t, q):
        obstacles[0].set_pose([0.5, 0.3 - 0.1 * t, 0.3])
        if t > 0.2:
            cloud.set_points(np.asarray(cloud.points) + 0.001)

    taskqp.sim.simulate(ctrl, q0, 0.5, 0.01, move, viewer=viewer)
    paths = viewer.scene_paths()
    for i in range(len(obstacles)):
        assert any(p.startswith(f"/taskqp/obstacles/{i}_") for p in paths), i
    assert sum("/cloud_" in p for p in paths) > 1  # changed points are recorded as snapshots
    assert sum(p.startswith("/taskqp/robot/") for p in paths) >= 8  # the Panda's meshes
    assert any(p.startswith("/taskqp/goal/") for p in paths)


def test_bad_arguments():
    with pytest.raises(taskqp.InputError, match="rate"):
        viz.Viewer(live=False, rate=0.0)
    viewer = viz.Viewer(live=False, announce=None)
    with pytest.raises(taskqp.InputError, match="add_ghost"):
        viewer.add_ghost({"t": [0.0, 0.1], "q": np.zeros((3, 5))})
    with pytest.raises(taskqp.InputError, match="add_ghost"):
        viewer.add_ghost({"q": np.zeros((3, 5))})
    scen = taskqp.load_scenario(PLANAR_LINE)()
    viewer.add_ghost({"t": [0.0], "q": np.zeros((1, 3))})  # wrong nq for this robot
    with pytest.raises(taskqp.InputError, match="nq"):
        viewer.start(scen.controller("reference"), scen.q0)


def test_self_collision_pairs_are_drawn_as_coloured_rods(tmp_path):
    """SelfCollisionAvoidance's link pairs get the rods (coloured by distance) that
    robot–obstacle points get, from one witness point to the other."""
    from taskqp.viz.scene import avoidance_rows

    scen = taskqp.load_scenario(ROOT / "tasks" / "panda_self_collision.py")()
    viewer = viz.Viewer(live=False, record=tmp_path / "self.html", announce=None)
    scen.run("qp", duration=1.5, viewer=viewer)
    task = next(t for t in scen.tasks if isinstance(t, taskqp.SelfCollisionAvoidance))
    rows = avoidance_rows(task)
    assert rows is not None
    rp, op, d = rows
    assert np.allclose(rp, task.points.points_a) and np.allclose(op, task.points.points_b)
    assert np.allclose(np.linalg.norm(rp - op, axis=1), np.abs(d), atol=1e-9)
    paths = viewer.scene_paths()
    assert any(p.startswith("/taskqp/avoidance/0/rod") for p in paths), paths
    assert "ρ₀" in (tmp_path / "self.html").read_text()  # the legend's contact … ρ₀ scale


def test_profile_removal_outlasts_a_helper_still_writing(tmp_path):
    """Chromium's helpers may write to the profile for a few ms after the main process
    is gone (CI saw 'Directory not empty: Default'); the removal retries until they stop."""
    from taskqp.viz.chromium import _remove_profile

    profile = tmp_path / "profile"
    (profile / "Default").mkdir(parents=True)
    stop = time.monotonic() + 0.3

    def writer() -> None:
        k = 0
        while time.monotonic() < stop:
            with contextlib.suppress(OSError):  # gone once the removal got there first
                (profile / "Default" / f"f{k}").write_text("x")
            k += 1

    t = threading.Thread(target=writer)
    t.start()
    _remove_profile(str(profile), tries=40, pause_s=0.05)  # up to 2 s, the writer stops at 0.3
    t.join()
    assert not profile.exists()


@needs_chromium
@pytest.mark.browser
def test_headless_page_close_ends_every_helper_and_removes_its_profile(tmp_path):
    page = tmp_path / "p.html"
    page.write_text("<html><body>hello</body></html>")
    with viz.HeadlessPage(page.resolve().as_uri()) as browser:
        pgid = browser._proc.pid
        profile = Path(browser._profile.name)
        assert profile.is_dir()
    assert _live_members(pgid) == []
    assert not profile.exists()


def _live_members(pgid: int) -> list[int]:
    """Pids of the process group that are still alive (:func:`_alive`: zombies count as
    dead)."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[2]) == pgid:  # stat's fifth field: the process group
            members.append(int(entry.name))
    return [pid for pid in members if _alive(pid)]
