"""Kinematic simulation and the scenarios of task definition files."""

from taskqp.sim.scenario import PathFollower, Scenario, Waypoints, load_scenario
from taskqp.sim.simulate import SimulationResult, simulate

__all__ = ["PathFollower", "Scenario", "SimulationResult", "Waypoints", "load_scenario", "simulate"]
