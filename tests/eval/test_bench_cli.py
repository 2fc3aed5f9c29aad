"""``taskqp bench`` and the QP benchmark script it runs (taskqp.eval.bench, bench_qp)."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from taskqp.cli.main import main


@pytest.mark.slow
def test_bench_json_has_machine_and_scaling(capsys: pytest.CaptureFixture[str],
                                            tmp_path: Path) -> None:
    from taskqp.eval.bench import bench_main

    assert bench_main(["--quick", "--only", "dof,points", "--json", "--out",
                       str(tmp_path)]) == 0
    data = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert data["machine"]["cpu"] and data["machine"]["versions"]["numpy"]
    assert {r["dof"] for r in data["dof"]} == {3, 10}
    assert all(math.isfinite(r["median_us"]) for r in data["points"])
    assert (tmp_path / "bench.png").stat().st_size > 1000
    assert json.loads((tmp_path / "bench.json").read_text())["dof"]


def test_bench_help_and_the_qp_script_entry_point(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["bench", "--help"])
    assert stop.value.code == 0
    assert "--only" in capsys.readouterr().out
    out = subprocess.run([sys.executable, "-m", "taskqp.eval.bench_qp", "--help"],
                         capture_output=True, text=True, check=True).stdout
    assert "--real-avoidance" in out


def test_quiet_runtime_freezes_the_collector_and_restores_it() -> None:
    import gc

    from taskqp.eval.machine import quiet_runtime

    assert gc.isenabled()
    with quiet_runtime():
        assert not gc.isenabled()
        assert gc.get_freeze_count() > 0  # everything so far is out of the collector's way
        try:
            from threadpoolctl import threadpool_info
        except ImportError:
            pass
        else:
            assert all(p["num_threads"] == 1 for p in threadpool_info()
                       if p["user_api"] == "blas")
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_qp_benchmark_has_a_reference_mode_row(capsys: pytest.CaptureFixture[str]) -> None:
    """The Panda part times the reference law on the same tasks (the speed issue's
    reference-mode goal is a ratio of this row); it tracks the target as the QP does and
    carries no QP solve time; the caller's CPU affinity is restored."""
    import os

    from taskqp.eval import bench_qp

    before = os.sched_getaffinity(0)
    assert bench_qp.main(["--only", "taskqp", "--cycles", "40", "--warmup", "10",
                          "--json"]) == 0
    # it pins itself to one core while it runs, and gives the caller its cores back (a
    # process left on one core caps every later worker pool to one process)
    assert os.sched_getaffinity(0) == before
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)["results"]}
    ref, qp = rows["taskqp/reference"], rows["taskqp"]
    assert ref["ratio_to_taskqp"] > 0 and "solve_median_us" not in ref
    assert "solve_median_us" in qp
    assert abs(ref["mean_tracking_error_mm"] - qp["mean_tracking_error_mm"]) < 5.0


def test_rows_carry_the_threads_cpu_time_and_the_p99_table(
        capsys: pytest.CaptureFixture[str]) -> None:
    """Every timed row also carries the same cycles in thread CPU time (the p99 goal's
    measure without the host's preemption), and the table prints both p99/median ratios."""
    from taskqp.eval import bench_qp
    from taskqp.eval.bench import _print_table

    assert bench_qp.main(["--only", "taskqp", "--cycles", "40", "--warmup", "10",
                          "--json"]) == 0
    panda = json.loads(capsys.readouterr().out)
    for r in panda["results"]:
        assert 0.0 < r["cpu_median_us"] <= r["cpu_p99_us"] < math.inf
    _print_table({"machine": {"cpu": "test cpu", "cores": 2}, "core": 0, "panda": panda})
    out = capsys.readouterr().out
    assert "[p99 / median]" in out and "cpu p99/med" in out
    line = next(ln for ln in out.splitlines() if ln.strip().startswith("taskqp/reference ")
                and "wall" in ln)
    got = re.search(r"wall\s+([\d.]+)\s+cpu\s+([\d.]+)\s+min over rounds\s+([\d.]+) "
                    r"\((\d+) rounds\)", line)
    assert got is not None, line
    wall, cpu, low = (float(x) for x in got.groups()[:3])
    r = next(r for r in panda["results"] if r["name"] == "taskqp/reference")
    assert wall == pytest.approx(r["p99_us"] / r["median_us"], abs=0.01)
    assert cpu == pytest.approx(r["cpu_p99_us"] / r["cpu_median_us"], abs=0.01)
    assert low == pytest.approx(r["min_rounds_p99_us"] / r["min_rounds_median_us"], abs=0.01)
    assert int(got.group(4)) == r["min_rounds"] == 1


