"""`--model-process`: feature building and onnxruntime in a child process of each worker.

Why: in one server process the event loop (parsing, validation, answers) and the model thread's
Python work (feature building and decoding) take turns on one GIL, so a worker used about one of
the machine's cores however many it had, and both threads paid for the hand-overs
(docs/SERVICE.md, "Seventh pass"). With a model process, the worker's model thread sends each
batch over a pipe and waits with the GIL released while the child builds the features and runs
onnxruntime; the outputs come back and are decoded on the batcher's finisher thread in the
worker while the child already computes the next batch. So the work of a batch is split over
two processes and two stages: the child (features, onnxruntime) and the worker (event loop and
decoding) each take about half of it (per-thread CPU in the docs).

A batch of one segment with no decoding owed (a lone client's) is scored whole in the worker,
whose own session is warmed for batches of one: there is nothing to overlap it with, and the
pipe and the second process cost it 1-2 ms of CPU (0.68-0.89x the segments/s of a server
without the option at one client, docs/SERVICE.md "Ninth pass").

A guard for decoding heavier than the child's stage: when a batch's outputs come back while the
batch before is still waiting for or in its decoding, the next batch is decoded in the child too
and its results come back whole; once the worker keeps up, decoding returns to it. In the bench's
loads the worker kept up (2 of 145 batches went to the child at 64 HTTP clients, none at 8 or
32); what kept both processes busy there was the batcher's split (`split_for_overlap`).

What crosses the pipe: the batch's validated segments with their arrays packed (a segment's map
polylines as one points array, so that pickling does not walk dozens of small objects: 0.06 ms
to pack the bench's median segment, 64 polylines, where pickling it whole took 0.28), and back
the network's outputs (the real segments' rows) and the SceneFrames decoding needs, without the
segments the worker already has.

A child that raises answers the batch with its error and lives on; a child that dies or stops
answering fails the batch it held (ComputeFailed for its segments, never a hang) and is started
again before the next batch sent to it (a lone segment scored in the worker does not need it).
"""

from __future__ import annotations

import logging
import multiprocessing
import pickle
import signal
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from model.features import Polyline, PolylineSet, Segment, ValidatedSegment
from service.workers import die_with_parent

log = logging.getLogger("riskscreen.service")

START_TIMEOUT_S = 600.0  # spawn, imports, the session and warm-up (every shape bucket): ~5-20 s here
REPLY_TIMEOUT_S = 120.0  # a batch's answer; a child silent this long is taken for hung and replaced
STOP_TIMEOUT_S = 5.0  # after the pipe closes, the child's time to exit before it is killed
WHERE_DECODED = ("worker", "child", "alone")  # the metric's labels: see ModelProcess.scorer
_SEGMENT_ARRAYS = ("length", "width", "x", "y", "vx", "vy", "heading", "valid")
_PICKLE = pickle.HIGHEST_PROTOCOL


class ModelProcessError(RuntimeError):
    """The model process raised, died, or did not answer in time (the message says which)."""


CLOSED = "the model process was closed (the server is stopping)"


def pack_request(segments: Sequence[Segment], decode_top_k: int | None) -> bytes:
    """A batch as bytes for the pipe: whether the child decodes it too (the top-k to decode with)
    or sends back the outputs for the worker to decode (None), then per segment its fields and
    arrays, its polylines as a type list, a points-per-polyline array and one concatenated (P, 2)
    points array."""
    rows = []
    for s in segments:
        lines = s.polylines
        if type(lines) is PolylineSet:  # already in this form
            types, sizes, points = lines.types, np.diff(lines.offsets), lines.points
        else:
            types = [p.type for p in lines]
            sizes = np.fromiter((len(p.points) for p in lines), dtype=np.int64, count=len(lines))
            points = np.concatenate([p.points for p in lines]) if lines else np.zeros((0, 2))
        rows.append((
            isinstance(s, ValidatedSegment), s.id, s.dt, s.agent_ids, s.agent_types,
            *(getattr(s, name) for name in _SEGMENT_ARRAYS), types, sizes, points,
        ))
    return pickle.dumps((decode_top_k, rows), protocol=_PICKLE)


