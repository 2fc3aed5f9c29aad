"""The 8-DOF drill boom drilling a pattern of holes on a tunnel face.

The face is the plane x = 7 m in front of the boom (5 m wide, 5 m high,
floor at z = 0). Each hole is a full pose: the bit's position on the face
and the drilling direction, which looks outward by up to 3° at the edge of
the face (look-out angle, so the next round keeps the tunnel profile). The
boom visits the holes one after the other — cut, helpers, walls, roof,
floor lifters — each within 5 mm and 0.01 rad before moving on. The pose
task has the top priority; a posture task uses the two spare degrees of
freedom to stay near mid-range, and the joint limits bound the motion.
"""

import numpy as np

import taskqp
from taskqp.model import patterns
from taskqp.model.patterns import lookout_direction

FACE_X = 7.0  # m, distance of the face from the swing axis
FACE_HALF_WIDTH = 2.5  # m
FACE_CENTER_Z = 2.5  # m
MAX_LOOKOUT = np.radians(3.0)  # rad, at the edge of the face

# (y, z) of the holes on the face, in drilling order (m)
PATTERN = [
    (0.0, 2.5), (0.3, 2.8), (-0.3, 2.2),        # cut
    (-1.2, 3.7), (1.2, 1.3), (1.2, 3.7),         # helpers
    (2.4, 2.5), (-2.4, 2.5),                     # walls
    (0.0, 4.9), (2.0, 4.6),                      # roof
    (-2.0, 0.2), (0.0, 0.1),                     # floor lifters
]


def hole_pose(y: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """Bit position on the face and tool quaternion (w, x, y, z) for a hole.

    The drilling direction looks outward in proportion to the hole's offset
    from the face centre; the tool convention of robots/drill_boom.toml is z
    along the drilling direction, x as close to world "down" as it allows.
    """
    direction = lookout_direction(MAX_LOOKOUT * y / FACE_HALF_WIDTH,
                                  MAX_LOOKOUT * (z - FACE_CENTER_Z) / FACE_HALF_WIDTH)
    return patterns.hole_pose([FACE_X, y, z], direction)


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("drill_boom")
    q0 = robot.neutral()
    holes = [hole_pose(y, z) for y, z in PATTERN]
    bit = taskqp.PoseTask("tool", *holes[0], kv=1.5, kw=1.5, v_max=0.5, w_max=0.25,
                          name="drill_bit")
    posture = taskqp.PostureTask(q0, gain=0.5, priority=1)
    pattern = taskqp.Waypoints(bit, holes, position_tolerance=5e-3,
                               orientation_tolerance=1e-2)
    return taskqp.Scenario(
        name="drill_pattern",
        robot=robot,
        tasks=[bit, posture, taskqp.JointLimits()],
        q0=q0,
        duration=120.0,
        dt=0.02,
        callbacks=[pattern],
        description=f"drill boom visiting {len(holes)} holes on a 5 m x 5 m face at x = 7 m",
        position_tolerance=5e-3,
        orientation_tolerance=1e-2,
        controller_options={"damping": 0.02},
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
