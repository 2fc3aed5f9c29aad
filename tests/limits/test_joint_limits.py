"""JointLimits (taskqp.limits.joint_limits): continuous joints, margins (issue 12 items 3, 12)."""

from __future__ import annotations

import numpy as np
import pytest

import taskqp

URDF = """<robot name="wheel_arm"><link name="a"/><link name="b"/><link name="c"/>
<joint name="wheel" type="continuous"><parent link="a"/><child link="b"/><axis xyz="0 0 1"/>
<limit velocity="1.0" effort="1"/></joint>
<joint name="elbow" type="revolute"><parent link="b"/><child link="c"/>
<origin xyz="0.3 0 0"/><axis xyz="0 1 0"/>
<limit lower="-1" upper="1" velocity="2.0" effort="1"/></joint></robot>"""


@pytest.fixture
def wheel_arm(tmp_path) -> taskqp.Robot:
    path = tmp_path / "wheel_arm.urdf"
    path.write_text(URDF)
    return taskqp.load_robot(str(path))


def test_continuous_joint_gets_velocity_bounds_and_the_revolute_its_position_bounds(
        wheel_arm) -> None:
    r = wheel_arm
    assert (r.nq, r.nv) == (3, 2)
    lim = taskqp.JointLimits()
    lim.bind(r)
    q = r.neutral()
    q[2] = 0.999  # elbow 1 mrad below its upper limit
    (jb,) = lim.terms(r, q, 0.0, 0.01)
    np.testing.assert_allclose(jb.lower, [-1.0, -2.0])
    np.testing.assert_allclose(jb.upper, [1.0, 0.001 / 0.01])  # stops at the limit in one cycle
    for solver in ("reference", "qp"):
        p, _ = r.frame_pose(q, r.ee_frame)
        task = taskqp.PoseTask(None, p + np.array([0.0, 0.5, 0.5]), kv=50.0)
        ctrl = taskqp.Controller(r, [task, lim], solver=solver)
        qd = ctrl.step(q)
        assert np.all(qd >= jb.lower - 1e-9) and np.all(qd <= jb.upper + 1e-9)


def test_margin_wider_than_half_a_range_is_refused(panda) -> None:
    with pytest.raises(taskqp.InputError, match="margin"):
        taskqp.JointLimits(margin=2.0).bind(panda)
    taskqp.JointLimits(margin=0.05).bind(panda)


def test_missing_velocity_limits_get_the_documented_default(tmp_path, caplog) -> None:
    """Issue 12 item 3: URDF velocity="0" left a joint unbounded (7.89e5 rad/s commanded)."""
    from taskqp.model.robot import DEFAULT_VELOCITY

    path = tmp_path / "zero.urdf"
    path.write_text(URDF.replace('velocity="2.0"', 'velocity="0"'))
    with caplog.at_level("WARNING"):
        r = taskqp.load_robot(str(path))
    assert r.velocity_limit.tolist() == [1.0, DEFAULT_VELOCITY]
    assert "elbow" in caplog.text
    q = r.neutral()
    p, _ = r.frame_pose(q, r.ee_frame)
    for solver in ("reference", "qp"):  # no JointLimits: the controller's guard alone
        qd = taskqp.Controller(r, [taskqp.PoseTask(None, p + np.array([0, 0, 3.0]), kv=1e4)],
                               solver=solver).step(q)
        assert np.all(np.abs(qd) <= r.velocity_limit * (1 + 1e-12))
