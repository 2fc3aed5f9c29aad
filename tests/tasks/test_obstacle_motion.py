"""The obstacle velocity estimate of ObstacleAvoidance (taskqp/tasks/avoidance.py,
``_ObstacleMotion``) against the estimate written out by hand — each obstacle's pose
change since the call that last saw it, over the time between — over random runs of
still spells (the calls that skip), moves, version bumps without motion, list changes
and a clock that goes back."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from taskqp.geometry.obstacles import Box, Sphere
from taskqp.tasks.avoidance import _ObstacleMotion


def test_the_estimate_is_the_pose_change_since_each_obstacle_was_last_seen() -> None:
    rng = np.random.default_rng(4)
    pool = [Sphere(rng.normal(size=3), 0.1, name=f"s{i}") for i in range(3)]
    pool.append(Box(rng.normal(size=3), [0.1, 0.2, 0.3], name="b"))
    motion = _ObstacleMotion()
    seen: dict[int, tuple[float, np.ndarray, np.ndarray, int]] = {}  # id -> t, p, R, version
    obstacles = pool[:2]
    t = 0.0
    skipped = 0
    for _ in range(400):
        u = rng.random()
        if u < 0.05:  # another list
            obstacles = [pool[i] for i in rng.permutation(4)[: int(rng.integers(1, 5))]]
        elif u < 0.07:
            t -= 0.05  # the clock goes back (a new run)
        t += 0.01
        for o in obstacles:
            w = rng.random()
            if w < 0.15:  # moves (position, sometimes orientation)
                quat = rng.normal(size=4) if rng.random() < 0.5 else None
                if quat is not None:
                    quat /= np.linalg.norm(quat)
                o.set_pose(o.position + rng.normal(scale=0.01, size=3), quat)
            elif w < 0.18:  # a new version, the same pose
                o.set_pose(o.position.copy())
        still = motion._still
        motion.observe(obstacles, t)
        skipped += still is not None and motion._still == t
        lin = np.zeros((len(obstacles), 3))
        ang = np.zeros((len(obstacles), 3))
        for i, o in enumerate(obstacles):
            prev = seen.get(id(o))
            if prev is not None and prev[3] != o.version and t > prev[0]:
                lin[i] = (o.position - prev[1]) / (t - prev[0])
                ang[i] = pin.log3(o.rotation @ prev[2].T) / (t - prev[0])
            if prev is None or prev[3] != o.version:
                seen[id(o)] = (t, o.position.copy(), o.rotation.copy(), o.version)
            else:
                seen[id(o)] = (t, prev[1], prev[2], prev[3])
        assert np.array_equal(motion.linear, lin) and np.array_equal(motion.angular, ang)
        assert motion.moving == bool(lin.any() or ang.any())
        assert np.array_equal(motion.origin, np.array([seen[id(o)][1] for o in obstacles]))
    assert skipped > 100  # the still path ran


def test_a_new_obstacle_in_a_freed_id_slot_has_no_history() -> None:
    """An obstacle dropped from the list and freed may leave its id to a new one: the new
    obstacle starts without a velocity (not the old one's pose difference), and while the
    list sits still, an edit of the list in place, a move without a new list, or a
    replacement by an obstacle with the old one's version is seen at the next call."""
    a = Sphere([0.0, 0.0, 0.0], 0.1)
    motion = _ObstacleMotion()
    motion.observe([a], 0.0)
    motion.observe([a], 0.01)  # at rest: the still path from now on
    assert motion._still == 0.01
    motion.observe([], 0.015)  # a leaves the list (and the task forgets it)
    old = id(a)
    del a
    keep = []
    b = Sphere([1.0, 0.0, 0.0], 0.1)
    for _ in range(5000):  # CPython gives a freed slot to a new object of its size soon
        if id(b) == old:
            break
        keep.append(b)
        b = Sphere([1.0, 0.0, 0.0], 0.1)
    assert id(b) == old  # (the case under test: the same id, another obstacle)
    motion.observe([b], 0.02)
    assert not motion.moving and not motion.linear.any()
    assert np.array_equal(motion.origin, [[1.0, 0.0, 0.0]])
    b.set_pose([1.0, 0.01, 0.0])
    motion.observe([b], 0.03)
    assert np.allclose(motion.linear, [[0.0, 1.0, 0.0]])  # from b's own last pose
    motion.observe([b], 0.04)
    motion.observe([b], 0.05)  # still again
    assert motion._still == 0.05
    # the same list object edited in place
    c = Sphere([0.0, 2.0, 0.0], 0.1)
    listed = [b]
    motion.observe(listed, 0.06)
    listed[0] = c
    motion.observe(listed, 0.07)
    assert np.array_equal(motion.origin, [[0.0, 2.0, 0.0]])
    # c moved in place between two still calls (the same list, a new version)
    motion.observe(listed, 0.08)
    c.set_pose([0.0, 2.0, 0.02])
    motion.observe(listed, 0.09)
    assert motion.moving and np.allclose(motion.linear, [[0.0, 0.0, 2.0]])
    # moving then still: the rows go back to zero
    motion.observe(listed, 0.10)
    assert not motion.moving and not motion.linear.any()
    # the clock going back while still, then a move: no velocity over a negative step
    motion.observe(listed, 0.11)
    c.set_pose([0.0, 2.0, 0.05])
    motion.observe(listed, 0.0)
    assert not motion.moving and not motion.linear.any()
    # another obstacle with c's version number replaces it: seen although versions match
    d = Sphere([3.0, 0.0, 0.0], 0.1)
    while d.version < c.version:
        d.set_pose([3.0, 0.0, 0.0])
    motion.observe(listed, 0.01)
    motion.observe(listed, 0.02)
    assert motion._still == 0.02 and d.version == c.version
    listed[0] = d
    motion.observe(listed, 0.03)
    assert np.array_equal(motion.origin, [[3.0, 0.0, 0.0]]) and motion._still == 0.03
