"""Compile every numba loop the server runs into numba's disk cache, without a model:
`python -m service.precompile` (the image does it at build time).

Why: the loops take about half a minute to compile the first time (the map and track loops about
20 s, the JSON reader about 9 s on a 2-core machine) and about 2 s to load from the cache. A
container whose cache is empty would pay the compile at every start, before it turns ready.
"""

from __future__ import annotations

import time


def compile_readers() -> None:
    """The request readers' loops: the gRPC reader's, the JSON body reader's and the JSON body
    scan's (the model's are `runtime.compile_loops`, which `ModelRuntime.warm_up` runs)."""
    from service import json_read, json_scan, wire_read

    wire_read.warm_up()
    json_read.warm_up()
    json_scan.warm_up()


def compile_all() -> None:
    """The feature builder's, the decoder's and the label rule's loops, then the readers'."""
    from service.runtime import compile_loops

    compile_loops()
    compile_readers()


def main() -> None:
    import numba

    started = time.perf_counter()
    compile_all()
    where = numba.config.CACHE_DIR or "next to the modules (__pycache__)"
    print(f"compiled loops cached in {where} in {time.perf_counter() - started:.1f} s")


if __name__ == "__main__":
    main()
