"""Batched results of the distance queries: :class:`AvoidancePoints`
(robot–obstacle, :mod:`taskqp.geometry.distance`) and
:class:`SelfAvoidancePoints` (robot–robot, :mod:`taskqp.geometry.self_distance`).

Both are sorted by distance, closest first, one row per group (link pair or
shape pair), and orient the normal from the second side to the first:
``robot_point − obstacle_point = ρ n`` and ``points_a − points_b = ρ n``.
The integer arrays (joint ids, shape and obstacle indices) may be read-only:
while the same pairs are selected from cycle to cycle the queries hand on
the same arrays; points, distances and normals are fresh each cycle.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from taskqp.errors import InputError
from taskqp.model.robot import Robot

__all__ = ["AvoidancePoints", "SelfAvoidancePoints", "relative_jacobians"]


#: (joint_ids_a, joint_ids_b, the two concatenated) of the last call of _both_sides
_last_sides: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None


def relative_jacobians(robot: Robot, ja: np.ndarray, jb: np.ndarray, pa: np.ndarray,
                       pb: np.ndarray) -> np.ndarray:
    """``J_a(p_a) − J_b(p_b)`` (k, 3, nv): the linear Jacobians of ``p_a − p_b`` for points
    ``pa``, ``pb`` (k, 3) m, world, fixed on the bodies of joints ``ja``, ``jb`` (k,) of one
    robot (at the cycle's configuration), both sides in one call (k rows of a, then k
    of b)."""
    k = ja.shape[0]
    J = robot.point_jacobians_unchecked(_both_sides(ja, jb), np.concatenate((pa, pb)))
    Ja = J[:k]
    Ja -= J[k:]
    return Ja


def _both_sides(ja: np.ndarray, jb: np.ndarray) -> np.ndarray:
    """``ja`` then ``jb`` in one (2k,) array: while the distance query hands on the
    same read-only arrays (the same pairs selected) the same read-only array as last
    time, so that the robot keeps the support mask of those joints."""
    global _last_sides
    last = _last_sides
    if last is not None and last[0] is ja and last[1] is jb:
        return last[2]
    both = np.concatenate((ja, jb))
    if not (ja.flags.writeable or jb.flags.writeable):  # shared, read-only: keep
        both.flags.writeable = False
        _last_sides = (ja, jb, both)
    return both


@dataclass(slots=True)
class AvoidancePoints:
    """Obstacle avoidance points of one cycle (batched; see the module docstring).

    Row i is the closest point pair of link ``links[i]`` and obstacle
    ``obstacle_indices[i]``; rows are sorted by distance, closest first.
    """

    joint_ids: np.ndarray  # (k,) int, pinocchio joint carrying the robot point
    robot_points: np.ndarray  # (k, 3) m, world
    obstacle_points: np.ndarray  # (k, 3) m, world
    distances: np.ndarray  # (k,) m, signed
    normals: np.ndarray  # (k, 3) unit, obstacle -> robot
    geometry_indices: np.ndarray  # (k,) int, index into RobotGeometry.shapes
    obstacle_indices: np.ndarray  # (k,) int, index into the query's obstacle list
    geometry_names: list[str] = field(default_factory=list)
    links: list[str] = field(default_factory=list)
    clearance: float = math.inf  # m, min signed distance robot-obstacles
    clearance_exact: bool = True
    penetrating: int = 0  # shape-obstacle pairs with a negative distance
    fallback_normals: int = 0
    pairs_checked: int = 0  # pairs sent to the narrow phase
    empty_obstacles: int = 0  # point clouds without points (skipped)

    def __len__(self) -> int:
        return int(self.distances.shape[0])

    @classmethod
    def empty(cls, clearance: float = math.inf, exact: bool = True, penetrating: int = 0,
              pairs_checked: int = 0, empty_obstacles: int = 0) -> AvoidancePoints:
        """No avoidance point; the cycle's clearance (m) and counts as given."""
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, dtype=np.int64)
        return cls(zi, z3, z3.copy(), np.zeros(0), z3.copy(), zi.copy(), zi.copy(),
                   clearance=clearance, clearance_exact=exact, penetrating=penetrating,
                   pairs_checked=pairs_checked, empty_obstacles=empty_obstacles)


