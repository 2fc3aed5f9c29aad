"""The compiled kernels' calls in the bench's scenes find their signature without a
search every cycle: arguments whose types no signature names exactly (a read-only array
where the signature takes a writable one) send every call through numba's search for a
conversion, ~0.2 ms a cycle instead of ~1 µs, with the right answer — a slowdown no other
test sees. A conversion numba registers once (a C array to an any-layout signature) is
searched for once; a read-only array's types are looked up on each call (numba's fast
path skips them) and must then name a signature exactly."""

from __future__ import annotations

import pytest

from taskqp.eval import bench, bench_qp
from taskqp.model.loading import load_robot


@pytest.fixture(autouse=True)
def _compiled() -> None:
    from taskqp import compiled

    if compiled.numba_module() is None:
        pytest.skip("no numba or TASKQP_NUMBA=0: the numpy path, no kernel")


@pytest.mark.parametrize("solver", ["reference", "qp"])
@pytest.mark.parametrize("dof", [3, 10])
def test_planar_chain_with_a_lower_level_posture(kernel_searches: list[str], solver: str,
                                                 dof: int) -> None:
    rows = bench.bench_dof([dof], cycles=20, warmup=5, solvers=(solver,))
    assert "error" not in rows[0]
    assert kernel_searches == []


def test_panda_with_avoidance_points(kernel_searches: list[str]) -> None:
    for row in bench.bench_points([1, 10], cycles=20, warmup=5):
        assert row["statuses"]
    assert kernel_searches == []


@pytest.mark.parametrize(("solver", "obstacles"), [
    ("reference", "none"), ("reference", "real"), ("qp", "none"), ("qp", "rows"),
    ("qp", "real")])
def test_panda_bench_loops(kernel_searches: list[str], solver: str, obstacles: str) -> None:
    robot = load_robot("panda")
    res = bench_qp.bench_taskqp(robot, 40, 0.01, obstacles != "none",
                                real=obstacles == "real", solver=solver)
    assert res
    assert kernel_searches == []


def test_panda_self_collision_loop(kernel_searches: list[str]) -> None:
    """The bench's self-collision loop (hard pair floor in pair order, compiled)."""
    from taskqp.controller import Controller

    robot, tasks, sc = bench._self_collision_stack()
    ctrl = Controller(robot, tasks, solver="qp", damping=0.01, dt=0.01)
    q = robot.neutral()
    for k in range(120):  # (pairs enter rho0 from about the 50th cycle)
        q = robot.integrate(q, ctrl.step(q, 0.01 * k), 0.01)
    assert len(sc.points) > 0 and sc._pair_tick > 50  # (the compiled pair floor ran)
    assert kernel_searches == []
