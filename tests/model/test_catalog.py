"""The robot catalogue: every example-robot-data robot by name, the ee-frame rule,
clear errors for the ones that cannot load, and ``taskqp robots``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_floating_base import fd_jacobian, on_manifold

import taskqp
from taskqp.cli.main import main
from taskqp.model import catalog
from taskqp.model.robot import robots_dir

ROWS = catalog.list_robots(robots_dir())
LISTED = {r.name: r for r in ROWS}
#: every robot of the listing with joints of its own (planar:N stands for planar:3)
LOADABLE = sorted(n for n, r in LISTED.items() if r.status == "ok" and n != "planar:N")
FEW = ["ur10", "talos_arm", "solo12", "kinova", "double_pendulum_continuous"]


def _check(robot: taskqp.Robot, row: catalog.RobotInfo) -> None:
    assert (robot.nq, robot.nv) == (row.nq, row.nv), row.name
    assert robot.ee_frame == row.ee_frame
    q = robot.neutral()
    assert np.all(q >= robot.lower) and np.all(q <= robot.upper), row.name
    p, quat = robot.frame_pose(q, robot.ee_frame)
    J = robot.frame_jacobian(q, robot.ee_frame)
    assert J.shape == (6, robot.nv)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(quat)) and np.all(np.isfinite(J))
    assert np.all(np.isfinite(robot.velocity_limit)) and np.all(robot.velocity_limit > 0)


def test_listing_reads_the_urdf_text_only_and_has_the_known_robots(monkeypatch) -> None:
    import pinocchio as pin

    def no_model(*args, **kwargs):
        raise AssertionError("taskqp robots must list from the URDF text, not build models")

    for builder in ("buildModelFromUrdf", "buildModelFromXML", "buildGeomFromUrdf",
                    "buildModelsFromUrdf"):
        if hasattr(pin, builder):
            monkeypatch.setattr(pin, builder, no_model)
    rows = catalog.list_robots(robots_dir())
    names = {r.name for r in rows}
    assert {"drill_boom", "planar:N", "panda", "ur5", "ur10", "talos", "solo12"} <= names
    assert len(names) >= 60
    assert all(r.status in ("ok", "floating base only") for r in rows)
    for r in rows:
        if r.nq is not None and r.nv is not None:
            assert (r.nq_floating, r.nv_floating) == (r.nq + 7, r.nv + 6)


def test_builtin_robots_keep_their_behaviour() -> None:
    panda = taskqp.load_robot("panda")
    assert (panda.name, panda.nv, panda.ee_frame) == ("panda", 7, "panda_hand")
    np.testing.assert_allclose(panda.neutral(), catalog.PANDA_READY)
    assert panda.source.endswith("panda_description/urdf/panda_collision.urdf")
    assert "panda_finger_joint1" not in panda.joint_names
    assert panda.collision_model is not None
    ur5 = taskqp.load_robot("ur5")
    assert (ur5.name, ur5.nv, ur5.ee_frame) == ("ur5", 6, "tool0")
    np.testing.assert_allclose(ur5.neutral(), catalog.UR_READY)
    assert ur5.source.endswith("ur_description/urdf/ur5_robot.urdf")


@pytest.mark.parametrize("name", FEW)
def test_a_few_robots_load(name: str) -> None:
    _check(taskqp.load_robot(name), LISTED[name])


@pytest.mark.parametrize("name", ["ur10", "talos"])
def test_jacobian_matches_finite_differences(name: str, rng: np.random.Generator) -> None:
    robot = taskqp.load_robot(name)
    for _ in range(2):
        q = on_manifold(robot, rng)
        J = robot.frame_jacobian(q, robot.ee_frame)
        np.testing.assert_allclose(J, fd_jacobian(robot, q, robot.ee_frame),
                                   atol=1e-6 * max(1.0, np.abs(J).max()))


@pytest.mark.slow
def test_every_listed_robot_loads() -> None:
    """Every robot ``taskqp robots`` lists loads, matches its listed DOF and frame, and has
    finite kinematics at its neutral configuration (about 20 s: mesh-heavy collision models)."""
    for name in LOADABLE:
        _check(taskqp.load_robot(name), LISTED[name])


def test_reference_postures_and_collision_geometry() -> None:
    solo = taskqp.load_robot("solo12")
    assert solo.srdf.endswith("solo.srdf")
    assert np.abs(solo.neutral()).max() > 0.5  # the SRDF's standing posture, not zeros
    assert solo.collision_model is not None and solo.collision_model.ngeoms > 0
    legs = taskqp.load_robot("talos_legs")
    assert legs.nv == 12 and all(j.startswith("leg_") for j in legs.joint_names)


def test_visual_geometry_is_read_at_first_use() -> None:
    robot = taskqp.load_robot("talos_arm")
    assert robot._visual_loader is not None
    visual = robot.visual_model
    assert visual is not None and visual.ngeoms > 0
    assert robot._visual_loader is None and robot.visual_model is visual


URDF = """<robot name="tree">
  <link name="base"/><link name="a"/><link name="b"/><link name="c"/><link name="tool"/>
  <link name="d"/><link name="e"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="a"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
  <joint name="j3" type="continuous"><parent link="b"/><child link="c"/></joint>
  <joint name="t" type="fixed"><parent link="c"/><child link="tool"/></joint>
  <joint name="j4" type="prismatic"><parent link="a"/><child link="d"/>
    <limit lower="0" upper="1" velocity="1" effort="1"/></joint>
  <joint name="j5" type="revolute"><parent link="d"/><child link="e"/>
    <limit lower="-1" upper="1" velocity="1" effort="1"/></joint>
