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
        skipped += still is not None and motion._still is not None and motion._still[1] == t \
            and still[0] == motion._still[0]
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
