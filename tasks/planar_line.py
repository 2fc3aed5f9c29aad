"""A planar 5-link redundant arm tracking a straight line (textbook case).

The tool point runs along a 0.6 m vertical line at 0.12 m/s, there and back;
the position task (Eq. 3.8, with the line's velocity as feed-forward) has the
top priority and a posture task uses the three spare degrees of freedom.
"""

import numpy as np

import taskqp

START = np.array([0.55, 0.30, 0.0])
END = np.array([0.55, -0.30, 0.0])
SPEED = 0.12  # m/s


def line(t: float):
    """Back and forth along START-END at SPEED; returns (position, None, velocity)."""
    length = float(np.linalg.norm(END - START))
    period = 2 * length / SPEED
    s = (t % period) * SPEED
    direction = (END - START) / length
    if s <= length:
        return START + s * direction, None, SPEED * direction
    return END - (s - length) * direction, None, -SPEED * direction


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("planar:5")
    q0 = np.array([0.6, -0.5, -0.5, -0.4, -0.3])
    tool = taskqp.PoseTask("tool", START, kv=10.0, name="tool_line")
    posture = taskqp.PostureTask(q0, gain=1.0, priority=1)
    follower = taskqp.PathFollower(tool, line, settle=0.5)
    return taskqp.Scenario(
        name="planar_line",
        robot=robot,
        tasks=[tool, posture, taskqp.JointLimits()],
        q0=q0,
        duration=2 * 0.6 / SPEED,  # one full there-and-back
        dt=0.01,
        callbacks=[follower],
        description="planar 5-link arm, tool point along a 0.6 m line at 0.12 m/s and back",
        position_tolerance=2e-3,
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
