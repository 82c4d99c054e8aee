"""The load benchmark's host-steal accounting (bench/bench_service.py): /proc/stat parsing and the
share of CPU time stolen between two readings."""

import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_service  # noqa: E402 - after the path set-up
import pytest  # noqa: E402

STAT = "cpu  100 5 30 800 10 1 4 50 0 0\ncpu0 50 2 15 400 5 0 2 25 0 0\nintr 1 2 3\n"


def test_steal_is_the_eighth_column_of_the_cpu_line_and_all_is_the_sum_of_the_first_eight():
    assert bench_service.host_ticks(STAT) == (50, 100 + 5 + 30 + 800 + 10 + 1 + 4 + 50)


def test_a_line_that_is_not_the_aggregate_cpu_line_reads_as_nothing():
    assert bench_service.host_ticks("cpu0 1 2 3 4 5 6 7 8\n") == (0, 0)
    assert bench_service.host_ticks("cpu 1 2 3\n") == (0, 0)
    assert bench_service.host_ticks("") == (0, 0)


def test_steal_percent_is_stolen_ticks_over_all_ticks_between_readings():
    assert bench_service.steal_percent((50, 1000), (70, 1200)) == 10.0
    assert bench_service.steal_percent((50, 1000), (50, 1400)) == 0.0
    assert math.isnan(bench_service.steal_percent((50, 1000), (50, 1000)))  # no time passed


def test_the_live_machine_reads_as_a_plausible_pair():
    steal, total = bench_service.host_ticks()
    if total == 0:
        pytest.skip("no /proc/stat here (not Linux)")
    assert 0 <= steal <= total
