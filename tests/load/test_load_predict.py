"""Bounded load on a real `python -m service` over loopback: figures printed, answers checked.

Steady: 32 client threads (one keep-alive connection each) post 32-configuration batches for
10 s (120 s with `DEEPCOLLIDE_SOAK=1`). Every request must get exactly one answer, a 200 whose
probabilities equal the unbatched predictor's within 1e-6 for exactly its own rows; the
server's own response counter must agree with the client's count; its memory, file
descriptors and threads must stay bounded.

Overload: 64 threads against a batcher that queues at most 8 requests: the excess is refused
with 503 + Retry-After, fast, with no other status, no client timeout (2 s), and the service
answers normally right after.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest
from prometheus_client.parser import text_string_to_metric_families

from deepcollide_core.predictor import Predictor
from tests.fault.processes import ServiceProcess, registry_copy, service
from tests.helpers import TinyModel

SOAK = os.environ.get("DEEPCOLLIDE_SOAK") == "1"
STEADY_S = 120.0 if SOAK else 10.0
CLIENTS = 32
CONFIGURATIONS = 32
OVERLOAD_CLIENTS = 64
OVERLOAD_S = 4.0
ANYIO_WORKER_THREADS = 40
"""AnyIO's default thread limiter: the most threads decoding and validating bodies at once
(they stay a while after a burst), so the server's thread count is bounded by it."""

pytestmark = [pytest.mark.timeout(STEADY_S + 180), pytest.mark.slow]


@dataclass(frozen=True)
class Record:
    latency_s: float
    status: int | None
    error: str | None = None
    retry_after: str | None = None
    correct: bool = True


Send = Callable[[httpx.Client, int], Record]
"""(the thread's client, request number) → what happened."""


def hammer(url: str, clients: int, duration_s: float, send: Send, timeout_s: float) -> list[Record]:
    """`clients` threads, each with its own connection, sending back to back for duration_s."""
    records: list[list[Record]] = [[] for _ in range(clients)]
    connections = [httpx.Client(base_url=url, timeout=timeout_s) for _ in range(clients)]
    start = threading.Barrier(clients + 1)  # clients are built before the clock starts
    deadline = 0.0

    def loop(http: httpx.Client, mine: list[Record], offset: int) -> None:
        start.wait()
        n = offset
        while time.monotonic() < deadline:
            mine.append(send(http, n))
            n += clients

    threads = [
        threading.Thread(target=loop, args=(connections[i], records[i], i)) for i in range(clients)
    ]
    for thread in threads:
        thread.start()
    deadline = time.monotonic() + duration_s
    start.wait()
    for thread in threads:
        thread.join(duration_s + 60)
        assert not thread.is_alive(), "a client thread hung"
    for http in connections:
        http.close()
    return [record for mine in records for record in mine]


def percentile_ms(records: list[Record], p: float) -> float:
    return float(np.percentile([r.latency_s for r in records], p) * 1e3)


def http_counts(url: str, route: str) -> dict[str, float]:
    """The server's own count of responses on `route`, by status code."""
    text = httpx.get(f"{url}/metrics").text
    counts: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.name == "deepcollide_http_requests_total" and sample.labels["route"] == route:
                counts[sample.labels["status"]] = (
                    counts.get(sample.labels["status"], 0) + sample.value
                )
    return counts


def metric_sum(url: str, name: str) -> float:
    text = httpx.get(f"{url}/metrics").text
    return sum(
        s.value for f in text_string_to_metric_families(text) for s in f.samples if s.name == name
    )


def served(
    tiny_model: TinyModel, workdir: Path, env: dict[str, str] | None = None
) -> Iterator[ServiceProcess]:
    with service(registry_copy(tiny_model.root, workdir / "registry"), workdir, env) as running:
        yield running


@pytest.fixture
def steady_server(tiny_model: TinyModel, tmp_path: Path) -> Iterator[ServiceProcess]:
    yield from served(tiny_model, tmp_path)


@pytest.fixture
def small_queue_server(tiny_model: TinyModel, tmp_path: Path) -> Iterator[ServiceProcess]:
    env = {"DEEPCOLLIDE_BATCHER_QUEUE_REQUESTS": "8", "DEEPCOLLIDE_MAX_WAIT_MS": "50"}
    yield from served(tiny_model, tmp_path, env)


