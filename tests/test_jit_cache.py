"""The compiled loops load from numba's disk cache in a later process and still run: a process
that loads a loop numba cannot cache safely (a recursive one did) crashes, it does not fail."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCRIPT = """
import numpy as np
from service.runtime import compile_loops
from model.future_kernels import pairwise_sum
compile_loops()  # every map, track and pair loop called once
a = np.random.default_rng(0).normal(0, 1, 1000)
print(pairwise_sum(a, 0, 1000) == np.sum(a), pairwise_sum(a, 3, 5) == np.sum(a[3:8]))
"""


def test_compiled_loops_run_after_loading_from_the_disk_cache(tmp_path):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"), PYTHONPATH=str(REPO))
    runs = [subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=tmp_path, capture_output=True,
                           text=True, timeout=600) for _ in range(2)]  # compiles and writes, then loads
    for run in runs:
        assert run.returncode == 0, run.stderr[-2000:]
        assert run.stdout.split() == ["True", "True"]
    assert any((tmp_path / "numba").rglob("*.nbc"))  # the second run had a cache to load


def test_the_model_threads_loops_keep_the_gil_and_the_readers_release_it():
    """risk_labels.jit: the loops the model thread runs hold the GIL (handing it to the event loop
    for tens of microseconds cost the model thread a wait each time); the readers that run on the
    event loop release it. Every compiled loop of these modules is one or the other."""
    import importlib

    from numba.core.registry import CPUDispatcher

    def loops(name):
        module = importlib.import_module(name)
        found = {k: v for k, v in vars(module).items() if isinstance(v, CPUDispatcher)
                 and v.targetoptions.get("inline") != "always"}
        assert found, name
        return found

    for name in ("model.polyline_kernels", "model.future_kernels", "risk_labels.pair_kernels"):
        for loop, dispatcher in loops(name).items():
            assert dispatcher.targetoptions.get("nogil") is False, f"{name}.{loop}"
    for name in ("service.wire_read", "service.json_read", "service.json_scan", "service.json_numbers"):
        for loop, dispatcher in loops(name).items():
            assert dispatcher.targetoptions.get("nogil") is True, f"{name}.{loop}"