def unpack_request(data: bytes) -> tuple[int | None, list[Segment]]:
    """`pack_request`'s bytes -> (decode_top_k, the segments), each segment of its original class
    (a ValidatedSegment stays one, so build_features does not validate it again)."""
    decode_top_k, rows = pickle.loads(data)
    out: list[Segment] = []
    for validated, seg_id, dt, ids, types, *arrays, line_types, sizes, points in rows:
        lines: Sequence[Polyline]
        if validated:  # points checked: one array, as the validators make it
            lines = PolylineSet(line_types, points, sizes)
        else:  # as sent, for build_features' validation to name what is wrong
            pieces = np.split(points, np.cumsum(sizes)[:-1]) if len(sizes) else []
            lines = [Polyline(t, p) for t, p in zip(line_types, pieces, strict=True)]
        kind = ValidatedSegment if validated else Segment
        out.append(kind(seg_id, dt, ids, types, *arrays, polylines=lines))
    return decode_top_k, out


def _reply(runtime: Any, data: bytes) -> tuple[Any, ...]:
    """("decoded", results) when the worker asked for the whole batch; otherwise ("forward",
    frames, outputs): ModelRuntime.forward, a frame's segment left out when it is the one the
    worker sent (it has it), so that only the frames' small arrays and the outputs cross back."""
    decode_top_k, segments = unpack_request(data)
    frames, outputs = runtime.forward(segments)
    if decode_top_k is not None:
        return ("decoded", runtime.decode(frames, outputs, decode_top_k))
    for f, s in zip(frames, segments, strict=True):
        if f.segment is s:
            f.segment = None
    return ("forward", frames, outputs)


def _child_main(conn: Any, runtime_options: dict[str, Any], warm: bool) -> None:
    """The model process: open the session, warm it, then run batches until the pipe closes."""
    # Ctrl-C in a terminal, or a process manager's SIGTERM to the whole group, reaches this
    # process too: stopping is the worker's to decide (it drains, then closes the pipe, and this
    # loop ends); if the worker dies without closing it, the kernel kills this process
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    die_with_parent(signal.SIGKILL)  # a hung model process is never left behind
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
            reply = pickle.dumps(_reply(runtime, data), protocol=_PICKLE)
        except Exception as exc:  # noqa: BLE001 - the batch fails, the process serves on
            reply = pickle.dumps(("error", f"{type(exc).__name__}: {exc}"), protocol=_PICKLE)
        try:
            conn.send_bytes(reply)
        except (EOFError, OSError):
            return  # the worker went away while this batch ran


