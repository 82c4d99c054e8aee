"""The one numba set-up of the project's compiled loops (risk_labels.pair_kernels,
model.polyline_kernels): IEEE arithmetic, no GIL, machine code cached on disk when it can be."""

from __future__ import annotations

import numba

# no fast-math (so no reordering and no fused multiply-add: results equal the numpy forms bit for
# bit), numpy's error model (division by zero gives inf / NaN instead of raising), GIL released
JIT_OPTIONS = dict(nogil=True, fastmath=False, error_model="numpy")


def compiled(fn):
    """numba.njit with the machine code cached on disk (NUMBA_CACHE_DIR, else next to the module
    or in the user's cache folder), or compiled once per process (about 1.5 s per module) where
    none of those is writable: a read-only container must still start."""
    try:
        return numba.njit(cache=True, **JIT_OPTIONS)(fn)
    except RuntimeError:  # numba: "cannot cache function ...: no locator available"
        return numba.njit(cache=False, **JIT_OPTIONS)(fn)


def inlined(fn):
    """A small loop helper compiled into each caller (numba inlines it when typing the caller):
    a call between compiled functions costs a reference count update of every array argument,
    which in a loop over a body's numbers was most of its time."""
    return numba.njit(inline="always", **JIT_OPTIONS)(fn)
