"""Prometheus metrics of one app instance (its own registry, so several apps can live in one process)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)


class Metrics:
    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        r = self.registry
        # endpoint: the matched route's template ("unmatched" for none); method: the HTTP method. Per-model counts are
        # tactile_frames'.
        self.requests = Counter(
            "tactile_requests",
            "HTTP requests and WebSocket frames answered",
            ["endpoint", "method", "status"],
            registry=r,
        )
        self.latency = Histogram(
            "tactile_request_latency_seconds",
            "Time from request (or WebSocket frame) received to answer ready",
            ["endpoint", "method"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        # priority: "stream" (WebSocket frames, served first) or "batch" (HTTP requests), the inference path's priority.
        self.frames = Counter("tactile_frames", "Frames run through a model", ["model", "priority"], registry=r)
        self.batch_size = Histogram(
            "tactile_batch_size",
            "Frames per model call",
            ["model"],
            buckets=(1, 2, 4, 8, 16, 32, 64, 128, 256),
            registry=r,
        )
        self.queue_depth = Gauge(
            "tactile_queue_depth", "Frames waiting in a model's batch queue", ["model"], registry=r
        )
        self.queue_full = Counter(
            "tactile_queue_full", "Requests refused because a batch queue was full", ["model"], registry=r
        )
        self.shed = Counter(
            "tactile_shed_requests",
            "Inference requests refused at the door (503) because too many were in flight",
            ["endpoint"],
            registry=r,
        )
        self.dropped = Counter(
            "tactile_dropped_frames",
            "Stream frames dropped because the client outpaced the model",
            ["sensor"],
            registry=r,
        )
        self.ws_paced = Counter(
            "tactile_stream_paced",
            "Times a stream's reading was held because a sensor sent over its frame-rate limit",
            ["sensor"],
            registry=r,
        )
        self.loaded = Gauge(
            "tactile_model_loaded_info", "1 for each model version loaded and serving", ["model", "version"], registry=r
        )
        self.reload_failures = Counter(
            "tactile_reload_failures",
            "Model loads that failed (the previous version, if any, kept serving)",
            ["model"],
            registry=r,
        )
        # Calibration adapters served in a backbone's bank (model: the backbone's name:version).
        self.adapters = Gauge(
            "tactile_adapters", "Calibration adapters resident in a model's bank", ["model"], registry=r
        )
        self.adapter_loads = Counter("tactile_adapter_loads", "Adapters loaded into a bank", ["model"], registry=r)
        self.adapter_evictions = Counter(
            "tactile_adapter_evictions",
            "Unused adapters evicted over the adapter memory budget (LRU)",
            ["model"],
            registry=r,
        )
        self.adapter_hits = Counter(
            "tactile_adapter_hits", "Requests whose adapter was resident", ["model"], registry=r
        )
        self.adapter_misses = Counter(
            "tactile_adapter_misses", "Requests whose adapter had to be loaded first", ["model"], registry=r
        )
        self.adapter_load_seconds = Histogram(
            "tactile_adapter_load_seconds",
            "Time to read, verify and add an adapter",
            ["model"],
            buckets=(0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5),
            registry=r,
        )
        self.canary_frames = Counter(
            "tactile_canary_frames",
            "Frames also run on a sensor's canary candidate and compared",
            ["sensor"],
            registry=r,
        )
        self.promotions_refused = Counter(
            "tactile_promotions_refused",
            "Moves of a served reference to a newer version refused: worse on the same held-back frames",
            ["model"],
            registry=r,
        )
        self.reloads = Counter("tactile_reloads", "Registry reloads that swapped in a new set of models", registry=r)
        self.ws_connections = Gauge("tactile_ws_connections", "Open streaming sockets", registry=r)
        self.refused = Counter(
            "tactile_refused_connections",
            "Stream sockets refused at a connection limit (ws_total, ws_per_client)",
            ["limit"],
            registry=r,
        )
        # The live view (WS /v1/watch, service/watch.py).
        self.watch_viewers = Gauge("tactile_watch_viewers", "Open /v1/watch viewer sockets", registry=r)
        self.watch_messages = Counter("tactile_watch_messages", "Messages sent to /v1/watch viewers", registry=r)
        self.watch_dropped = Counter(
            "tactile_watch_dropped",
            "Answers not sent to a viewer because a newer one of the same sensor replaced them first (the rate "
            "bound, or a slow viewer)",
            registry=r,
        )

    def answered(self, endpoint: str, method: str, status: int, seconds: float | None = None) -> None:
        """One HTTP request or one stream frame answered: the request metrics, labelled by the matched route's
        template (``method`` "WS" for a stream frame), the method and the status; latency for answers only."""
        self.requests.labels(endpoint, method, str(status)).inc()
        if seconds is not None:
            self.latency.labels(endpoint, method).observe(seconds)
