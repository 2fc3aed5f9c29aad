"""Live visualization in meshcat, self-contained HTML recordings, and screenshots.

::

    viewer = taskqp.viz.Viewer()                       # starts a meshcat server, prints its URL
    taskqp.sim.simulate(ctrl, q0, 5.0, 0.01, viewer=viewer)

    taskqp.viz.Viewer(live=False, record="run.html")   # no server: an offline HTML animation

:class:`Viewer` implements the viewer protocol of :func:`taskqp.sim.simulate`
(``start``/``update``/``finish``). It draws, under the meshcat path
``/taskqp``:

* the robot — URDF visual meshes (``robot.visual_model``, sent as compact
  binary triangle meshes) or, for DH robots, the link capsules of
  ``robot.capsules`` with dark joint cylinders;
* the obstacles of every task that has an ``obstacles`` list (spheres,
  boxes, capsules, cylinders, planes, convex and triangle meshes, point
  clouds coloured by an ``obstacle.color`` (r, g, b[, a]) / ``colors``
  (N, 3) attribute, else by height), moving when they move;
* the goal of every :class:`~taskqp.tasks.PoseTask` (a frame triad, or a
  sphere for a position-only task) and the end-effector path traced so far;
* every active obstacle avoidance point of an
  :class:`~taskqp.tasks.avoidance.ObstacleAvoidance` task (its ``points``) as a
  rod from the obstacle point to the robot point, coloured by distance: red
  at contact, yellow at ρ₀/2, green at ρ₀;
* the commanded end-effector velocity J q̇ as an arrow (length = the
  distance covered in ``velocity_scale`` s, default 1 s);
* optionally a translucent *ghost* robot replaying another run's log in sync
  (:meth:`Viewer.add_ghost`), e.g. the other solver on the same task.

Throttling: :meth:`Viewer.update` returns after one float comparison unless
``1/rate`` s of *simulated* time passed since the last frame; live, a frame
is also skipped when less than ``1/rate`` s of *wall* time passed since the
last drawn one, so a fast simulation is never slowed down by drawing (the
run is shown fast-forwarded; ``realtime=1.0`` paces it to the wall clock
instead). Live commands are pipelined to the server (no round trip per
command) and dropped, never waited for, when the server falls behind.

Recording: with ``record=PATH`` every display-rate frame (simulated time)
becomes a keyframe of a three.js animation; :meth:`finish` writes a single
HTML file holding meshcat's viewer JavaScript, the scene and the animation
(:meth:`Viewer.static_html`), which plays offline in any browser. It is
generated from a local copy of the scene, so recording needs no server.
Live *and* recording, the animation is also sent to the open browser at the
end: the page replays the run at its real speed.

Server lifetime: ``Viewer()`` starts ``meshcat.servers.zmqserver`` as a
child process (or, with ``zmq_url``, attaches to a running server it then
leaves alone). The child is stopped in :meth:`finish`, which
:func:`~taskqp.sim.simulate` calls also on exceptions and Ctrl-C; it is also
stopped when the Viewer is garbage-collected or the interpreter exits, and —
on Linux — dies with its parent even when that is killed outright
(``PR_SET_PDEATHSIG``).

meshcat 0.3.2 with numpy 2: ``meshcat.transformations`` and
``meshcat.animation`` (which use ``copy=False``) and ``Visualizer.close()``
are not used; every transform is sent as float64 Python floats; camera
placement is done with plain ``set_property`` commands.

Camera: the scene under ``/taskqp`` is shifted so that the centre of the
task (robot, goals, obstacles, ghost path) sits at meshcat's origin, which
is the point the default camera orbits and looks at; the camera is placed
to frame that region (see :class:`Camera`). ``viewer.vis`` is a
``meshcat.Visualizer`` over the same connection for drawing extra things
(recorded too).
"""

from __future__ import annotations

import base64
import contextlib
import html as _html
import itertools
import math
import os
import selectors
import shutil
import struct
import subprocess
import sys
import tempfile
import time
import warnings
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import pinocchio as pin
import umsgpack
import zmq

with warnings.catch_warnings():  # meshcat 0.3.2 imports a deprecated pyzmq module
    warnings.simplefilter("ignore", DeprecationWarning)
    import meshcat
    import meshcat.geometry as mg

from taskqp.errors import InputError, VizError
from taskqp.spatial import matrices_to_quaternions_xyzw, quaternion_to_matrix
from taskqp.tasks.pose import PoseTask

__all__ = [
    "Camera",
    "Viewer",
    "VizError",
    "find_chromium",
    "screenshot",
]

ROOT = "/taskqp"
_CAMERA = "/Cameras/default/rotated/<object>"
_HIDDEN = 1e-9  # scale of a hidden object (three.js cannot decompose a zero scale)

# ----------------------------------------------------------------- palette
# (r, g, b) in [0, 1]; chosen to stay distinct on the light background.
ROBOT_COLOR = (0.30, 0.50, 0.80)
JOINT_COLOR = (0.22, 0.24, 0.28)
GHOST_COLOR = (0.98, 0.55, 0.10)
GHOST_OPACITY = 0.35
OBSTACLE_COLOR = (0.85, 0.22, 0.20)
OBSTACLE_OPACITY = 0.6
PLANE_OPACITY = 0.30
PATH_COLOR = (0.05, 0.20, 0.55)
GHOST_PATH_COLOR = (0.85, 0.40, 0.00)
GOAL_COLOR = (0.10, 0.65, 0.30)
VELOCITY_COLOR = (0.78, 0.10, 0.78)
FLOOR_COLOR = (0.92, 0.93, 0.95)
GRID_COLOR = (0.62, 0.65, 0.70)
BACKGROUND_TOP = (0.97, 0.98, 1.00)
BACKGROUND_BOTTOM = (0.80, 0.84, 0.90)
_DEFAULT_MESH_COLOR = (0.9, 0.9, 0.9, 1.0)  # pinocchio's colour when the URDF gives none


# ================================================================ helpers
def _hex(rgb: Sequence[float]) -> int:
    r, g, b = (min(255, max(0, round(255 * float(c)))) for c in rgb[:3])
    return (r << 16) | (g << 8) | b


def _color(value: Any, default: Sequence[float]) -> tuple[float, float, float, float]:
    """(r, g, b, a) in [0, 1] from an int 0xRRGGBB, '#rrggbb', or 3/4 floats (0-1 or 0-255)."""
    if value is None:
        value = default
    if isinstance(value, str):
        text = value.lstrip("#")
        value = int(text, 16)
    if isinstance(value, int | np.integer):
        v = int(value)
        return ((v >> 16) & 255) / 255, ((v >> 8) & 255) / 255, (v & 255) / 255, 1.0
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size not in (3, 4) or not np.all(np.isfinite(arr)):
        raise InputError(f"colour: expected 3 or 4 numbers, got {value!r}")
    if arr.max() > 1.0:
        arr = arr / 255.0
    a = float(arr[3]) if arr.size == 4 else 1.0
    return float(arr[0]), float(arr[1]), float(arr[2]), a


def _material(rgb: Sequence[float], opacity: float = 1.0, *, kind: str = "phong",
              transparent: bool | None = None) -> Any:
    """A meshcat material; translucent ones do not write depth. ``transparent=True``
    with opacity 1 puts an opaque-looking object in three.js's transparent pass,
    where ``renderOrder`` orders it (see :data:`_ORDER`)."""
    props: dict[str, Any] = {}
    if opacity < 1.0:
        props["depthWrite"] = False
    if transparent is None:
        transparent = opacity < 1.0
    if kind == "phong":
        return mg.MeshPhongMaterial(color=_hex(rgb), opacity=opacity, transparent=transparent,
                                    shininess=40, **props)
    if kind == "basic":
        return mg.MeshBasicMaterial(color=_hex(rgb), opacity=opacity,
                                    transparent=opacity < 1.0, **props)
    return mg.LineBasicMaterial(color=_hex(rgb), opacity=opacity, transparent=opacity < 1.0)


# renderOrder in three.js's transparent pass: the ghost first, then the solid
# robot (opaque-looking, writing depth, so it always covers the ghost instead of
# blending into a grey), then translucent obstacles and markers over both.
_ORDER = {"ghost": 0, "robot": 1, "translucent": 2}


class _Object(mg.Object):
    """A meshcat object whose three.js node is named ``<object>`` (animation tracks
    such as ``<object>.material.color`` address it by that name)."""

    def __init__(self, kind: str, geometry: Any, material: Any,
                 order: int | None = None) -> None:
        super().__init__(geometry, material)
        self._type = kind
        self.order = order

    def lower(self) -> dict[str, Any]:
        data = super().lower()
        data["object"]["name"] = "<object>"
        if self.order is not None:
            data["object"]["renderOrder"] = self.order
        return data


def _mesh(V: np.ndarray, F: np.ndarray, rgb: Sequence[float], opacity: float = 1.0,
          order: int | None = None) -> _Object:
    if order is None and opacity < 1.0:
        order = _ORDER["translucent"]
    return _Object("Mesh", mg.TriangularMeshGeometry(V, F),
                   _material(rgb, opacity, transparent=True if order is not None else None),
                   order)


def _basis(d: np.ndarray) -> np.ndarray:
    """A rotation (3, 3) whose first column is the unit vector ``d``."""
    d = np.asarray(d, dtype=float)
    d = d / np.linalg.norm(d)
    helper = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    y = np.cross(helper, d)
    y /= np.linalg.norm(y)
    return np.column_stack([d, y, np.cross(d, y)])


