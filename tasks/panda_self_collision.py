"""A Franka Panda folding its hand back past its own shoulder.

The hand starts in the ready posture in front of the robot and must reach a
point behind it and to its left, low beside the base (position only: the
hand's orientation is free). The straight path, followed with the default
redundancy resolution, swings the hand and fingers through the shoulder
(link 2): without self-collision avoidance the fingers cut 5 cm into the
upper arm's capsule.

Self-collision avoidance (:class:`taskqp.SelfCollisionAvoidance`) treats every
pair of non-adjacent links within ρ₀ = 10 cm as an avoidance point with the
relative Jacobian J_a(p_a) − J_b(p_b) of its witness points: the closed-form
law (Eq. 3.18) pushes the pair apart along the collision line in the null
space of the hand task (Eq. 3.17 with µ = 2e-5 m⁴/s, the line form), and the
QP keeps the velocity damper ρ̇ = nᵀ(J_a − J_b) q̇ >= −ξ (ρ − ρ_s)/(ρ₀ − ρ_s)
as a hard constraint above the hand task (ρ_s = 2 cm, ξ = 0.3 m/s). Measured
(8 s at dt = 10 ms): the QP keeps every pair >= ρ_s = 2 cm; the closed-form
law, whose hand task has the last word, keeps them > 5 mm; both reach the
goal. ``clearance_margin`` promises 4 mm, what both solvers keep.

Franka's link1 and link3 collision capsules overlap in every posture: the
pairs that overlap at 20 sampled configurations (``always_within``) are
excluded, as an SRDF would.
"""

import numpy as np

import taskqp
from taskqp.geometry import SelfDistanceQuery

GOAL = np.array([-0.35, 0.25, 0.35])  # m, behind the base, to its left, low
RHO0 = 0.10  # m, influence distance
RHO_S = 0.02  # m, security distance of the QP's damper


def always_overlapping(robot: taskqp.Robot, geometry: taskqp.RobotGeometry,
                       samples: int = 20, seed: int = 0) -> list[tuple[str, str]]:
    """The link pairs whose capsules overlap at every one of ``samples`` random
    configurations inside the joint limits (a fixed seed: the same list every run)."""
    rng = np.random.default_rng(seed)
    lo, hi = robot.lower, robot.upper
    configurations = [lo + (hi - lo) * rng.uniform(0.05, 0.95, robot.nq) for _ in range(samples)]
    pairs = SelfDistanceQuery(geometry, RHO0).always_within(configurations)
    robot.update(robot.neutral())
    return pairs


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("panda")
    q0 = robot.neutral()
    geometry = taskqp.RobotGeometry(robot)
    hand = taskqp.PoseTask("panda_hand", GOAL, None, kv=1.5, v_max=0.3, name="hand")
    self_avoid = taskqp.SelfCollisionAvoidance(
        RHO0, 2e-5, hard=True, rho_s=RHO_S, xi=0.3, form="line",
        exclude=always_overlapping(robot, geometry), geometry=geometry)
    posture = taskqp.PostureTask(q0, gain=0.5, priority=2)
    return taskqp.Scenario(
        name="panda_self_collision",
        robot=robot,
        tasks=[hand, self_avoid, posture, taskqp.JointLimits()],
        q0=q0,
        duration=8.0,
        dt=0.01,
        description="Panda hand folded back past its own shoulder, link-link avoidance",
        position_tolerance=2e-3,
        orientation_tolerance=1e-2,
        clearance_margin=0.004,
        controller_options={"damping": 0.005},
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
