"""A planar 4-link arm tracking a line past a circular obstacle (the textbook case).

The tool point follows a vertical line (x = 0.6 m, y from 0.35 to −0.35 m at
0.12 m/s). A circular obstacle (a sphere in the arm's plane, radius 6 cm)
sits where the elbow would sweep: without avoidance the second link passes
through it. The line task has the top priority; the obstacle avoidance
points of the links within ρ₀ = 0.15 m are pushed away by the repulsion of
Eq. 3.17 in its null space (Eq. 3.18 — the redundant links bend around the
circle while the tool stays on the line), and in QP mode the velocity damper
(hard, ρ_s = 3 cm) keeps them out. A posture task at the lowest priority
keeps the arm near its start shape.
"""

import numpy as np

import taskqp

START = np.array([0.6, 0.35, 0.0])
END = np.array([0.6, -0.35, 0.0])
APPROACH = 1.0  # s holding the start point before the line
TRAVEL = 6.0  # s along the line
OBSTACLE_CENTER = np.array([0.214, 0.396, 0.0])
OBSTACLE_RADIUS = 0.06  # m


def line(t: float):
    """(position, None, velocity) of the tool's path at time t (s)."""
    if t < APPROACH:
        return START, None, None
    s = min((t - APPROACH) / TRAVEL, 1.0)
    velocity = (END - START) / TRAVEL if s < 1.0 else np.zeros(3)
    return START + s * (END - START), None, velocity


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("planar:4")
    q0 = np.array([0.9, -0.6, -0.5, -0.4])
    tool = taskqp.PoseTask("tool", START, kv=5.0, name="tool_line")
    circle = taskqp.Sphere(OBSTACLE_CENTER, OBSTACLE_RADIUS)
    avoid = taskqp.ObstacleAvoidance([circle], rho0=0.15, mu=2e-4, hard=True, rho_s=0.03,
                                     xi=0.3)
    posture = taskqp.PostureTask(q0, gain=0.5, priority=2)
    return taskqp.Scenario(
        name="planar_circle",
        robot=robot,
        tasks=[tool, avoid, posture, taskqp.JointLimits()],
        q0=q0,
        duration=APPROACH + TRAVEL + 1.0,
        dt=0.01,
        callbacks=[taskqp.PathFollower(tool, line, settle=APPROACH)],
        description="planar 4-link arm, tool along a line, elbow bending around a 6 cm circle",
        position_tolerance=2e-3,
        clearance_margin=0.015,
        obstacles=[circle],
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
