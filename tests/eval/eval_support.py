"""What the tests of taskqp.eval share (imported by name: pytest puts this folder on sys.path)."""

from __future__ import annotations

from pathlib import Path

import pytest

from taskqp.eval import peers

ROOT = Path(__file__).resolve().parents[2]
PINK = peers.peer_available("pink")[0]
MINK = peers.peer_available("mink")[0]
needs_pink = pytest.mark.skipif(not PINK, reason="pink is not installed")
needs_mink = pytest.mark.skipif(not MINK, reason="mink/mujoco is not installed")

TINY_TASK = '''
"""A planar 3-link arm moving its tool past a small circle (test scenario)."""
import numpy as np
import taskqp


def scenario():
    robot = taskqp.load_robot("planar:3")
    q0 = np.array([0.8, -0.7, -0.6])
    p0, _ = robot.frame_pose(q0, "tool")
    tool = taskqp.PoseTask("tool", p0 + np.array([0.05, -0.15, 0.0]), kv=4.0, name="tool")
    circle = taskqp.Sphere([0.35, 0.45, 0.0], 0.05)
    avoid = taskqp.ObstacleAvoidance([circle], rho0=0.12, mu=1e-4, hard=True, rho_s=0.02,
                                     xi=0.3)
    posture = taskqp.PostureTask(q0, gain=0.5, priority=1)
    return taskqp.Scenario("tiny", robot, [tool, avoid, posture, taskqp.JointLimits()], q0,
                           1.0, 0.01, description="test scenario", obstacles=[circle])
'''


def tiny_task_file(folder: Path) -> Path:
    """TINY_TASK written to ``folder/tiny.py``."""
    path = folder / "tiny.py"
    path.write_text(TINY_TASK)
    return path
