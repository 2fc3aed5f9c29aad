"""TALOS on a floating base reaching forward with its right hand, feet fixed.

The humanoid is loaded with ``floating_base=True`` (a free-flyer root, 38
velocities: 6 for the pelvis, 32 joints) in its half-sitting posture, soles on
the ground. The stack, highest priority first:

0. both soles stay where they are: two 6-D ``PoseTask``s built ``hard=True``
   (equalities in QP mode) — 12 rows;
1. the centre of mass stays over the middle of the two soles, in x–y only
   (:class:`ComXYTask` below: the ``ComTask`` without its z row, so the robot
   may crouch) — 2 rows;
2. the right gripper reaches a point 25 cm forward and 15 cm up, keeping its
   orientation (6 rows) — the run's goal;

plus the joint limits (and the base's velocity limits). 18 velocities remain
free, resolved by the damping.

The closed-form solver runs the classical task-priority law here
(``law="task_priority"``, see :class:`FloatingReach`): the seed's Eq. 3.18
sums the secondary tasks' projections into the feet's null space without a
hierarchy between them, so the centre-of-mass and hand terms pull against
each other and the hand closes in over some 37 s instead of 2 s
(``taskqp run tasks/talos_floating_reach.py --solver reference --law eq318
--duration 40`` shows it). ``reached`` also needs the soles held (1 mm, 0.01 rad) and the
centre of mass within 2 mm.
"""

from typing import Any

import numpy as np

import taskqp
from taskqp.controller import Controller
from taskqp.model.robot import Robot
from taskqp.tasks.com import ComTask

REACH = np.array([0.25, 0.0, 0.15])  # m, gripper offset from its start, world axes
FEET = ("left_sole_link", "right_sole_link")


class ComXYTask(ComTask):
    """The centre of mass's x and y (2 rows): e = c_d,xy − c_xy(q), J = ∂c_xy/∂q.
    ``target`` takes three values; its z is ignored."""

    def error(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        return super().error(robot, q)[:2]

    def jacobian(self, robot: Robot, q: np.ndarray) -> np.ndarray:
        return super().jacobian(robot, q)[:2]


class FloatingReach(taskqp.Scenario):
    """The scenario, with ``law="task_priority"`` as the reference solver's default
    (module docstring); an explicit ``law`` (``--law``) wins."""

    def controller(self, solver: str = "reference", **options: Any) -> Controller:
        if solver == "reference":
            options.setdefault("law", "task_priority")
        return super().controller(solver, **options)


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot("talos", floating_base=True)
    q0 = robot.neutral()  # half-sitting, pelvis at 1.02 m: soles on the ground
    soles = []
    for frame in FEET:
        p, quat = robot.frame_pose(q0, frame)
        soles.append(taskqp.PoseTask(frame, p, quat, kv=2.0, kw=2.0, hard=True, goal=True,
                                     priority=0, name=frame.removesuffix("_link")))
    support = 0.5 * (soles[0].position + soles[1].position)
    com = ComXYTask(support, gain=2.0, v_max=0.2, priority=1, goal=True, tolerance=2e-3)
    p, quat = robot.frame_pose(q0, robot.ee_frame)
    hand = taskqp.PoseTask(robot.ee_frame, p + REACH, quat, kv=3.0, kw=3.0, v_max=0.3,
                           w_max=0.6, priority=2, goal=True, name="hand")
    return FloatingReach(
        name="talos_floating_reach",
        robot=robot,
        tasks=[hand, *soles, com, taskqp.JointLimits()],  # hand first: the primary goal
        q0=q0,
        duration=4.0,
        dt=0.01,
        description="TALOS, floating base: soles fixed (hard), CoM x-y over the support, "
        "right gripper 25 cm forward and 15 cm up",
        position_tolerance=1e-3,
        orientation_tolerance=1e-2,
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
