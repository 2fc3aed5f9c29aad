"""The drill boom drilling in a scanned tunnel, past a rock bolt hanging from the roof.

The tunnel — walls at y = ±3 m, roof at 5.5 m, the face at x = 7 m — is a
point cloud of about 10⁵ points, as a scanner on the carrier would give it
(4 cm spacing, 1 cm noise). The boom collars 8 holes of the pattern, each a
position 0.3 m in front of the face and the drilling direction with look-out
angles, one after the other. A rock bolt with its plate and a strand of
mesh (7 cm radius), left hanging 1.3 m down from the roof, stands in the way
of the feed beam on its way to the top hole: without avoidance the beam runs
into it.

A hole asks for five things: the bit's position and the drilling axis (the
tool's z); the feed's roll about that axis is free. The bit is an
``AxisAlignTask`` (5 rows) at the top priority. The obstacle avoidance points
of the 8 link capsules within ρ₀ = 0.4 m of the cloud or the bolt are pushed
away by Eq. 3.17 in its null space (Eq. 3.18) — here in the form along the
collision line (``form="line"``): with the 5-D task the 8-DOF boom has a 3-D
null space (a full 6-D pose would leave 2-D), which can meet a 1-D repulsion
per point but not a 3-D one — and in QP mode kept out by the velocity damper
(hard, ρ_s = 0.1 m). ``HOLE_DOF = 6`` (or ``scenario(hole_dof=6)``) gives the
full 6-D ``PoseTask`` (tool x as close to world "down" as the direction
allows), for comparison.
"""

import numpy as np

import taskqp
from taskqp.model.patterns import lookout_direction
from taskqp.sim.drilling import drill_holes

FACE_X = 7.0
STANDOFF = 0.3  # m in front of the face: the collaring position of the bit
BOLT_TOP = (3.0, -0.6, 5.5)  # m, where the rock bolt leaves the roof
BOLT_TIP = (3.0, -0.6, 4.2)  # m, its lower end, in the feed's way to the top hole
MAX_LOOKOUT = np.radians(3.0)
#: 5: the hole as position + drilling direction (AxisAlignTask, roll free); 6: a full pose
HOLE_DOF = 5
HOLES = [(0.0, 2.5), (1.2, 3.7), (2.3, 2.5), (1.2, 1.0), (-1.2, 1.0), (-2.3, 2.5),
         (-1.2, 3.7), (0.0, 4.6)]


def hole(y: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Collaring position and unit drilling direction of a hole at (y, z) on the face."""
    direction = lookout_direction(MAX_LOOKOUT * y / 2.5, MAX_LOOKOUT * (z - 2.5) / 2.5)
    return np.array([FACE_X, y, z]) - STANDOFF * direction, direction


def tunnel_cloud(spacing: float = 0.04, noise: float = 0.01, seed: int = 7) -> np.ndarray:
    """Walls, roof and face of the tunnel as an (N, 3) point cloud (m)."""
    rng = np.random.default_rng(seed)
    xs = np.arange(0.0, FACE_X, spacing)
    ys = np.arange(-3.0, 3.0 + 1e-9, spacing)
    zs = np.arange(0.0, 5.5 + 1e-9, spacing)
    parts = []
    for wall_y in (-3.0, 3.0):
        X, Z = np.meshgrid(xs, zs)
        parts.append(np.column_stack([X.ravel(), np.full(X.size, wall_y), Z.ravel()]))
    X, Y = np.meshgrid(xs, ys)
    parts.append(np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, 5.5)]))
    Y, Z = np.meshgrid(ys, zs)
    parts.append(np.column_stack([np.full(Y.size, FACE_X), Y.ravel(), Z.ravel()]))
    cloud = np.vstack(parts)
    return cloud + rng.normal(scale=noise, size=cloud.shape)


def scenario(hole_dof: int | None = None) -> taskqp.Scenario:
    """The tunnel with 5-D holes (``hole_dof`` None: :data:`HOLE_DOF`) or 6-D ones."""
    dof = HOLE_DOF if hole_dof is None else hole_dof
    robot = taskqp.load_robot("drill_boom")
    q0 = robot.neutral()
    bit, holes = drill_holes("tool", [hole(y, z) for y, z in HOLES], dof,
                             position_tolerance=5e-3, orientation_tolerance=1e-2,
                             kv=1.5, kw=1.5, v_max=0.5, w_max=0.25, name="drill_bit")
    cloud = taskqp.PointCloud(tunnel_cloud(), name="tunnel_scan")
    bolt = taskqp.Capsule(BOLT_TOP, BOLT_TIP, 0.07, name="rock_bolt")
    avoid = taskqp.ObstacleAvoidance([cloud, bolt], rho0=0.4, mu=2e-2, form="line",
                                     hard=True, rho_s=0.1, xi=0.3)
    posture = taskqp.PostureTask(q0, gain=0.5, priority=2)
    return taskqp.Scenario(
        name="drill_tunnel",
        robot=robot,
        tasks=[bit, avoid, posture, taskqp.JointLimits()],
        q0=q0,
        duration=50.0,
        dt=0.02,
        callbacks=[holes],
        description=f"drill boom collaring {len(HOLES)} holes ({dof}-D) in a scanned tunnel "
        "(1e5-point cloud) past a rock bolt hanging from the roof",
        position_tolerance=5e-3,
        orientation_tolerance=1e-2,
        clearance_margin=0.015,
        controller_options={"damping": 0.02},
        obstacles=[cloud, bolt],
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
