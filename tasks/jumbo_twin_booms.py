"""A twin-boom jumbo: two 8-DOF drill booms on one carrier drill one face together.

The robot (``robots/jumbo_twin_booms.toml``) is two copies of the drill boom
side by side (swing axes 2 m apart), 16 joints in one model with the tool
frames ``left_tool`` and ``right_tool``. The pattern (``twin_boom_grid``) is a
6 x 6 grid of parallel holes on the face at x = 7 m; the booms drill
interleaved halves of it: the left boom the odd rows (1, 3, 5 from the floor),
the right boom the even rows, each sweeping its rows across the whole face
(boustrophedon), the two sweeps in opposite directions. The right boom starts
on its middle row, so whenever the booms meet they are three rows (1.8 m)
apart in height: each pass crosses them over, one boom above the other —
without boom–boom avoidance the left feed beam runs into the right boom's
tube (about 6 cm deep).

Each hole is a 5-D task (:class:`taskqp.AxisAlignTask`: the bit's position
and drilling direction, the roll free) visited in turn; a posture task uses
the spare degrees of freedom, the joint limits bound the motion, and
:class:`taskqp.SelfCollisionAvoidance` with ``between=(left links, right
links)`` checks only pairs with one link on each boom (each boom's feed beam
overhangs its own boom head by design). ρ₀ = 0.5 m, µ = 3e-3 m⁴/s (Eq. 3.17,
the point form of Eq. 3.18 with the relative Jacobians), and in QP mode the
velocity damper with ρ_s = 0.1 m, ξ = 0.3 m/s. Measured (90 s at dt = 20 ms):
the QP keeps the booms >= ρ_s = 0.1 m apart, the closed-form law (the bits
have the last word, the booms dodge in their null spaces) > 2 cm; both drill
all 36 holes. ``clearance_margin`` promises 1 cm, what both solvers keep.
"""

import numpy as np

import taskqp
from taskqp.model.patterns import load_pattern
from taskqp.model.robot import robots_dir
from taskqp.sim.drilling import drill_holes

ROBOT = robots_dir() / "jumbo_twin_booms.toml"
PATTERN = "twin_boom_grid"
RHO0 = 0.5  # m, influence distance
RHO_S = 0.1  # m, security distance of the QP's damper

Hole = tuple[np.ndarray, np.ndarray]


def interleaved_halves(pattern: str = PATTERN) -> tuple[list[Hole], list[Hole]]:
    """(left boom's holes, right boom's holes) in drilling order.

    The pattern's rows (holes of one height), lowest first, are dealt in turn:
    rows 1, 3, 5 to the left boom, rows 2, 4, 6 to the right boom. The left
    boom drills its rows in order, the right boom starts on its middle row
    (rows 4, 6, 2): while they work, the right boom's row is 3 rows above or
    below the left boom's. Each row is swept across the face, alternately
    towards -y and +y, the right boom's sweeps the other way.
    """
    holes = load_pattern(pattern).holes
    heights = sorted({round(float(h.position[2]), 6) for h in holes})
    rows = [sorted((h for h in holes if round(float(h.position[2]), 6) == z),
                   key=lambda h: -float(h.position[1])) for z in heights]
    left_rows, right_rows = rows[0::2], rows[1::2]
    right_rows = right_rows[1:] + right_rows[:1]  # start on the middle row
    left: list[Hole] = []
    right: list[Hole] = []
    for k, (lrow, rrow) in enumerate(zip(left_rows, right_rows, strict=True)):
        lrow = lrow if k % 2 == 0 else lrow[::-1]  # +y -> -y, then back
        rrow = rrow[::-1] if k % 2 == 0 else rrow  # the other way
        left += [(h.position, h.direction) for h in lrow]
        right += [(h.position, h.direction) for h in rrow]
    return left, right


def scenario() -> taskqp.Scenario:
    robot = taskqp.load_robot(ROBOT)
    q0 = robot.neutral()
    left_holes, right_holes = interleaved_halves()
    gains = {"position_tolerance": 5e-3, "orientation_tolerance": 1e-2,
             "kv": 1.5, "kw": 1.5, "v_max": 0.5, "w_max": 0.25}
    left, left_pattern = drill_holes("left_tool", left_holes, 5, name="left_bit", **gains)
    right, right_pattern = drill_holes("right_tool", right_holes, 5, name="right_bit", **gains)
    left_links = [n for n in robot.joint_names if n.startswith("left_")]
    right_links = [n for n in robot.joint_names if n.startswith("right_")]
    booms = taskqp.SelfCollisionAvoidance(RHO0, 3e-3, hard=True, rho_s=RHO_S, xi=0.3,
                                          between=(left_links, right_links), name="boom_boom")
    posture = taskqp.PostureTask(q0, gain=0.5, priority=1)
    return taskqp.Scenario(
        name="jumbo_twin_booms",
        robot=robot,
        tasks=[left, right, booms, posture, taskqp.JointLimits()],
        q0=q0,
        duration=90.0,
        dt=0.02,
        callbacks=[left_pattern, right_pattern],
        description=f"twin-boom jumbo drilling interleaved halves of {PATTERN} "
        f"({len(left_holes)} + {len(right_holes)} holes), boom-boom avoidance",
        position_tolerance=5e-3,
        orientation_tolerance=1e-2,
        clearance_margin=0.01,
        controller_options={"damping": 0.02},
    )


if __name__ == "__main__":
    taskqp.run_main(scenario)
