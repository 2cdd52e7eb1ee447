"""The training queue is bounded even against a burst: `max_queued_jobs` is exact.

16 different training requests arrive at once at a real `python -m service` whose queue
(Redis database 15, no worker) admits 2: exactly 2 are accepted (202), the other 14 are
refused with 429 + Retry-After, quickly, and Redis holds exactly 2 jobs. A request whose
model is already published does not count against the cap.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import httpx
import pytest
from rq import Queue

from tests.fault.processes import registry_copy, service
from tests.helpers import TinyModel, flushed_database, redis_url, tiny_request

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

BURST = 16
CAP = 2


def test_a_burst_of_submissions_gets_exactly_the_cap(tmp_path: Path, tiny_model: TinyModel) -> None:
    root, published_model = tiny_model
    root = registry_copy(root, tmp_path / "registry")
    env = {
        "DEEPCOLLIDE_REDIS_URL": redis_url("contract"),
        "DEEPCOLLIDE_QUEUE": "burst",
        "DEEPCOLLIDE_MAX_QUEUED_JOBS": str(CAP),
    }
    bodies = [tiny_request(seed=200 + i).model_dump(mode="json") for i in range(BURST)]
    answers: list[tuple[int, str | None, float]] = []
    with flushed_database(redis_url("contract")) as redis, service(root, tmp_path, env) as api:
        clients = [httpx.Client(base_url=api.url, timeout=30) for _ in range(BURST)]
        start = threading.Barrier(BURST)

        def submit(index: int) -> None:
            start.wait()
            started = time.perf_counter()
            answer = clients[index].post("/scenes", json=bodies[index])
            elapsed = time.perf_counter() - started
            answers.append((answer.status_code, answer.headers.get("retry-after"), elapsed))

        threads = [threading.Thread(target=submit, args=(i,)) for i in range(BURST)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(60)
        for client in clients:
            client.close()
        statuses = sorted(status for status, _, _ in answers)
        print(
            f"burst of {BURST} submissions, cap {CAP}: {statuses.count(202)} accepted, "
            f"{statuses.count(429)} refused 429, slowest answer {max(a[2] for a in answers):.2f} s"
        )
        assert statuses == [202] * CAP + [429] * (BURST - CAP)
        assert {retry for status, retry, _ in answers if status == 429} == {"1"}
        assert Queue("burst", connection=redis).count == CAP

        again = httpx.post(f"{api.url}/scenes", json=tiny_request().model_dump(mode="json"))
        assert again.status_code == 202  # its model is published: nothing to wait for
        assert again.json()["model_id"] == published_model