def test_minimum_over_rounds_drops_the_hosts_spikes_and_keeps_the_codes() -> None:
    """Cycle by cycle the least time over the rounds: a spike that lands on another cycle
    in each round (the host) is gone, a cycle slow in every round (the code) stays; with
    one round the statistics are that round's own; rounds are cut to the shortest."""
    from taskqp.eval.bench_qp import minimum_over_rounds

    rng = np.random.default_rng(3)
    base = 10.0 + rng.random(400)
    rounds = []
    for _ in range(3):
        r = base + rng.random(400) * 0.1
        r[rng.choice(400, 40, replace=False)] += 50.0  # host: 10 % of cycles, other ones
        rounds.append(r)
    one = minimum_over_rounds(rounds[:1])
    assert one["min_rounds"] == 1
    assert one["min_rounds_p99_us"] == pytest.approx(np.percentile(rounds[0], 99))
    assert one["min_rounds_p99_us"] > 50.0
    low = minimum_over_rounds(rounds)
    assert low["min_rounds"] == 3
    assert low["min_rounds_p99_us"] < 11.2  # the spikes hit another cycle each round
    assert low["min_rounds_median_us"] == pytest.approx(np.median(np.min(rounds, axis=0)))
    slow = [r.copy() for r in rounds]
    for r in slow:
        r[::50] += 30.0  # the code: every 50th cycle in every round (2 %)
    assert minimum_over_rounds(slow)["min_rounds_p99_us"] > 40.0
    cut = minimum_over_rounds([rounds[0], rounds[1][:300]])
    assert cut["min_rounds_median_us"] == pytest.approx(
        np.median(np.minimum(rounds[0][:300], rounds[1][:300])))


def test_interleaved_rounds_carry_the_minimum_over_rounds(
        capsys: pytest.CaptureFixture[str]) -> None:
    """With ``--repeats 2`` every row holds the per-cycle minimum over both rounds: its
    median is at most the kept round's median."""
    from taskqp.eval import bench_qp

    assert bench_qp.main(["--only", "taskqp", "--cycles", "40", "--warmup", "10",
                          "--repeats", "2", "--json"]) == 0
    for r in json.loads(capsys.readouterr().out)["results"]:
        assert r["min_rounds"] == 2
        assert 0.0 < r["min_rounds_median_us"] <= r["median_us"] + 1e-9
        assert r["min_rounds_median_us"] <= r["min_rounds_p99_us"]


def test_set_target_is_timed_alone(capsys: pytest.CaptureFixture[str]) -> None:
    """The issue's ``set_target`` goal has its own measurement in the Panda part: the pose
    task given the loop's moving targets in timed batches, the last target taken; the
    table prints it."""
    from taskqp.eval import bench_qp
    from taskqp.eval.bench import _print_table

    assert bench_qp.main(["--only", "taskqp", "--cycles", "120", "--warmup", "10",
                          "--json"]) == 0
    panda = json.loads(capsys.readouterr().out)
    st = panda["set_target"]
    assert st["batch"] == bench_qp.SET_TARGET_BATCH
    assert st["calls"] == 120 // st["batch"] * st["batch"] > 0
    assert 0.0 < st["median_us"] <= st["p99_us"] < math.inf
    _print_table({"machine": {"cpu": "test cpu", "cores": 2}, "core": 0, "panda": panda})
    assert "PoseTask.set_target alone" in capsys.readouterr().out


def test_boom_rows_take_turns_and_carry_the_minimum_over_rounds() -> None:
    """The drill-boom rows (the cloud goal's) run ``repeats`` fresh rounds in turn: each
    row keeps its lowest-median round and the per-cycle minimum over all rounds, and no
    raw cycle array is left in the report."""
    from taskqp.eval.bench import bench_cloud_boom

    rows = bench_cloud_boom(cycles=6, warmup=2, repeats=2)
    assert [r["solver"] for r in rows] == ["boom static", "boom replaced"]
    for r in rows:
        assert "error" not in r and "cycle_us" not in r
        assert r["min_rounds"] == 2
        assert 0.0 < r["min_rounds_median_us"] <= r["median_us"] + 1e-9
        assert r["points"] > 50_000
