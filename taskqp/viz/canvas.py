"""What the scene parts draw on: meshcat commands, per-frame placements, keyframes.

A part sends its objects once (:meth:`Canvas.set_object`) and, every frame,
places its moving nodes (:meth:`Canvas.place`): a placement becomes a
keyframe while recording and a live command while the frame is drawn, and is
sent only when it changed. ``scale`` (m) is the radius of the framed scene;
marker sizes are fractions of it. ``centre`` (m) is the world point shown at
meshcat's origin.
"""

from __future__ import annotations

from typing import Any

import meshcat
import numpy as np
from meshcat.commands import SetTransform

from taskqp.viz.recording import Recorder, SceneWindow

__all__ = ["Canvas"]


class Canvas:
    """A ``meshcat.Visualizer`` on a :class:`SceneWindow`, with the frame's state."""

    def __init__(self, window: SceneWindow) -> None:
        self.window = window
        self.vis = meshcat.Visualizer(window=window)
        self.recorder = Recorder()
        self.recording = False  # this frame is a keyframe
        self.drawing = True  # this frame is sent to the live server
        self.droppable = True  # the live server may miss this frame's placements
        self.scale = 1.0
        self.centre = np.zeros(3)
        self._sent: dict[str, np.ndarray] = {}  # last placement sent, by path

    # ------------------------------------------------------ one-off commands
    def set_object(self, path: str, obj: Any) -> None:
        self.vis[path].set_object(obj)

    def set_transform(self, path: str, M: np.ndarray) -> None:
        """A static placement (never dropped, not a keyframe)."""
        self.vis[path].set_transform(M)

    def delete(self, path: str) -> None:
        self.vis[path].delete()

    # ------------------------------------------------------- per frame
    def place(self, path: str, M: np.ndarray, force: bool = False) -> None:
        """A per-frame placement: recorded, and sent when this frame is drawn
        (``force``: sent now, for one-off events); a live server that is
        behind misses it (unless ``droppable`` is off)."""
        if self.recording:
            self.recorder.transform(path, M)
        if self.drawing or force:
            last = self._sent.get(path)
            if (last is None or not np.array_equal(last, M)) and self.window.send(
                    SetTransform(M, self.vis[path].path), droppable=self.droppable):
                self._sent[path] = M

    def color(self, path: str, rgb: tuple[float, float, float]) -> None:
        """The colour of a node's material in this frame's keyframe."""
        if self.recording:
            self.recorder.color(path, rgb)

    def resend(self) -> None:
        """Send every placement of the next drawn frame, changed or not."""
        self._sent.clear()
