"""The peer adapters on issue 14's tasks and limits: pink's and mink's own counterparts
(or the generic rows) give taskqp's first-cycle velocity, hold the limits, and the
self-collision barrier/limit keeps the link pairs apart."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from eval_support import ROOT, needs_mink, needs_pink

import taskqp
from taskqp.eval import peers

Q0 = np.array([0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.6])
PEERS = [pytest.param(peers.PinkController, marks=needs_pink, id="pink"),
         pytest.param(peers.MinkController, marks=needs_mink, id="mink")]


def _pose(robot, offset=(0.06, -0.05, 0.04)):
    p, quat = robot.frame_pose(Q0, "panda_hand")
    return taskqp.PoseTask("panda_hand", p + np.array(offset), quat, kv=2.0, kw=2.0)


def _extras():
    ref = np.array([0.2, -0.1, 0.3, 0.0, -0.2, 0.1, 0.25])
    return {
        "damping": lambda: [taskqp.DampingTask(weight=0.2)],
        "joint_velocity": lambda: [taskqp.JointVelocityTask(ref, weight=0.1)],
        # q1 − 1.4 q3 = 0.02 at Q0: pink's own task (offset 0) and the generic rows
        "coupling": lambda: [taskqp.JointCouplingTask(["panda_joint1", "panda_joint3"],
                                                      [1.0, -1.4], 0.0, gain=2.0,
                                                      weight=0.5)],
        "coupling_offset": lambda: [taskqp.JointCouplingTask(["panda_joint1", "panda_joint3"],
                                                             [1.0, -1.4], 0.3, gain=2.0,
                                                             weight=0.5)],
        "manipulability": lambda: [taskqp.ManipulabilityTask("panda_hand", gain=2.0,
                                                             weight=0.1)],
    }


@pytest.mark.parametrize("cls", PEERS)
@pytest.mark.parametrize("extra", list(_extras()))
def test_first_cycle_matches_taskqp(panda, cls, extra) -> None:
    """One level, weights: the peer's q̇ is taskqp's weighted least squares (the
    reference solver's closed form) to the mapping's O(‖ẋ‖ dt)."""
    make = _extras()[extra]
    want = taskqp.Controller(panda, [_pose(panda), *make()], damping=0.01).step(Q0)
    ctrl = cls(panda, [_pose(panda), *make()], dt=0.01, damping=0.01)
    got = ctrl.step(Q0)
    assert ctrl.last_status == "ok"
    assert np.linalg.norm(got - want) <= 2e-3 * np.linalg.norm(want)
    # the task changes the answer (a mapping that dropped it would be caught)
    plain = taskqp.Controller(panda, [_pose(panda)], damping=0.01).step(Q0)
    assert np.linalg.norm(plain - want) > 1e-2 * np.linalg.norm(want)


@pytest.mark.parametrize("cls", PEERS)
def test_low_acceleration_follows_the_previous_command(panda, cls) -> None:
    """Two cycles: the second pulls towards the first command in both (the adapters hand
    the command to pink's set_last_integration / to taskqp's task for mink's rows)."""

    def stack():
        return [_pose(panda), taskqp.LowAccelerationTask(weight=0.3)]

    ref = taskqp.Controller(panda, stack(), damping=0.01)
    peer = cls(panda, stack(), dt=0.01, damping=0.01)
    q = Q0
    for _ in range(2):
        want, got = ref.step(q), peer.step(q)
        assert np.linalg.norm(got - want) <= 2e-3 * np.linalg.norm(want)
        q = panda.integrate(q, want, 0.01)


@pytest.mark.parametrize("cls", PEERS)
def test_dof_freezing_in_the_peers(panda, cls) -> None:
    stack = [_pose(panda), taskqp.DofFreezing(["panda_joint3"])]
    want = taskqp.Controller(panda, stack, solver="qp", damping=0.01).step(Q0)
    got = cls(panda, [_pose(panda), taskqp.DofFreezing(["panda_joint3"])], dt=0.01,
              damping=0.01).step(Q0)
    assert abs(got[2]) < 1e-9
    assert np.linalg.norm(got - want) <= 2e-3 * np.linalg.norm(want)


@pytest.mark.parametrize("cls", PEERS)
def test_acceleration_limit_in_the_peers(panda, cls) -> None:
    a_max, dt = 4.0, 0.01
    stack = [_pose(panda, (0.12, -0.1, 0.05)), taskqp.AccelerationLimit(a_max),
             taskqp.JointLimits()]
    res = taskqp.simulate(cls(panda, stack, dt=dt), Q0, 0.5, dt)
    qdot = np.vstack([np.zeros(7), res.log["qdot"]])
    assert np.abs(np.diff(qdot, axis=0)).max() / dt <= a_max * (1 + 1e-3)
    assert np.abs(qdot).max() > 0.5 * a_max * dt * 10  # it does move (10 cycles' worth)


@pytest.mark.slow
@pytest.mark.parametrize("cls", PEERS)
def test_self_collision_file_in_the_peers(cls) -> None:
    """tasks/panda_self_collision.py in pink (SelfCollisionBarrier) and mink
    (CollisionAvoidanceLimit) over taskqp's link pairs: the pairs stay apart."""
    scen = taskqp.load_scenario(Path(ROOT) / "tasks" / "panda_self_collision.py")()
    ctrl = cls(scen)
    res = taskqp.simulate(ctrl, scen.q0, 3.0, scen.dt)
    assert res.metrics["collisions"] == 0
    assert res.metrics["min_clearance"] >= 0.02 - 2e-3  # ρ_s, to the linearisation
    assert res.metrics["fallbacks"] == 0


@pytest.mark.parametrize("cls", PEERS)
def test_a_hard_coupling_is_an_equality_in_the_peers(panda, cls) -> None:
    """hard=True: the generic rows as the peer's equality constraint, met exactly."""
    coupling = taskqp.JointCouplingTask(["panda_joint2", "panda_joint4"], [1.0, -0.5], 0.55,
                                        gain=2.0, hard=True)
    ctrl = cls(panda, [_pose(panda), coupling], dt=0.01, damping=0.01)
    qdot = ctrl.step(Q0)
    rate = qdot[1] - 0.5 * qdot[3]
    assert rate == pytest.approx(2.0 * (0.55 - (Q0[1] - 0.5 * Q0[3])), abs=1e-6)


@pytest.mark.parametrize("cls", PEERS)
def test_one_pass_tasks_are_posed_through_their_contract(panda, cls) -> None:
    """AxisAlignTask's one-pass terms (marked contract_terms) still reach the peers
    through its error and Jacobian: their first cycle is taskqp's weighted least squares;
    a task with terms of its own (not marked) is refused, naming it."""
    p, _ = panda.frame_pose(Q0, "panda_hand")

    def axis() -> taskqp.AxisAlignTask:
        return taskqp.AxisAlignTask("panda_hand", p + np.array([0.05, -0.03, 0.02]),
                                    [0.2, 0.1, -1.0], kv=2.0, kw=2.0)

    want = taskqp.Controller(panda, [axis()], damping=0.01).step(Q0)
    ctrl = cls(panda, [axis()], dt=0.01, damping=0.01)
    got = ctrl.step(Q0)
    assert ctrl.last_status == "ok"
    assert np.linalg.norm(got - want) <= 2e-3 * np.linalg.norm(want)

    class OwnTerms(taskqp.AxisAlignTask):
        def terms(self, robot, q, t, dt):  # type: ignore[no-untyped-def]
            return super().terms(robot, q, t, dt)

    own = OwnTerms("panda_hand", p, [0.0, 0.0, -1.0])
    with pytest.raises(taskqp.TaskqpError, match="no counterpart"):
        cls(panda, [own], dt=0.01, damping=0.01).step(Q0)