def _revolve(profile: Sequence[tuple[float, float]], n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Surface of revolution about the local x axis.

    ``profile`` lists (x, radius) from one end to the other; radius 0 is a
    pole. Repeating a profile point gives a sharp edge (separate normals).
    """
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.column_stack([np.cos(phi), np.sin(phi)])
    verts: list[np.ndarray] = []
    rows: list[tuple[int, int]] = []  # (start index, count) of each profile entry
    count = 0
    for x, r in profile:
        if r <= 0.0:
            verts.append(np.array([[x, 0.0, 0.0]]))
            rows.append((count, 1))
            count += 1
        else:
            verts.append(np.column_stack([np.full(n, x), r * ring]))
            rows.append((count, n))
            count += n
    faces: list[np.ndarray] = []
    j = np.arange(n)
    jn = (j + 1) % n
    for (a, na), (b, nb) in itertools.pairwise(rows):
        if na == 1 and nb == 1:
            continue
        if na == 1:
            faces.append(np.column_stack([np.full(n, a), b + jn, b + j]))
        elif nb == 1:
            faces.append(np.column_stack([a + j, a + jn, np.full(n, b)]))
        else:
            faces.append(np.column_stack([a + j, a + jn, b + jn]))
            faces.append(np.column_stack([a + j, b + jn, b + j]))
    return np.vstack(verts), np.vstack(faces).astype(np.uint32)


def _capsule_profile(length: float, radius: float, k: int = 7) -> list[tuple[float, float]]:
    """Profile of a capsule along x from 0 to ``length`` (hemispheres beyond)."""
    prof = []
    for a in np.linspace(-np.pi / 2, 0.0, k):
        prof.append((radius * np.sin(a), radius * np.cos(a)))
    for a in np.linspace(0.0, np.pi / 2, k):
        prof.append((length + radius * np.sin(a), radius * np.cos(a)))
    prof[0] = (-radius, 0.0)
    prof[-1] = (length + radius, 0.0)
    return prof


def capsule_mesh(p0: Any, p1: Any, radius: float, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """Vertices (N, 3) and triangles (M, 3) of a capsule around the segment p0–p1."""
    a, b = np.asarray(p0, dtype=float), np.asarray(p1, dtype=float)
    L = float(np.linalg.norm(b - a))
    V, F = _revolve(_capsule_profile(L, radius), n)
    R = _basis(b - a) if L > 1e-12 else np.eye(3)
    return V @ R.T + a, F


def _cylinder_x(length: float, radius: float, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder along x from 0 to ``length``."""
    return _revolve([(0.0, 0.0), (0.0, radius), (0.0, radius), (length, radius),
                     (length, radius), (length, 0.0)], n)


def _cone_x(length: float, radius: float, n: int = 16) -> tuple[np.ndarray, np.ndarray]:
    return _revolve([(0.0, 0.0), (0.0, radius), (0.0, radius), (length, 0.0)], n)


def _tube_mesh(points: np.ndarray, radius: float, n: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A tube (open ends) of ``radius`` around a short polyline (k, 3), k >= 2.

    The rings are oriented by one reference axis per polyline (the world axis
    least aligned with it), which is twist-free for the short chunks drawn here.
    """
    P = np.asarray(points, dtype=float)
    k = P.shape[0]
    T = np.gradient(P, axis=0)
    norms = np.linalg.norm(T, axis=1)
    T = np.where(norms[:, None] > 1e-12, T / np.maximum(norms, 1e-300)[:, None],
                 np.array([1.0, 0.0, 0.0]))
    ref = np.eye(3)[int(np.argmin(np.abs(T.sum(axis=0))))]
    N = ref - (T @ ref)[:, None] * T
    nn = np.linalg.norm(N, axis=1)
    bad = nn < 1e-6
    if np.any(bad):  # a tangent along the reference: use another axis there
        alt = np.eye(3)[(int(np.argmax(ref)) + 1) % 3]
        N[bad] = alt - (T[bad] @ alt)[:, None] * T[bad]
        nn[bad] = np.linalg.norm(N[bad], axis=1)
    N /= nn[:, None]
    B = np.cross(T, N)
    phi = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    ring = np.cos(phi)[None, :, None] * N[:, None, :] + np.sin(phi)[None, :, None] * B[:, None, :]
    V = P[:, None, :] + radius * ring
    a = (np.arange(k - 1)[:, None] * n + np.arange(n)[None, :]).reshape(-1)
    b = (np.arange(k - 1)[:, None] * n + (np.arange(n)[None, :] + 1) % n).reshape(-1)
    F = np.concatenate([np.column_stack([a, b, b + n]), np.column_stack([a, b + n, a + n])])
    return V.reshape(-1, 3), F.astype(np.uint32)


def _pack_str(text: str) -> bytes:
    raw = text.encode("utf-8")
    n = len(raw)
    if n < 32:
        return bytes([0xA0 | n]) + raw
    if n < 256:
        return b"\xd9" + bytes([n]) + raw
    return b"\xda" + struct.pack(">H", n) + raw


_TRANSFORM_HEAD = b"\x83" + _pack_str("type") + _pack_str("set_transform") + _pack_str("path")
_MATRIX_KEY = _pack_str("matrix") + b"\xdc\x00\x10"
_MATRIX_FMT = struct.Struct(">" + "Bd" * 16)


def _pack_transform(path: str, M: np.ndarray) -> bytes:
    """msgpack of ``{"type": "set_transform", "path": path, "matrix": M column-major}``
    (byte-identical to ``umsgpack.packb`` of that dict, ~20x faster)."""
    vals = M.T.reshape(-1).tolist()
    args: list[Any] = []
    for v in vals:
        args.append(0xCB)
        args.append(v)
    return _TRANSFORM_HEAD + _pack_str(path) + _MATRIX_KEY + _MATRIX_FMT.pack(*args)


_X_TO_Z = np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])  # maps x to z


def _homogeneous(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = p
    return M


def _f32(values: Any) -> umsgpack.Ext:
    """A Float32Array for meshcat's msgpack decoder."""
    return umsgpack.Ext(0x17, np.ascontiguousarray(values, dtype=np.float32).tobytes())


def _distance_color(d: float, rho0: float) -> tuple[float, float, float]:
    """Red at contact (d <= 0), yellow at rho0/2, green at rho0."""
    f = min(1.0, max(0.0, d / rho0)) if rho0 > 0 else 1.0
    red, yellow, green = (0.85, 0.08, 0.08), (0.95, 0.75, 0.05), (0.15, 0.70, 0.20)
    if f < 0.5:
        a, b, s = red, yellow, f / 0.5
    else:
        a, b, s = yellow, green, (f - 0.5) / 0.5
    return (a[0] + s * (b[0] - a[0]), a[1] + s * (b[1] - a[1]), a[2] + s * (b[2] - a[2]))


def _safe(name: str) -> str:
    return str(name).replace("/", "_").replace(" ", "_") or "_"


# ======================================================== scene mirror
class _Node(dict):
    """One path of the mirrored meshcat scene tree (children by name)."""

    __slots__ = ("object", "properties", "transform")

    def __init__(self) -> None:
        super().__init__()
        self.object: bytes | None = None
        self.properties: dict[str, bytes] = {}
        self.transform: bytes | None = None


class _Tree:
    """Local copy of what the meshcat server would hold (same semantics), so a
    static page can be written without a server."""

    def __init__(self) -> None:
        self.root = _Node()
        self.animation: bytes | None = None

    def _find(self, path: str) -> _Node:
        node = self.root
        for part in path.split("/"):
            if part:
                node = node.setdefault(part, _Node())
        return node

    def apply(self, kind: str, path: str, data: dict[str, Any], packed: bytes) -> None:
        if kind == "set_transform":
            self._find(path).transform = packed
        elif kind == "set_object":
            node = self._find(path)
            node.object = packed
            node.properties = {}
        elif kind == "set_property":
            self._find(path).properties[str(data.get("property"))] = packed
        elif kind == "set_animation":
            self.animation = packed
        elif kind == "delete":
            parts = [p for p in path.split("/") if p]
            if not parts:
                self.root = _Node()
                return
            parent = self._find("/".join(parts[:-1]))
            parent.pop(parts[-1], None)

    def commands(self) -> list[bytes]:
        out: list[bytes] = []

        def walk(node: _Node) -> None:
            if node.object is not None:
                out.append(node.object)
            out.extend(node.properties.values())
            if node.transform is not None:
                out.append(node.transform)
            for child in node.values():
                walk(child)

        walk(self.root)
        if self.animation is not None:
            out.append(self.animation)
        return out


def _viewer_js() -> str:
    path = Path(meshcat.__file__).resolve().parent / "viewer" / "dist" / "main.min.js"
    return path.read_text(encoding="utf-8").replace("</script", "<\\/script")


_PAGE = """<!DOCTYPE html>
<html>
<head>
<meta charset="utf-8">
<title>{title}</title>
<style>
body {{ margin: 0; overflow: hidden; font-family: sans-serif; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}
#taskqp-legend {{ position: absolute; left: 6px; top: 6px; max-width: 62vw;
  padding: 4px 8px; background: rgba(255, 255, 255, 0.8); border-radius: 4px;
  font-size: 11px; line-height: 1.5; color: #222; pointer-events: none; }}
#taskqp-legend i {{ display: inline-block; width: 10px; height: 10px; margin: 0 3px 0 6px;
  vertical-align: -1px; border-radius: 2px; }}
#taskqp-legend small {{ color: #555; }}
</style>
</head>
<body>
<div id="meshcat-pane"></div>
{legend}
<script>
{js}
</script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
var commands = [
{commands}
];
for (var i = 0; i < commands.length; i++) {{
  var raw = atob(commands[i]);
  var bytes = new Uint8Array(raw.length);
  for (var j = 0; j < raw.length; j++) {{ bytes[j] = raw.charCodeAt(j); }}
  viewer.handle_command_bytearray(bytes);
}}
// "#t=SECONDS" (or "#t=end") in the address opens the recording paused at that time
(function () {{
  var m = /(?:^|[#&])t=([^&]+)/.exec(location.hash);
  var a = viewer.animator;
  if (!m || !a.actions.length) return;
  var t = m[1] === "end" ? a.duration : parseFloat(m[1]);
  if (!isFinite(t)) return;
  a.pause();
  a.seek(Math.max(0, Math.min(a.duration, t)));
  a.display_progress(t);
}})();
</script>
</body>
</html>
"""


# ======================================================= server + link
def _stop_process(proc: subprocess.Popen[bytes]) -> None:
    """Terminate (then kill) a child process and reap it."""
    if proc.poll() is None:
        try:
            proc.terminate()
            proc.wait(timeout=3.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=3.0)
        except ProcessLookupError:
            pass
    else:
        proc.wait()


# The server is meshcat's own, run through a tiny launcher that asks Linux to
# terminate it when its parent dies (even by SIGKILL) and checks that the
# parent did not die before that request took effect.
_LAUNCHER = (
    "import os, signal, sys\n"
    "try:\n"
    "    import ctypes\n"
    "    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)\n"
    "except Exception:\n"
    "    pass\n"
    "if os.getppid() != int(sys.argv[1]):\n"
    "    sys.exit(0)\n"
    "sys.argv = sys.argv[:1] + sys.argv[2:]\n"
    "import runpy\n"
    "runpy.run_module('meshcat.servers.zmqserver', run_name='__main__')\n"
)


def _start_server(timeout: float = 30.0) -> tuple[subprocess.Popen[bytes], str, str]:
    """Start a meshcat server child; returns (process, zmq_url, web_url)."""
    env = dict(os.environ)
    site_dir = str(Path(meshcat.__file__).resolve().parent.parent)
    env["PYTHONPATH"] = site_dir + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH")
                                    else "")
    args = [sys.executable, "-u", "-c", _LAUNCHER, str(os.getpid())]
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.DEVNULL, env=env, start_new_session=True)
    urls: dict[str, str] = {}
    try:
        assert proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        buf = b""
        while len(urls) < 2:
            left = deadline - time.monotonic()
            if left <= 0:
                raise VizError(f"the meshcat server did not start within {timeout:g} s")
            if not sel.select(timeout=min(left, 0.5)):
                if proc.poll() is not None:
                    raise VizError(f"the meshcat server exited at start (code {proc.returncode})")
                continue
            chunk = os.read(proc.stdout.fileno(), 4096)
            if not chunk:
                raise VizError(f"the meshcat server exited at start (code {proc.wait()})")
            buf += chunk
            *lines, buf = buf.split(b"\n")
            for line in lines:
                key, _, value = line.decode("utf-8", "replace").strip().partition("=")
                if key in ("zmq_url", "web_url"):
                    urls[key] = value
        sel.close()
        proc.stdout.close()  # the server prints nothing else on stdout in normal use
    except BaseException:
        _stop_process(proc)
        raise
    return proc, urls["zmq_url"], urls["web_url"]


