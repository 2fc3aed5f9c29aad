"""Structure optimisation (taskqp.design.structure) and drilling patterns (taskqp.model.patterns).

- a pattern the stock drill boom cannot fully reach becomes reachable, checked
  by an independent damped-least-squares IK (written here, on the public Robot
  API) on the optimised DH file loaded with taskqp.load_robot;
- the analytic residual Jacobian (configuration, DH-parameter, base and tool
  columns, every objective term) against central finite differences;
- known optima: a planar 2R arm whose link lengths follow by hand from two
  poses, a base pose recovered from poses it generated, and the minimal total
  link length of a 3R arm reaching a point;
- bad input raises taskqp exceptions; files round-trip.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import taskqp
from taskqp.design import structure as design
from taskqp.design.parameters import describe_parameter, table_with
from taskqp.errors import InputError, RobotError, TaskqpError
from taskqp.jsonable import jsonable
from taskqp.model.dh import build_model, planar_table
from taskqp.model.dh_file import load_dh_table
from taskqp.model.patterns import (
    DrillPattern,
    Hole,
    load_pattern,
    pattern_names,
    patterns_dir,
    tunnel_pattern,
    write_pattern,
)
from taskqp.model.robot import robots_dir

DRILL_BOOM = robots_dir() / "drill_boom.toml"
FREE_BOOM = [
    "boom_extension.d",
    "boom_swing.a",
    "feed_tilt.a",
    "feed_roll.d",
    "feed_extension.a",
    "base.z",
]


def rot_z(t: float) -> np.ndarray:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ----------------------------------------------------------------------------
# An IK that shares nothing with taskqp.design.structure: damped least squares on the
# public Robot API (frame_pose / frame_jacobian), clipped to the joint limits.
# ----------------------------------------------------------------------------


def dls_ik(
    robot: taskqp.Robot,
    position: np.ndarray,
    direction: np.ndarray,
    q0: np.ndarray,
    iters: int = 400,
) -> tuple[np.ndarray, float, float]:
    """Reach ``position`` with the tool z axis along ``direction`` (roll free).

    Returns (q, position error m, direction error rad).
    """
    q = q0.copy()
    lo, hi = robot.lower, robot.upper
    mid = 0.5 * (lo + hi)
    for _ in range(iters):
        p, quat = robot.frame_pose(q, robot.ee_frame)
        w, x, y, z = quat
        zt = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
        e = np.concatenate([position - p, np.cross(zt, direction)])
        if np.linalg.norm(e[:3]) < 1e-9 and np.linalg.norm(e[3:]) < 1e-9:
            break
        J = robot.frame_jacobian(q, robot.ee_frame)
        Jp = J.T @ np.linalg.inv(J @ J.T + 1e-6 * np.eye(6))
        dq = Jp @ e + (np.eye(robot.nv) - Jp @ J) @ (0.05 * (mid - q) / (hi - lo))
        q = np.clip(q + dq, lo, hi)
    p, quat = robot.frame_pose(q, robot.ee_frame)
    w, x, y, z = quat
    zt = np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])
    ang = math.acos(min(1.0, float(zt @ direction)))
    return q, float(np.linalg.norm(position - p)), ang


def ik_reaches(robot: taskqp.Robot, hole: Hole, starts: list[np.ndarray],
               tol: float = 1e-6) -> bool:
    for q0 in starts:
        q, ep, ea = dls_ik(robot, hole.position, hole.direction, q0)
        if ep < tol and ea < tol:
            assert np.all(q >= robot.lower) and np.all(q <= robot.upper)
            return True
    return False


def ik_starts(robot: taskqp.Robot, n_random: int, seed: int = 3) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    mid = 0.5 * (robot.lower + robot.upper)
    span = robot.upper - robot.lower
    return [mid] + [robot.lower + span * rng.uniform(0.2, 0.8, robot.nq)
                    for _ in range(n_random)]


# ----------------------------------------------------------------------------
# 1. Unreachable -> reachable, checked independently on the saved file
# ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def far_design() -> design.DesignResult:
    return design.optimize_structure("drill_boom", "tunnel_5x5_far", FREE_BOOM)


def test_stock_boom_cannot_reach_far_pattern(far_design: design.DesignResult) -> None:
    pattern = far_design.pattern
    before = far_design.before
    assert before.n_reached < len(pattern)
    missed = [h for h, ok in zip(pattern.holes, before.reached, strict=True) if not ok]
    assert {"K14", "L01", "L06"} <= {h.name for h in missed}
    # the crown hole is further from the boom pivot than the bit ever gets
    stock = load_dh_table(DRILL_BOOM)
    stretched = 0.5 * (stock.lower + stock.upper)
    stretched[[2, 6]] = stock.upper[[2, 6]]
    reach = np.linalg.norm(stock.forward(stretched)[:3, 3] - stock.base[:3, 3])
    crown = next(h for h in pattern.holes if h.name == "K14")
    assert np.linalg.norm(crown.position - stock.base[:3, 3]) > reach + 0.05
    # and the independent IK cannot reach the missed holes from several starts
    robot = taskqp.load_robot("drill_boom")
    starts = ik_starts(robot, 2)
    for hole in missed[::3]:
        assert not ik_reaches(robot, hole, starts, tol=1e-3), hole.name


@pytest.mark.slow
def test_optimised_boom_reaches_every_hole(far_design: design.DesignResult,
                                           tmp_path: Path) -> None:
    res = far_design
    assert res.all_reached, res.summary()
    assert res.solver["status"] > 0
    # bounds are hard: parameters inside them, configurations inside the limits
    for fp in res.free:
        assert fp.lower <= res.parameters[fp.name][1] <= fp.upper
    t = res.table_after
    assert np.all(res.after.q >= t.lower) and np.all(res.after.q <= t.upper)
    path = design.write_dh_table(t, tmp_path / "boom_opt.toml", "optimised in a test")
    robot = taskqp.load_robot(path)
    assert robot.nq == 8 and robot.name == "drill_boom_opt"
    starts = ik_starts(robot, 2)
    unreached = [h.name for h in res.pattern.holes if not ik_reaches(robot, h, starts)]
    assert unreached == []


def test_far_design_report_and_json(far_design: design.DesignResult) -> None:
    d = json.loads(json.dumps(jsonable(far_design.to_dict())))
    assert d["before"]["reached"] < d["holes"] == d["after"]["reached"] == 51
    assert d["after"]["min_joint_margin"] > 0.0
    assert set(d["parameters"]) == set(FREE_BOOM)
    assert d["link_lengths"]["boom_extension.d"]["before"] == pytest.approx(3.7)
    text = far_design.summary()
    assert "holes reached" in text and "boom_extension.d" in text and "iterations" in text


# ----------------------------------------------------------------------------
# 2. Analytic Jacobians against finite differences
# ----------------------------------------------------------------------------

FD_FREE = [
    "boom_swing.theta",
    "boom_swing.d",
    "boom_lift.a",
    "boom_lift.alpha",
    "boom_extension.theta",  # prismatic joint: theta is a constant
    "boom_extension.d",  # prismatic joint: d is the offset of its variable
    "feed_roll.alpha",
    "feed_tilt.a",
    "feed_swing.theta",  # revolute joint: theta is the offset of its variable
    "feed_extension.a",
    "feed_rotation.d",
    "base.*",
    "tool.*",
]


def fd_jacobian(problem: design.DesignProblem, x: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.empty((problem.m, len(x)))
    for k in range(len(x)):
        e = np.zeros_like(x)
        e[k] = h
        J[:, k] = (problem.residuals(x + e) - problem.residuals(x - e)) / (2 * h)
    return J


@pytest.mark.parametrize("orientation", ["direction", "full", "position"])
def test_jacobian_matches_finite_differences(orientation: str) -> None:
    table = load_dh_table(DRILL_BOOM)
    pattern = DrillPattern("few", load_pattern("tunnel_5x5").holes[::12], "direction")
    free = design.free_parameters(table, FD_FREE)
    assert len(free) == 11 + 6 + 3
    weights = design.Weights(joint_margin=0.2, link_length=0.3, manipulability=0.5,
                             structure_change=0.4)
    problem = design.DesignProblem(table, pattern, free, weights, orientation)
    lo, hi = problem.bounds()
    rng = np.random.default_rng(11)
    x = lo + (hi - lo) * rng.uniform(0.2, 0.8, len(lo))
    J = problem.jacobian(x)
    assert J.shape == (problem.m, problem.n_unknowns)
    Jd = J.toarray()
    Jfd = fd_jacobian(problem, x)
    scale = max(1.0, float(np.abs(Jfd).max()))
    np.testing.assert_allclose(Jd, Jfd, atol=1e-6 * scale, rtol=0)
    # every structure column is exercised by the pose rows
    pose_rows = [i for i, n in enumerate(problem.row_names())
                 if n.split(":")[1] in ("px", "py", "pz", "dir1", "dir2", "rx", "ry", "rz")]
    assert np.all(np.abs(Jfd[pose_rows, : problem.n_p]).max(axis=0) > 1e-3)
    # the fixed sparsity pattern holds every non-zero; hole h's rows touch only q_h and p
    pattern01 = problem.sparsity().toarray()
    assert np.all((np.abs(Jfd) > 1e-9) <= (pattern01 > 0))
    rows_h = problem.rows_hole
    for h in range(problem.H):
        block = pattern01[h * rows_h:(h + 1) * rows_h, problem.n_p:]
        cols = np.flatnonzero(block.any(axis=0))
        assert cols.min() >= h * problem.nm and cols.max() < (h + 1) * problem.nm


def test_configuration_columns_are_pinocchio_frame_jacobian() -> None:
    table = load_dh_table(DRILL_BOOM)
    pattern = DrillPattern("one", load_pattern("tunnel_5x5").holes[:1], "position")
    problem = design.DesignProblem(table, pattern, (), design.Weights(joint_margin=0.0))
    robot = taskqp.load_robot(DRILL_BOOM)
    q = robot.neutral() + 0.1
    J = problem.jacobian(problem.pack(None, q[None, :])).toarray()
    np.testing.assert_allclose(J, robot.frame_jacobian(q, "tool")[:3], atol=1e-12)


def test_planar_jacobian_with_base_rotation() -> None:
    table = planar_table(3, 0.4)
    holes = tuple(Hole(f"h{k}", [0.5, 0.2 * k, 0.0], [0.0, 0.0, 1.0], rot_z(0.3 * k))
                  for k in range(3))
    pattern = DrillPattern("p", holes, "full")
    free = design.free_parameters(table, ["*.a", "*.theta", "base.*"])
    problem = design.DesignProblem(table, pattern, free,
                                   design.Weights(joint_margin=0.1, structure_change=0.1))
    x = problem.pack(None, np.array([[0.3, -0.4, 0.5]] * 3))
    np.testing.assert_allclose(problem.jacobian(x).toarray(), fd_jacobian(problem, x),
                               atol=1e-6)


# ----------------------------------------------------------------------------
# 3. Known optima
# ----------------------------------------------------------------------------


def test_planar_link_lengths_recovered() -> None:
    """A 2R arm must put its tool at (1.4, 0) pointing along x and at (0.8, 0.6)
    pointing along y. The first pose is the stretched arm: a1 + a2 = 1.4; the
    second has the elbow at (a1, 0) (q1 = 0, q2 = 90 deg): a1 = 0.8, a2 = 0.6 —
    with |(0.8, 0.6 - a2)| = a1 and a1 = 1.4 - a2 the only solution."""
    table = planar_table(2, 0.5)
    holes = (
        Hole("A", [1.4, 0.0, 0.0], [0.0, 0.0, 1.0], rot_z(0.0)),
        Hole("B", [0.8, 0.6, 0.0], [0.0, 0.0, 1.0], rot_z(math.pi / 2)),
    )
    pattern = DrillPattern("hand", holes, "full")
    res = design.optimize_structure(
        table, pattern, [("joint_1.a", 0.1, 2.0), ("joint_2.a", 0.1, 2.0)],
        design.Weights(joint_margin=0.0, structure_change=0.0),
    )
    assert res.before.n_reached == 0  # 0.5 + 0.5 < 1.4
    assert res.parameters["joint_1.a"][1] == pytest.approx(0.8, abs=1e-8)
    assert res.parameters["joint_2.a"][1] == pytest.approx(0.6, abs=1e-8)
    assert res.all_reached
    np.testing.assert_allclose(res.after.q[1], [0.0, math.pi / 2], atol=1e-7)


def test_planar_base_pose_recovered() -> None:
    """Poses generated by a 2R arm on a moved base (x, y, yaw) give the base
    position back; the yaw is not identifiable (the first joint turns about the
    base's z axis too), so it stays fixed and every q1 absorbs it."""
    true = planar_table(2, 0.5)
    names = ("base.x", "base.y", "base.yaw")
    shifted = table_with(true, [describe_parameter(true, n) for n in names],
                         np.array([0.3, -0.2, 0.4]))
    base = np.eye(4)
    base[:3, :3] = rot_z(0.4)
    base[:3, 3] = [0.3, -0.2, 0.0]
    np.testing.assert_allclose(shifted.base, base, atol=1e-15)
    qs = np.array([[0.3, 0.9], [-0.5, 1.2], [1.0, -0.7]])
    holes = []
    for k, q in enumerate(qs):
        T = shifted.forward(q)
        holes.append(Hole(f"h{k}", T[:3, 3], T[:3, 2], T[:3, :3]))
    res = design.optimize_structure(
        true, DrillPattern("gen", tuple(holes), "full"), ["base.x", "base.y"],
        design.Weights(joint_margin=0.0, structure_change=0.0),
    )
    got = [res.parameters[n][1] for n in ("base.x", "base.y")]
    np.testing.assert_allclose(got, [0.3, -0.2], atol=1e-8)
    np.testing.assert_allclose(res.after.q, qs + np.array([0.4, 0.0]), atol=1e-7)


def test_minimal_total_link_length() -> None:
    """A 3R arm reaching (1.5, 0) with the weighted lengths as the only other
    cost: min (1.5 − Σa)² + w² Σa² gives equal links a = 1.5 / (3 (1 + w²/3))."""
    w = 0.05
    table = planar_table(3, 0.8)
    pattern = DrillPattern("one", (Hole("A", [1.5, 0.0, 0.0], [0.0, 0.0, 1.0]),), "position")
    res = design.optimize_structure(
        table, pattern, ["*.a=0.1:2"],
        design.Weights(joint_margin=0.0, structure_change=0.0, link_length=w),
        position_tolerance=0.01, tol=1e-12,
    )
    a = np.array([res.parameters[f"joint_{k}.a"][1] for k in (1, 2, 3)])
    expected = 1.5 / (3 * (1 + w * w / 3))
    assert a.sum() == pytest.approx(3 * expected, abs=1e-5)
    np.testing.assert_allclose(a, expected, atol=1e-4)  # a flat valley at a singular optimum


# ----------------------------------------------------------------------------
# Patterns
# ----------------------------------------------------------------------------


def test_shipped_patterns() -> None:
    assert {"tunnel_5x5", "tunnel_5x5_far"} <= set(pattern_names())
    near, far = load_pattern("tunnel_5x5"), load_pattern(patterns_dir() / "tunnel_5x5_far.toml")
    for pat, face_x in ((near, 7.0), (far, 8.0)):
        assert 40 <= len(pat) <= 60
        assert {h.kind for h in pat.holes} == {"relief", "cut", "stoping", "contour", "lifter"}
        P, D = pat.positions, pat.directions
        np.testing.assert_allclose(P[:, 0], face_x)
        assert P[:, 1].min() > -2.5 and P[:, 1].max() < 2.5
        assert P[:, 2].min() > 0.0 and P[:, 2].max() < 5.0
        lookout = np.degrees(np.arccos(D[:, 0]))
        assert lookout.max() < 4.3  # 3 deg per axis, corner lifters on both
        contour = [i for i, h in enumerate(pat.holes) if h.kind == "contour"]
        assert np.all(lookout[contour] > 2.9)
        assert pat.profile is not None and pat.orientation == "direction"
    np.testing.assert_allclose(near.positions + np.array([1.0, 0.0, 0.0]), far.positions)
    gen = tunnel_pattern(7.0)
    np.testing.assert_allclose(near.positions, gen.positions, atol=1e-4)
    np.testing.assert_allclose(near.directions, gen.directions, atol=1e-6)


def test_stock_boom_reaches_near_pattern() -> None:
    pattern = load_pattern("tunnel_5x5")
    _, rep = design.solve_configurations(load_dh_table(DRILL_BOOM), pattern)
    assert rep.n_reached == len(pattern)


def test_pattern_round_trip(tmp_path: Path) -> None:
    pat = tunnel_pattern(7.2)
    for kwargs in ({}, {"lookout": True}):
        back = load_pattern(write_pattern(pat, tmp_path / "p.toml", header="x\ny", **kwargs))
        assert [h.name for h in back.holes] == [h.name for h in pat.holes]
        np.testing.assert_allclose(back.positions, pat.positions, atol=1e-15)
        np.testing.assert_allclose(back.directions, pat.directions, atol=1e-12)
    full = pat.with_orientation("full")
    back = load_pattern(write_pattern(full, tmp_path / "f.toml"))
    assert back.orientation == "full"
    np.testing.assert_allclose(back.rotations, full.rotations, atol=1e-12)
    # tool x points down, as the drill boom's tool convention says
    assert np.all(back.rotations[:, 2, 0] < -0.99)


def test_pattern_file_roll_and_quaternion(tmp_path: Path) -> None:
    path = tmp_path / "r.toml"
    path.write_text(
        'angle_unit = "deg"\norientation = "full"\n'
        '[[holes]]\nposition = [7, 0, 2]\nlookout = [0, 0]\nroll = 90\n'
        '[[holes]]\nposition = [7, 1, 2]\nquaternion = [0.70710678, 0, 0.70710678, 0]\n'
    )
    pat = load_pattern(path)
    assert [h.name for h in pat.holes] == ["H01", "H02"]
    R0, R1 = pat.rotations
    np.testing.assert_allclose(R0[:, 2], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(R0[:, 0], [0, 1, 0], atol=1e-12)  # down turned 90 deg
    np.testing.assert_allclose(R1[:, 2], [1, 0, 0], atol=1e-8)
    np.testing.assert_allclose(R1[:, 0], [0, 0, -1], atol=1e-8)


# ----------------------------------------------------------------------------
# Writing DH tables
# ----------------------------------------------------------------------------


def test_write_dh_table_round_trip(tmp_path: Path) -> None:
    table = load_dh_table(DRILL_BOOM)
    free = design.free_parameters(table, ["base.*", "*.theta", "*.alpha", "feed_tilt.a"])
    rng = np.random.default_rng(2)
    p = np.array([rng.uniform(f.lower, f.upper) for f in free])
    problem = design.DesignProblem(table, load_pattern("tunnel_5x5"), free)
    changed = problem.structure(p, name="changed")
    back = load_dh_table(design.write_dh_table(changed, tmp_path / "c.toml", "a\nb"))
    assert back.name == "changed" and back.ee_frame == changed.ee_frame
    np.testing.assert_allclose(back.base, changed.base, atol=1e-13)
    np.testing.assert_allclose(back.tool, changed.tool, atol=1e-13)
    for a, b in zip(back.joints, changed.joints, strict=True):
        assert (a.name, a.type, a.capsule) == (b.name, b.type, b.capsule)
        np.testing.assert_allclose([a.theta, a.d, a.a, a.alpha, a.lower, a.upper, a.velocity,
                                    a.radius],
                                   [b.theta, b.d, b.a, b.alpha, b.lower, b.upper, b.velocity,
                                    b.radius], atol=1e-13)
    for _ in range(5):
        q = table.lower + (table.upper - table.lower) * rng.uniform(size=table.n)
        np.testing.assert_allclose(back.forward(q), changed.forward(q), atol=1e-12)
    assert len(build_model(back)[1]) == len(build_model(table)[1])


# ----------------------------------------------------------------------------
# Bad input
# ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("free", "needle"),
    [
        (["boom_extension.length"], "unknown structure parameter"),
        (["elbow.a"], "unknown structure parameter"),
        (["base.w"], "unknown structure parameter"),
        (["*.radius"], "matches no parameter"),
        (["boom_extension.d=5:3"], "must be below"),
        ([("boom_extension.d", 5.0, 3.0)], "must be below"),
        ([design.FreeParameter("boom_extension.d", 1.0, 1.0 + 1e-9)], "outside the bounds"),
        (["boom_extension.d=4:5"], "outside the bounds"),
        (["boom_extension.d=abc"], "LO:HI"),
        (["boom_extension.d", "boom_extension.d=3:4"], "freed twice"),
        ([("boom_extension.d", 3.0)], "expected (name, lower, upper)"),
        ([], "at least one"),
    ],
)
def test_bad_free_parameters(free: list, needle: str) -> None:
    with pytest.raises(InputError, match=None) as info:
        design.optimize_structure("drill_boom", "tunnel_5x5", free)
    assert needle in str(info.value)


def test_inverted_bounds_rejected() -> None:
    with pytest.raises(InputError, match="must be below"):
        design.FreeParameter("base.x", 0.5, -0.5)
    with pytest.raises(InputError, match="finite"):
        design.FreeParameter("base.x", -math.inf, 0.5)


def test_empty_and_broken_patterns(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="has no holes"):
        DrillPattern("empty", ())
    empty = tmp_path / "empty.toml"
    empty.write_text('name = "empty"\nholes = []\n')
    with pytest.raises(InputError, match="at least one"):
        design.optimize_structure("drill_boom", empty, ["base.x"])
    cases = {
        "missing": None,
        "syntax": 'holes = [\n',
        "unknown key": '[[holes]]\nposition = [1, 0, 0]\ndirection = [1, 0, 0]\ndepth = 4\n',
        "no direction": '[[holes]]\nposition = [1, 0, 0]\n',
        "two directions": '[[holes]]\nposition = [1, 0, 0]\ndirection = [1, 0, 0]\n'
                          'lookout = [0, 0]\n',
        "zero direction": '[[holes]]\nposition = [1, 0, 0]\ndirection = [0, 0, 0]\n',
        "nan": '[[holes]]\nposition = [nan, 0, 0]\ndirection = [1, 0, 0]\n',
        "duplicate": '[[holes]]\nname = "a"\nposition = [1, 0, 0]\ndirection = [1, 0, 0]\n'
                     '[[holes]]\nname = "a"\nposition = [2, 0, 0]\ndirection = [1, 0, 0]\n',
        "orientation": 'orientation = "roll"\n[[holes]]\nposition = [1, 0, 0]\n'
                       'direction = [1, 0, 0]\n',
        "quaternion norm": '[[holes]]\nposition = [1, 0, 0]\nquaternion = [1, 1, 0, 0]\n',
    }
    for label, text in cases.items():
        path = tmp_path / f"{label.replace(' ', '_')}.toml"
        if text is not None:
            path.write_text(text)
        with pytest.raises(InputError) as info:
            load_pattern(path)
        assert str(path) in str(info.value), label
    with pytest.raises(InputError, match="no shipped pattern"):
        load_pattern("no_such_pattern")
    with pytest.raises(InputError, match="rotation for every hole"):
        DrillPattern("x", (Hole("a", [1, 0, 0], [1, 0, 0]),), "full")


def test_other_bad_input() -> None:
    with pytest.raises(RobotError, match="DH table"):
        design.optimize_structure("panda", "tunnel_5x5", ["base.x"])
    with pytest.raises(InputError, match="weights"):
        design.Weights.parse("position=1,speed=2")
    with pytest.raises(InputError, match=r"weights\.joint_margin"):
        design.Weights(joint_margin=-1.0)
    with pytest.raises(InputError, match="position"):
        design.Weights(position=0.0)
    assert design.Weights.parse(["manipulability=0.5", "position=2"]).position == 2.0
    with pytest.raises(TaskqpError):
        design.optimize_structure("drill_boom", "tunnel_5x5", ["base.x"],
                                  position_tolerance=0.0)


# ----------------------------------------------------------------------------
# Command line
# ----------------------------------------------------------------------------


@pytest.mark.slow
def test_design_main_writes_files_and_json(tmp_path: Path, capsys) -> None:
    far = load_pattern("tunnel_5x5_far")
    small = DrillPattern("corners", tuple(h for h in far.holes
                                          if h.name in ("R01", "K14", "L01", "L06", "K09")),
                         "direction", profile=far.profile)
    pfile = write_pattern(small, tmp_path / "corners.toml")
    out = tmp_path / "out"
    code = design.design_main([str(pfile), "--robot", "drill_boom", "--free",
                               ",".join(FREE_BOOM), "--out", str(out), "--json",
                               "--weights", "joint_margin=0.01,structure_change=0.1"])
    lines = capsys.readouterr().out.strip().splitlines()
    assert code == 0 and len(lines) == 1
    data = json.loads(lines[0])
    assert data["before"]["reached"] < data["after"]["reached"] == 5
    robot = taskqp.load_robot(data["files"]["table"])
    assert robot.nq == 8
    assert Path(data["files"]["plot"]).stat().st_size > 10_000
    assert json.loads(Path(data["files"]["json"]).read_text())["all_reached"] is True


def test_design_main_table_and_errors(capsys) -> None:
    assert design.design_main(["tunnel_5x5", "--free", "nope.a"]) == 2
    assert "unknown structure parameter" in capsys.readouterr().err
    assert design.design_main(["missing_pattern", "--free", "base.x"]) == 2
    assert "no shipped pattern" in capsys.readouterr().err
    assert design.design_main(["tunnel_5x5", "--weights", "bogus=1"]) == 2
    assert "weights" in capsys.readouterr().err


def test_hole_pose_quaternion_matches_hole_rotation() -> None:
    import pinocchio as pin

    from taskqp.model.patterns import hole_pose, hole_rotation, lookout_direction

    direction = lookout_direction(0.04, -0.03)
    p, quat = hole_pose([7.0, 1.0, 2.0], direction, roll=0.2)
    w, x, y, z = quat
    R = pin.Quaternion(w, x, y, z).toRotationMatrix()
    np.testing.assert_allclose(R, hole_rotation(direction, 0.2), atol=1e-12)
    np.testing.assert_allclose(R[:, 2], direction / np.linalg.norm(direction), atol=1e-12)
    assert quat[0] >= 0 and np.allclose(p, [7.0, 1.0, 2.0])
