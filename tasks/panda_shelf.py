"""A Franka Panda reaching into a shelf, under its upper board.

The hand starts in front of the shelf and must reach a point above the lower
board, pointing down, under the upper board (a 3 cm plate at 0.62 m height
whose front edge, at x = 0.5 m, sits where the direct motion takes the
wrist). The
pose task has the top priority; the obstacle avoidance points of the links
within ρ₀ = 0.12 m are pushed away from the boards by the repulsion of
Eq. 3.17 in its null space (Eq. 3.18), and in QP mode kept out by the
velocity damper (hard, ρ_s = 2 cm). Without avoidance the forearm cuts
through the upper board.
"""

import numpy as np

import taskqp

GOAL = np.array([0.60, 0.0, 0.30])
DOWN = np.array([0.0, 1.0, 0.0, 0.0])  # hand pointing down (w, x, y, z)


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("panda")
    q0 = robot.neutral()
    hand = taskqp.PoseTask("panda_hand", GOAL, DOWN, kv=1.5, kw=1.5, v_max=0.3, w_max=0.6,
                           name="hand")
    upper = taskqp.Box([0.65, 0.0, 0.62], [0.30, 0.80, 0.03], name="upper_board")
    lower = taskqp.Box([0.65, 0.0, 0.10], [0.30, 0.80, 0.03], name="lower_board")
    avoid = taskqp.ObstacleAvoidance([upper, lower], rho0=0.12, mu=2e-4, hard=True,
                                     rho_s=0.02, xi=0.3)
    posture = taskqp.PostureTask(q0, gain=0.5, priority=2)
    return taskqp.Scenario(
        name="panda_shelf",
        robot=robot,
        tasks=[hand, avoid, posture, taskqp.JointLimits()],
        q0=q0,
        duration=8.0,
        dt=0.01,
        description="Panda hand into a shelf under its upper board, boards as boxes",
        position_tolerance=2e-3,
        orientation_tolerance=1e-2,
        clearance_margin=0.005,
        obstacles=[upper, lower],
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
