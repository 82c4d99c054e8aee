"""onnxruntime intra-op spinning vs sleeping while Python work runs beside it (the server's situation:
the event loop and decoding share the cores with the model thread).

    python bench/bench_ort_spinning.py

A model thread runs the tiny network (batch 1, 16 agents, 64 polylines) in a loop while the main
thread does pure-Python work, for 1.5 s per trial, variants interleaved, medians of 4 trials:
model runs and Python work units done, per session setting.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "bench"))

from bench_service import pick_tiny  # noqa: E402

from service.runtime import ModelRuntime, dummy_features  # noqa: E402


def session(path: str, spin: bool, threads: int) -> ort.InferenceSession:
    o = ort.SessionOptions()
    o.log_severity_level = 3
    if threads:
        o.intra_op_num_threads = threads
    o.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    return ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])


def trial(sess: ort.InferenceSession, feed: dict, seconds: float) -> tuple[int, int]:
    stop = time.perf_counter() + seconds
    runs = [0]

    def model() -> None:
        while time.perf_counter() < stop:
            sess.run(None, feed)
            runs[0] += 1

    thread = threading.Thread(target=model)
    thread.start()
    units = 0
    while time.perf_counter() < stop:
        sum(i * i for i in range(2000))  # stands for the event loop's Python work
        units += 1
    thread.join()
    return runs[0], units


def main() -> None:
    path = str(pick_tiny())
    rt = ModelRuntime(path, providers=("CPUExecutionProvider",))
    feed = dummy_features(rt.feature_config, 1, 16, 64)
    variants = {
        "spinning, default threads": session(path, True, 0),
        "sleeping, default threads": session(path, False, 0),
        "spinning, 1 thread": session(path, True, 1),
        "sleeping, 2 threads": session(path, False, 2),
    }
    results: dict[str, list[tuple[int, int]]] = {k: [] for k in variants}
    for _ in range(4):
        for name, sess in variants.items():
            results[name].append(trial(sess, feed, 1.5))
    for name, got in results.items():
        runs, units = np.median([g[0] for g in got]), np.median([g[1] for g in got])
        print(f"{name:28s} model runs {runs:6.1f}   python work units {units:7.1f}")


if __name__ == "__main__":
    main()