</robot>
"""


def test_ee_frame_rule(tmp_path: Path) -> None:
    """The last link of the longest chain of movable joints; a fixed tool after it wins;
    a tie goes to the first link in the file; locked joints do not count."""
    path = tmp_path / "tree.urdf"
    path.write_text(URDF)
    summary = catalog.urdf_summary(path)
    assert summary.ee_frame == "tool"  # j1 j2 j3 (+ fixed t) beats j1 j4 j5 by the fixed joint
    assert (summary.nq, summary.nv) == (6, 5)  # the continuous joint has two coordinates
    assert catalog.urdf_summary(path, locked=["j3"]).ee_frame == "e"
    robot = taskqp.load_robot(path)
    assert (robot.nq, robot.nv) == (summary.nq, summary.nv)


@pytest.mark.parametrize("name, why", [
    ("cassie", "SDF only"),
    ("bravo7_gripper", "does not ship"),
    ("iiwa", "unknown robot 'iiwa'.*taskqp robots"),
])
def test_unloadable_names_give_a_clear_robot_error(name: str, why: str) -> None:
    with pytest.raises(taskqp.RobotError, match=why):
        taskqp.load_robot(name)


def test_broken_entries_are_robot_errors_and_marked(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A URDF that does not parse, and one whose meshes are missing (it loads, without
    collision geometry)."""
    robots = tmp_path / "share" / "example-robot-data" / "robots"
    (robots / "x").mkdir(parents=True)
    (robots / "x" / "broken.urdf").write_text("<robot name='b'><link name='a'>")
    meshless = URDF.replace('<link name="a"/>', '<link name="a"><collision><geometry><mesh '
                            'filename="package://nowhere/a.stl"/></geometry></collision></link>')
    (robots / "x" / "meshless.urdf").write_text(meshless)
    entries = {
        "broken": catalog.Entry("broken", "x/broken.urdf", "does not parse"),
        "meshless": catalog.Entry("meshless", "x/meshless.urdf", "meshes missing"),
    }
    monkeypatch.setattr(catalog, "ENTRIES", entries)
    monkeypatch.setattr(catalog, "erd_share", lambda: tmp_path / "share")
    with pytest.raises(taskqp.RobotError, match="could not be parsed"):
        taskqp.load_robot("broken")
    robot = taskqp.load_robot("meshless")
    assert robot.nv == 5 and robot.collision_model is None
    rows = {r.name: r for r in catalog.list_robots(robots_dir(), include_unavailable=True)}
    assert rows["broken"].status.startswith("unavailable") and rows["meshless"].status == "ok"
    assert "broken" not in {r.name for r in catalog.list_robots(robots_dir())}


def test_cli_robots_table_and_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["robots"]) == 0
    out = capsys.readouterr().out
    assert "talos" in out and "gripper_right_base_link" in out and "39/38" in out
    assert main(["robots", "--json"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 1
    data = json.loads(lines[0])
    assert data["example_robot_data"] == catalog.erd_version()
    rows = {r["name"]: r for r in data["robots"]}
    assert rows["ur10"]["nq"] == 6 and rows["ur10"]["ee_frame"] == "tool0"
    assert rows["solo12"]["nv_floating"] == 18
    assert main(["robots", "--all", "--json"]) == 0
    every = json.loads(capsys.readouterr().out)["robots"]
    assert any(r["name"] == "cassie" and r["status"].startswith("unavailable") for r in every)


def test_cli_robots_check_marks_failures(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    """``--check`` loads each robot: one that lists but fails to load is marked."""
    robots = tmp_path / "share" / "example-robot-data" / "robots"
    robots.mkdir(parents=True)
    bad = URDF.replace('type="revolute"><parent link="d"/>', 'type="revolute"><parent link="d"/>'
                       '<origin xyz="nan 0 0"/>')
    (robots / "bad.urdf").write_text(bad)
    monkeypatch.setattr(catalog, "ENTRIES", {"bad": catalog.Entry("bad", "bad.urdf", "NaN")})
    monkeypatch.setattr(catalog, "erd_share", lambda: tmp_path / "share")
    assert main(["robots", "--check", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["robots"]}
    assert rows["bad"]["status"].startswith("fails:")
    assert rows["drill_boom"]["status"] == "ok"
