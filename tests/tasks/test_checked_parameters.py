"""Parameters assigned after construction are checked as the constructor checks them
(taskqp.validation.Checked): a clear InputError naming the attribute, nothing changed."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import taskqp
from taskqp.errors import InputError
from taskqp.limits import JointLimits
from taskqp.stack import StackItem
from taskqp.tasks import PoseTask, PostureTask, Task
from taskqp.validation import Checked


def _pose(robot: taskqp.Robot) -> PoseTask:
    p, quat = robot.frame_pose(robot.neutral(), "panda_hand")
    task = PoseTask("panda_hand", p, quat)
    task.bind(robot)
    return task


def _posture(robot: taskqp.Robot) -> PostureTask:
    task = PostureTask(robot.neutral(), weight=1e-3)
    task.bind(robot)
    return task


def _limits(robot: taskqp.Robot) -> JointLimits:
    limits = JointLimits()
    limits.bind(robot)
    return limits


_Make = Callable[[taskqp.Robot], StackItem]

#: (item, attribute, a bad value, what the message names)
_BAD: list[tuple[_Make, str, Any, str]] = [
    (_pose, "position", np.zeros(2), "position"),  # (read past its end by the pass before)
    (_pose, "position", [0.0, np.nan, 0.0], "position"),
    (_pose, "position", [1e9, 0.0, 0.0], "position"),
    (_pose, "position", "up", "position"),
    (_pose, "quaternion", [1.0, 0.0, 0.0], "quaternion"),
    (_pose, "quaternion", [0.0, 0.0, 0.0, 0.0], "quaternion"),
    (_pose, "quaternion", [2.0, 0.0, 0.0, 0.0], "quaternion"),  # not a unit quaternion
    (_pose, "kv", -1.0, "kv"),
    (_pose, "kw", np.inf, "kw"),
    (_pose, "kw", True, "kw"),
    (_pose, "w_max", 0.0, "w_max"),
    (_pose, "v_max", -0.1, "v_max"),
    (_pose, "weight", 0.0, "weight"),
    (_pose, "weight", np.array([1.0, 2.0]), "weight"),
    (_pose, "gain", "fast", "gain"),
    (_pose, "feedforward", np.zeros(3), "feedforward"),  # a 6-D task: 6 rows
    (_pose, "feedforward", np.full(6, np.nan), "feedforward"),
    (_posture, "target_q", np.zeros(3), "target_q"),  # the Panda's nq is 7
    (_posture, "target_q", np.full(7, np.inf), "target_q"),
    (_posture, "feedforward", np.zeros(3), "feedforward"),  # (numpy's ValueError before)
    (_posture, "gain", -2.0, "gain"),
    (_posture, "weight", -1e-3, "weight"),
    (_limits, "gain", 0.0, "gain"),
    (_limits, "gain", 1.5, "gain"),
]


@pytest.mark.parametrize(("make", "attr", "bad", "named"), _BAD,
                         ids=[f"{m.__name__[1:]}.{a}={b!r}"[:60] for m, a, b, _ in _BAD])
def test_a_bad_assignment_is_refused_and_changes_nothing(
        panda: taskqp.Robot, make: _Make, attr: str, bad: Any, named: str) -> None:
    item = make(panda)
    before = getattr(item, attr)
    with pytest.raises(InputError, match=named):
        setattr(item, attr, bad)
    after = getattr(item, attr)
    assert after is before


def test_good_assignments_are_stored_clean(panda: taskqp.Robot) -> None:
    pose, posture, limits = _pose(panda), _posture(panda), _limits(panda)
    given = [0.3, 0.0, 0.5]
    pose.position = given
    assert pose.position.dtype == np.float64 and pose.position.tolist() == given
    pose.quaternion = [1.0 + 1e-7, 0.0, 0.0, 0.0]  # renormalised, as the constructor does
    assert pose.quaternion.tolist() == [1.0, 0.0, 0.0, 0.0]
    pose.weight = 2  # an int: the float the fed path wants
    assert pose.weight.__class__ is float and pose.weight == 2.0
    pose.kv, pose.w_max, pose.feedforward = np.float32(3.0), None, np.zeros(6)
    assert pose.kv.__class__ is float and pose.w_max is None
    ff = np.ones(7)
    posture.feedforward = ff
    ff[0] = 5.0  # a copy is kept: the caller's array may change
    assert posture.feedforward is not None and posture.feedforward[0] == 1.0
    posture.target_q = panda.neutral().tolist()
    assert posture.target_q.shape == (7,)
    limits.gain = 1
    assert limits.gain == 1.0
    pose.quaternion = None  # a 6-D task may become position-only: 3 rows from now on
    with pytest.raises(InputError, match="feedforward"):
        pose.feedforward = np.zeros(6)
    pose.feedforward = np.zeros(3)


def test_assigned_parameters_drive_the_cycle_as_the_constructors_do(
        panda: taskqp.Robot) -> None:
    """The same stack built with a parameter and given it by assignment: the same q̇ in
    both modes (the assignment is not only checked but taken)."""
    q = panda.neutral()
    p, quat = panda.frame_pose(q, "panda_hand")
    goal = p + np.array([0.1, -0.05, 0.05])
    for solver in ("reference", "qp"):
        built = [PoseTask("panda_hand", goal, quat, kv=3.0, kw=2.0, v_max=0.2),
                 PostureTask(q + 0.1, gain=0.5, weight=1e-3), JointLimits(gain=0.5)]
        pose = PoseTask("panda_hand", p, quat)
        posture = PostureTask(q, weight=1e-3)
        limits = JointLimits()
        a = taskqp.Controller(panda, built, solver=solver, dt=0.01)
        b = taskqp.Controller(panda, [pose, posture, limits], solver=solver, dt=0.01)
        b.step(q)  # a cycle first: the assignments land on a running stack
        pose.position, pose.kv, pose.kw, pose.v_max = goal.tolist(), 3, 2, 0.2
        posture.target_q, posture.gain, limits.gain = q + 0.1, 0.5, 0.5
        qa, qb = q.copy(), q.copy()
        for k in range(40):
            da, db = a.step(qa, 0.01 * k), b.step(qb, 0.01 * k)
            np.testing.assert_allclose(da, db, rtol=0.0, atol=1e-12, err_msg=solver)
            qa, qb = panda.integrate(qa, da, 0.01), panda.integrate(qb, db, 0.01)


def test_a_feedforward_set_before_bind_is_checked_at_bind(panda: taskqp.Robot) -> None:
    posture = PostureTask(panda.neutral())
    posture.feedforward = np.zeros(3)  # the robot's nv is not known yet
    with pytest.raises(InputError, match="feedforward"):
        posture.bind(panda)


class _ThreeRows(Task):
    """A user's task of 3 rows: its length is known only when its error is."""

    def error(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
        return np.ones(3)

    def jacobian(self, robot: taskqp.Robot, q: np.ndarray) -> np.ndarray:
        return np.eye(3, robot.nv)


def test_a_feedforward_of_the_wrong_length_is_refused_at_the_first_cycle(
        panda: taskqp.Robot) -> None:
    task = _ThreeRows(name="three")
    task.feedforward = [0.5]  # one value: numpy would broadcast it to every row
    q = panda.neutral()
    panda.update(q)
    with pytest.raises(InputError, match="three: feedforward"):
        task.terms(panda, q, 0.0, 0.01)
    task.feedforward = [0.5, 0.0, 0.0]
    (term,) = task.terms(panda, q, 0.0, 0.01)
    assert term.xdot.tolist() == [1.5, 1.0, 1.0]  # type: ignore[union-attr]


def test_a_checked_attribute_is_a_property_over_its_private_name() -> None:
    """The class holds a property (Checked made it), the value lives under the private
    name the cycle reads, and the instance's ``__dict__`` is never made (on CPython 3.11
    making it slows every attribute of the object)."""
    pose = PoseTask(None, [0.0, 0.0, 0.0])
    assert isinstance(PoseTask.__dict__["position"], property)
    assert pose.position is pose._position
    pose.position = [1.0, 2.0, 3.0]
    assert pose._position.tolist() == [1.0, 2.0, 3.0]
    assert not any(isinstance(v, Checked) for c in PoseTask.__mro__ for v in vars(c).values())
