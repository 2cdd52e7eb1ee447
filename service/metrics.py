"""What the service measures: Prometheus series to scrape, percentiles for `/models/{id}/metrics`.

Each app owns its own `CollectorRegistry`, so two apps in one process (tests) never share or
clash on series. Histograms of time are in seconds; batch sizes count requests and
configurations per forward pass.
"""

from __future__ import annotations

from collections import defaultdict, deque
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
        self._latencies_ms: dict[tuple[str, str], deque[float]] = defaultdict(
            lambda: deque(maxlen=self._window)
        )
        self._requests: dict[tuple[str, str], int] = defaultdict(int)
        self._configurations: dict[tuple[str, str], int] = defaultdict(int)
        self._verified: dict[tuple[str, str], int] = defaultdict(int)

    def observe_batch(
        self, model_id: str, device: str, requests: int, configurations: int, compute_s: float
    ) -> None:
        """One forward pass of the micro-batcher."""
        self.batch_requests.labels(model_id, device).observe(requests)
        self.batch_configurations.labels(model_id, device).observe(configurations)
        self.compute_seconds.labels(model_id, device).observe(compute_s)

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
        self.request_seconds.labels(model_id, device).observe(latency_s)
        self.verified_configurations.labels(model_id, device).inc(verified)
        self._verified[(model_id, device)] += verified
        self.queue_wait_seconds.labels(model_id, device).observe(queue_wait_s)
        self.predicted_configurations.labels(model_id, device).inc(configurations)
        key = (model_id, device)
        self._latencies_ms[key].append(latency_s * 1e3)
        self._requests[key] += 1
        self._configurations[key] += configurations

    def serving(self, model_id: str) -> dict[str, Any]:
        """The `serving` block of `GET /models/{id}/metrics` (percentiles null before traffic)."""
        keys = [key for key in self._requests if key[0] == model_id]
        by_device = {
            device: {
                "requests": self._requests[(model_id, device)],
                "configurations": self._configurations[(model_id, device)],
                "verified_configurations": self._verified[(model_id, device)],
                "latency_ms": _percentiles(list(self._latencies_ms[(model_id, device)])),
            }
            for _, device in sorted(keys)
        }
        every = [ms for key in keys for ms in self._latencies_ms[key]]
        return {
            "requests": sum(self._requests[key] for key in keys),
            "configurations": sum(self._configurations[key] for key in keys),
            "verified_configurations": sum(self._verified[key] for key in keys),
            "latency_ms": _percentiles(every),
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
