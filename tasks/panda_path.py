"""A Franka Panda tracing a circle with its hand, orientation held fixed.

The hand frame (panda_hand) follows a 0.12 m radius circle in the y–z plane
at 0.5 rad/s, one full turn after a short approach; a posture task at the
next priority level keeps the elbow near the ready posture, and joint limits
bound the motion.
"""

import numpy as np

import taskqp

CENTER = np.array([0.45, 0.0, 0.45])
RADIUS = 0.12  # m
OMEGA = 0.5  # rad/s along the circle
DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # hand pointing down (w, x, y, z)
APPROACH = 1.0  # s spent moving to the circle's start


def circle(t: float):
    """(position, quaternion, velocity) of the path at time t (s)."""
    s = max(0.0, t - APPROACH)
    angle = OMEGA * s
    pos = CENTER + RADIUS * np.array([0.0, np.cos(angle), np.sin(angle)])
    vel = np.zeros(6)
    if t > APPROACH:
        vel[:3] = RADIUS * OMEGA * np.array([0.0, -np.sin(angle), np.cos(angle)])
    return pos, DOWN, vel


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("panda")
    q0 = robot.neutral()
    hand = taskqp.PoseTask("panda_hand", circle(0.0)[0], DOWN, kv=8.0, kw=8.0,
                           v_max=0.5, w_max=1.0, name="hand_circle")
    posture = taskqp.PostureTask(q0, gain=1.0, priority=1)
    return taskqp.Scenario(
        name="panda_path",
        robot=robot,
        tasks=[hand, posture, taskqp.JointLimits()],
        q0=q0,
        duration=APPROACH + 2 * np.pi / OMEGA + 1.0,
        dt=0.005,
        callbacks=[taskqp.PathFollower(hand, circle, settle=APPROACH + 0.5)],
        description="Panda hand along a 0.12 m circle at 0.5 rad/s, orientation held",
        position_tolerance=1e-3,
        orientation_tolerance=1e-2,
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