class _Link:
    """A pipelined connection to a meshcat server (DEALER talking to its REP).

    Commands are sent without waiting for their reply; replies are collected
    once per drawn frame (:meth:`collect`) or when too many are outstanding.
    When ``max_inflight`` replies are outstanding, droppable commands
    (transforms) are dropped instead of waited for.
    """

    def __init__(self, zmq_url: str, max_inflight: int = 400) -> None:
        self.url = zmq_url
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.connect(zmq_url)
        self.outstanding = 0
        self.max_inflight = max_inflight
        self.dropped = 0
        self.alive = True

    def collect(self) -> None:
        while self.outstanding:
            try:
                self.sock.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                return
            self.outstanding -= 1

    def drain(self, timeout: float | None) -> bool:
        """Wait for every outstanding reply (None: no limit, Ctrl-C aborts)."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.outstanding:
            wait_ms = 100 if deadline is None else int(max(0.0, deadline - time.monotonic()) * 1e3)
            if deadline is not None and wait_ms <= 0:
                return False
            if self.sock.poll(min(wait_ms, 100) if deadline is None else wait_ms):
                self.sock.recv_multipart()
                self.outstanding -= 1
        return True

    def request(self, command: bytes, timeout: float) -> bytes | None:
        if not self.drain(timeout):
            return None
        self.sock.send_multipart([b"", command])
        if not self.sock.poll(int(timeout * 1e3)):
            self.outstanding += 1  # the reply may still come
            return None
        return self.sock.recv_multipart()[-1]

    def send(self, frames: list[bytes], droppable: bool) -> bool:
        if not self.alive:
            return False
        if self.outstanding >= self.max_inflight:
            self.collect()
        if self.outstanding >= self.max_inflight:
            if droppable:
                self.dropped += 1
                return False
            if not self.drain(10.0):
                self.alive = False
                warnings.warn(f"meshcat server at {self.url} stopped answering; live view off",
                              RuntimeWarning, stacklevel=4)
                return False
        try:
            self.sock.send_multipart([b"", *frames], flags=zmq.NOBLOCK)
        except zmq.Again:
            self.dropped += 1
            return False
        self.outstanding += 1
        return True

    def close(self) -> None:
        with contextlib.suppress(zmq.ZMQError):
            self.sock.close(linger=0)


class _Window:
    """What ``meshcat.Visualizer`` talks to: the scene mirror plus an optional live link."""

    def __init__(self) -> None:
        self.tree = _Tree()
        self.link: _Link | None = None
        self.web_url: str | None = None
        self.zmq_url: str | None = None
        self.title = "taskqp"
        self.legend = ""

    def submit(self, data: dict[str, Any], droppable: bool = False) -> bool:
        kind, path = data["type"], data.get("path", "")
        return self.submit_packed(kind, path, umsgpack.packb(data), data, droppable)

    def submit_packed(self, kind: str, path: str, packed: bytes,
                      data: dict[str, Any] | None = None, droppable: bool = False) -> bool:
        self.tree.apply(kind, path, data or {}, packed)
        if self.link is None:
            return True
        return self.link.send([kind.encode(), path.encode(), packed], droppable)

    # meshcat.Visualizer's window interface
    def send(self, command: Any) -> None:
        self.submit(command.lower())

    def get_scene(self) -> str:
        cmds = ",\n".join(f'"{base64.b64encode(c).decode("ascii")}"' for c in self.tree.commands())
        return _PAGE.format(title=_html.escape(self.title), legend=self.legend,
                            js=_viewer_js(), commands=cmds)

    def open(self) -> None:
        if self.web_url:
            import webbrowser

            webbrowser.open(self.web_url, new=2)

    def wait(self) -> str:
        return "ok"


# ============================================================== recorder
class _Recorder:
    """Keyframes of transforms and colours at the display rate (simulated time)."""

    def __init__(self) -> None:
        self.times: list[float] = []
        self.tf: dict[str, list[tuple[int, np.ndarray]]] = {}
        self.colors: dict[str, list[tuple[int, tuple[float, float, float]]]] = {}

    def frame(self, t: float) -> None:
        self.times.append(float(t))

    def transform(self, path: str, M: np.ndarray) -> None:
        k = len(self.times) - 1
        samples = self.tf.get(path)
        if samples is None:
            self.tf[path] = [(k, M.copy())]
        elif not np.array_equal(samples[-1][1], M):
            samples.append((k, M.copy()))

    def color(self, path: str, rgb: tuple[float, float, float]) -> None:
        k = len(self.times) - 1
        samples = self.colors.get(path)
        if samples is None:
            self.colors[path] = [(k, rgb)]
        elif samples[-1][1] != rgb:
            samples.append((k, rgb))

    def _keys(self, samples: list[tuple[int, Any]], hidden: Any) -> tuple[list[int], list[Any]]:
        """Key frames of a piecewise-constant-or-moving sample list."""
        last = len(self.times) - 1
        ks: list[int] = []
        vs: list[Any] = []
        k0 = samples[0][0]
        if k0 > 0 and hidden is not None:
            ks.append(0)
            vs.append(hidden)
            if k0 - 1 > 0:
                ks.append(k0 - 1)
                vs.append(hidden)
        for i, (k, v) in enumerate(samples):
            if i > 0 and k - 1 > samples[i - 1][0]:
                ks.append(k - 1)
                vs.append(samples[i - 1][1])
            ks.append(k)
            vs.append(v)
        if ks[-1] < last:
            ks.append(last)
            vs.append(vs[-1])
        return ks, vs

    def lower(self) -> list[dict[str, Any]]:
        T = np.asarray(self.times)
        clips: dict[str, list[dict[str, Any]]] = {}
        for path, samples in self.tf.items():
            M0 = samples[0][1]
            hidden = M0.copy()
            hidden[:3, :3] *= _HIDDEN
            ks, vs = self._keys(samples, hidden)
            if len(ks) < 2 and samples[0][0] == 0:
                continue  # never changed: the static scene already holds it
            Ms = np.asarray(vs)
            pos = Ms[:, :3, 3]
            scale = np.linalg.norm(Ms[:, :3, :3], axis=1)  # column norms
            R = Ms[:, :3, :3] / scale[:, None, :]
            quat = matrices_to_quaternions_xyzw(R)
            times = _f32(T[ks])
            tracks = [
                {"name": ".position", "type": "vector3", "times": times, "values": _f32(pos)},
                {"name": ".quaternion", "type": "quaternion", "times": times,
                 "values": _f32(quat)},
            ]
            if np.any(np.abs(scale - 1.0) > 1e-9):
                tracks.append({"name": ".scale", "type": "vector3", "times": times,
                               "values": _f32(scale)})
            clips.setdefault(path, []).extend(tracks)
        for path, csamples in self.colors.items():
            ks, vs = self._keys(csamples, None)
            if len(ks) < 2:
                continue
            clips.setdefault(path, []).append(
                {"name": "<object>.material.color", "type": "color",
                 "times": _f32(T[ks]), "values": _f32(np.asarray(vs))})
        return [{"path": path, "clip": {"fps": 1, "name": "default", "tracks": tracks}}
                for path, tracks in clips.items()]


# ================================================================ camera
@dataclass(frozen=True)
class Camera:
    """Where the viewer's camera looks from: ``eye`` and ``target`` (world, m),
    vertical field of view ``fov`` (degrees), up = world z."""

    eye: np.ndarray
    target: np.ndarray
    fov: float

    def project(self, points: Any, width: int, height: int) -> np.ndarray:
        """Pixel coordinates (k, 2) (x right, y down) of world points (k, 3)
        in a ``width`` × ``height`` page; NaN behind the camera."""
        P = np.asarray(points, dtype=float).reshape(-1, 3)
        f = self.target - self.eye
        f = f / np.linalg.norm(f)
        r = np.cross(f, [0.0, 0.0, 1.0])
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        d = P - self.eye
        z = d @ f
        tan = math.tan(math.radians(self.fov) / 2)
        with np.errstate(divide="ignore", invalid="ignore"):
            x_ndc = (d @ r) / (z * tan * width / height)
            y_ndc = (d @ u) / (z * tan)
        px = np.column_stack([(x_ndc + 1) * 0.5 * width, (1 - y_ndc) * 0.5 * height])
        px[z <= 0] = np.nan
        return px


def _nice_step(extent: float) -> float:
    """A 1/2/5 × 10^k grid spacing giving about 10-20 cells over ``extent``."""
    raw = extent / 12.0
    k = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * k:
            return m * k
    return 10 * k


# ============================================================ mesh cache
_MESH_CACHE: dict[tuple[str, tuple[float, ...], int], tuple[np.ndarray, np.ndarray]] = {}


def _geometry_mesh(geom_obj: Any) -> tuple[np.ndarray, np.ndarray] | Any | None:
    """Vertices and triangles of a pinocchio GeometryObject's coal geometry (local
    frame), a meshcat primitive (box, sphere), or None when it cannot be drawn."""
    g = geom_obj.geometry
    kind = type(g).__name__
    if kind.startswith("BVHModel"):
        key = (str(geom_obj.meshPath), tuple(np.asarray(geom_obj.meshScale, dtype=float)),
               int(g.num_tris))
        hit = _MESH_CACHE.get(key)
        if hit is None:
            V = np.asarray(g.vertices(), dtype=float).reshape(-1, 3)
            tris = [g.tri_indices(i) for i in range(g.num_tris)]
            F = np.array([[t[0], t[1], t[2]] for t in tris], dtype=np.uint32).reshape(-1, 3)
            hit = (V, F)
            if key[0]:
                _MESH_CACHE[key] = hit
        return hit
    if kind == "Box":
        return mg.Box([float(2 * h) for h in g.halfSide])
    if kind == "Sphere":
        return mg.Sphere(float(g.radius))
    if kind in ("Cylinder", "Capsule"):
        L = 2.0 * float(g.halfLength)
        r = float(g.radius)
        V, F = _cylinder_x(L, r, 24) if kind == "Cylinder" else _revolve(_capsule_profile(L, r), 24)
        V = V - [L / 2, 0.0, 0.0]
        return V @ _X_TO_Z.T, F
    if kind.startswith("Convex"):
        try:
            from scipy.spatial import ConvexHull

            pts = np.asarray(g.points(), dtype=float).reshape(-1, 3)
            hull = ConvexHull(pts)
            return pts, hull.simplices.astype(np.uint32)
        except Exception:
            return None
    return None


# ================================================================ viewer
@dataclass
class _Ghost:
    label: str
    t: np.ndarray
    q: np.ndarray
    robot: Any
    data: Any = None
    nodes: list[tuple[str, int]] | None = None
    ee_fid: int = 0


class _Trace:
    """An end-effector path drawn as chunks of a tube: chunk i holds points
    i·C … (i+1)·C (C = ``chunk``) and, in a recording, becomes visible from
    the frame of its first segment. Live without recording, only the last
    ``max_chunks`` chunks are kept (older ones are deleted)."""

    def __init__(self, path: str, rgb: Sequence[float], chunk: int,
                 max_chunks: int | None) -> None:
        self.path = path
        self.rgb = tuple(rgb)
        self.chunk = chunk
        self.max_chunks = max_chunks
        self.points: list[np.ndarray] = []  # global points base, base + 1, ...
        self.base = 0
        self.count = 0  # points so far (global)
        self.first = 0  # oldest chunk still drawn
        self.sent_complete = 0  # chunks already sent in their final form
        self.sent_count = 0  # points when last sent

    def append(self, p: np.ndarray) -> None:
        self.points.append(p.copy())
        self.count += 1

    def last(self) -> np.ndarray | None:
        return self.points[-1] if self.points else None

    def n_chunks(self) -> int:
        return 0 if self.count < 2 else (self.count - 2) // self.chunk + 1

    def chunk_points(self, i: int) -> np.ndarray:
        a = i * self.chunk - self.base
        return np.asarray(self.points[a: a + self.chunk + 1])

    def drop_oldest(self) -> int:
        """Forget the oldest chunk; returns its index."""
        i = self.first
        self.first += 1
        keep_from = self.first * self.chunk
        del self.points[: keep_from - self.base]
        self.base = keep_from
        return i


class Viewer:
    """Meshcat viewer for :func:`taskqp.sim.simulate` (see the module docstring).

    Parameters
    ----------
    zmq_url : str | None
        Attach to a running meshcat server (``meshcat-server`` prints its
        ``zmq_url``) instead of starting one. That server is left running.
    live : bool
        Show the run in a browser (starts or attaches to a server). With
        ``live=False`` nothing but the recording is made, without a server.
    record : str | Path | None
        Write a self-contained HTML animation of the run to this file in
        :meth:`finish`.
    label : str
        Name of the robot shown (e.g. the solver), used in the scene tree and
        the recording's legend.
    announce : text stream | None
        Where the URL to open (and the recording's path) is printed.
    rate : float
        Display rate (Hz): frames per second of simulated time (and, live,
        at most that many per second of wall time).
    realtime : float | None
        Live only: pace the simulation to ``realtime`` × the wall clock
        (1.0 = real time) by sleeping in :meth:`update`, outside the timed
        control cycle. None (default): run as fast as possible.
    wait_for_browser : bool
        Live only: in :meth:`start`, block until a browser has the page open.
    velocity_scale : float
        The velocity arrow shows the distance covered in this many seconds.
    title : str | None
        Title of the recording's page (default "taskqp — LABEL").
    max_record_frames : int
        The recording stops (with a warning) after this many frames
        (default 36 000: 20 min at 30 Hz), bounding memory and file size.
    connect_timeout : float
        Seconds to wait for the server at ``zmq_url`` to answer.

    After a run, ``frames_recorded``/``frames_drawn`` count the frames,
    ``shown_t`` is the simulated time of the last frame sent live and
    ``camera`` (a :class:`Camera`) tells where the view looks from.
    """

    def __init__(
        self,
        zmq_url: str | None = None,
        live: bool = True,
        record: str | os.PathLike[str] | None = None,
        label: str = "",
        announce: IO[str] | None = sys.stdout,
        rate: float = 30.0,
        *,
        realtime: float | None = None,
        wait_for_browser: bool = False,
        velocity_scale: float = 1.0,
        title: str | None = None,
        max_record_frames: int = 36_000,
        connect_timeout: float = 5.0,
    ) -> None:
        if not (isinstance(rate, int | float) and math.isfinite(rate) and rate > 0):
            raise InputError(f"rate: expected a display rate > 0 Hz, got {rate!r}")
        if realtime is not None and not (math.isfinite(realtime) and realtime > 0):
            raise InputError(f"realtime: expected a speed factor > 0 or None, got {realtime!r}")
        self.live = bool(live or zmq_url)
        self.record = None if record is None else Path(record)
        self.label = str(label) or "robot"
        self.announce = announce
        self.rate = float(rate)
        self.period = 1.0 / self.rate
        self.realtime = realtime
        self.wait_for_browser = bool(wait_for_browser)
        self.velocity_scale = float(velocity_scale)
        self.max_record_frames = int(max_record_frames)
        self.connect_timeout = float(connect_timeout)
        self.shown_t: float | None = None
        self._window = _Window()
        self._window.title = title or f"taskqp — {self.label}"
        self.vis = meshcat.Visualizer(window=self._window)
        self._server: subprocess.Popen[bytes] | None = None
        self._finalizer: Any = None
        self._ghosts: list[_Ghost] = []
        self._started = False
        self._finished = False
        self._next_t = -math.inf
        self._t_last = 0.0
        self.frames_recorded = 0
        self.frames_drawn = 0
        self.camera: Camera | None = None
        self.centre = np.zeros(3)
        self.scale = 1.0
        if self.live:
            self._connect(zmq_url)

    # ----------------------------------------------------------- server
    def _connect(self, zmq_url: str | None) -> None:
        win = self._window
        if zmq_url is None:
            proc, zmq_url, web_url = _start_server()
            self._server = proc
            self._finalizer = weakref.finalize(self, _stop_process, proc)
        else:
            web_url = None
        try:
            link = _Link(zmq_url)
            if web_url is None:
                reply = link.request(b"url", timeout=self.connect_timeout)
                if reply is None:
                    link.close()
                    raise VizError(f"zmq_url: no meshcat server answered at {zmq_url!r} "
                                   f"within {self.connect_timeout:g} s (start one with "
                                   "`meshcat-server`)")
                web_url = reply.decode("utf-8", "replace")
                link.send([b"delete", ROOT.encode(), umsgpack.packb(
                    {"type": "delete", "path": ROOT})], droppable=False)
        except BaseException:
            self._stop_server()
            raise
        win.link, win.zmq_url, win.web_url = link, zmq_url, web_url
        where = (f"meshcat server at {zmq_url}" if self._server is None
                 else f"meshcat server pid {self._server.pid}, stopped at the end of the run")
        self._say(f"taskqp viz: open {web_url} in a browser to watch the run ({where})")

    def _say(self, text: str) -> None:
        if self.announce is not None:
            with contextlib.suppress(OSError, ValueError):  # a closed or broken stream
                print(text, file=self.announce, flush=True)

    @property
    def url(self) -> str | None:
        """The page to open (live), else None."""
        return self._window.web_url

    @property
    def zmq_url(self) -> str | None:
        return self._window.zmq_url

    @property
    def server_pid(self) -> int | None:
        """Process id of the meshcat server this viewer started (None if attached or offline)."""
        return None if self._server is None else self._server.pid

    @property
    def dropped(self) -> int:
        """Live transforms dropped because the server was behind."""
        link = self._window.link
        return 0 if link is None else link.dropped

    def _stop_server(self) -> None:
        link = self._window.link
        if link is not None:
            link.close()
            self._window.link = None
        if self._server is not None:
            if self._finalizer is not None:
                self._finalizer()  # runs _stop_process once
            else:
                _stop_process(self._server)

    # ------------------------------------------------------------- send
    def _set_object(self, path: str, obj: Any) -> None:
        self._window.submit({"type": "set_object", "object": obj.lower(), "path": path})

    def _set_transform(self, path: str, M: np.ndarray, droppable: bool = False) -> bool:
        return self._window.submit_packed("set_transform", path, _pack_transform(path, M),
                                          None, droppable)

    def _set_property(self, path: str, key: str, value: Any) -> None:
        self._window.submit({"type": "set_property", "path": path, "property": key,
                             "value": value})

    def _place(self, path: str, M: np.ndarray, force: bool = False) -> None:
        """A per-frame transform: recorded, and sent when this frame is drawn
        (``force``: sent now, for one-off events)."""
        if self._recording:
            self._rec.transform(path, M)
        if self._drawing or force:
            last = self._sent.get(path)
            if (last is None or not np.array_equal(last, M)) and self._set_transform(path, M, True):
                self._sent[path] = M

    # ------------------------------------------------------------ ghost
    def add_ghost(self, log: dict[str, Any], label: str = "ghost", robot: Any = None) -> None:
        """Replay another run (its ``log["t"]``, ``log["q"]``, e.g.
        ``simulate(...).log``) as a translucent robot in sync with the shown
        run. ``robot`` defaults to the shown run's robot."""
        if self._finished:
            raise InputError("add_ghost: this viewer has finished")
        try:
            t = np.asarray(log["t"], dtype=float).reshape(-1)
            q = np.asarray(log["q"], dtype=float)
        except (KeyError, TypeError, IndexError):
            raise InputError("add_ghost: log must hold arrays 't' (n,) and 'q' (n, nq)") from None
        if q.ndim != 2 or q.shape[0] != t.shape[0] or t.size == 0:
            raise InputError(f"add_ghost: log 't' {t.shape} and 'q' {q.shape} do not match")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(q))):
            raise InputError("add_ghost: log holds NaN or inf")
        ghost = _Ghost(_safe(label) if label else f"ghost{len(self._ghosts) + 1}", t, q, robot)
        self._ghosts.append(ghost)
        if self._started:
            self._build_ghost(ghost)

    def _check_ghost(self, ghost: _Ghost) -> None:
        robot = ghost.robot or self._robot
        ghost.robot = robot
        if ghost.q.shape[1] != robot.nq:
            raise InputError(f"add_ghost: log 'q' has {ghost.q.shape[1]} columns, robot "
                             f"{robot.name!r} has nq = {robot.nq}")
        name = self._robot.model.frames[self._ee_fid].name
        ghost.ee_fid = robot.frame_id(name if robot.model.existFrame(name) else robot.ee_frame)

    def _build_ghost(self, ghost: _Ghost) -> None:
        self._check_ghost(ghost)
        robot = ghost.robot
        ghost.data = robot.model.createData()
        ghost.nodes = self._build_robot(robot, f"{ROOT}/ghost/{ghost.label}", GHOST_COLOR,
                                        GHOST_OPACITY, use_mesh_colors=False)
        self._ghost_traces.append(_Trace(f"{ROOT}/path/ghost_{ghost.label}", GHOST_PATH_COLOR,
                                         self._chunk, self._max_chunks))

    # ------------------------------------------------------------ build
    def _build_robot(self, robot: Any, prefix: str, rgb: Sequence[float], opacity: float,
                     use_mesh_colors: bool = True) -> list[tuple[str, int]]:
        """Send the robot's geometry under ``prefix``; returns the (node path,
        joint id) pairs whose transform follows the joints."""
        model = robot.model
        order = _ORDER["ghost"] if opacity < 1.0 else _ORDER["robot"]

        def part(V: np.ndarray, F: np.ndarray, color: Sequence[float]) -> _Object:
            return _mesh(V, F, color, opacity, order)

        moving: dict[int, str] = {}

        def node(jid: int) -> str:
            path = f"{prefix}/{_safe(model.names[jid])}"
            if jid and jid not in moving:
                moving[jid] = path
            return path

        vm = robot.visual_model if robot.visual_model is not None else robot.collision_model
        drawn = 0
        if vm is not None and len(vm.geometryObjects):
            for gobj in vm.geometryObjects:
                mesh = _geometry_mesh(gobj)
                if mesh is None:
                    continue
                color = rgb
                if use_mesh_colors:
                    mc = tuple(float(c) for c in np.asarray(gobj.meshColor).reshape(-1)[:4])
                    if len(mc) >= 3 and any(abs(a - b) > 1e-6 for a, b in
                                            zip(mc, _DEFAULT_MESH_COLOR, strict=False)):
                        color = mc[:3]
                path = f"{node(int(gobj.parentJoint))}/{_safe(gobj.name)}"
                if isinstance(mesh, tuple):
                    self._set_object(path, part(mesh[0], mesh[1], color))
                else:
                    self._set_object(path, _Object(
                        "Mesh", mesh, _material(color, opacity, transparent=True), order))
                self._set_transform(path, np.asarray(gobj.placement.homogeneous, dtype=float))
                drawn += 1
        elif robot.capsules:
            for i, cap in enumerate(robot.capsules):
                jid = int(model.getJointId(cap.joint))
                V, F = capsule_mesh(cap.p0, cap.p1, cap.radius)
                self._set_object(f"{node(jid)}/capsule_{i}", part(V, F, rgb))
                drawn += 1
            radius = {int(model.getJointId(c.joint)): float(c.radius) for c in robot.capsules}
            r_joint = 1.3 * (max(radius.values()) if radius else 0.02 * self.scale)
            for jid in range(1, model.njoints):
                if "JointModelR" not in model.joints[jid].shortname():
                    continue
                r = 1.3 * radius.get(jid, r_joint / 1.3)
                V, F = _cylinder_x(2.2 * r, r, 24)
                V = (V - [1.1 * r, 0.0, 0.0]) @ _X_TO_Z.T  # along the joint's z axis
                self._set_object(f"{node(jid)}/joint", part(V, F, JOINT_COLOR))
            # base plate under the first joint
            M1 = model.jointPlacements[1]
            rb = 2.2 * r_joint
            V, F = _cylinder_x(0.6 * rb, rb, 32)
            V = (V - [0.6 * rb + 1.1 * r_joint, 0.0, 0.0]) @ _X_TO_Z.T
            base = f"{prefix}/base"
            self._set_object(base, part(V, F, JOINT_COLOR))
            self._set_transform(base, np.asarray(M1.homogeneous, dtype=float))
        if not drawn:
            # no geometry at all: a skeleton of capsules between joint origins
            data = model.createData()
            pin.forwardKinematics(model, data, robot.neutral())
            r = 0.02 * self.scale
            for jid in range(1, model.njoints):
                parent = int(model.parents[jid])
                a = np.zeros(3)
                b = np.asarray(model.jointPlacements[jid].translation, dtype=float)
                if np.linalg.norm(b) < 1e-9:
                    continue
                V, F = capsule_mesh(a, b, r)
                if parent == 0:
                    self._set_object(f"{prefix}/universe/link_{jid}", part(V, F, rgb))
                else:
                    self._set_object(f"{node(parent)}/link_{jid}", part(V, F, rgb))
        return [(p, j) for j, p in moving.items()]

    def _robot_points(self, robot: Any, data: Any) -> list[np.ndarray]:
        """World points on the robot's drawn geometry (joint origins, mesh
        vertices, capsule ends ± radius) for the placements in ``data``."""
        pts = [np.asarray(M.translation, dtype=float) for M in data.oMi]
        vm = robot.visual_model if robot.visual_model is not None else robot.collision_model
        if vm is not None:
            for gobj in vm.geometryObjects:
                mesh = _geometry_mesh(gobj)
                if isinstance(mesh, tuple):
                    V = mesh[0][:: max(1, mesh[0].shape[0] // 200)]
                elif hasattr(mesh, "lengths"):
                    V = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1)
                                  for sz in (-1, 1)]) * 0.5 * np.asarray(mesh.lengths)
                elif hasattr(mesh, "radius"):
                    V = np.vstack([np.eye(3), -np.eye(3)]) * float(mesh.radius)
                else:
                    continue
                M = data.oMi[int(gobj.parentJoint)] * gobj.placement
                pts.extend(V @ np.asarray(M.rotation).T + np.asarray(M.translation))
        for cap in robot.capsules:
            M = data.oMi[int(robot.model.getJointId(cap.joint))]
            for end in (cap.p0, cap.p1):
                c = np.asarray(M.act(np.asarray(end, dtype=float)), dtype=float)
                pts.extend([c - cap.radius, c + cap.radius])
        return pts

    def _scene_points(self, ctrl: Any, q0: np.ndarray) -> np.ndarray:
        """World points the camera must frame."""
        robot = self._robot
        pts = self._robot_points(robot, robot.data)
        pts.append(np.asarray(robot.data.oMf[self._ee_fid].translation, dtype=float))
        for task in self._poses:
            pts.append(np.asarray(task.position, dtype=float))
        for obs in self._obstacles:
            pts.extend(_obstacle_points(obs))
        for ghost in self._ghosts:
            self._check_ghost(ghost)
            gmodel = ghost.robot.model
            data = gmodel.createData()
            idx = np.linspace(0, ghost.q.shape[0] - 1, min(50, ghost.q.shape[0])).astype(int)
            for j, i in enumerate(idx):
                pin.forwardKinematics(gmodel, data, ghost.q[i])
                pin.updateFramePlacements(gmodel, data)
                pts.append(np.asarray(data.oMf[ghost.ee_fid].translation, dtype=float))
                if j % 5 == 0 or i == idx[-1]:  # the ghost's body, now and then
                    pts.extend(self._robot_points(ghost.robot, data))
        return np.asarray(pts)

    def _frame_scene(self, pts: np.ndarray) -> None:
        """Choose the centre, the scale and the camera for the scene ``pts``
        (world points), and send camera, background and floor."""
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        extent = hi - lo
        zmin = float(lo[2])
        margin = max(0.03, 0.05 * float(np.linalg.norm(extent)))
        radius = max(0.25, 0.5 * float(np.linalg.norm(extent)) + margin)
        centre = 0.5 * (lo + hi)
        self.centre, self.scale = centre, radius
        # Look at the task from beside the line from the robot's base to the
        # centre (40° off it, or further round when obstacles would hide the
        # robot from there), from high above for a flat scene (a planar arm).
        base = np.asarray(self._robot.data.oMi[1].translation if self._robot.model.njoints > 1
                          else np.zeros(3), dtype=float)
        u = centre[:2] - base[:2]
        forward = math.atan2(u[1], u[0]) if np.linalg.norm(u) > 1e-6 else 0.0
        flatness = float(extent[2]) / max(float(max(extent[0], extent[1])), 1e-9)
        s = min(1.0, max(0.0, (flatness - 0.3) / 0.5))
        el = math.radians(60.0 + s * (26.0 - 60.0))
        fov = 40.0
        tan_v = math.tan(math.radians(fov) / 2) * 0.85  # 15 % margin
        tan_h = tan_v * 4.0 / 3.0
        rel = np.vstack([pts - centre, margin * np.vstack([np.eye(3), -np.eye(3)])])
        body = np.asarray(self._robot_points(self._robot, self._robot.data))
        robot_pts = body[:: max(1, body.shape[0] // 150)]
        blockers = []
        for obs in self._obstacles:
            with contextlib.suppress(Exception):
                c, r = obs.bounding_sphere()
                if np.isfinite(r) and r > 0:
                    blockers.append((np.asarray(c, dtype=float), float(r)))
        best: tuple[int, int, np.ndarray, float] | None = None
        for rank, off in enumerate((40, -40, 70, -70, 110, -110, 150, -150)):
            az = forward + math.radians(off)
            direction = np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el),
                                  math.sin(el)])
            # the closest distance at which every point fits in a 4:3 view
            right = np.cross(-direction, [0.0, 0.0, 1.0])
            right /= np.linalg.norm(right)
            up = np.cross(right, -direction)
            need = (np.maximum(np.abs(rel @ right) / tan_h, np.abs(rel @ up) / tan_v)
                    + rel @ direction)
            dist = max(float(need.max()), 2.0 * margin)
            eye_try = centre + dist * direction
            hidden = sum(_segment_hits_sphere(eye_try, p, c, r) for p in robot_pts
                         for c, r in blockers)
            if best is None or hidden < best[0]:
                best = (hidden, rank, direction, dist)
            if hidden == 0:
                break
        assert best is not None
        _, _, direction, dist = best
        eye = centre + dist * direction
        self.camera = Camera(eye=eye, target=centre.copy(), fov=fov)
        # Camera and background first: a browser that connects later gets the
        # scene in this order, and these are what a screenshot needs soonest.
        off = eye - centre
        self._set_property(_CAMERA, "position", [float(off[0]), float(off[2]), float(-off[1])])
        self._set_property(_CAMERA, "fov", fov)
        self._set_property(_CAMERA, "far", float(max(100.0, 20 * dist)))
        self._set_property("/Grid", "visible", False)
        self._set_property("/Axes", "visible", False)
        self._set_property("/Background", "top_color", list(BACKGROUND_TOP))
        self._set_property("/Background", "bottom_color", list(BACKGROUND_BOTTOM))
        # the shift that puts the centre at meshcat's orbit point (the origin)
        self._set_transform(ROOT, _homogeneous(np.eye(3), -centre))
        # floor with a grid
        z = min(0.0, zmin) - 0.004 * radius
        step = _nice_step(2.0 * radius)
        half = math.ceil(2.5 * radius / step) * step
        cx, cy = round(centre[0] / step) * step, round(centre[1] / step) * step
        ticks = np.arange(-half, half + 0.5 * step, step)
        segs = []
        for s in ticks:
            segs += [[cx + s, cy - half, z], [cx + s, cy + half, z],
                     [cx - half, cy + s, z], [cx + half, cy + s, z]]
        grid = np.asarray(segs, dtype=np.float32).T
        self._set_object(f"{ROOT}/floor/grid", mg.LineSegments(mg.PointsGeometry(grid),
                                                               _material(GRID_COLOR, kind="line")))
        quad = np.array([[cx - half, cy - half, z - 0.001 * radius],
                         [cx + half, cy - half, z - 0.001 * radius],
                         [cx + half, cy + half, z - 0.001 * radius],
                         [cx - half, cy + half, z - 0.001 * radius]])
        self._set_object(f"{ROOT}/floor/plane", _Object(
            "Mesh", mg.TriangularMeshGeometry(quad, np.array([[0, 1, 2], [0, 2, 3]])),
            _material(FLOOR_COLOR, kind="basic")))
        self._set_object(f"{ROOT}/axes", mg.triad(0.12 * radius))
        self._floor_z = z

    def _build_obstacles(self) -> None:
        self._obstacle_items: list[dict[str, Any]] = []
        tr = _ORDER["translucent"]
        for i, obs in enumerate(self._obstacles):
            path = f"{ROOT}/obstacles/{i}_{_safe(getattr(obs, 'name', 'obstacle'))}"
            rgba = _color(getattr(obs, "color", None), OBSTACLE_COLOR)
            kind = type(obs).__name__
            opacity = rgba[3] if rgba[3] < 1.0 else OBSTACLE_OPACITY
            item: dict[str, Any] = {"obs": obs, "path": path, "version": None, "kind": kind,
                                    "rgb": rgba[:3], "points_base": None, "snapshots": 0}
            geometry: Any = None
            if kind == "Sphere":
                geometry = _Object("Mesh", mg.Sphere(float(obs.radius)),
                                   _material(rgba, opacity, transparent=True), tr)
            elif kind == "Box":
                geometry = _Object("Mesh", mg.Box([float(s) for s in obs.size]),
                                   _material(rgba, opacity, transparent=True), tr)
            elif kind in ("Capsule", "Cylinder"):
                L, r = float(obs.length), float(obs.radius)
                V, F = (_revolve(_capsule_profile(L, r), 32) if kind == "Capsule"
                        else _cylinder_x(L, r, 32))
                geometry = _mesh((V - [L / 2, 0.0, 0.0]) @ _X_TO_Z.T, F, rgba, opacity)
            elif kind == "Plane":
                h = 1.2 * self.scale
                quad = np.array([[-h, -h, 0.0], [h, -h, 0.0], [h, h, 0.0], [-h, h, 0.0]])
                geometry = _mesh(quad, np.array([[0, 1, 2], [0, 2, 3]]), rgba,
                                 rgba[3] if rgba[3] < 1.0 else PLANE_OPACITY)
            elif hasattr(obs, "vertices") and hasattr(obs, "triangles"):
                geometry = _mesh(np.asarray(obs.vertices), np.asarray(obs.triangles), rgba,
                                 opacity)
            elif kind == "PointCloud" or hasattr(obs, "points"):
                item["kind"] = "PointCloud"
            else:
                warnings.warn(f"taskqp.viz: obstacle {obs!r} of type {kind} is not drawn",
                              RuntimeWarning, stacklevel=3)
                continue
            if geometry is not None:
                self._set_object(f"{path}/shape", geometry)
            self._obstacle_items.append(item)

    def _cloud_object(self, obs: Any, rgb: Sequence[float]) -> Any:
        P = np.asarray(obs.points, dtype=np.float32).reshape(-1, 3)
        colors = getattr(obs, "colors", None)
        if colors is not None:
            C = np.asarray(colors, dtype=np.float32).reshape(-1, 3)
            if C.shape[0] != P.shape[0]:
                C = None
            elif C.size and C.max() > 1.0:
                C = C / 255.0
        else:
            C = None
        if C is None:
            if P.shape[0] and np.ptp(P[:, 2]) > 1e-9:
                s = (P[:, 2] - P[:, 2].min()) / np.ptp(P[:, 2])
            else:
                s = np.zeros(P.shape[0], dtype=np.float32)
            lo, hi = np.asarray(rgb) * 0.55, np.minimum(1.0, np.asarray(rgb) * 1.15 + 0.1)
            C = (lo[None, :] + s[:, None] * (hi - lo)[None, :]).astype(np.float32)
        size = float(getattr(obs, "resolution", 0.0) or 0.0)
        size = min(max(size * 0.6, 0.006 * self.scale), 0.03 * self.scale)
        return _Object("Points", mg.PointsGeometry(P.T, C.T.astype(np.float32)),
                       mg.PointsMaterial(size=size))

    # ------------------------------------------------------------ start
    def start(self, ctrl: Any, q0: np.ndarray) -> None:
        """Build the scene for ``ctrl`` at ``q0`` (called by :func:`simulate`)."""
        if self._finished:
            raise InputError("this Viewer has finished; make a new one for another run")
        if self._started:
            raise InputError("Viewer.start: already started")
        self._started = True
        self._ctrl = ctrl
        robot = self._robot = ctrl.robot
        q0 = np.asarray(q0, dtype=float)
        robot.update(q0)
        self._poses = [task for task in ctrl.tasks if isinstance(task, PoseTask)]
        ee = self._poses[0].frame if self._poses and self._poses[0].frame else robot.ee_frame
        self._ee_fid = robot.frame_id(ee)
        self._avoid = [task for task in ctrl.tasks if hasattr(task, "obstacles")]
        seen: set[int] = set()
        self._obstacles = []
        for task in self._avoid:
            for obs in list(getattr(task, "obstacles", []) or []):
                if id(obs) not in seen:
                    seen.add(id(obs))
                    self._obstacles.append(obs)
        self._recording = self.record is not None
        self._drawing = True
        self._rec = _Recorder()
        self._sent: dict[str, np.ndarray] = {}
        self._start_pts = self._scene_points(ctrl, q0)
        self._extent: list[np.ndarray] = []  # where the run went (recordings reframe on it)
        self._frame_scene(self._start_pts)
        self._chunk = 8
        self._max_chunks = None if self._recording else 2500
        self._tube_radius = 0.005 * self.scale
        self._nodes = self._build_robot(robot, f"{ROOT}/robot/{_safe(self.label)}", ROBOT_COLOR,
                                        1.0)
        self._trace = _Trace(f"{ROOT}/path/{_safe(self.label)}", PATH_COLOR, self._chunk,
                             self._max_chunks)
        self._ghost_traces: list[_Trace] = []
        for ghost in self._ghosts:
            self._build_ghost(ghost)
        self._build_obstacles()
        self._build_goals()
        self._slots: list[dict[str, Any]] = []
        self._build_arrow()
        self._wall0 = time.perf_counter()
        self._last_wall = -math.inf
        self._frame(0.0, q0, np.zeros(robot.nv), draw=True)
        self._next_t = self.period - 1e-12
        if self.live and self.wait_for_browser and self._window.link is not None:
            self._say("taskqp viz: waiting for a browser to open the page ...")
            self._window.link.drain(10.0)
            # A REQ socket of its own: meshcat's server answers "wait" outside its
            # stream handler, after which it stops reading a DEALER peer's requests.
            req = zmq.Context.instance().socket(zmq.REQ)
            req.setsockopt(zmq.LINGER, 0)
            try:
                req.connect(self._window.zmq_url)
                req.send(b"wait")
                while not req.poll(100):  # Ctrl-C stays responsive
                    pass
                req.recv()
            finally:
                req.close(linger=0)
            self._wall0 = time.perf_counter()

    def _build_goals(self) -> None:
        s = self.scale
        self._goal_paths: list[str] = []
        for i, task in enumerate(self._poses):
            path = f"{ROOT}/goal/{i}_{_safe(task.name)}"
            self._goal_paths.append(path)
            dot = _Object("Mesh", mg.Sphere(0.018 * s), _material(GOAL_COLOR, 0.6),
                          _ORDER["translucent"])
            self._set_object(f"{path}/dot", dot)
            if task.quaternion is not None:
                L, r = 0.16 * s, 0.006 * s
                V, F = _cylinder_x(L, r, 12)
                for axis, rgb, R in (("x", (0.90, 0.15, 0.15), np.eye(3)),
                                     ("y", (0.15, 0.75, 0.20), _basis([0.0, 1.0, 0.0])),
                                     ("z", (0.15, 0.35, 0.95), _X_TO_Z)):
                    self._set_object(f"{path}/{axis}", _mesh(V @ R.T, F, rgb))

    def _build_arrow(self) -> None:
        s = self.scale
        self._arrow_head = 0.05 * s
        V, F = _cylinder_x(1.0, 0.007 * s, 12)
        self._set_object(f"{ROOT}/velocity/shaft", _mesh(V, F, VELOCITY_COLOR))
        V, F = _cone_x(self._arrow_head, 0.02 * s, 16)
        self._set_object(f"{ROOT}/velocity/head", _mesh(V, F, VELOCITY_COLOR))

    def _slot(self, k: int) -> dict[str, Any]:
        while len(self._slots) <= k:
            i = len(self._slots)
            slot = {"rod": f"{ROOT}/avoidance/{i}/rod", "dot": f"{ROOT}/avoidance/{i}/dot",
                    "level": None}
            self._slots.append(slot)
        return self._slots[k]

    def _slot_objects(self, slot: dict[str, Any], rgb: Sequence[float]) -> None:
        s = self.scale
        V, F = _cylinder_x(1.0, 0.005 * s, 10)
        self._set_object(slot["rod"], _mesh(V, F, rgb))
        self._set_object(slot["dot"], _Object("Mesh", mg.Sphere(0.012 * s), _material(rgb)))

    # ----------------------------------------------------------- update
    def update(self, t: float, q: np.ndarray, qdot: np.ndarray, ctrl: Any = None) -> None:
        """Show the state after a control cycle (throttled; see the module docstring)."""
        self._t_last = t
        if t < self._next_t:
            return
        if not self._started or self._finished:
            if self._finished:
                return
            raise InputError("Viewer.update: call start(ctrl, q0) first")
        self._next_t = (math.floor(t * self.rate + 1e-9) + 1) * self.period - 1e-12
        now = time.perf_counter()
        if self.realtime is not None and self.live:
            delay = self._wall0 + t / self.realtime - now
            if delay > 0:
                time.sleep(delay)
                now = time.perf_counter()
        draw = self.live and now - self._last_wall >= self.period
        self._frame(t, q, qdot, draw)

    def _frame(self, t: float, q: np.ndarray | None, qdot: np.ndarray, draw: bool) -> None:
        robot = self._robot
        if q is not None:
            robot.update(q)
        self._drawing = draw
        if not (draw or self._recording):
            self._traces_only(t)
            return
        if self._recording:
            if self.frames_recorded >= self.max_record_frames:
                self._recording = False
                warnings.warn(f"taskqp.viz: the recording stops at t = {t:g} s after "
                              f"{self.max_record_frames} frames (max_record_frames)",
                              RuntimeWarning, stacklevel=3)
                if not draw:
                    return
            else:
                self._rec.frame(t)
                self.frames_recorded += 1
        if draw and self._window.link is not None:
            self._window.link.collect()
        data = robot.data
        oMi = data.oMi
        for path, jid in self._nodes:
            self._place(path, oMi[jid].homogeneous)
        # ghosts, in sync by time
        for ghost, trace in zip(self._ghosts, self._ghost_traces, strict=True):
            qg = self._ghost_q(ghost, t)
            model = ghost.robot.model
            pin.forwardKinematics(model, ghost.data, qg)
            for path, jid in ghost.nodes or []:
                self._place(path, ghost.data.oMi[jid].homogeneous)
            ee = pin.updateFramePlacement(model, ghost.data, ghost.ee_fid)
            self._trace_point(trace, np.asarray(ee.translation, dtype=float))
        # obstacles
        for item in self._obstacle_items:
            self._obstacle_frame(item)
        # goals
        for task, path in zip(self._poses, self._goal_paths, strict=True):
            R = np.eye(3) if task.quaternion is None else quaternion_to_matrix(task.quaternion)
            self._place(path, _homogeneous(R, task.position))
            if self._recording:
                self._extent.append(np.asarray(task.position, dtype=float))
        if self._recording and self.frames_recorded % 10 == 1:
            self._extent.extend(np.asarray(M.translation, dtype=float) for M in oMi)
        # end-effector path and commanded velocity
        Mee = data.oMf[self._ee_fid]
        p = np.asarray(Mee.translation, dtype=float)
        self._trace_point(self._trace, p)
        if self._recording:
            self._extent.append(p)
        v = robot.frame_jacobian(None, robot.model.frames[self._ee_fid].name)[:3] @ qdot \
            if np.any(qdot) else np.zeros(3)
        self._arrow(p, v * self.velocity_scale)
        # obstacle avoidance points
        self._avoidance_frame()
        if draw:
            self._last_wall = time.perf_counter()
            self.frames_drawn += 1
            self.shown_t = t
        self._drawing = False

    def _ghost_q(self, ghost: _Ghost, t: float) -> np.ndarray:
        i = int(np.searchsorted(ghost.t, t + 1e-9, side="right")) - 1
        return ghost.q[min(max(i, 0), ghost.q.shape[0] - 1)]

    def _traces_only(self, t: float) -> None:
        """A frame neither drawn nor recorded: only the paths grow."""
        self._trace_point(self._trace, np.asarray(self._robot.data.oMf[self._ee_fid].translation,
                                                  dtype=float))
        for ghost, trace in zip(self._ghosts, self._ghost_traces, strict=True):
            model = ghost.robot.model
            pin.forwardKinematics(model, ghost.data, self._ghost_q(ghost, t))
            ee = pin.updateFramePlacement(model, ghost.data, ghost.ee_fid)
            self._trace_point(trace, np.asarray(ee.translation, dtype=float))

    def _trace_point(self, trace: _Trace, p: np.ndarray) -> None:
        last = trace.last()
        if last is None or not np.array_equal(last, p):
            trace.append(p)
            n = trace.count
            if self._recording and n >= 2 and (n - 2) % trace.chunk == 0:
                # a chunk starts with this segment: visible from this frame on
                self._rec.transform(f"{trace.path}/{(n - 2) // trace.chunk}", np.eye(4))
        if self._drawing and trace.count != trace.sent_count:
            if trace.max_chunks is not None:
                while trace.n_chunks() - trace.first > trace.max_chunks:
                    i = trace.drop_oldest()
                    self._window.submit({"type": "delete", "path": f"{trace.path}/{i}"})
                trace.sent_complete = max(trace.sent_complete, trace.first)
            for i in range(trace.sent_complete, trace.n_chunks()):
                V, F = _tube_mesh(trace.chunk_points(i), self._tube_radius)
                self._set_object(f"{trace.path}/{i}", _mesh(V, F, trace.rgb))
            trace.sent_complete = min((trace.count - 1) // trace.chunk, trace.n_chunks())
            trace.sent_count = trace.count

    def _arrow(self, p: np.ndarray, v: np.ndarray) -> None:
        L = float(np.linalg.norm(v))
        shaft, head = f"{ROOT}/velocity/shaft", f"{ROOT}/velocity/head"
        if self.scale * 1e-4 > L:
            hidden = _homogeneous(np.eye(3) * _HIDDEN, p)
            self._place(shaft, hidden)
            self._place(head, hidden)
            return
        R = _basis(v)
        h = min(self._arrow_head, 0.4 * L)
        sh = R.copy()
        sh[:, 0] *= L - h
        self._place(shaft, _homogeneous(sh, p))
        self._place(head, _homogeneous(R * (h / self._arrow_head), p + R[:, 0] * (L - h)))

    def _obstacle_frame(self, item: dict[str, Any]) -> None:
        obs = item["obs"]
        version = getattr(obs, "version", None)
        if version is not None and version == item["version"] and not self._drawing:
            return
        item["version"] = version
        kind = item["kind"]
        if kind == "Plane":
            n = np.asarray(obs.normal, dtype=float)
            p0 = self.centre - (float(n @ self.centre) - float(obs.offset)) * n
            p0 = p0 + 0.0015 * self.scale * n  # just inside the solid side, off the floor
            R = _basis(n)[:, [1, 2, 0]]  # z along the normal
            self._place(item["path"], _homogeneous(R, p0))
            return
        M = _homogeneous(np.asarray(obs.rotation, dtype=float),
                         np.asarray(obs.position, dtype=float))
        self._place(item["path"], M)
        if kind == "PointCloud":
            pts = obs.points
            base = pts.base if getattr(pts, "base", None) is not None else pts
            if base is not item["points_base"]:
                item["points_base"] = base
                n = item["snapshots"]
                limit = 60 if self._recording else 1
                if n >= limit:
                    n -= 1  # beyond the limit the last snapshot is replaced
                else:
                    item["snapshots"] = n + 1
                    if n:
                        self._place(f"{item['path']}/cloud_{n - 1}",
                                    _homogeneous(np.eye(3) * _HIDDEN, np.zeros(3)), force=True)
                path = f"{item['path']}/cloud_{n}"
                self._set_object(path, self._cloud_object(obs, item["rgb"]))
                self._place(path, np.eye(4), force=True)

    def _avoidance_frame(self) -> None:
        k = 0
        for task in self._avoid:
            rows = _avoidance_rows(task)
            if rows is None:
                continue
            rp, op, dist = rows
            rho0 = float(getattr(task, "rho0", 0.0) or 0.0)
            for i in range(dist.shape[0]):
                if rho0 > 0 and dist[i] > rho0:
                    continue
                self._show_slot(self._slot(k), rp[i], op[i], float(dist[i]), rho0)
                k += 1
        for slot in self._slots[k:]:
            if slot["level"] is not None:
                hidden = _homogeneous(np.eye(3) * _HIDDEN, np.zeros(3))
                self._place(slot["rod"], hidden)
                self._place(slot["dot"], hidden)

    def _show_slot(self, slot: dict[str, Any], rp: np.ndarray, op: np.ndarray, d: float,
                   rho0: float) -> None:
        rgb = _distance_color(d, rho0)
        level = round(24 * min(1.0, max(0.0, d / rho0))) if rho0 > 0 else 24
        if slot["level"] is None or (self._drawing and level != slot.get("sent_level")):
            self._slot_objects(slot, _distance_color(level / 24 * rho0, rho0) if rho0 > 0
                               else rgb)
            slot["sent_level"] = level
        slot["level"] = level
        if self._recording:
            self._rec.color(slot["rod"], rgb)
            self._rec.color(slot["dot"], rgb)
        seg = np.asarray(rp, dtype=float) - np.asarray(op, dtype=float)
        L = float(np.linalg.norm(seg))
        if L > 1e-9:
            R = _basis(seg)
            Rs = R.copy()
            Rs[:, 0] *= L
            self._place(slot["rod"], _homogeneous(Rs, op))
        else:
            self._place(slot["rod"], _homogeneous(np.eye(3) * _HIDDEN, op))
        self._place(slot["dot"], _homogeneous(np.eye(3), rp))

    # ----------------------------------------------------------- finish
    def finish(self) -> None:
        """Draw the final state, write the recording, stop the server (idempotent).

        Called by :func:`simulate` after the run, also when it is interrupted.
        """
        if self._finished:
            return
        self._finished = True
        try:
            if self._started:
                self._final_frame()
                if self.record is not None:
                    # frame the whole run (the live camera only knew the start)
                    self._frame_scene(np.vstack([self._start_pts, *self._extent])
                                      if self._extent else self._start_pts)
                    self._write_recording()
                link = self._window.link
                if link is not None:
                    link.drain(3.0)  # let the server forward everything before it stops
        finally:
            self._stop_server()

    close = finish

    def __enter__(self) -> Viewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.finish()

    def _final_frame(self) -> None:
        self._drawing = True
        self._sent.clear()
        if self._window.link is not None:
            self._window.link.max_inflight = 1 << 30  # the final state is never dropped
        was = self._recording
        self._recording = False  # the last recorded frame stays the last keyframe
        try:
            # the robot's kinematics are those of the last cycle (the controller's update)
            self._frame(self._t_last, None, self._last_qdot(), draw=True)
        finally:
            self._recording = was

    def _last_qdot(self) -> np.ndarray:
        res = getattr(self._ctrl, "last_result", None)
        qdot = getattr(res, "qdot", None)
        if qdot is None:
            return np.zeros(self._robot.nv)
        return np.asarray(qdot, dtype=float)

    def _legend(self) -> str:
        def item(rgb: Sequence[float], text: str, opacity: float = 1.0) -> str:
            r, g, b = (round(255 * c) for c in rgb[:3])
            return (f'<i style="background: rgba({r},{g},{b},{opacity})"></i>'
                    f"{_html.escape(text)}")

        items = [item(ROBOT_COLOR, self.label)]
        items += [item(GHOST_COLOR, f"{g.label} (ghost)", 0.6) for g in self._ghosts]
        items.append(item(PATH_COLOR, "path"))
        if self._poses:
            items.append(item(GOAL_COLOR, "goal"))
        if self._obstacles:
            items.append(item(OBSTACLE_COLOR, "obstacle"))
        if self._avoid:
            items.append(item(_distance_color(0.0, 1.0), "contact")
                         + " … " + item(_distance_color(1.0, 1.0), "ρ₀"))
        items.append(item(VELOCITY_COLOR, f"velocity × {self.velocity_scale:g} s"))
        t_end = self._rec.times[-1] if self._rec.times else 0.0
        return ('<div id="taskqp-legend"><b>' + _html.escape(self._window.title) + "</b> · "
                f"{t_end:.2f} s<br>" + " ".join(items)
                + '<br><small>replay: Open Controls → Animations; '
                "open at a time: add #t=SECONDS to the address</small></div>")

    def _write_recording(self) -> None:
        assert self.record is not None
        anim = {"type": "set_animation", "animations": self._rec.lower(),
                "options": {"play": True, "repetitions": 1}, "path": ""}
        self._window.submit(anim)
        self._window.legend = self._legend()
        text = self.static_html()
        path = self.record
        if path.parent and not path.parent.exists():
            path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
        self._say(f"taskqp viz: recording written to {path} ({len(text) / 1e6:.1f} MB, "
                  f"{self.frames_recorded} frames)")

    def scene_paths(self) -> list[str]:
        """Paths of the meshcat scene nodes holding an object (as in the recording)."""
        out: list[str] = []

        def walk(node: _Node, path: str) -> None:
            if node.object is not None:
                out.append(path)
            for name, child in node.items():
                walk(child, f"{path}/{name}")

        walk(self._window.tree.root, "")
        return out

    def static_html(self) -> str:
        """A self-contained HTML page of the current scene (and the recorded
        animation once :meth:`finish` has run): meshcat's viewer inlined, no
        network access needed."""
        return self._window.get_scene()


def _segment_hits_sphere(a: np.ndarray, b: np.ndarray, c: np.ndarray, r: float) -> bool:
    """Whether the segment a–b passes through the ball (c, r) (b itself outside it)."""
    d = b - a
    L2 = float(d @ d)
    if L2 <= 0.0 or float((b - c) @ (b - c)) <= r * r:
        return False
    s = min(1.0, max(0.0, float((c - a) @ d) / L2))
    foot = a + s * d
    return float((foot - c) @ (foot - c)) < r * r


def _obstacle_points(obs: Any) -> list[np.ndarray]:
    """World points on an obstacle's surface, for framing the camera (none for planes)."""
    kind = type(obs).__name__
    axes = np.vstack([np.eye(3), -np.eye(3)])
    try:
        R = np.asarray(obs.rotation, dtype=float)
        p = np.asarray(obs.position, dtype=float)
        if kind == "Sphere":
            return list(p + float(obs.radius) * axes)
        if kind == "Box":
            corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)])
            return list((0.5 * corners * np.asarray(obs.size)) @ R.T + p)
        if kind in ("Capsule", "Cylinder"):
            ends = [np.asarray(obs.p0, dtype=float), np.asarray(obs.p1, dtype=float)]
            return [e + float(obs.radius) * a for e in ends for a in axes]
        if hasattr(obs, "vertices"):
            V = np.asarray(obs.vertices, dtype=float)[:: max(1, len(obs.vertices) // 500)]
            return list(V @ R.T + p)
        if kind == "PointCloud" or hasattr(obs, "world_points"):
            P = np.asarray(obs.world_points(), dtype=float)
            return list(P[:: max(1, P.shape[0] // 2000)])
        c, r = obs.bounding_sphere()
        if np.isfinite(r) and r > 0:
            return list(np.asarray(c, dtype=float) + float(r) * axes)
    except Exception:  # an obstacle type this viewer does not know: not framed
        pass
    return []


def _avoidance_rows(task: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(robot points (k, 3), obstacle points (k, 3), distances (k,)) of a task's
    latest obstacle avoidance points, or None."""
    pts = getattr(task, "points", None)
    if pts is None:
        return None
    rp = getattr(pts, "robot_points", None)
    op = getattr(pts, "obstacle_points", None)
    d = getattr(pts, "distances", None)
    if rp is None or op is None or d is None:
        return None
    rp = np.asarray(rp, dtype=float).reshape(-1, 3)
    op = np.asarray(op, dtype=float).reshape(-1, 3)
    d = np.asarray(d, dtype=float).reshape(-1)
    if not (rp.shape[0] == op.shape[0] == d.shape[0]):
        return None
    return rp, op, d


# ============================================================ screenshots
def find_chromium() -> str | None:
    """Path of a Chromium/Chrome binary, or None."""
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable",
                 "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


def screenshot(
    page: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    width: int = 800,
    height: int = 600,
    budget_ms: int = 5000,
    timeout: float = 120.0,
    chromium: str | None = None,
) -> Path:
    """Render a page (an ``http://`` URL or an HTML file, optionally with a
    ``#t=SECONDS`` fragment for recordings) in headless Chromium with
    software WebGL and save a PNG screenshot; returns its path.

    ``budget_ms`` is the virtual time the page gets before the capture
    (recordings play their animation in it).
    """
    exe = chromium or find_chromium()
    if exe is None:
        raise VizError("no chromium binary found (Debian: apt-get install chromium)")
    text = os.fspath(page)
    if "://" in text:
        url = text
    else:
        file, sep, fragment = text.partition("#")
        url = Path(file).resolve().as_uri() + sep + fragment
    out = Path(out).resolve()
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists():
        out.unlink()
    with tempfile.TemporaryDirectory(prefix="taskqp-chromium-") as profile:
        cmd = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
               "--disable-background-networking", "--disable-component-update",
               "--disable-sync", "--no-first-run", "--hide-scrollbars",
               f"--user-data-dir={profile}", f"--virtual-time-budget={int(budget_ms)}",
               f"--window-size={int(width)},{int(height)}", f"--screenshot={out}", url]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout,
                                  stdin=subprocess.DEVNULL)
        except subprocess.TimeoutExpired:
            raise VizError(f"chromium did not finish within {timeout:g} s") from None
    if not out.is_file():
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise VizError(f"chromium wrote no screenshot (exit {proc.returncode}): {tail}")
    return out
