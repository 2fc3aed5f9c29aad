"""A bare AvoidancePointsTask for tests of its rows (no robot geometry, no distance
query): the tests hand it Jacobians, distances and normals directly."""

from __future__ import annotations

import logging

import numpy as np

from taskqp.tasks.avoidance_points import AvoidancePointsTask

NV = 7
RHO0, RHO_S, XI, MU = 0.3, 0.05, 0.5, 1e-4


class BareRows(AvoidancePointsTask):
    def capacity_bound(self) -> int:
        return 64


def bare_task(form: str, capacity: int, overflow: str = "grow") -> BareRows:
    """A hard task of ``NV`` joints, bound by hand (what ``bind`` would set)."""
    task = BareRows(RHO0, MU, form=form, hard=True, rho_s=RHO_S, xi=XI, rho_min=1e-3,
                    capacity=capacity, overflow=overflow, geometry=None, priority=0,
                    weight=1.0, name="rows", logger=logging.getLogger("test"), subject="test")
    task._nv = NV
    task._empty_J = np.zeros((0, NV))
    task._empty_x = np.zeros(0)
    task._reserve_upper()
    task._damper_name = "rows.damper"
    return task
