"""The one numba set-up of the project's compiled loops (risk_labels.pair_kernels,
model.polyline_kernels, model.future_kernels, the service's readers): IEEE arithmetic, machine
code cached on disk when it can be, and a choice per loop of whether it releases the GIL."""

from __future__ import annotations

import numba

# no fast-math (so no reordering and no fused multiply-add: results equal the numpy forms bit for
# bit), numpy's error model (division by zero gives inf / NaN instead of raising)
JIT_OPTIONS = dict(fastmath=False, error_model="numpy")


def compiled(fn=None, *, release_gil: bool = True):
    """numba.njit with the machine code cached on disk (NUMBA_CACHE_DIR, else next to the module
    or in the user's cache folder), or compiled once per process (about 1.5 s per module) where
    none of those is writable: a read-only container must still start. `@compiled` or
    `@compiled(release_gil=False)`.

    release_gil=False is for the short loops the server's model thread runs between its numpy
    steps (tens of microseconds each, a dozen per batch). A loop that releases the GIL hands it
    to the event loop, which is busy parsing and answering; the model thread then waits for the
    event loop's next system call (or the 5 ms switch interval) to get it back, and the model
    thread is what bounds throughput. The readers that run on the event loop (and its decode
    threads) release it, so the model thread can run meanwhile. numba's cache key does not hold
    this flag: a module's cached code follows a change of it once the module's file changes."""

    def build(f):
        try:
            return numba.njit(cache=True, nogil=release_gil, **JIT_OPTIONS)(f)
        except RuntimeError:  # numba: "cannot cache function ...: no locator available"
            return numba.njit(cache=False, nogil=release_gil, **JIT_OPTIONS)(f)

    return build if fn is None else build(fn)


def inlined(fn):
    """A small loop helper compiled into each caller (numba inlines it when typing the caller, so
    the caller's GIL choice applies): a call between compiled functions costs a reference count
    update of every array argument, which in a loop over a body's numbers was most of its time."""
    return numba.njit(inline="always", **JIT_OPTIONS)(fn)
