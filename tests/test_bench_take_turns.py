"""The load benchmark's repeat loop (bench/bench_service.py `take_turns`): every cell on every
server each repeat, the order reversed every other repeat, fresh server processes per repeat
unless told otherwise, and every server stopped however the loop ends."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import bench_service  # noqa: E402 - after the path set-up
import pytest  # noqa: E402


class FakeServer:
    started: list["FakeServer"] = []

    def __init__(self, name: str, fail_ready: bool = False) -> None:
        self.name, self.fail_ready, self.stopped = name, fail_ready, False
        FakeServer.started.append(self)

    def wait_ready(self) -> "FakeServer":
        if self.fail_ready:
            raise TimeoutError("server not ready")
        return self

    def stop(self) -> None:
        self.stopped = True


@pytest.fixture(autouse=True)
def _fresh_registry():
    FakeServer.started = []


def test_every_cell_runs_on_every_server_each_repeat_in_alternating_order():
    calls = []
    out = bench_service.take_turns(lambda: {"on": FakeServer("on"), "off": FakeServer("off")}, 3,
                                    lambda server, cell: calls.append((server.name, cell)) or len(calls),
                                    ["c1", "c8"])
    assert calls == [("on", "c1"), ("off", "c1"), ("on", "c8"), ("off", "c8"),
                     ("off", "c1"), ("on", "c1"), ("off", "c8"), ("on", "c8"),
                     ("on", "c1"), ("off", "c1"), ("on", "c8"), ("off", "c8")]
    assert out[("on", "c1")] == [1, 6, 9] and out[("off", "c8")] == [4, 7, 12]


def test_fresh_servers_every_repeat_and_all_stopped_at_the_end():
    bench_service.take_turns(lambda: {"a": FakeServer("a"), "b": FakeServer("b")}, 3,
                              lambda server, cell: 0.0, ["x"])
    assert len(FakeServer.started) == 6 and all(s.stopped for s in FakeServer.started)


def test_kept_servers_start_once():
    bench_service.take_turns(lambda: {"a": FakeServer("a")}, 4, lambda server, cell: 0.0, ["x"], fresh=False)
    assert len(FakeServer.started) == 1 and FakeServer.started[0].stopped


def test_a_server_that_does_not_start_stops_the_others_and_the_error_goes_on():
    with pytest.raises(TimeoutError):
        bench_service.take_turns(lambda: {"a": FakeServer("a"), "b": FakeServer("b", fail_ready=True)}, 2,
                                  lambda server, cell: 0.0, ["x"])
    assert all(s.stopped for s in FakeServer.started)


def test_a_run_that_fails_still_stops_every_server():
    def boom(server, cell):
        raise RuntimeError("load generator missing")

    with pytest.raises(RuntimeError):
        bench_service.take_turns(lambda: {"a": FakeServer("a"), "b": FakeServer("b")}, 2, boom, ["x"])
    assert FakeServer.started and all(s.stopped for s in FakeServer.started)


def test_a_server_waits_for_the_workers_its_extra_options_name():
    # bench_service_ab's --server-args may carry --workers: the server must wait for each of them
    assert bench_service.workers_in([], 1) == 1
    assert bench_service.workers_in(["--workers", "2"], 1) == 2
    assert bench_service.workers_in(["--max-queue-delay-ms", "0", "--workers=3"], 1) == 3
    assert bench_service.workers_in(["--workers", "2", "--workers", "4"], 1) == 4  # argparse: last wins
    assert bench_service.workers_in(["--model-process"], 2) == 2
