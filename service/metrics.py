"""What the service measures: Prometheus series to scrape, percentiles for `/models/{id}/metrics`.

Each app owns its own `CollectorRegistry`, so two apps in one process (tests) never share or
clash on series. Histograms of time are in seconds; batch sizes count requests and
configurations per forward pass.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest

LATENCY_BUCKETS_S = (
    0.0005,
    0.001,
    0.002,
    0.005,
    0.01,
    0.02,
    0.05,
    0.1,
    0.2,
    0.5,
    1.0,
    2.0,
    5.0,
    10.0,
)
BATCH_REQUEST_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024)
BATCH_CONFIGURATION_BUCKETS = (1, 16, 256, 1024, 4096, 16_384, 65_536, 262_144)
PERCENTILES = (50, 95, 99)


@dataclass
class _Series:
    """One (model, device)'s labelled children of the collectors, looked up once (`labels()`
    takes a lock and builds a key per call: nine of them cost more than the rest of the
    bookkeeping of a batch-1 request), and its counts and latency window for `serving`."""

    request_seconds: Histogram
    queue_wait_seconds: Histogram
    compute_seconds: Histogram
    batch_requests: Histogram
    batch_configurations: Histogram
    predicted_configurations: Counter
    verified_configurations: Counter
    latencies_ms: deque[float]
    requests: int = 0
    configurations: int = 0
    verified: int = 0


class ServiceMetrics:
    """The app's Prometheus collectors plus per-model latency windows."""

    def __init__(self, latency_window: int) -> None:
        self.registry = CollectorRegistry()
        labels = ("model", "device")
        self.request_seconds = Histogram(
            "deepcollide_predict_request_seconds",
            "Predict request latency, from body received to answer encoded",
            labels,
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.queue_wait_seconds = Histogram(
            "deepcollide_predict_queue_wait_seconds",
            "Time a validated request waited in the micro-batcher before its forward pass",
            labels,
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.compute_seconds = Histogram(
            "deepcollide_model_compute_seconds",
            "Duration of one batched forward pass",
            labels,
            buckets=LATENCY_BUCKETS_S,
            registry=self.registry,
        )
        self.batch_requests = Histogram(
            "deepcollide_batch_requests",
            "Requests coalesced into one forward pass",
            labels,
            buckets=BATCH_REQUEST_BUCKETS,
            registry=self.registry,
        )
        self.batch_configurations = Histogram(
            "deepcollide_batch_configurations",
            "Configurations in one forward pass",
            labels,
            buckets=BATCH_CONFIGURATION_BUCKETS,
            registry=self.registry,
        )
        self.predicted_configurations = Counter(
            "deepcollide_predicted_configurations",
            "Configurations answered",
            labels,
            registry=self.registry,
        )
        self.verified_configurations = Counter(
            "deepcollide_verified_configurations",
            "Configurations re-checked by PyBullet in verify mode",
            labels,
            registry=self.registry,
        )
        self.http_requests = Counter(
            "deepcollide_http_requests",
            "HTTP responses by route template and status code",
            ("method", "route", "status"),
            registry=self.registry,
        )
        self._window = latency_window
        self._series: dict[tuple[str, str], _Series] = {}

    def _of(self, model_id: str, device: str) -> _Series:
        """The (model, device)'s series, made on first use."""
        key = (model_id, device)
        series = self._series.get(key)
        if series is None:
            series = self._series[key] = _Series(
                request_seconds=self.request_seconds.labels(*key),
                queue_wait_seconds=self.queue_wait_seconds.labels(*key),
                compute_seconds=self.compute_seconds.labels(*key),
                batch_requests=self.batch_requests.labels(*key),
                batch_configurations=self.batch_configurations.labels(*key),
                predicted_configurations=self.predicted_configurations.labels(*key),
                verified_configurations=self.verified_configurations.labels(*key),
                latencies_ms=deque(maxlen=self._window),
            )
        return series

    def observe_batch(
        self, model_id: str, device: str, requests: int, configurations: int, compute_s: float
    ) -> None:
        """One forward pass of the micro-batcher."""
        series = self._of(model_id, device)
        series.batch_requests.observe(requests)
        series.batch_configurations.observe(configurations)
        series.compute_seconds.observe(compute_s)

    def observe_request(
        self,
        model_id: str,
        device: str,
        configurations: int,
        queue_wait_s: float,
        latency_s: float,
        verified: int = 0,
    ) -> None:
        """One answered predict request (`verified`: rows PyBullet re-checked)."""
        series = self._of(model_id, device)
        series.request_seconds.observe(latency_s)
        series.queue_wait_seconds.observe(queue_wait_s)
        series.predicted_configurations.inc(configurations)
        series.verified_configurations.inc(verified)
        series.latencies_ms.append(latency_s * 1e3)
        series.requests += 1
        series.configurations += configurations
        series.verified += verified

    def serving(self, model_id: str) -> dict[str, Any]:
        """The `serving` block of `GET /models/{id}/metrics` (percentiles null before traffic)."""
        keys = sorted(key for key in self._series if key[0] == model_id)
        mine = [(key[1], self._series[key]) for key in keys]
        by_device = {
            device: {
                "requests": series.requests,
                "configurations": series.configurations,
                "verified_configurations": series.verified,
                "latency_ms": _percentiles(list(series.latencies_ms)),
            }
            for device, series in mine
        }
        return {
            "requests": sum(series.requests for _, series in mine),
            "configurations": sum(series.configurations for _, series in mine),
            "verified_configurations": sum(series.verified for _, series in mine),
            "latency_ms": _percentiles([ms for _, series in mine for ms in series.latencies_ms]),
            "by_device": by_device,
        }

    def exposition(self) -> bytes:
        """Prometheus text format of every series."""
        return generate_latest(self.registry)


def _percentiles(values_ms: list[float]) -> dict[str, float | None]:
    if not values_ms:
        return {f"p{p}": None for p in PERCENTILES}
    points = np.percentile(np.asarray(values_ms), PERCENTILES)
    return {f"p{p}": round(float(v), 4) for p, v in zip(PERCENTILES, points, strict=True)}
