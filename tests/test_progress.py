"""The shared progress display: a tqdm bar on a terminal, one line every few seconds in logs."""

from __future__ import annotations

import io

from risk_labels.progress import LineProgress, progress


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_log_gets_one_line_per_interval_not_a_flood():
    out, clock = io.StringIO(), FakeClock()
    bar = LineProgress(total=1000, desc="labelling", unit="files", file=out, interval_s=5.0, clock=clock)
    for _ in range(1000):  # 1000 updates over 20 s of fake time
        clock.now += 0.02
        bar.update()
    bar.set_postfix_str("12,345 agent-frames")
    bar.close()
    bar.close()  # idempotent
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert 4 <= len(lines) <= 5  # one every 5 s of 20 s, plus the closing line
    assert lines[0].startswith("labelling: ") and "/1,000 files (" in lines[0] and "ETA" in lines[0]
    assert lines[-1] == "labelling: 1,000/1,000 files (100%), 20 s, 12,345 agent-frames"


def test_eta_comes_from_the_rate_so_far():
    clock = FakeClock()
    bar = LineProgress(total=10, desc="build-cache", unit="files", file=io.StringIO(), clock=clock)
    clock.now += 120.0
    bar.update(4)
    # 4 files in 2 min: 6 more take 3 min
    assert bar.line() == "build-cache: 4/10 files (40%), 2.0 min, ETA 3.0 min"


def test_iteration_without_total_and_disabled_output():
    out = io.StringIO()
    items = list(LineProgress(iter(range(7)), desc="evaluate", unit="batch", file=out, clock=FakeClock()))
    assert items == list(range(7))
    assert out.getvalue() == "evaluate: 7 batch, 0 s\n"
    quiet = io.StringIO()
    bar = LineProgress(total=3, file=quiet, disable=True)
    bar.update(3)
    bar.close()
    assert quiet.getvalue() == ""


def test_not_a_terminal_gets_line_progress_and_a_terminal_gets_tqdm():
    from tqdm import tqdm

    assert isinstance(progress(total=3, file=io.StringIO()), LineProgress)

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    bar = progress(total=3, file=Terminal())
    assert isinstance(bar, tqdm)
    bar.close()