def test_steady_load_every_request_answered_correctly(
    steady_server: ServiceProcess, tiny_model: TinyModel, tiny_predictor: Predictor
) -> None:
    url = steady_server.url
    rng = np.random.default_rng(3)
    pool = [
        rng.uniform(
            tiny_predictor.lower, tiny_predictor.upper, (CONFIGURATIONS, tiny_predictor.dof)
        )
        for _ in range(64)
    ]
    bodies = [
        {
            "model_id": tiny_model.model_id,
            "configurations": q.tolist(),
            "return_probabilities": True,
        }
        for q in pool
    ]
    expected = [tiny_predictor.predict_proba(q) for q in pool]

    def send(http: httpx.Client, n: int) -> Record:
        started = time.perf_counter()
        try:
            answer = http.post("/predict", json=bodies[n % len(pool)])
        except httpx.HTTPError as exc:
            return Record(time.perf_counter() - started, None, f"{type(exc).__name__}: {exc}")
        latency = time.perf_counter() - started
        correct = answer.status_code == 200 and bool(
            np.allclose(answer.json()["probability"], expected[n % len(pool)], atol=1e-6, rtol=0)
        )
        return Record(latency, answer.status_code, correct=correct)

    assert httpx.post(f"{url}/predict", json=bodies[0]).status_code == 200  # load the model
    warm_up = hammer(url, CLIENTS, 1.0, send, timeout_s=10.0)  # connections and pools up
    assert {r.status for r in warm_up} == {200}
    server = psutil.Process(steady_server.process.pid)
    time.sleep(0.5)  # compare idle with idle: closed connections' descriptors are gone
    rss, fds, threads = server.memory_info().rss, server.num_fds(), server.num_threads()
    before = http_counts(url, "/predict")["200"]

    records = hammer(url, CLIENTS, STEADY_S, send, timeout_s=10.0)

    time.sleep(0.5)
    answered = http_counts(url, "/predict")
    batches = metric_sum(url, "deepcollide_batch_requests_count")
    batched = metric_sum(url, "deepcollide_batch_requests_sum")
    ok = [r for r in records if r.status == 200]
    rate = len(records) / STEADY_S
    growth_mb = (server.memory_info().rss - rss) / 1e6
    print(
        f"steady load, {CLIENTS} clients x {STEADY_S:.0f} s, {CONFIGURATIONS} configs/request "
        f"(2-core CPU, loopback, client and server on one machine): {len(records)} requests, "
        f"{rate:.0f} req/s = {rate * CONFIGURATIONS:.0f} configs/s, "
        f"p50 {percentile_ms(records, 50):.1f} ms, p99 {percentile_ms(records, 99):.1f} ms, "
        f"errors {len(records) - len(ok)}, mean micro-batch {batched / batches:.1f} requests; "
        f"server RSS {growth_mb:+.1f} MB, fds {server.num_fds() - fds:+d}, "
        f"threads {server.num_threads() - threads:+d}"
    )
    assert [r.error for r in records if r.error] == []
    assert len(ok) == len(records), {r.status for r in records}
    assert all(r.correct for r in records), "an answer did not match its own request"
    assert answered == {"200": before + len(records)}  # server and client counts agree
    assert batched / batches > 1.0  # concurrent requests do share forward passes
    assert growth_mb < 50
    assert abs(server.num_fds() - fds) <= 10
    assert server.num_threads() <= threads + ANYIO_WORKER_THREADS  # a pool, not a leak


def test_overload_is_refused_fast_with_retry_after_and_recovers(
    small_queue_server: ServiceProcess, tiny_model: TinyModel, tiny_predictor: Predictor
) -> None:
    url = small_queue_server.url
    q = np.random.default_rng(4).uniform(
        tiny_predictor.lower, tiny_predictor.upper, (8, tiny_predictor.dof)
    )
    body = {"model_id": tiny_model.model_id, "configurations": q.tolist()}

    def send(http: httpx.Client, n: int) -> Record:
        started = time.perf_counter()
        try:
            answer = http.post("/predict", json=body)
        except httpx.HTTPError as exc:
            return Record(time.perf_counter() - started, None, f"{type(exc).__name__}: {exc}")
        return Record(
            time.perf_counter() - started,
            answer.status_code,
            retry_after=answer.headers.get("retry-after"),
        )

    assert httpx.post(f"{url}/predict", json=body).status_code == 200
    records = hammer(url, OVERLOAD_CLIENTS, OVERLOAD_S, send, timeout_s=2.0)

    refused = [r for r in records if r.status == 503]
    ok = [r for r in records if r.status == 200]
    print(
        f"overload, {OVERLOAD_CLIENTS} clients x {OVERLOAD_S:.0f} s against an 8-request "
        f"batcher queue: {len(records)} requests, {len(ok)} answered 200 "
        f"(p99 {percentile_ms(ok, 99):.1f} ms), {len(refused)} refused 503 "
        f"(p50 {percentile_ms(refused, 50):.1f} ms, p99 {percentile_ms(refused, 99):.1f} ms), "
        f"other {len(records) - len(ok) - len(refused)}"
    )
    assert [r.error for r in records if r.error] == []  # no timeouts, no resets
    assert len(ok) + len(refused) == len(records)  # no 500, nothing else
    assert refused, "the queue bound was never reached: the test proved nothing"
    assert {r.retry_after for r in refused} == {"1"}
    assert ok, "overload starved every request"
    counted = http_counts(url, "/predict")
    assert counted == {"200": len(ok) + 1, "503": len(refused)}  # one answer per request

    recovered = time.perf_counter()
    assert httpx.post(f"{url}/predict", json=body).status_code == 200
    assert time.perf_counter() - recovered < 3.0  # no backlog left behind the overload
