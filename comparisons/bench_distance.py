"""Benchmark of taskqp's distance queries (issue 3, item 5), on one core.

Measures

1. primitive pairs, per pair type: one coal call from Python (functor call +
   reading the witness points, as the per-pair loop does it for octree
   pairs), and the per-pair cost inside one ``pin.computeDistances`` over 16
   pairs (how :class:`taskqp.geometry.distance.DistanceQuery` runs every non-cloud
   pair), reading back the distance only and with the witness points; then
   the marginal cost of one more pair inside a full ``DistanceQuery.compute``
   (broad phase, narrow phase, normals, grouping);
2. the drill boom's link capsules (the 6 of its DH table plus 2 added here —
   a feed cradle and the rock drill — to make 8) against a 100,000-point
   tunnel cloud, per control cycle along a smooth joint trajectory:

   * the cloud static (``PointCloud(method="kdtree")``, exact point distances),
   * the cloud replaced every cycle (``set_points`` of a fresh sensor frame:
     the KD-tree is rebuilt from the points inside the robot's box only),
   * the same with coal's OcTree (``method="octree"``), static and replaced,
   * a numpy brute force over all points (reference for exactness and speed).

Usage::

    python comparisons/bench_distance.py [--points 100000] [--cycles 400]
        [--rho0 0.5] [--capsules 8] [--cpu 0] [--json]

``--json`` prints one JSON object (all figures, µs) instead of the table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
import time
from typing import Any

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import coal  # noqa: E402
import numpy as np  # noqa: E402
import pinocchio as pin  # noqa: E402

import taskqp  # noqa: E402
from taskqp.geometry.distance import DistanceQuery  # noqa: E402
from taskqp.geometry.obstacles import (  # noqa: E402
    Box,
    Capsule,
    ConvexMesh,
    Cylinder,
    Mesh,
    Plane,
    PointCloud,
    Sphere,
)
from taskqp.geometry.robot_geometry import RobotGeometry  # noqa: E402


def pin_core(cpu: int | None) -> str:
    if cpu is None or not hasattr(os, "sched_setaffinity"):
        return "not pinned"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as exc:
        return f"not pinned ({exc})"
    return f"core {cpu}"


def stats(samples_us: list[float] | np.ndarray) -> dict[str, float]:
    a = np.asarray(samples_us, dtype=float)
    return {"median": float(np.median(a)), "p99": float(np.percentile(a, 99)),
            "mean": float(a.mean()), "n": int(a.size)}


# ------------------------------------------------------------ primitive pairs
def _cube() -> tuple[np.ndarray, np.ndarray]:
    V = np.array([[x, y, z] for x in (-0.3, 0.3) for y in (-0.3, 0.3) for z in (-0.3, 0.3)])
    T = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                  [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    return V, T


def primitive_pairs(reps: int) -> dict[str, dict[str, Any]]:
    """Per-pair time (µs): the coal call from Python (as the per-pair loop makes it) and
    inside one ``pin.computeDistances`` over 16 pairs (as DistanceQuery makes it)."""
    V, T = _cube()
    robot_caps = coal.Capsule(0.1, 0.8)
    cases: list[tuple[str, coal.CollisionGeometry, Any]] = [
        ("sphere-sphere", coal.Sphere(0.1), Sphere([0.5, 0.2, 0.1], 0.2)),
        ("capsule-sphere", robot_caps, Sphere([0.5, 0.2, 0.1], 0.2)),
        ("capsule-box", robot_caps, Box([0.6, 0.2, 0.1], [0.3, 0.4, 0.5],
                                        (0.9238795, 0.0, 0.3826834, 0.0))),
        ("capsule-plane", robot_caps, Plane((0, 0, -1), -1.0)),
        ("capsule-capsule", robot_caps, Capsule([0.6, -0.3, 0], [0.6, 0.3, 0.2], 0.1)),
        ("capsule-cylinder", robot_caps, Cylinder([0.6, -0.3, 0], [0.6, 0.3, 0.2], 0.1)),
        ("capsule-convex(8 vertices)", robot_caps, ConvexMesh(V, position=[0.9, 0.1, 0.0])),
        ("capsule-mesh(12 triangles)", robot_caps, Mesh(V, T, position=[0.9, 0.1, 0.0])),
    ]
    req = coal.DistanceRequest()
    req.enable_signed_distance = True
    out: dict[str, dict[str, Any]] = {}
    rng = np.random.default_rng(0)
    for name, shape, obs in cases:
        functor = coal.ComputeDistance(shape, obs.geometry)
        res = coal.DistanceResult()
        tf = coal.Transform3s()
        tf_o = obs.transform
        poses = [rng.normal(scale=0.05, size=3) for _ in range(16)]
        batch = []
        for _ in range(reps):
            t0 = time.perf_counter()
            for p in poses:
                tf.setTranslation(p)
                res.clear()
                functor(tf, tf_o, req, res)
                res.getNearestPoint1()
                res.getNearestPoint2()
                res.normal  # noqa: B018
            batch.append((time.perf_counter() - t0) * 1e6 / len(poses))
        # the same 16 relative poses as 16 pairs of one pinocchio GeometryModel
        gm = pin.GeometryModel()
        for k, p in enumerate(poses):
            gm.addGeometryObject(pin.GeometryObject(f"shape{k}", 0, pin.SE3(np.eye(3), p), shape))
        o = gm.addGeometryObject(pin.GeometryObject("obstacle", 0, pin.SE3(obs.rotation,
                                                                           obs.position),
                                                    obs.geometry))
        for k in range(len(poses)):
            gm.addCollisionPair(pin.CollisionPair(k, o))
        gd = gm.createData()
        for r in gd.distanceRequests:
            r.enable_signed_distance = True
        results = list(gd.distanceResults)
        model = pin.Model()
        data = model.createData()
        pin.updateGeometryPlacements(model, data, gm, gd)
        cpp, cpp_w = [], []
        for _ in range(reps):
            t0 = time.perf_counter()
            pin.computeDistances(gm, gd)
            [x.min_distance for x in results]
            t1 = time.perf_counter()
            [(x.getNearestPoint1(), x.getNearestPoint2()) for x in results]
            t2 = time.perf_counter()
            cpp.append((t1 - t0) * 1e6 / len(poses))
            cpp_w.append((t2 - t0) * 1e6 / len(poses))
        agree = max(abs(x.min_distance - functor(coal.Transform3s(np.eye(3), p), tf_o, req,
                                                  coal.DistanceResult()))
                    for x, p in zip(results, poses, strict=True))
        out[name] = {**stats(batch), "pinocchio_median": float(np.median(cpp)),
                     "pinocchio_with_witness_median": float(np.median(cpp_w)),
                     "max_difference_m": float(agree)}
    return out


def marginal_pair_cost(cycles: int) -> dict[str, float]:
    """µs per extra capsule–sphere pair inside a full DistanceQuery.compute."""
    robot = taskqp.load_robot("planar:1")
    robot.update(np.zeros(1))
    times = {}
    for n_shapes, n_obs in ((1, 1), (8, 8)):
        g = RobotGeometry(robot, "none")
        for i in range(n_shapes):
            g.add_capsule("joint_1", [0, 0.1 * i, 0], [0.5, 0.1 * i, 0], 0.05, name=f"c{i}")
        obs = [Sphere([0.25, 0.1 * k, 0.3], 0.1) for k in range(n_obs)]
        q = DistanceQuery(g, obs, 5.0)  # every pair within the horizon
        q.compute(robot)
        samples = []
        for _ in range(cycles):
            t0 = time.perf_counter()
            q.compute(robot)
            samples.append((time.perf_counter() - t0) * 1e6)
        times[n_shapes * n_obs] = float(np.median(samples))
    return {"one_pair_query_us": times[1], "64_pairs_query_us": times[64],
            "marginal_us_per_pair": (times[64] - times[1]) / 63.0}


# --------------------------------------------------------------- drill boom
def tunnel(rng: np.random.Generator, n: int) -> np.ndarray:
    """A tunnel around the boom: vault (r = 3 m about x at z = 2 m), floor, face at x = 7 m."""
    k1, k2 = n // 2, n // 4
    k3 = n - k1 - k2
    th = rng.uniform(0, np.pi, k1)
    vault = np.c_[rng.uniform(-2, 7, k1), 3.0 * np.cos(th), 2.0 + 3.0 * np.sin(th)]
    floor = np.c_[rng.uniform(-2, 7, k2), rng.uniform(-3, 3, k2), np.zeros(k2)]
    face = np.c_[np.full(k3, 7.0), rng.uniform(-3, 3, k3), rng.uniform(0, 5, k3)]
    return np.vstack([vault, floor, face]) + rng.normal(scale=0.01, size=(n, 3))


def boom_geometry(robot: taskqp.Robot, capsules: int) -> RobotGeometry:
    g = RobotGeometry(robot)  # the DH table's 6 capsules
    if capsules >= 7:  # feed cradle between the feed-swing axis and the beam
        g.add_capsule("feed_swing", [0, 0, 0], [0, 0, 0.45], 0.15, name="feed_cradle")
    if capsules >= 8:  # rock drill on the feed, behind the bit
        g.add_capsule("feed_rotation", [0, 0, -1.6], [0, 0, -0.3], 0.12, name="rock_drill")
    return g


def trajectory(robot: taskqp.Robot, rng: np.random.Generator, cycles: int) -> np.ndarray:
    """Smooth joint path: linear segments between random configurations, 40 cycles each."""
    lo = robot.lower + 0.05 * (robot.upper - robot.lower)
    hi = robot.upper - 0.05 * (robot.upper - robot.lower)
    way = lo + (hi - lo) * rng.uniform(size=(cycles // 40 + 2, robot.nq))
    s = np.linspace(0, 1, 40, endpoint=False)[:, None]
    path = np.vstack([a + s * (b - a) for a, b in itertools.pairwise(way)])
    return path[:cycles]


def brute_clearance(g: RobotGeometry, P: np.ndarray) -> float:
    best = np.inf
    for i, s in enumerate(g):
        a, d = g.A[i], g.B[i] - g.A[i]
        t = np.clip(((P - a) @ d) / max(d @ d, 1e-300), 0, 1)
        best = min(best, float(np.sqrt(((P - a - t[:, None] * d) ** 2).sum(1)).min()) - s.radius)
    return best


def boom_vs_cloud(n_points: int, cycles: int, rho0: float, capsules: int,
                  octree_cycles: int) -> dict[str, Any]:
    rng = np.random.default_rng(1)
    robot = taskqp.load_robot("drill_boom")
    g = boom_geometry(robot, capsules)
    Q = trajectory(robot, rng, cycles)
    frames = [tunnel(rng, n_points) for _ in range(8)]  # "sensor frames", made beforehand
    out: dict[str, Any] = {"capsules": len(g), "capsule_names": g.names, "points": n_points,
                           "rho0_m": rho0, "cycles": cycles}

    def run(cloud: PointCloud, replace: bool, n: int) -> tuple[dict[str, float], dict[str, Any]]:
        qry = DistanceQuery(g, [cloud], rho0)
        robot.update(Q[0])
        qry.compute(robot)  # first build outside the timing (static case)
        samples, builds, crops, active, exact, errs = [], [], [], [], [], []
        for k in range(n):
            robot.update(Q[k % len(Q)])
            b0 = cloud.builds
            t0 = time.perf_counter()
            if replace:
                cloud.set_points(frames[k % len(frames)])
            ap = qry.compute(robot)
            samples.append((time.perf_counter() - t0) * 1e6)
            if cloud.builds > b0:
                builds.append(cloud.last_build_ms * 1e3)
                crops.append(cloud.last_crop_ms * 1e3)
            active.append(len(ap))
            exact.append(ap.clearance_exact)
            if k % 25 == 0 and cloud.method == "kdtree":
                truth = brute_clearance(g, cloud.points)
                if ap.clearance_exact:
                    errs.append(abs(ap.clearance - truth))
                else:
                    errs.append(max(0.0, ap.clearance - truth))  # a bound must not exceed
        info = {
            "index": cloud.index_info["index"],
            "builds_per_cycle": len(builds) / n,
            "build_us": stats(builds) if builds else None,  # crop + index build
            "crop_us": stats(crops) if crops else None,  # selecting the points to index
            "points_in_last_build": cloud.index_info["last_build_points"],
            "mean_active_points": float(np.mean(active)),
            "exact_clearance_fraction": float(np.mean(exact)),
            "max_error_vs_brute_force_m": float(max(errs)) if errs else None,
        }
        return stats(samples), info

    kd_static, kd_static_info = run(PointCloud(frames[0]), False, cycles)
    kd_repl, kd_repl_info = run(PointCloud(frames[0]), True, cycles)
    oc_static, oc_static_info = run(PointCloud(frames[0], 0.05, method="octree"), False,
                                    octree_cycles)
    oc_repl, oc_repl_info = run(PointCloud(frames[0], 0.05, method="octree"), True,
                                max(3, octree_cycles // 10))
    # brute force, for scale
    robot.update(Q[0])
    g.update(robot)
    bf = []
    for _ in range(5):
        t0 = time.perf_counter()
        brute_clearance(g, frames[0])
        bf.append((time.perf_counter() - t0) * 1e6)
    # forward kinematics (robot.update), not part of the query
    fk = []
    for k in range(200):
        t0 = time.perf_counter()
        robot.update(Q[k % len(Q)] + 1e-12 * k)
        fk.append((time.perf_counter() - t0) * 1e6)
    out.update({
        "kdtree_static": {"cycle_us": kd_static, **kd_static_info},
        "kdtree_replaced_every_cycle": {"cycle_us": kd_repl, **kd_repl_info},
        "octree_static": {"cycle_us": oc_static, **oc_static_info},
        "octree_replaced_every_cycle": {"cycle_us": oc_repl, **oc_repl_info},
        "numpy_brute_force_us": stats(bf),
        "robot_update_fk_us": stats(fk),
    })
    return out


# ------------------------------------------------------------------- report
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=100_000)
    ap.add_argument("--cycles", type=int, default=400)
    ap.add_argument("--octree-cycles", type=int, default=60)
    ap.add_argument("--rho0", type=float, default=0.5)
    ap.add_argument("--capsules", type=int, default=8, choices=(6, 7, 8))
    ap.add_argument("--reps", type=int, default=2000, help="repetitions per primitive pair")
    ap.add_argument("--cpu", type=int, default=0, help="core to pin to (-1: do not pin)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    core = pin_core(None if args.cpu < 0 else args.cpu)
    result = {
        "core": core,
        "coal": coal.__version__ if hasattr(coal, "__version__") else "",
        "primitive_pairs_us": primitive_pairs(args.reps),
        "query_overhead": marginal_pair_cost(max(200, args.cycles)),
        "drill_boom_vs_cloud": boom_vs_cloud(args.points, args.cycles, args.rho0, args.capsules,
                                             args.octree_cycles),
    }
    if args.json:
        json.dump(result, sys.stdout, indent=1)
        print()
        return 0
    print(f"taskqp distance benchmark — one core ({core}), coal {result['coal']}")
    print("\n1. primitive pairs, µs a pair: coal called from Python (incl. reading witness "
          "points and normal)\n   vs inside one pin.computeDistances over 16 pairs (reading "
          "the distance; and the witness points)")
    print(f"   {'pair':32s} {'Python':>8s} {'p99':>8s} {'pinocchio':>10s} {'+witness':>9s}")
    for name, s in result["primitive_pairs_us"].items():
        print(f"   {name:32s} {s['median']:8.2f} {s['p99']:8.2f} {s['pinocchio_median']:10.2f} "
              f"{s['pinocchio_with_witness_median']:9.2f}")
    ov = result["query_overhead"]
    print(f"   DistanceQuery.compute, 1 pair: {ov['one_pair_query_us']:.1f} µs; 64 pairs: "
          f"{ov['64_pairs_query_us']:.1f} µs -> {ov['marginal_us_per_pair']:.2f} µs per extra "
          "pair")
    b = result["drill_boom_vs_cloud"]
    print(f"\n2. drill boom, {b['capsules']} capsules ({', '.join(b['capsule_names'])})")
    print(f"   vs a {b['points']:,}-point tunnel cloud, rho0 = {b['rho0_m']} m "
          f"(horizon {2 * b['rho0_m']} m), per control cycle along a joint trajectory")
    print(f"   {'case':30s} {'median µs':>10s} {'p99 µs':>9s} {'builds/cyc':>10s} "
          f"{'build µs':>9s} {'crop µs':>8s} {'pts built':>9s} {'active':>6s} {'max err m':>10s}"
          "  index")
    for key in ("kdtree_static", "kdtree_replaced_every_cycle", "octree_static",
                "octree_replaced_every_cycle"):
        r = b[key]
        build = r["build_us"]["median"] if r["build_us"] else float("nan")
        crop = r["crop_us"]["median"] if r["crop_us"] else float("nan")
        err = r["max_error_vs_brute_force_m"]
        err_s = f"{err:.1e}" if err is not None else "  (cells)"
        print(f"   {key:30s} {r['cycle_us']['median']:10.1f} {r['cycle_us']['p99']:9.1f} "
              f"{r['builds_per_cycle']:10.2f} {build:9.0f} {crop:8.0f} "
              f"{r['points_in_last_build']:9d} {r['mean_active_points']:6.2f} {err_s:>10s}  "
              f"{r['index']}")
    print(f"   numpy brute force over all points: {b['numpy_brute_force_us']['median']:.0f} µs; "
          f"robot.update (FK, not included above): {b['robot_update_fk_us']['median']:.1f} µs")
    kd = b["kdtree_static"]["cycle_us"]["median"]
    print(f"\n   target: static cloud median < 1000 µs -> {kd:.0f} µs "
          f"({'met' if kd < 1000 else 'NOT met'}); spatial index: scipy cKDTree (exact point "
          "distances, two-round capsule-axis search)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
