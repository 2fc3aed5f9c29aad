"""Robot–robot distances: the pair set (adjacency, exclusion list), distances against coal
and analytic values, witness points and normals, relative Jacobians, two robots."""

from __future__ import annotations

import math

import coal
import numpy as np
import pinocchio as pin
import pytest
from conftest import random_configuration
from geometry_support import fd_body_point, on_surface

import taskqp
from taskqp.errors import FrameError, InputError
from taskqp.geometry import SelfAvoidancePoints, SelfDistanceQuery, SelfPairSet
from taskqp.geometry.robot_geometry import RobotGeometry

REQ = coal.DistanceRequest()
REQ.enable_signed_distance = True


def coal_witness(ga: RobotGeometry, i: int, gb: RobotGeometry, k: int
                 ) -> tuple[float, np.ndarray, np.ndarray]:
    """Signed distance and witness points of shape i of ``ga`` and shape k of ``gb``,
    straight from coal."""
    res = coal.DistanceResult()
    d = coal.distance(ga[i].geometry, coal.Transform3s(ga.R[i], ga.t[i]), gb[k].geometry,
                      coal.Transform3s(gb.R[k], gb.t[k]), REQ, res)
    return d, res.getNearestPoint1(), res.getNearestPoint2()


def coal_pair(ga: RobotGeometry, i: int, gb: RobotGeometry, k: int) -> float:
    return coal_witness(ga, i, gb, k)[0]


def truth_per_link_pair(query: SelfDistanceQuery) -> dict[tuple[str, str], float]:
    """Brute force over the pair set: the smallest coal distance per (link a, link b)."""
    ps = query.pairs
    ga, gb = ps.geometry, ps.side_b
    out: dict[tuple[str, str], float] = {}
    for i, k in zip(ps.a.tolist(), ps.b.tolist(), strict=True):
        key = (ga[i].link, gb[k].link)
        out[key] = min(out.get(key, math.inf), coal_pair(ga, i, gb, k))
    return out


def check_rows(pts: SelfAvoidancePoints, ga: RobotGeometry, gb: RobotGeometry,
               atol: float = 1e-7) -> None:
    """Unit normals from b to a, p_a − p_b = ρ n, distances and witness points equal to
    coal's (or, where the closest points are not unique, other points on both surfaces),
    joint ids those of the shapes."""
    if len(pts) == 0:
        return
    np.testing.assert_allclose(np.linalg.norm(pts.normals, axis=1), 1.0, atol=1e-9)
    np.testing.assert_allclose(pts.points_a - pts.points_b, pts.distances[:, None] * pts.normals,
                               atol=atol)
    for row in range(len(pts)):
        i, k = int(pts.shapes_a[row]), int(pts.shapes_b[row])
        d, p1, p2 = coal_witness(ga, i, gb, k)
        assert pts.distances[row] == pytest.approx(d, abs=atol)
        pa, pb = pts.points_a[row], pts.points_b[row]
        if max(np.abs(pa - p1).max(), np.abs(pb - p2).max()) > 1e-9:
            assert d > 0
            assert on_surface(ga[i].geometry, coal.Transform3s(ga.R[i], ga.t[i]), pa)
            assert on_surface(gb[k].geometry, coal.Transform3s(gb.R[k], gb.t[k]), pb)
        assert pts.joint_ids_a[row] == ga[i].joint_id and pts.joint_ids_b[row] == gb[k].joint_id
        assert (pts.links_a[row], pts.links_b[row]) == (ga[i].link, gb[k].link)


@pytest.fixture
def planar3() -> taskqp.Robot:
    return taskqp.load_robot("planar:3")


