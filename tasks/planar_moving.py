"""A planar 5-link arm holding its tool point while a circular obstacle drifts in.

The tool holds a point at (0.7, 0, 0) m; a circular obstacle (a sphere in the
arm's plane, radius 6 cm) drifts at 5 cm/s from above the arm down across
the place where the elbow is, and on. The arm has three spare degrees of
freedom: the obstacle avoidance points of the links within ρ₀ = 0.15 m use
them to bend the chain out of the way (Eq. 3.17 repulsion in the null space,
Eq. 3.18; in QP mode the velocity damper, hard, ρ_s = 2 cm) while the tool
stays where it is. Without avoidance the obstacle passes through the links.
"""

import numpy as np

import taskqp

TOOL = np.array([0.7, 0.0, 0.0])
START = np.array([0.28, 0.55, 0.0])
VELOCITY = np.array([0.0, -0.05, 0.0])  # m/s
RADIUS = 0.06  # m


class Drift:
    """Callback moving the obstacle along a straight line at constant velocity."""

    def __init__(self, obstacle: taskqp.Sphere) -> None:
        self.obstacle = obstacle

    def __call__(self, t: float, q: np.ndarray) -> None:
        self.obstacle.set_pose(START + t * VELOCITY)


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("planar:5")
    q0 = np.array([0.5, 0.3, -0.4, -0.5, -0.4])
    tool = taskqp.PoseTask("tool", TOOL, kv=5.0, name="tool")
    obstacle = taskqp.Sphere(START, RADIUS, name="drifting_circle")
    avoid = taskqp.ObstacleAvoidance([obstacle], rho0=0.15, mu=2e-4, hard=True, rho_s=0.02,
                                     xi=0.3)
    posture = taskqp.PostureTask(q0, gain=0.3, priority=2)
    return taskqp.Scenario(
        name="planar_moving",
        robot=robot,
        tasks=[tool, avoid, posture, taskqp.JointLimits()],
        q0=q0,
        duration=14.0,
        dt=0.01,
        callbacks=[Drift(obstacle)],
        description="planar 5-link arm holding its tool, a 6 cm circle drifting across at 5 cm/s",
        position_tolerance=2e-3,
        clearance_margin=0.005,
        obstacles=[obstacle],
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