@dataclass(slots=True)
class SelfAvoidancePoints:
    """Robot–robot avoidance points of one cycle (batched; see
    :mod:`taskqp.geometry.self_distance`).

    Row i is the closest point pair of shape ``shapes_a[i]`` of the query's
    geometry and shape ``shapes_b[i]`` of its ``other`` geometry (the same
    geometry for self-collision) — one row per link pair (or shape pair with
    ``per="shape"``) within ρ₀; rows are sorted by distance, closest first.
    ``normals`` are unit vectors from b towards a: ``points_a − points_b =
    ρ n``, so ``ρ̇ = nᵀ (J_a(p_a) − J_b(p_b)) q̇`` (:meth:`relative_jacobians`).
    """

    joint_ids_a: np.ndarray  # (k,) int, pinocchio joint carrying points_a (robot a)
    joint_ids_b: np.ndarray  # (k,) int, pinocchio joint carrying points_b (robot b)
    points_a: np.ndarray  # (k, 3) m, world
    points_b: np.ndarray  # (k, 3) m, world
    distances: np.ndarray  # (k,) m, signed
    normals: np.ndarray  # (k, 3) unit, b -> a
    shapes_a: np.ndarray  # (k,) int, index into the geometry's shapes
    shapes_b: np.ndarray  # (k,) int, index into the other geometry's shapes
    links_a: list[str] = field(default_factory=list)
    links_b: list[str] = field(default_factory=list)
    clearance: float = math.inf  # m, min signed distance over the pair set
    clearance_exact: bool = True
    penetrating: int = 0  # shape pairs with a negative distance
    fallback_normals: int = 0
    pairs_checked: int = 0  # pairs sent to the narrow phase
    two_robots: bool = False  # b is another robot (else the same robot as a)

    def __len__(self) -> int:
        return int(self.distances.shape[0])

    @classmethod
    def empty(cls, clearance: float = math.inf, exact: bool = True,
              two_robots: bool = False, penetrating: int = 0, pairs_checked: int = 0
              ) -> SelfAvoidancePoints:
        """No avoidance point; the cycle's clearance (m) and counts as given."""
        z3 = np.zeros((0, 3))
        zi = np.zeros(0, dtype=np.int64)
        return cls(zi, zi.copy(), z3, z3.copy(), np.zeros(0), z3.copy(), zi.copy(), zi.copy(),
                   clearance=clearance, clearance_exact=exact, penetrating=penetrating,
                   pairs_checked=pairs_checked, two_robots=two_robots)

    def relative_jacobians(self, robot: Robot, other: Robot | None = None) -> np.ndarray:
        """Linear Jacobians of ``p_a − p_b`` (both points fixed on their bodies):
        ``J_a(p_a) − J_b(p_b)``, (k, 3, nv) for one robot; for two robots
        ``[J_a(p_a), −J_b(p_b)]``, (k, 3, nv_a + nv_b) over the stacked
        velocities ``(q̇_a, q̇_b)``. Both robots at the cycle's configuration."""
        if not self.two_robots:
            return relative_jacobians(robot, self.joint_ids_a, self.joint_ids_b, self.points_a,
                                      self.points_b)
        Ja = robot.point_jacobians_unchecked(self.joint_ids_a, self.points_a)
        if other is None:
            raise InputError("relative_jacobians: these points pair two robots; pass other=")
        Jb = other.point_jacobians_unchecked(self.joint_ids_b, self.points_b)
        return np.concatenate((Ja, -Jb), axis=2)

    def distance_jacobians(self, robot: Robot, other: Robot | None = None) -> np.ndarray:
        """Rows ``nᵢᵀ (J_a(p_a) − J_b(p_b))`` (k, nv) (or (k, nv_a + nv_b)):
        ρ̇ = row · q̇ (see :meth:`relative_jacobians`)."""
        rows: np.ndarray = np.einsum("ki,kin->kn", self.normals,
                                     self.relative_jacobians(robot, other))
        return rows