# ------------------------------------------------------------------ pair set
def test_panda_default_pair_set_excludes_adjacent_links(panda) -> None:
    geom = RobotGeometry(panda)
    ps = SelfDistanceQuery(geom, 0.1).pairs
    parents = panda.model.parents
    joint_of = {s.link: s.joint_id for s in geom}
    assert len(ps) > 0
    for la, lb in ps.link_pairs:
        ja, jb = joint_of[la], joint_of[lb]
        assert ja != jb and parents[ja] != jb and parents[jb] != ja, (la, lb)
    # every pair of links on the same or parent/child joints is left out, and says why
    excluded = ps.excluded()
    links = geom.links
    for x in range(len(links)):
        for y in range(x + 1, len(links)):
            ja, jb = joint_of[links[x]], joint_of[links[y]]
            if ja == jb:
                assert excluded[(links[x], links[y])] == "same joint"
            elif parents[ja] == jb or parents[jb] == ja:
                assert excluded[(links[x], links[y])] == "adjacent"
            else:
                assert (links[x], links[y]) in ps.link_pairs
    assert excluded[("panda_link3", "panda_link4")] == "adjacent"
    assert excluded[("panda_link7", "panda_hand")] == "same joint"  # fixed joint: one body
    assert ("panda_link1", "panda_link3") in ps.link_pairs
    # adjacent=True adds the parent/child pairs, never links on one joint
    with_adjacent = SelfPairSet(geom, adjacent=True)
    assert ("panda_link3", "panda_link4") in with_adjacent.link_pairs
    assert ("panda_link7", "panda_hand") not in with_adjacent.link_pairs
    assert len(with_adjacent) > len(ps)


def test_exclusion_list(panda) -> None:
    geom = RobotGeometry(panda)
    query = SelfDistanceQuery(geom, 0.5, exclude=[("panda_link3", "panda_link1"),
                                                  ("panda_link5", "panda_hand")])
    ps = query.pairs
    assert ("panda_link1", "panda_link3") not in ps.link_pairs
    assert ("panda_link5", "panda_hand") not in ps.link_pairs
    assert ps.excluded()[("panda_link1", "panda_link3")] == "excluded"
    panda.update(panda.neutral())
    pts = query.compute(panda)
    pairs = set(zip(pts.links_a, pts.links_b, strict=True))
    assert ("panda_link1", "panda_link3") not in pairs
    assert ("panda_link5", "panda_hand") not in pairs
    # at the neutral posture link1 and link3 overlap: without the exclusion they are a row
    full = SelfDistanceQuery(geom, 0.5).compute(panda)
    rows = dict(zip(zip(full.links_a, full.links_b, strict=True), full.distances, strict=True))
    assert rows[("panda_link1", "panda_link3")] < 0
    with pytest.raises(FrameError, match="no link called 'panda_link99'"):
        SelfDistanceQuery(geom, 0.1, exclude=[("panda_link1", "panda_link99")])
    # a link without shapes (SRDF lists name them) is accepted and changes nothing
    assert len(SelfPairSet(geom, exclude=[("panda_link1", "panda_link8")])) == len(
        SelfPairSet(geom))
    with pytest.raises(InputError, match="pairs of names"):
        SelfDistanceQuery(geom, 0.1, exclude=["panda_link1"])  # type: ignore[list-item]


def test_always_within_finds_the_overlapping_capsules(panda, rng) -> None:
    """Franka's link1 and link3 collision capsules overlap in every posture."""
    geom = RobotGeometry(panda)
    query = SelfDistanceQuery(geom, 0.05)
    samples = [random_configuration(panda, rng) for _ in range(20)]
    assert query.always_within(samples) == [("panda_link1", "panda_link3")]
    clean = SelfDistanceQuery(geom, 0.05, exclude=query.always_within(samples))
    for q in samples[:5]:
        panda.update(q)
        pts = clean.compute(panda)
        assert ("panda_link1", "panda_link3") not in set(zip(pts.links_a, pts.links_b,
                                                             strict=True))
        assert pts.clearance >= query.compute(panda).clearance
    with pytest.raises(InputError, match="rho0"):
        query.always_within(samples, distance=0.1)


def test_pair_set_follows_geometry_changes(panda) -> None:
    geom = RobotGeometry(panda)
    query = SelfDistanceQuery(geom, 0.3)
    panda.update(panda.neutral())
    n = len(query.pairs)
    geom.exclude("panda_link1")
    query.compute(panda)
    assert len(query.pairs) < n
    assert not any("panda_link1" in p for p in query.pairs.link_pairs)
    geom.include("panda_link1")
    pts = query.compute(panda)
    assert len(query.pairs) == n and "panda_link1" in pts.links_a


