"""Prometheus metrics of the server (``GET /metrics``), in one registry per server instance."""

from __future__ import annotations

import contextlib
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

_LATENCY_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0)
_BATCH_BUCKETS = (1, 10, 50, 100, 500, 1000, 3500, 5000, 13000, 30000, 100000)


class Metrics:
    """Requests, failures, latency and batch sizes per model and version; model loads."""

    content_type = CONTENT_TYPE_LATEST

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self._children: dict[tuple[int, tuple[str, ...]], Any] = {}
        labels = ("model", "version", "transport")
        self.requests = Counter("mprbfn_requests_total", "Prediction requests answered", labels, registry=self.registry)
        self.failures = Counter(
            "mprbfn_request_failures_total", "Requests answered with an error", ("transport", "error"),
            registry=self.registry,
        )  # fmt: skip
        self.latency = Histogram(
            "mprbfn_request_latency_seconds", "Time in the core per request (validation, inference, framing)",
            labels, buckets=_LATENCY_BUCKETS_S, registry=self.registry,
        )  # fmt: skip
        self.trajectories = Counter(
            "mprbfn_trajectories_total", "Trajectories predicted", ("model", "version"), registry=self.registry
        )
        self.request_size = Histogram(
            "mprbfn_request_queries", "Queries per request", ("model", "version"), buckets=_BATCH_BUCKETS,
            registry=self.registry,
        )  # fmt: skip
        self.batch_size = Histogram(
            "mprbfn_inference_batch_queries", "Queries per onnxruntime call (after dynamic batching)",
            ("model", "version"), buckets=_BATCH_BUCKETS, registry=self.registry,
        )  # fmt: skip
        self.inference_latency = Histogram(
            "mprbfn_inference_seconds", "Time of one onnxruntime call", ("model", "version"),
            buckets=_LATENCY_BUCKETS_S, registry=self.registry,
        )  # fmt: skip
        self.model_loads = Counter(
            "mprbfn_model_loads_total", "Model version loads by outcome", ("model", "version", "outcome"),
            registry=self.registry,
        )  # fmt: skip
        self.loaded_versions = Gauge(
            "mprbfn_model_versions_loaded", "Versions loaded and serving", ("model",), registry=self.registry
        )
        self.newest_version = Gauge(
            "mprbfn_model_newest_version", "The newest loaded version", ("model",), registry=self.registry
        )
        self.default_version = Gauge(
            "mprbfn_model_default_version", "The version answering unpinned requests (promoted, else newest)",
            ("model",), registry=self.registry,
        )  # fmt: skip
        self.dropped = Counter(
            "mprbfn_grid_dropped_total", "Grid queries dropped by feasible_only, by reason",
            ("model", "version", "reason"), registry=self.registry,
        )  # fmt: skip

    def child(self, metric: Counter | Histogram, *labels: str) -> Any:
        """``metric.labels(*labels)``, looked up once: prometheus_client's ``labels`` checks and joins the labels on
        every call (~3 us; a request made six). The children of these metrics are never removed."""
        key = (id(metric), labels)
        found = self._children.get(key)
        if found is None:
            found = self._children[key] = metric.labels(*labels)
        return found

    def forget(self, model: str) -> None:
        """Drop a vanished model's newest and default version gauges (a stale value would still be scraped)."""
        for gauge in (self.newest_version, self.default_version):
            with contextlib.suppress(KeyError):
                gauge.remove(model)

    def exposition(self) -> bytes:
        return generate_latest(self.registry)
