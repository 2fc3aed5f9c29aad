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