# ----------------------------------------------------------------- distances
def test_planar_arm_parallel_capsules_analytic(planar3) -> None:
    """Folded into a U, links 1 and 3 are parallel capsules 1/3 m apart (radius 0.03)."""
    geom = RobotGeometry(planar3)
    query = SelfDistanceQuery(geom, 0.5)
    assert query.pairs.link_pairs == [("joint_1", "joint_3")]  # 1–2 and 2–3 are adjacent
    planar3.update(np.array([0.0, math.pi / 2, math.pi / 2]))
    pts = query.compute(planar3)
    assert len(pts) == 1 and pts.pairs_checked == 1
    assert pts.distances[0] == pytest.approx(1 / 3 - 0.06, abs=1e-9)
    np.testing.assert_allclose(pts.normals[0], [0.0, -1.0, 0.0], atol=1e-9)  # from b to a
    assert pts.points_a[0][1] == pytest.approx(0.03, abs=1e-9)
    assert pts.points_b[0][1] == pytest.approx(1 / 3 - 0.03, abs=1e-9)
    assert pts.clearance == pytest.approx(1 / 3 - 0.06, abs=1e-9) and pts.clearance_exact
    assert (pts.joint_ids_a[0], pts.joint_ids_b[0]) == (1, 3)
    check_rows(pts, geom, geom)


def test_planar_arm_against_coal_and_brute_force(planar3, rng) -> None:
    """Random foldings (separated and crossing): coal's distance on the same capsules, and
    a dense sampling of both segments (independent of coal)."""
    geom = RobotGeometry(planar3)
    query = SelfDistanceQuery(geom, 1.0, horizon=math.inf)
    s = np.linspace(0.0, 1.0, 801)[:, None]
    penetrating = 0
    folded = [np.array([0.0, 2.6, 1.5]), np.array([0.0, 2.8, 2.0])]  # link 3 crosses link 1
    for q in [*folded, *rng.uniform(-2.8, 2.8, (18, 3))]:
        planar3.update(q)
        pts = query.compute(planar3)
        assert len(pts) <= 1
        A, B = geom.A, geom.B
        P, Q = A[0] + s * (B[0] - A[0]), A[2] + s * (B[2] - A[2])
        sampled = float(np.min(np.linalg.norm(P[:, None] - Q[None], axis=2))) - 0.06
        assert pts.clearance == pytest.approx(sampled, abs=1e-3)
        assert pts.clearance == pytest.approx(coal_pair(geom, 0, geom, 2), abs=1e-9)
        penetrating += pts.penetrating
        check_rows(pts, geom, geom)
    assert penetrating > 0


def test_panda_rows_match_coal_per_pair(panda, rng) -> None:
    """Per link pair: the smallest coal distance over its shape pairs; every link pair
    within ρ₀ is a row, none beyond; the clearance is the smallest over the pair set."""
    geom = RobotGeometry(panda)
    query = SelfDistanceQuery(geom, 0.15)
    per_shape = SelfDistanceQuery(geom, 0.15, per="shape")
    seen = 0
    for _ in range(8):
        panda.update(random_configuration(panda, rng))
        pts = query.compute(panda)
        truth = truth_per_link_pair(query)
        expected = {k for k, d in truth.items() if d <= 0.15}
        assert set(zip(pts.links_a, pts.links_b, strict=True)) == expected
        for row in range(len(pts)):
            key = (pts.links_a[row], pts.links_b[row])
            assert pts.distances[row] == pytest.approx(truth[key], abs=1e-7)
        assert list(pts.distances) == sorted(pts.distances)
        check_rows(pts, geom, geom)
        best = min(truth.values())
        if best <= query.horizon:
            assert pts.clearance_exact and pts.clearance == pytest.approx(best, abs=1e-7)
        else:
            assert not pts.clearance_exact and query.horizon <= pts.clearance <= best + 1e-9
        shapes = per_shape.compute(panda)
        assert len(shapes) >= len(pts)
        if len(pts):
            assert shapes.distances[0] == pytest.approx(pts.distances[0], abs=1e-12)
        seen += len(pts)
    assert seen > 5


