"""Exceptions raised by taskqp.

Every error taskqp raises on purpose derives from :class:`TaskqpError`, so a
caller can catch the whole family with one ``except``. Subclasses say which
kind of thing went wrong; the message names the argument and the problem.
"""

from __future__ import annotations


class TaskqpError(Exception):
    """Base class of every exception taskqp raises on purpose."""


class InputError(TaskqpError, ValueError):
    """An argument has the wrong shape, dtype, sign or contains NaN/inf."""


class RobotError(TaskqpError):
    """A robot cannot be loaded: unknown name, missing or malformed file."""


class FrameError(TaskqpError, KeyError):
    """A frame, joint or link name is not part of the robot model."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0]) if self.args else ""


class ObstacleError(InputError):
    """An obstacle is degenerate, empty, or its file does not exist/parse."""


class SolverError(TaskqpError):
    """A solver cannot be built or is asked for an unknown back-end."""


class VizError(TaskqpError):
    """The meshcat server could not be started or reached."""


class PeerError(SolverError):
    """A peer library (pink, mink) cannot be used for this problem."""


class PeerUnavailableError(PeerError):
    """The peer library (pink, or mink with mujoco) is not installed."""


class PeerUnsupportedError(PeerError):
    """The task stack contains something the peer library cannot express."""


class NotApplicableError(TaskqpError):
    """A comparison variant cannot pose this task file's problem (reported "n/a")."""

