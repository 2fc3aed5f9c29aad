"""Limits: pure constraints on the joint velocity (no objective of their own)."""

from taskqp.limits.joint_limits import JointLimits

__all__ = ["JointLimits"]