def test_ur5_meshes_bounded_pairs(ur5, rng) -> None:
    """Mesh shapes go through the bounding-sphere broad phase: rows equal coal, the
    clearance is exact below the horizon and a lower bound beyond it."""
    geom = RobotGeometry(ur5)
    assert "mesh" in {s.kind for s in geom}
    query = SelfDistanceQuery(geom, 0.1)
    exact = SelfDistanceQuery(geom, 0.1, horizon=math.inf)
    assert query.pairs.bounded.size > 0
    for _ in range(6):
        ur5.update(random_configuration(ur5, rng))
        pts = query.compute(ur5)
        check_rows(pts, geom, geom, atol=1e-6)
        truth = min(truth_per_link_pair(query).values())
        ref = exact.compute(ur5)
        assert ref.clearance_exact and ref.clearance == pytest.approx(truth, abs=1e-6)
        assert pts.clearance <= truth + 1e-6
        if pts.clearance_exact:
            assert pts.clearance == pytest.approx(truth, abs=1e-6)


def test_touching_spheres_use_coal_normal(planar3) -> None:
    geom = RobotGeometry(planar3, "none")
    geom.add_sphere("joint_1", [0.2, 0.0, 0.0], 0.125)
    geom.add_sphere("joint_3", [-0.125, 0.0, 0.0], 0.125)  # world x = 2/3 - 0.125 at q = 0
    planar3.update(np.zeros(3))
    geom.update(planar3)
    gap = float(np.linalg.norm(geom.A[1] - geom.A[0])) - 0.25
    pts = SelfDistanceQuery(geom, 0.5).compute(planar3)
    assert pts.distances[0] == pytest.approx(gap, abs=1e-12) and pts.fallback_normals == 0
    geom.remove("joint_3_sphere")
    geom.add_sphere("joint_3", [0.45 - 2 / 3, 0.0, 0.0], 0.125)  # world x = 0.45: touching
    pts = SelfDistanceQuery(geom, 0.5).compute(planar3)
    assert abs(pts.distances[0]) < 1e-7
    np.testing.assert_allclose(pts.normals[0], [-1.0, 0.0, 0.0], atol=1e-9)  # b is at +x
    assert pts.fallback_normals == 1


# ----------------------------------------------------------------- Jacobians
def fd_relative(robot: taskqp.Robot, q: np.ndarray, pts: SelfAvoidancePoints, row: int
                ) -> np.ndarray:
    """Finite differences of p_a − p_b with both points fixed on their bodies."""
    ja, jb = int(pts.joint_ids_a[row]), int(pts.joint_ids_b[row])
    la = robot.data.oMi[ja].actInv(pts.points_a[row])
    lb = robot.data.oMi[jb].actInv(pts.points_b[row])
    return fd_body_point(robot, q, ja, la) - fd_body_point(robot, q, jb, lb)


def test_relative_jacobians_match_finite_differences(panda, rng) -> None:
    geom = RobotGeometry(panda)
    query = SelfDistanceQuery(geom, 0.3)
    checked = 0
    for _ in range(3):
        q = random_configuration(panda, rng)
        panda.update(q)
        pts = query.compute(panda)
        J = pts.relative_jacobians(panda)
        assert J.shape == (len(pts), 3, panda.nv)
        rows = pts.distance_jacobians(panda)
        np.testing.assert_allclose(rows, np.einsum("ki,kin->kn", pts.normals, J), atol=1e-14)
        for row in range(min(len(pts), 4)):
            np.testing.assert_allclose(J[row], fd_relative(panda, q, pts, row), atol=1e-6)
            checked += 1
    assert checked >= 4


# ---------------------------------------------------------------- two robots
def shifted_planar(n: int, offset: tuple[float, float, float]) -> taskqp.Robot:
    robot = taskqp.load_robot(f"planar:{n}")
    robot.model.jointPlacements[1] = pin.SE3(np.eye(3), np.array(offset))
    return robot


