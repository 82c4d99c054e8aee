"""Prometheus metrics of one server instance (own registry, so several servers can share a process).

With `--workers N` (PROMETHEUS_MULTIPROC_DIR set by the supervisor before the workers start),
prometheus_client keeps every value in files of that folder and `render` reports the sum over
all workers (gauges: as each one's multiprocess_mode says)."""

from __future__ import annotations

import gc
import os
import time

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS_S = (
    0.0005,
    0.001,
    0.0025,
    0.005,
    0.01,
    0.025,
    0.05,
    0.1,
    0.25,
    0.5,
    1.0,
    2.5,
    5.0,
    10.0,
    30.0,
)
BATCH_SEGMENT_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
BATCH_AGENT_BUCKETS = (1, 4, 16, 64, 128, 256, 512, 1024, 2048, 4096)
GC_PAUSE_BUCKETS_S = (0.0001, 0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25)


class Metrics:
    """Everything /metrics reports. Names are prefixed `riskscreen_`."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.request_seconds = Histogram(
            "riskscreen_request_duration_seconds",
            "Seconds from request arrival to answer (a ScoreStream: the whole stream)",
            ["protocol"],
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.queue_seconds = Histogram(
            "riskscreen_queue_duration_seconds",
            "Seconds a segment waited in the batcher's queue",
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.compute_seconds = Histogram(
            "riskscreen_compute_duration_seconds",
            "Seconds of one model call: features, onnxruntime, decoding",
            buckets=LATENCY_BUCKETS_S,
            registry=r,
        )
        self.batch_segments = Histogram(
            "riskscreen_batch_segments",
            "Segments per model call",
            buckets=BATCH_SEGMENT_BUCKETS,
            registry=r,
        )
        self.batch_agents = Histogram(
            "riskscreen_batch_agents",
            "Real agents per model call",
            buckets=BATCH_AGENT_BUCKETS,
            registry=r,
        )
        self.requests = Counter(
            "riskscreen_requests",
            "Requests answered, by protocol and status code (unit: requests; each ScoreStream "
            "message counts as one request)",
            ["protocol", "code"],
            registry=r,
        )
        self.rejections = Counter(  # segments: queue_full, deadline_unmeetable, deadline, draining, not_ready
            "riskscreen_rejected_segments",
            "Segments refused or not computed, by reason (unit: segments)",
            ["reason"],
            registry=r,
        )
        self.rejected_requests = Counter(  # requests: invalid, payload_too_large, unsupported_media_type
            "riskscreen_rejected_requests",
            "Requests refused before queueing, by reason (unit: requests; a ScoreStream message is one)",
            ["reason"],
            registry=r,
        )
        self.batch_agent_rows = Counter(
            "riskscreen_batch_agent_rows",
            "Agent rows the network computed, by kind: real agents, or padding (batch rows x padded agents"
            " - real agents); padding / (real + padding) is the padding waste (unit: agent rows)",
            ["kind"],
            registry=r,
        )
        self.model_process_restarts = Counter(
            "riskscreen_model_process_restarts",
            "Times a model process (--model-process) died or hung and was started again (its batch "
            "was answered with an error)",
            registry=r,
        )
        self.model_process_decoded = Counter(
            "riskscreen_model_process_decoded_batches",
            "Batches a --model-process worker decoded, by where: in the worker (while the child "
            "computes the next batch), in the child (while the worker's decoding was behind), or "
            "alone (a batch of one with nothing to overlap, scored whole by the worker)",
            ["where"],
            registry=r,
        )
        self.queue_depth = Gauge(
            "riskscreen_queue_depth", "Segments waiting in the queue (unit: segments)", registry=r,
            multiprocess_mode="livesum",
        )
        self.ready = Gauge(
            "riskscreen_ready", "1 when the server accepts work (every worker)", registry=r,
            multiprocess_mode="livemin",
        )
        self.model_info = Gauge(
            "riskscreen_model_info",
            "The served model (always 1; its identity is in the labels)",
            ["name", "version", "sha256", "provider"],
            registry=r,
            multiprocess_mode="livemax",
        )
        self.worker_segments = Gauge(
            "riskscreen_worker_segments_scored",
            "Segments this process ran through the model (with --workers: one series per worker pid; "
            "unit: segments)",
            registry=r,
            multiprocess_mode="all",
        )
        self.segments_scored = Counter(
            "riskscreen_segments_scored", "Segments run through the model (unit: segments)", registry=r
        )
        self.streams = Counter(
            "riskscreen_streams",
            "ScoreStream calls ended, by gRPC status (unit: streams; their messages count in "
            "riskscreen_requests_total{protocol=\"grpc-stream\"})",
            ["code"],
            registry=r,
        )
        self.gc_pause_seconds = Histogram(
            "riskscreen_gc_pause_seconds",
            "Seconds each garbage collection held every Python thread of the process, by generation",
            ["generation"],
            buckets=GC_PAUSE_BUCKETS_S,
            registry=r,
        )
        # the database sink (serve --sink, service/sink.py); zero without one
        self.sink_rows = Counter(
            "riskscreen_sink_rows",
            "Scored segments by what the database sink did: written, spooled, replayed, dropped",
            ["outcome"],
            registry=r,
        )
        self.sink_queue_depth = Gauge(
            "riskscreen_sink_queue_depth", "Results queued for it", registry=r, multiprocess_mode="livesum"
        )
        self.sink_spool_rows = Gauge(
            "riskscreen_sink_spool_rows", "Results in the sink's spool", registry=r,
            multiprocess_mode="livemax",
        )
        self.sink_up = Gauge(
            "riskscreen_sink_database_up", "1 while its database answers", registry=r,
            multiprocess_mode="livemin",
        )

    def timing_gc(self) -> GcPauseTimer:
        """A context in which every garbage collection's pause is observed into gc_pause_seconds."""
        return GcPauseTimer(self.gc_pause_seconds)

    def render(self) -> bytes:
        if os.environ.get("PROMETHEUS_MULTIPROC_DIR"):  # --workers: the sum over all processes
            from prometheus_client import multiprocess

            registry = CollectorRegistry()
            multiprocess.MultiProcessCollector(registry)
            return generate_latest(registry)
        return generate_latest(self.registry)


class GcPauseTimer:
    """A `gc.callbacks` hook, installed while the context is open, that times each collection: a
    full collection stops every request in the process, and a histogram shows it where a log
    would not (service.server.freeze_startup_heap keeps those pauses short)."""

    def __init__(self, histogram: Histogram) -> None:
        self.histogram = histogram
        self._by_generation: dict[int, object] = {}  # each generation's child, looked up once
        self._started = 0.0

    def __call__(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._started = time.perf_counter()
        else:
            g = info["generation"]
            if g not in self._by_generation:
                self._by_generation[g] = self.histogram.labels(str(g))
            self._by_generation[g].observe(time.perf_counter() - self._started)

    def __enter__(self) -> GcPauseTimer:
        gc.callbacks.append(self)
        return self

    def __exit__(self, *exc: object) -> None:
        if self in gc.callbacks:
            gc.callbacks.remove(self)
