"""pink classes of the adapter (imports pink: import it only after :func:`import_peer`).

* :class:`PinkTaskqpTask` — any taskqp task as a ``pink.tasks.Task`` (its
  error and Jacobian, mapped by :class:`taskqp.eval.peer_common.TaskRows`);
* :class:`ObstacleBarrier` — pink's ``SelfCollisionBarrier`` evaluated afresh
  in every solve.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pink
import pink.barriers
import pink.tasks

from taskqp.eval.peer_common import TaskRows, TaskRowsTask

__all__ = ["ObstacleBarrier", "PinkTaskqpTask"]


class PinkTaskqpTask(TaskRowsTask, pink.tasks.Task):
    """A taskqp task posed to pink: ``e_p = −dt · ẋ``, ``J_p = J``, gain 1, cost √w.

    pink's objective of a task is ``½ ‖c (J_p Δq + α e_p)‖²`` (``compute_qp_objective``
    of ``pink.tasks.Task``), its equality constraint ``J_p Δq = −α e_p``; see
    :class:`~taskqp.eval.peer_common.TaskRows` for why these rows make both taskqp's.
    """

    def __init__(self, rows: TaskRows, cost: float) -> None:
        super().__init__(cost=float(cost), gain=1.0, lm_damping=0.0)
        self.rows = rows


class ObstacleBarrier(pink.barriers.SelfCollisionBarrier):
    """``SelfCollisionBarrier`` without the cache of pink's ``Barrier`` base class.

    pink's base class keeps the barrier's rows while ``np.allclose(q, q_cached)``
    holds, which ignores moving obstacles and slow joints. This subclass
    computes them in every solve from the configuration's collision data of
    this cycle, through the barrier's public ``compute_barrier`` and
    ``compute_jacobian``: ``∂h/∂q · Δq/dt ≥ −γ h`` as pink's
    ``compute_qp_inequalities`` forms it. The safe-displacement cost is off
    (``safe_displacement_gain=0``), so its objective is zero.
    """

    def __init__(self, n_collision_pairs: int, gain: float, d_min: float) -> None:
        super().__init__(n_collision_pairs, gain=gain, safe_displacement_gain=0.0, d_min=d_min)

    def compute_qp_objective(self, configuration: Any) -> tuple[np.ndarray, np.ndarray]:
        nv = configuration.model.nv
        return np.zeros((nv, nv)), np.zeros(nv)

    def compute_qp_inequalities(self, configuration: Any, dt: float = 1e-3
                                ) -> tuple[np.ndarray, np.ndarray]:
        G = -self.compute_jacobian(configuration) / dt
        barrier = self.compute_barrier(configuration)
        h = np.array([self.gain[i] * self.gain_function(barrier[i]) for i in range(self.dim)])
        return G, h
