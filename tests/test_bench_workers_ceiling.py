"""The load benchmark's 1 -> N workers ceiling (bench/bench_service.py): the cores a one-worker run
kept busy, server and load generator, and what is left for more workers on the machine's cores."""

import math
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_service  # noqa: E402 - after the path set-up
import pytest  # noqa: E402


def test_busy_cores_are_throughput_times_cpu_seconds_per_segment():
    row = {"throughput": 400.0, "cpu_ms": 3.0, "load_cpu_ms": 0.25}
    assert bench_service.busy_cores(row) == pytest.approx((1.2, 0.1))


def test_the_ceiling_is_the_cores_over_what_one_worker_kept_busy():
    one = {"throughput": 400.0, "cpu_ms": 3.0, "load_cpu_ms": 0.25}  # 1.3 cores busy
    assert bench_service.workers_ceiling(one, cores=2) == pytest.approx(2 / 1.3)
    # a worker that keeps exactly one core busy leaves the second whole: 2x
    assert bench_service.workers_ceiling({"throughput": 250.0, "cpu_ms": 4.0, "load_cpu_ms": 0.0},
                                         cores=2) == pytest.approx(2.0)
    # the more a worker overlaps its threads, the less a second one can add
    busier = {"throughput": 450.0, "cpu_ms": 3.0, "load_cpu_ms": 0.25}
    assert bench_service.workers_ceiling(busier, cores=2) < bench_service.workers_ceiling(one, cores=2)


def test_load_cpu_counts_this_process_and_children_that_ended():
    before = bench_service.load_cpu_s()
    subprocess.run([sys.executable, "-c", "sum(i * i for i in range(3_000_000))"], check=True)
    after = bench_service.load_cpu_s()
    assert after - before > 0.05  # the child's ~0.1-0.3 s of CPU, counted once it was reaped


def test_a_run_row_carries_the_load_generators_cpu_per_segment():
    host = (0, 0)
    stats = {"batch_count": 0.0, "batch_sum": 0.0, "rows_real": 0.0, "rows_padding": 0.0}
    before = {"stats": stats, "cpu_s": 1.0, "faults": 0, "host": host, "load_cpu_s": 10.0}
    after = {"stats": {**stats, "batch_count": 50.0, "batch_sum": 200.0, "rows_real": 1600.0},
             "cpu_s": 1.6, "faults": 0, "host": host, "load_cpu_s": 10.05}
    row = bench_service._summary_of(before, after, 200, 1.0, 0.01, 0.02, 0)
    assert row["load_cpu_ms"] == pytest.approx(0.25)
    assert row["cpu_ms"] == pytest.approx(3.0)
    assert math.isnan(bench_service._summary_of(before, after, 0, 1.0, 0.01, 0.02, 0)["load_cpu_ms"])


def test_cores_the_host_steals_are_not_there_for_the_second_worker():
    one = {"throughput": 250.0, "cpu_ms": 4.0, "load_cpu_ms": 0.0}  # one core busy
    assert bench_service.workers_ceiling(one, cores=2, steal_percent=25.0) == pytest.approx(1.5)
    assert bench_service.workers_ceiling(one, cores=2, steal_percent=math.nan) == pytest.approx(2.0)
