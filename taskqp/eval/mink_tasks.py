"""mink classes of the adapter (imports mink: import it only after :func:`import_peer`)."""

from __future__ import annotations

import mink
import numpy as np

from taskqp.eval.peer_common import TaskRows, TaskRowsTask

__all__ = ["MinkTaskqpTask"]


class MinkTaskqpTask(TaskRowsTask, mink.Task):
    """A taskqp task posed to mink: ``e_p = −dt · ẋ``, ``J_p = J``, gain 1, cost √w.

    mink's objective of a task is ``½ ‖c (J_p Δq + α e_p)‖²`` (``mink.Task``),
    its equality constraint ``J_p Δq = −α e_p``; see
    :class:`~taskqp.eval.peer_common.TaskRows` for why these rows make both
    taskqp's. ``cost`` is one value for every row (a (1,) array: mink
    broadcasts it), so the number of rows need not be known in advance. The
    rows' columns are in MuJoCo's joint order and the configuration is read
    back in taskqp's (the rows' ``columns`` and ``to_taskqp``).
    """

    def __init__(self, rows: TaskRows, cost: float) -> None:
        super().__init__(cost=np.array([float(cost)]), gain=1.0, lm_damping=0.0)
        self.rows = rows
