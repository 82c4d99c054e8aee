"""`--model-process`: the model (features, onnxruntime, decoding) in a child process of its own.

Why: in one server process the event loop (parsing, validation, answers) and the model thread's
Python work (feature building and decoding) take turns on one GIL, so a worker used about one of
the machine's cores however many it had, and both threads paid for the hand-overs
(docs/SERVICE.md, "Seventh pass"). With the model in a child, the server's model thread only
sends each batch over a pipe and waits for the answer with the GIL released: the child computes
at the in-process pipeline's pace while the event loop works on another core.

What crosses the pipe: the batch's validated segments with their arrays packed (a segment's map
polylines as one points array, so that pickling does not walk dozens of small objects: 0.06 ms
to pack the bench's median segment, 64 polylines, where pickling it whole took 0.28), and the
decoded results back, pickled (0.09 + 0.05 ms). The hop costs the most at one client (a batch of
one still wakes two processes): docs/SERVICE.md, "Seventh pass", has both sides.

A child that raises answers the batch with its error and lives on; a child that dies or stops
answering fails the batch it held (ComputeFailed for its segments, never a hang) and is started
again before the next batch.
"""

from __future__ import annotations

import logging
import multiprocessing
import pickle
import signal
import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from model.features import Polyline, Segment, ValidatedSegment

log = logging.getLogger("riskscreen.service")

START_TIMEOUT_S = 600.0  # spawn, imports, the session and warm-up (every shape bucket): ~5-20 s here
REPLY_TIMEOUT_S = 120.0  # a batch's answer; a child silent this long is taken for hung and replaced
STOP_TIMEOUT_S = 5.0  # after the pipe closes, the child's time to exit before it is killed
_SEGMENT_ARRAYS = ("length", "width", "x", "y", "vx", "vy", "heading", "valid")
_PICKLE = pickle.HIGHEST_PROTOCOL


class ModelProcessError(RuntimeError):
    """The model process raised, died, or did not answer in time (the message says which)."""


def pack_segments(segments: Sequence[Segment], top_k: int) -> bytes:
    """The batch as bytes for the pipe: per segment its fields and arrays, its polylines as a type
    list, a points-per-polyline array and one concatenated (P, 2) points array."""
    rows = []
    for s in segments:
        lines = s.polylines
        sizes = np.fromiter((len(p.points) for p in lines), dtype=np.int64, count=len(lines))
        points = np.concatenate([p.points for p in lines]) if lines else np.zeros((0, 2))
        rows.append((
            isinstance(s, ValidatedSegment), s.id, s.dt, s.agent_ids, s.agent_types,
            *(getattr(s, name) for name in _SEGMENT_ARRAYS), [p.type for p in lines], sizes, points,
        ))
    return pickle.dumps((top_k, rows), protocol=_PICKLE)


def unpack_segments(data: bytes) -> tuple[int, list[Segment]]:
    """`pack_segments`' bytes -> (top_k, the segments), each of its original class (a
    ValidatedSegment stays one, so build_features does not validate it again)."""
    top_k, rows = pickle.loads(data)
    out: list[Segment] = []
    for validated, seg_id, dt, ids, types, *arrays, line_types, sizes, points in rows:
        pieces = np.split(points, np.cumsum(sizes)[:-1]) if len(sizes) else []
        kind = ValidatedSegment if validated else Segment
        lines = [Polyline(t, p) for t, p in zip(line_types, pieces, strict=True)]
        out.append(kind(seg_id, dt, ids, types, *arrays, polylines=lines))
    return top_k, out


