"""`POST /sweeps` and `GET /sweeps/{id}`: real 2-cell sweeps with in-process jobs and through
Redis (database 11) and a burst RQ worker, and the queue cap under concurrent submissions."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient
from redis import Redis

from deepcollide_core.errors import NotFound
from deepcollide_core.registry import Registry
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.sweep import SweepRequest, collect, expand
from service.app import create_app
from service.jobs import JobInfo
from tests.helpers import (
    flushed_database,
    redis_url,
    run_worker,
    serve,
    settings_for,
    tiny_sweep,
    unique_queue,
)

pytestmark = pytest.mark.timeout(300)

SWEEP_REDIS_URL = redis_url("sweeps")


def _poll(client: TestClient, sweep_id: str, timeout_s: float = 240.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = client.get(f"/sweeps/{sweep_id}").json()
        if body["status"] in ("finished", "failed") or time.monotonic() > deadline:
            return body
        time.sleep(0.2)


def _check_finished(body: dict[str, Any], sweep: SweepRequest, root: Path) -> None:
    assert body["status"] == "finished", body
    assert body["cells_total"] == body["cells_done"] == 2
    assert [row["model_id"] for row in body["table"]] == [c.model_id for c in expand(sweep)]
    assert [row["sigma"] for row in body["table"]] == [1.0, 2.0]
    for row in body["table"]:
        assert 0.0 <= row["validation_accuracy"] <= 1.0
        assert 0.0 <= row["accuracy"] <= 1.0
        assert row["us_per_config"] > 0 and row["pybullet_us_per_config"] > 0
        assert row["robots"] == 1 and row["train"] == 300 and row["test"] == 100
    (best,) = body["best"]
    winner = max(body["table"], key=lambda row: row["validation_accuracy"])
    assert best["config"] == winner["config"] and best["accuracy"] == winner["accuracy"]
    stored = Registry(root).get_sweep(body["sweep_id"])
    assert stored["results"]["cells_done"] == 2
    assert (root / "sweeps" / body["sweep_id"] / "results.csv").is_file()


@pytest.mark.slow
def test_in_process_sweep_through_the_api_and_rerun_reuses_cells(tmp_path: Path) -> None:
    sweep = tiny_sweep()
    with serve(settings_for(tmp_path)) as client:
        response = client.post("/sweeps", json=sweep.model_dump(mode="json"))
        assert response.status_code == 202, response.text
        created = response.json()
        assert created["sweep_id"] == sweep.sweep_id and created["cells"] == 2
        assert len(created["job_ids"]) == 3
        body = _poll(client, sweep.sweep_id)
        _check_finished(body, sweep, tmp_path)
        first = {
            row["model_id"]: Registry(tmp_path).get_manifest(row["model_id"])
            for row in body["table"]
        }
        # The same sweep again: every cell is published already, nothing is retrained.
        assert client.post("/sweeps", json=sweep.model_dump(mode="json")).status_code == 202
        again = _poll(client, sweep.sweep_id)
        assert again["status"] == "finished"
        for model_id, manifest in first.items():
            assert Registry(tmp_path).get_manifest(model_id).created_at == manifest.created_at
        assert client.get("/sweeps/w-0000000000000000").status_code == 404
        bad = client.post("/sweeps", json={"model": {"params": {"gama": [1.0]}}})
        assert bad.status_code == 422


@pytest.fixture
def sweep_redis() -> Iterator[Redis]:
    with flushed_database(SWEEP_REDIS_URL) as client:
        yield client


@pytest.mark.slow
def test_rq_sweep_runs_on_a_burst_worker(sweep_redis: Redis, tmp_path: Path) -> None:
    sweep = tiny_sweep(beta=[1.0])
    queue = unique_queue()
    settings = settings_for(tmp_path, redis_url=SWEEP_REDIS_URL, queue=queue)
    with serve(settings) as client:
        created = client.post("/sweeps", json=sweep.model_dump(mode="json")).json()
        assert client.get(f"/sweeps/{sweep.sweep_id}").json()["status"] == "queued"
        run_worker(tmp_path, queue, redis=SWEEP_REDIS_URL)
        body = client.get(f"/sweeps/{sweep.sweep_id}").json()
        _check_finished(body, sweep, tmp_path)
        for job_id in created["job_ids"]:
            assert client.get(f"/jobs/{job_id}").json()["status"] == "finished"
    assert len(collect(sweep, Registry(tmp_path))) == 2


class SlowQueue:
    """A job backend whose submissions stay queued and take a while to enqueue: the window in
    which concurrent submissions would all see room under the cap."""

    def __init__(self) -> None:
        self.queued = 0
        self.lock = threading.Lock()

    def submit(self, request: TrainingRequest) -> str:
        return self.submit_sweep(SweepRequest())[-1]

    def submit_sweep(self, sweep: SweepRequest) -> list[str]:
        time.sleep(0.05)
        with self.lock:
            self.queued += 1
            return [f"job-{self.queued}"]

    def get(self, job_id: str) -> JobInfo:
        raise NotFound(f"job {job_id} not found")

    def queued_count(self) -> int:
        with self.lock:
            return self.queued

    def ping(self) -> bool:
        return True

    def job_for_model(self, model_id: str) -> JobInfo | None:
        return None

    def close(self) -> None:
        raise AssertionError("an injected job backend is the caller's to close")


def test_concurrent_sweeps_are_admitted_under_the_queue_cap(tmp_path: Path) -> None:
    jobs = SlowQueue()
    app = create_app(
        settings_for(tmp_path, max_queued_jobs=2), registry=Registry(tmp_path), jobs=jobs
    )
    sweeps = [tiny_sweep(sigma=[float(i + 1)]) for i in range(6)]

    async def main() -> list[int]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
                answers = await asyncio.gather(
                    *(http.post("/sweeps", json=s.model_dump(mode="json")) for s in sweeps)
                )
        return sorted(answer.status_code for answer in answers)

    assert asyncio.run(main()) == [202, 202, 429, 429, 429, 429]
    assert jobs.queued == 2