class ModelProcess:
    """The worker's handle on its model process: `start` (blocking), `forward` (the batcher's
    model thread, one call at a time; it restarts a child that died before it sends), `close`."""

    def __init__(
        self,
        runtime_options: dict[str, Any],
        *,
        warm: bool = True,
        reply_timeout_s: float = REPLY_TIMEOUT_S,
        on_restart: Any = None,
        on_decoded: Any = None,
    ) -> None:
        self.runtime_options = runtime_options
        self.warm = warm
        self.reply_timeout_s = reply_timeout_s
        self.on_restart = on_restart  # called after each restart (a metrics counter's inc)
        self.on_decoded = on_decoded  # called with "child" or "worker" per batch the scorer decodes
        self.num_modes: int | None = None
        self.pid: int | None = None
        self.restarts = 0
        self._ctx = multiprocessing.get_context("spawn")  # never fork a process with gRPC's threads
        self._proc: Any = None
        self._conn: Any = None
        self._lock = threading.Lock()  # start and batches (executor, model thread); not close()
        self._closed = False
        # decodings handed to the worker and finished there: each written by one thread only
        # (the model thread, the finisher), so their difference needs no lock
        self._decodes_handed = 0
        self._decodes_done = 0
        self._worker_behind = False  # decode the next batch in the child

    def start(self, timeout_s: float = START_TIMEOUT_S) -> None:
        """Spawn the child and wait until it is ready; ModelProcessError if it failed to start."""
        with self._lock:
            self._start(timeout_s)

    def _start(self, timeout_s: float) -> None:
        if self._closed:
            raise ModelProcessError(CLOSED)
        self._stop_child()
        conn, child_end = self._ctx.Pipe()
        proc = self._ctx.Process(
            target=_child_main, args=(child_end, self.runtime_options, self.warm),
            name="riskscreen-model", daemon=True,
        )
        try:
            proc.start()
        except BaseException:
            conn.close()
            raise
        finally:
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
        if self._closed:  # closed while it started: close() could not reach this child
            self._stop_child()
            raise ModelProcessError(CLOSED)
        self.num_modes = value

    def scorer(self, runtime: Any) -> Callable[[Sequence[Segment], int], Any]:
        """The batcher's scorer: per batch either two stages, `forward` in the child (model thread)
        then `runtime.decode` (the worker's ModelRuntime) as the returned callable (the finisher
        thread), or, while the worker's decoding is behind, the results decoded in the child.
        A batch of one segment while no decoding is owed (one client: nothing could overlap it)
        is scored whole by the worker's own session: the trip through the pipe and the second
        process cost it more than they could win."""

        def score(segments: Sequence[Segment], top_k: int) -> Any:
            alone = len(segments) == 1 and self._decodes_handed == self._decodes_done
            if alone and runtime.session is not None:
                results = runtime.score(segments, top_k)  # nothing to overlap: no trip to the child
                self._worker_behind = False  # nothing is owed
                self._count("alone")
                return results
            if self._worker_behind:
                results = self.decoded(segments, top_k)
                self._worker_behind = self._decodes_handed > self._decodes_done
                self._count("child")
                return results
            frames, outputs = self.forward(segments)
            # the batch before still waits for, or is in, its decoding while this one's child
            # stage is already done: the worker is the slower side, so the child decodes next
            self._worker_behind = self._decodes_handed > self._decodes_done
            self._decodes_handed += 1
            return lambda: self._decode_here(runtime, frames, outputs, top_k)

        return score

    def _decode_here(self, runtime: Any, frames: list[Any], outputs: dict[str, np.ndarray],
                     top_k: int) -> list[Any]:
        try:
            return runtime.decode(frames, outputs, top_k)
        finally:
            self._decodes_done += 1
            self._count("worker")

    def _count(self, where: str) -> None:
        if self.on_decoded is not None:
            self.on_decoded(where)

    def forward(self, segments: Sequence[Segment]) -> tuple[list[Any], dict[str, np.ndarray]]:
        """(model thread) ModelRuntime.forward of the batch in the child: its SceneFrames (each
        with its segment again) and the outputs of its segments' rows."""
        _, frames, outputs = self._call(pack_request(segments, None))
        for f, s in zip(frames, segments, strict=True):
            if f.segment is None:
                f.segment = s
        return frames, outputs

    def decoded(self, segments: Sequence[Segment], top_k: int) -> list[Any]:
        """(model thread) ModelRuntime.score of the batch in the child: its results, decoded there."""
        return self._call(pack_request(segments, top_k))[1]

    def _call(self, data: bytes) -> tuple[Any, ...]:
        with self._lock:
            if self._closed:
                raise ModelProcessError(CLOSED)
            if self._proc is None or not self._proc.is_alive():
                self._restart()
            conn = self._conn
            try:
                conn.send_bytes(data)
                if not conn.poll(self.reply_timeout_s):
                    raise ModelProcessError(f"no answer from the model process in {self.reply_timeout_s:g} s")
                reply = pickle.loads(conn.recv_bytes())
            except (EOFError, OSError, ModelProcessError) as exc:
                code = self._stop_child()
                what = str(exc) if isinstance(exc, ModelProcessError) else f"it exited (code {code})"
                raise ModelProcessError(f"the model process failed during a batch: {what}") from None
        if reply[0] == "error":
            raise ModelProcessError(f"the model process raised: {reply[1]}")
        return reply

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
        """Close the pipe (the child's loop ends) and wait for the child; kill it if it lingers.
        Does not wait for a batch or a start in progress (the drain is over when this is called):
        the child is killed and the waiting call fails; no child is started afterwards."""
        self._closed = True
        proc = self._proc
        if self._lock.acquire(timeout=STOP_TIMEOUT_S):
            try:
                self._stop_child()
            finally:
                self._lock.release()
        elif proc is not None:  # a batch or a start holds the lock: end its child under it
            proc.kill()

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