def _child_main(conn: Any, runtime_options: dict[str, Any], warm: bool) -> None:
    """The model process: open the session, warm it, then score batches until the pipe closes."""
    # Ctrl-C in a terminal reaches the whole process group: stopping is the server's to decide
    # (it drains, then closes the pipe, and this loop ends)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from service.runtime import ModelRuntime

    try:
        runtime = ModelRuntime(**runtime_options)
        if warm:
            runtime.warm_up()
    except Exception as exc:  # noqa: BLE001 - reported to the server, which refuses to start
        conn.send(("failed", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", runtime.num_modes))
    while True:
        try:
            data = conn.recv_bytes()
        except (EOFError, OSError):
            return  # the server closed its end: it is stopping
        try:
            top_k, segments = unpack_segments(data)
            reply = ("ok", runtime.score(segments, top_k))
        except Exception as exc:  # noqa: BLE001 - the batch fails, the process serves on
            reply = ("error", f"{type(exc).__name__}: {exc}")
        conn.send_bytes(pickle.dumps(reply, protocol=_PICKLE))


class ModelProcess:
    """The server's handle on its model process: `start` (blocking), `score` (the batcher's model
    thread, one call at a time), `close`. `score` restarts a child that died before it sends."""

    def __init__(
        self,
        runtime_options: dict[str, Any],
        *,
        warm: bool = True,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        on_restart: Any = None,
    ) -> None:
        self.runtime_options = runtime_options
        self.warm = warm
        self.reply_timeout_s = reply_timeout_s
        self.on_restart = on_restart  # called after each restart (a metrics counter's inc)
        self.num_modes: int | None = None
        self.pid: int | None = None
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")  # never fork a process with gRPC's threads
        self._proc: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()  # start / close from the loop's executor vs the model thread

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Spawn the child and wait until it is ready; ModelProcessError if it failed to start."""
        with self._lock:
            self._start(timeout_s)

    def _start(self, timeout_s: float) -> None:
        self._stop_child()
        conn, child_end = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_child_main, args=(child_end, self.runtime_options, self.warm),
            name="riskscreen-model", daemon=True,
        )
        proc.start()
        child_end.close()
        self._proc, self._conn, self.pid = proc, conn, proc.pid
        try:
            if not conn.poll(timeout_s):
                raise ModelProcessError(f"the model process was not ready after {timeout_s:g} s")
            kind, value = conn.recv()
        except (EOFError, OSError):
            proc.join(STOP_TIMEOUT_S)
            kind, value = "failed", f"it exited with code {proc.exitcode}"
        except ModelProcessError:
            self._stop_child()
            raise
        if kind != "ready":
            self._stop_child()
            raise ModelProcessError(f"the model process failed to start: {value}")
        self.num_modes = value

    def score(self, segments: Sequence[Segment], top_k: int) -> list[Any]:
        """(model thread) The batch's results, as ModelRuntime.score returns them."""
        with self._lock:
            if self._proc is None or not self._proc.is_alive():
                self._restart()
            conn = self._conn
            data = pack_segments(segments, top_k)
            try:
                conn.send_bytes(data)
                if not conn.poll(self.reply_timeout_s):
                    raise ModelProcessError(f"no answer from the model process in {self.reply_timeout_s:g} s")
                kind, value = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError, ModelProcessError) as exc:
                code = self._stop_child()
                what = str(exc) if isinstance(exc, ModelProcessError) else f"it exited (code {code})"
                raise ModelProcessError(f"the model process failed during a batch: {what}") from None
        if kind != "ok":
            raise ModelProcessError(f"the model process raised: {value}")
        return value

    def _restart(self) -> None:
        code = None if self._proc is None else self._proc.exitcode
        t0 = time.perf_counter()
        self._start(START_TIMEOUT_S)
        self.restarts += 1
        log.warning("the model process (exit code %s) was started again in %.1f s (pid %s)",
                    code, time.perf_counter() - t0, self.pid)
        if self.on_restart is not None:
            self.on_restart()

    def close(self) -> None:
        """Close the pipe (the child's loop ends) and wait for the child; kill it if it lingers."""
        with self._lock:
            self._stop_child()

    def _stop_child(self) -> int | None:
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        if conn is not None:
            conn.close()
        if proc is None:
            return None
        proc.join(STOP_TIMEOUT_S)
        if proc.is_alive():
            proc.kill()
            proc.join(STOP_TIMEOUT_S)
        return proc.exitcode