def test_two_robots(rng) -> None:
    a = taskqp.load_robot("planar:2")
    b = shifted_planar(3, (0.8, 0.1, 0.0))
    ga, gb = RobotGeometry(a), RobotGeometry(b)
    query = SelfDistanceQuery(ga, 0.4, other=gb, horizon=math.inf)
    assert len(query.pairs) == len(ga) * len(gb)  # no adjacency between two robots
    seen = 0
    for _ in range(12):
        qa, qb = rng.uniform(-2.5, 2.5, 2), rng.uniform(-2.5, 2.5, 3)
        a.update(qa)
        b.update(qb)
        pts = query.compute(a, b)
        assert pts.two_robots
        check_rows(pts, ga, gb)
        truth = truth_per_link_pair(query)
        assert pts.clearance == pytest.approx(min(truth.values()), abs=1e-9)
        assert set(zip(pts.links_a, pts.links_b, strict=True)) == {
            k for k, d in truth.items() if d <= 0.4}
        J = pts.relative_jacobians(a, b)
        assert J.shape == (len(pts), 3, a.nv + b.nv)
        for row in range(len(pts)):  # finite differences over the stacked (q_a, q_b)
            ja, jb = int(pts.joint_ids_a[row]), int(pts.joint_ids_b[row])
            la = a.data.oMi[ja].actInv(pts.points_a[row])
            lb = b.data.oMi[jb].actInv(pts.points_b[row])

            def rel(x: np.ndarray, ja: int = ja, jb: int = jb, la: np.ndarray = la,
                    lb: np.ndarray = lb) -> np.ndarray:
                da, db = a.model.createData(), b.model.createData()
                pin.forwardKinematics(a.model, da, x[:2])
                pin.forwardKinematics(b.model, db, x[2:])
                return da.oMi[ja].act(la) - db.oMi[jb].act(lb)

            x0 = np.concatenate((qa, qb))
            fd = np.array([(rel(x0 + 1e-6 * e) - rel(x0 - 1e-6 * e)) / 2e-6
                           for e in np.eye(5)]).T
            np.testing.assert_allclose(J[row], fd, atol=1e-6)
            seen += 1
    assert seen > 3
    with pytest.raises(InputError, match="other="):
        pts.relative_jacobians(a)


def test_two_robots_exclusion_is_ordered() -> None:
    a, b = taskqp.load_robot("planar:2"), shifted_planar(2, (0.5, 0.0, 0.0))
    ga, gb = RobotGeometry(a), RobotGeometry(b)
    ps = SelfPairSet(ga, gb, exclude=[("joint_2", "joint_1")])  # link 2 of a, link 1 of b
    assert ("joint_2", "joint_1") not in ps.link_pairs and ("joint_1", "joint_2") in ps.link_pairs
    assert ps.excluded() == {("joint_2", "joint_1"): "excluded"}


def test_octree_shapes_are_left_out(planar3, caplog) -> None:
    geom = RobotGeometry(planar3)
    geom.add("cells", "joint_3", coal.makeOctree(np.array([[0.1, 0.0, 0.0]]), 0.05))
    query = SelfDistanceQuery(geom, 0.5)
    assert query.pairs.link_pairs == [("joint_1", "joint_3")]
    assert all(geom[int(k)].name != "cells" for k in query.pairs.b)
    assert caplog.text.count("'cells' (an octree) is left out") == 1


def test_bad_input(planar3) -> None:
    geom = RobotGeometry(planar3)
    with pytest.raises(InputError, match="rho0"):
        SelfDistanceQuery(geom, 0.0)
    with pytest.raises(InputError, match="horizon"):
        SelfDistanceQuery(geom, 0.5, horizon=0.1)
    with pytest.raises(InputError, match="per"):
        SelfDistanceQuery(geom, 0.5, per="joint")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="geometry"):
        SelfDistanceQuery("robot", 0.5)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="other"):
        SelfDistanceQuery(geom, 0.5, other="robot")  # type: ignore[arg-type]
    empty = SelfDistanceQuery(RobotGeometry(planar3, "none"), 0.5)
    planar3.update(np.zeros(3))
    pts = empty.compute(planar3)
    assert len(pts) == 0 and pts.clearance == math.inf and pts.clearance_exact
