"""Every task definition in tasks/ runs with both solvers and meets its promises."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

import taskqp
from taskqp.cli.main import main

pytestmark = pytest.mark.slow  # every test here runs whole task files

TASKS = sorted((Path(__file__).resolve().parents[2] / "tasks").glob("*.py"))
SOLVERS = ["reference", "qp"]


@pytest.fixture(scope="module", params=TASKS, ids=lambda p: p.stem)
def factory(request: pytest.FixtureRequest):
    return taskqp.load_scenario(request.param)


@pytest.mark.parametrize("solver", SOLVERS)
def test_task_reaches_goal_and_keeps_promises(factory, solver: str,
                                              kernel_searches: list[str]) -> None:
    scen = factory()
    res = scen.run(solver)
    assert kernel_searches == []  # no compiled kernel searched for its signature each cycle
    m = res.metrics
    assert m["reached"], m
    assert m["joint_limit_violations"] == 0, m
    assert m["fallbacks"] == 0, m
    if scen.clearance_margin is not None:
        assert m["min_clearance"] is not None and m["min_clearance"] >= scen.clearance_margin, m


def test_cli_json_prints_exactly_one_object(capsys) -> None:
    path = next(p for p in TASKS if p.stem == "planar_line")
    assert main(["run", str(path), "--json", "--duration", "1.0"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    data = json.loads(out[0])
    for key in ("reached", "time_to_reach", "final_position_error", "final_orientation_error",
                "min_clearance", "collisions", "joint_limit_violations", "cycle_us_median",
                "cycle_us_p99"):
        assert key in data


def test_cli_table_and_errors(capsys, tmp_path) -> None:
    path = next(p for p in TASKS if p.stem == "planar_line")
    assert main(["run", str(path), "--duration", "0.2"]) == 0
    assert "reached" in capsys.readouterr().out
    assert main(["run", str(tmp_path / "missing.py")]) == 2
    assert "does not exist" in capsys.readouterr().err
    bad = tmp_path / "bad.py"
    bad.write_text("x = 1\n")
    assert main(["run", str(bad)]) == 2
    assert "scenario()" in capsys.readouterr().err


def test_task_file_runs_as_script() -> None:
    path = next(p for p in TASKS if p.stem == "planar_line")
    out = subprocess.run(
        [sys.executable, str(path), "--json", "--duration", "0.5"],
        capture_output=True, text=True, check=True, timeout=120,
    ).stdout
    assert "cycle_us_median" in json.loads(out)


def _without_avoidance(scen: taskqp.Scenario) -> int:
    """Turn every avoidance task into a pure clearance monitor: it still measures the
    distances each cycle (so the run reports its clearance) but hands no term to the
    solver — no repulsion, no damper, and no zero-velocity objective either."""
    count = 0
    for task in scen.tasks:
        if isinstance(task, taskqp.tasks.AvoidancePointsTask):
            measure = task.terms
            task.terms = lambda robot, q, t, dt, _m=measure: (_m(robot, q, t, dt), [])[1]
            count += 1
    return count


@pytest.mark.parametrize("solver", SOLVERS)
def test_avoidance_scenes_collide_without_avoidance(factory, solver: str) -> None:
    """The same scene with the avoidance switched off collides: the margin means something."""
    scen = factory()
    if scen.clearance_margin is None:
        pytest.skip(f"{scen.name} has no avoidance task")
    assert _without_avoidance(scen) > 0
    m = scen.run(solver).metrics
    assert m["min_clearance"] is not None and m["min_clearance"] < 0.0, m
