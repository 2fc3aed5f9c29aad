"""The twin-boom jumbo: two DH chains on one carrier in one pinocchio model
(``robots/jumbo_twin_booms.toml``), and the ``[[chains]]`` keys of the DH table format."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

import taskqp
from taskqp.errors import RobotError
from taskqp.model.dh import DHJoint, DHTable, build_model
from taskqp.model.dh_file import load_dh_table

ROBOTS = Path(__file__).resolve().parents[2] / "robots"
JUMBO = ROBOTS / "jumbo_twin_booms.toml"
OFFSET = np.array([0.0, 1.0, 0.0])  # the left boom's swing axis is 1 m to the left (+y)


@pytest.fixture(scope="module")
def table() -> DHTable:
    return load_dh_table(JUMBO)


@pytest.fixture(scope="module")
def jumbo() -> taskqp.Robot:
    return taskqp.load_robot(str(JUMBO))


def test_one_model_two_booms(table: DHTable, jumbo: taskqp.Robot) -> None:
    assert jumbo.nq == jumbo.nv == 16 and table.dof == 16 and table.n == 8
    assert [c.name for c in table.chains] == ["right"]
    assert jumbo.ee_frame == "left_tool"
    names = jumbo.joint_names
    assert all(n.startswith("left_") for n in names[:8])
    assert all(n.startswith("right_") for n in names[8:])
    for frame in ("base", "link_8", "left_tool", "right_base", "right_link_8", "right_tool"):
        assert jumbo.model.existFrame(frame), frame
    assert len(jumbo.capsules) == 16
    # both chains hang from the carrier (the universe)
    assert jumbo.model.parents[1] == 0 and jumbo.model.parents[9] == 0
    np.testing.assert_array_equal(jumbo.lower, table.lower)
    np.testing.assert_array_equal(jumbo.velocity_limit, table.velocity)


def test_each_boom_is_the_drill_boom(table: DHTable, jumbo: taskqp.Robot, boom, rng) -> None:
    """Each boom moves like robots/drill_boom.toml displaced by ±1 m in y, and its DH
    table's own forward kinematics is the model's."""
    for _ in range(10):
        qa = boom.lower + (boom.upper - boom.lower) * rng.uniform(0.05, 0.95, 8)
        qb = boom.lower + (boom.upper - boom.lower) * rng.uniform(0.05, 0.95, 8)
        q = np.concatenate([qa, qb])
        pa, quat_a = jumbo.frame_pose(q, "left_tool")
        pb, quat_b = jumbo.frame_pose(q, "right_tool")
        ref_a, rquat_a = boom.frame_pose(qa, "tool")
        ref_b, rquat_b = boom.frame_pose(qb, "tool")
        np.testing.assert_allclose(pa, ref_a + OFFSET, atol=1e-12)
        np.testing.assert_allclose(pb, ref_b - OFFSET, atol=1e-12)
        np.testing.assert_allclose(quat_a, rquat_a, atol=1e-12)
        np.testing.assert_allclose(quat_b, rquat_b, atol=1e-12)
        np.testing.assert_allclose(table.forward(qa)[:3, 3], pa, atol=1e-12)
        np.testing.assert_allclose(table.chains[0].forward(qb)[:3, 3], pb, atol=1e-12)
        for i, T in enumerate(table.chains[0].dh_frames(qb)[1:]):
            np.testing.assert_allclose(jumbo.frame_placement(q, f"right_link_{i + 1}")
                                       .homogeneous, T, atol=1e-12)


def test_jacobians_are_block_diagonal(jumbo: taskqp.Robot, rng) -> None:
    """A boom's tool does not move with the other boom's joints."""
    q = jumbo.lower + (jumbo.upper - jumbo.lower) * rng.uniform(0.05, 0.95, 16)
    Ja = jumbo.frame_jacobian(q, "left_tool")
    Jb = jumbo.frame_jacobian(q, "right_tool")
    assert np.all(Ja[:, 8:] == 0.0) and np.all(Jb[:, :8] == 0.0)
    assert np.linalg.matrix_rank(Ja[:, :8]) == 6 and np.linalg.matrix_rank(Jb[:, 8:]) == 6


def test_existing_tables_have_no_chains() -> None:
    boom = load_dh_table(ROBOTS / "drill_boom.toml")
    assert boom.chains == () and boom.dof == boom.n == 8
    model, capsules = build_model(boom)
    assert model.nq == 8 and len(capsules) == 8


def joint(table: str, name: str, kind: str = "revolute", *, a: float = 0.0,
          lower: float = -1.0, upper: float = 1.0, velocity: float = 1.0,
          radius: float = 0.0) -> str:
    """One ``[[joints]]`` (or ``[[chains.joints]]``) table of a DH file, theta = d = alpha = 0."""
    keys = {"name": f'"{name}"', "type": f'"{kind}"', "theta": 0.0, "d": 0.0, "a": a,
            "alpha": 0.0, "lower": lower, "upper": upper, "velocity": velocity}
    if radius:
        keys["radius"] = radius
    return f"[[{table}]]\n" + "".join(f"{k} = {v}\n" for k, v in keys.items())


#: two chains: a (two revolute links of 0.5 m along x) and b (mounted 1 m to the right:
#: a prismatic joint along z, then a revolute link of 0.3 m)
GOOD = (
    'name = "twin"\nee_frame = "a_tool"\n'
    + joint("joints", "a1", a=0.5, radius=0.05) + joint("joints", "a2", a=0.5)
    + '\n[[chains]]\nname = "b"\n[chains.base]\nxyz = [0.0, -1.0, 0.0]\n'
    + joint("chains.joints", "b1", "prismatic", lower=0.0, upper=0.4, velocity=0.2, radius=0.05)
    + joint("chains.joints", "b2", a=0.3, lower=-2.0, upper=2.0)
)


def write(tmp_path: Path, text: str, name: str = "twin.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_small_two_chain_file(tmp_path: Path) -> None:
    robot = taskqp.load_robot(str(write(tmp_path, GOOD)))
    assert robot.nq == 4 and robot.ee_frame == "a_tool"
    assert robot.model.existFrame("b_tool") and robot.model.existFrame("b_link_2")
    np.testing.assert_allclose(robot.lower, [-1.0, -1.0, 0.0, -2.0])
    q = np.array([0.0, 0.0, 0.25, 0.0])
    pa, _ = robot.frame_pose(q, "a_tool")
    pb, _ = robot.frame_pose(q, "b_tool")
    np.testing.assert_allclose(pa, [1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(pb, [0.3, -1.0, 0.25], atol=1e-12)  # slid 0.25 along z
    assert [c.joint for c in robot.capsules] == ["a1", "b1"]


BROKEN = [
    ("unknown chain key", GOOD.replace('name = "b"', 'name = "b"\nprefix = "b_"'),
     "chains[0] ('b'): unknown key(s) ['prefix']"),
    ("chain without name", GOOD.replace('name = "b"\n', ""), "missing required key(s) ['name']"),
    ("chain without joints", GOOD.split("[[chains.joints]]")[0],
     "chains[0] ('b'): missing required key(s) ['joints']"),
    ("empty chains", "chains = []\n" + GOOD.split("[[chains]]")[0], "at least one [[chains]]"),
    ("chains not tables", "chains = [1]\n" + GOOD.split("[[chains]]")[0], "chains[0]: expected"),
    ("chains a number", "chains = 1\n" + GOOD.split("[[chains]]")[0], "at least one"),
    ("bad chain joint", GOOD.replace("upper = 0.4", "upper = -0.4"),
     "chains[0].joints[0]: joint 'b1': lower limit"),
    ("chain joint key", GOOD.replace("velocity = 0.2", "velocity = 0.2\nspeed = 1.0"),
     "chains[0].joints[0] ('b1'): unknown key"),
    ("chain base", GOOD.replace("xyz = [0.0, -1.0, 0.0]", "xyz = [0.0, -1.0]"),
     "chains[0] ('b').base.xyz"),
    ("duplicate joints", GOOD.replace('name = "b2"', 'name = "a2"'),
     "duplicate joint names ['a2'] across chains"),
    ("ee frame clash", GOOD.replace('name = "b"\n', 'name = "b"\nee_frame = "a_tool"\n'),
     "clash across chains"),
    ("frame clash", GOOD.replace('ee_frame = "a_tool"', 'ee_frame = "b_base"'),
     "['b_base']"),
    ("joint named like a frame", GOOD.replace('name = "a1"', 'name = "b_link_1"'),
     "['b_link_1']"),
    ("nested chains", GOOD + '[[chains.chains]]\nname = "c"\n', "unknown key(s) ['chains']"),
    ("chain name type", GOOD.replace('name = "b"', "name = 2"), "chains[0].name"),
]


@pytest.mark.parametrize(("label", "text", "needle"), BROKEN, ids=[b[0] for b in BROKEN])
def test_broken_chain_files_are_rejected(tmp_path: Path, label: str, text: str,
                                         needle: str) -> None:
    """As strict as the one-chain loader: RobotError naming the file and the place."""
    path = write(tmp_path, text, "broken.toml")
    with pytest.raises(RobotError, match=re.escape(needle)) as info:
        load_dh_table(path)
    assert str(path) in str(info.value)


def test_direct_construction_of_chains_is_checked() -> None:
    j = DHJoint("j", "revolute", 0, 0, 1, 0, -1.0, 1.0, 1.0)
    k = DHJoint("k", "revolute", 0, 0, 1, 0, -1.0, 1.0, 1.0)
    chain = DHTable("c", "", (k,), ee_frame="c_tool")
    assert DHTable("t", "", (j,), chains=[chain]).chains == (chain,)  # a list is accepted
    with pytest.raises(RobotError, match=r"\['tool'\] clash"):  # both tool frames "tool"
        DHTable("t", "", (j,), chains=(DHTable("c", "", (k,)),))
    with pytest.raises(RobotError, match="sequence of DHTables"):
        DHTable("t", "", (j,), chains=chain)  # type: ignore[arg-type]
    with pytest.raises(RobotError, match="chains must be DHTable"):
        DHTable("t", "", (j,), chains=(k,))  # type: ignore[arg-type]
    with pytest.raises(RobotError, match="chains of its own"):
        m = DHJoint("m", "revolute", 0, 0, 1, 0, -1.0, 1.0, 1.0)
        nested = DHTable("c", "", (k,), ee_frame="c_tool",
                         chains=(DHTable("d", "", (m,), ee_frame="d_tool"),))
        DHTable("t", "", (j,), chains=(nested,))
    with pytest.raises(RobotError, match="duplicate chain names"):
        DHTable("t", "", (j,), chains=(chain, DHTable("c", "", (
            DHJoint("m", "revolute", 0, 0, 1, 0, -1.0, 1.0, 1.0),), ee_frame="d_tool")))
