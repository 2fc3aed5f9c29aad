"""meshcat visualisation: live viewer, HTML recordings, ghost runs."""

from taskqp.viz.viewer import Viewer

__all__ = ["Viewer"]
