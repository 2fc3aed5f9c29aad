"""The 8-DOF drill boom drilling a pattern of holes on a tunnel face.

The face is the plane x = 7 m in front of the boom (5 m wide, 5 m high,
floor at z = 0). Each hole is the bit's position on the face and the
drilling direction, which looks outward by up to 3° at the edge of the face
(look-out angle, so the next round keeps the tunnel profile). The boom
visits the holes one after the other — cut, helpers, walls, roof, floor
lifters — each within 5 mm and 0.01 rad before moving on.

A hole asks for five things, not six: the bit's position and the direction
of the drilling axis (the tool's z); the roll of the feed about that axis
does not matter to the hole. So the bit is an ``AxisAlignTask`` (5 rows) at
the top priority, and the 8-DOF boom keeps three spare degrees of freedom
instead of two; a posture task uses them to stay near mid-range, and the
joint limits bound the motion. ``HOLE_DOF = 6`` (or ``scenario(hole_dof=6)``)
gives the full 6-D ``PoseTask`` of the tool convention of
``robots/drill_boom.toml`` (tool x as close to world "down" as the direction
allows), for comparison.
"""

import numpy as np

import taskqp
from taskqp.model.patterns import lookout_direction
from taskqp.sim.drilling import drill_holes

FACE_X = 7.0  # m, distance of the face from the swing axis
FACE_HALF_WIDTH = 2.5  # m
FACE_CENTER_Z = 2.5  # m
MAX_LOOKOUT = np.radians(3.0)  # rad, at the edge of the face
#: 5: the hole as position + drilling direction (AxisAlignTask, roll free); 6: a full pose
HOLE_DOF = 5

# (y, z) of the holes on the face, in drilling order (m)
PATTERN = [
    (0.0, 2.5), (0.3, 2.8), (-0.3, 2.2),        # cut
    (-1.2, 3.7), (1.2, 1.3), (1.2, 3.7),         # helpers
    (2.4, 2.5), (-2.4, 2.5),                     # walls
    (0.0, 4.9), (2.0, 4.6),                      # roof
    (-2.0, 0.2), (0.0, 0.1),                     # floor lifters
]


def hole(y: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Bit position on the face and the unit drilling direction for a hole.

    The drilling direction looks outward in proportion to the hole's offset
    from the face centre.
    """
    direction = lookout_direction(MAX_LOOKOUT * y / FACE_HALF_WIDTH,
                                  MAX_LOOKOUT * (z - FACE_CENTER_Z) / FACE_HALF_WIDTH)
    return np.array([FACE_X, y, z]), direction


def scenario(hole_dof: int | None = None) -> taskqp.Scenario:
    """The pattern with 5-D holes (``hole_dof`` None: :data:`HOLE_DOF`) or 6-D ones."""
    dof = HOLE_DOF if hole_dof is None else hole_dof
    robot = taskqp.load_robot("drill_boom")
    q0 = robot.neutral()
    bit, pattern = drill_holes("tool", [hole(y, z) for y, z in PATTERN], dof,
                               position_tolerance=5e-3, orientation_tolerance=1e-2,
                               kv=1.5, kw=1.5, v_max=0.5, w_max=0.25, name="drill_bit")
    posture = taskqp.PostureTask(q0, gain=0.5, priority=1)
    return taskqp.Scenario(
        name="drill_pattern",
        robot=robot,
        tasks=[bit, posture, taskqp.JointLimits()],
        q0=q0,
        duration=120.0,
        dt=0.02,
        callbacks=[pattern],
        description=f"drill boom visiting {len(PATTERN)} holes on a 5 m x 5 m face at x = 7 m "
        f"({dof}-D holes)",
        position_tolerance=5e-3,
        orientation_tolerance=1e-2,
        controller_options={"damping": 0.02},
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
