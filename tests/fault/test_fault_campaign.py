"""Nothing lost: a campaign of training jobs through the real service while work horses die.

Ten submissions (two distinct tiny requests, five times each) go through
`POST /scenes` of a real `python -m service` to a real `python -m worker` (Redis database 13,
two retries per job). A killer thread SIGKILLs about half of the work horses at a random
moment of their life. Afterwards: every accepted job is in exactly one terminal state (RQ's
finished or failed registry, never started), the service reports the same, every request got
exactly one answer, each model is published once, by one of the jobs that asked for it, and
verifies; re-running a finished request publishes nothing new.
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
import time
from pathlib import Path

import httpx
import pytest
from redis import Redis
from rq.registry import FailedJobRegistry, FinishedJobRegistry, StartedJobRegistry

from deepcollide_core.registry import MANIFEST_FILE, Registry
from tests.fault.processes import WorkerProcess, service, worker
from tests.helpers import flushed_database, redis_url, tiny_request, unique_queue

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

SUBMISSIONS = 10
SEEDS = (61, 62)
KILL_PROBABILITY = 0.5
RETRIES = 2


class HorseKiller(threading.Thread):
    """Watches a worker's horses; kills each with probability p, 0.1–3 s into its life."""

    def __init__(self, running: WorkerProcess, rng: random.Random) -> None:
        super().__init__(daemon=True)
        self.running = running
        self.rng = rng
        self.stop = threading.Event()
        self.seen: set[int] = set()
        self.killed: list[int] = []
        self._deadlines: dict[int, float] = {}

    def run(self) -> None:
        while not self.stop.wait(0.01):
            now = time.monotonic()
            for pid in self.running.horse_pids():
                if pid not in self.seen:
                    self.seen.add(pid)
                    if self.rng.random() < KILL_PROBABILITY:
                        self._deadlines[pid] = now + self.rng.uniform(0.1, 3.0)
            for pid, deadline in list(self._deadlines.items()):
                if now >= deadline:
                    del self._deadlines[pid]
                    try:
                        os.kill(pid, signal.SIGKILL)
                        self.killed.append(pid)
                    except ProcessLookupError:
                        pass  # it finished first


def test_every_accepted_job_ends_once_and_nothing_is_published_twice(tmp_path: Path) -> None:
    queue = unique_queue()
    root = tmp_path / "registry"
    url = redis_url("fault")
    env = {
        "DEEPCOLLIDE_REDIS_URL": url,
        "DEEPCOLLIDE_QUEUE": queue,
        "DEEPCOLLIDE_MAX_QUEUED_JOBS": str(SUBMISSIONS + 1),
        "DEEPCOLLIDE_JOB_RETRIES": str(RETRIES),
        "DEEPCOLLIDE_JOB_RETRY_INTERVALS_S": "[0]",
    }
    requests = [tiny_request(seed=SEEDS[i % len(SEEDS)]) for i in range(SUBMISSIONS)]
    with (
        flushed_database(url) as redis,
        service(root, tmp_path / "logs", env) as api,
        httpx.Client(base_url=api.url, timeout=10) as http,
    ):
        answers = [http.post("/scenes", json=r.model_dump(mode="json")) for r in requests]
        assert [a.status_code for a in answers] == [202] * SUBMISSIONS  # one answer each
        jobs = {a.json()["job_id"]: r.model_id for a, r in zip(answers, requests, strict=True)}
        assert len(jobs) == SUBMISSIONS

        started = time.monotonic()
        with worker(url, queue, root, tmp_path / "logs") as running:
            killer = HorseKiller(running, random.Random(7))
            killer.start()
            final = wait_all_terminal(http, list(jobs), timeout_s=240)
            killer.stop.set()
            killer.join(5)
        took = time.monotonic() - started
        assert_one_terminal_state_each(redis, queue, list(jobs), final)

        statuses = [final[job_id]["status"] for job_id in jobs]
        print(
            f"campaign: {SUBMISSIONS} jobs ({len(SEEDS)} distinct requests), "
            f"{len(killer.seen)} work horses, {len(killer.killed)} SIGKILLed; "
            f"{statuses.count('finished')} finished, {statuses.count('failed')} failed "
            f"(retries exhausted) in {took:.1f} s"
        )
        assert killer.killed, "the campaign killed nothing: it proved nothing"
        for info in final.values():
            if info["status"] == "failed":
                assert "Work-horse terminated unexpectedly" in str(info["error"]), info

        registry = Registry(root)
        published = {m.model_id: m for m in registry.list_models()}
        finished_models = {jobs[j] for j, info in final.items() if info["status"] == "finished"}
        assert finished_models <= set(published)
        assert set(published) <= set(jobs.values())
        for model_id, manifest in published.items():
            assert manifest.job_id in {j for j, m in jobs.items() if m == model_id}
        assert set(registry.verify().values()) <= {"ok"}
        assert len(list(registry.models_dir.iterdir())) == len(published)  # one dir per model

        # Re-running a finished request: accepted, finished, and nothing new is written.
        redo_model = next(iter(finished_models))
        manifest_path = registry.models_dir / redo_model / MANIFEST_FILE
        before = (manifest_path.read_bytes(), manifest_path.stat().st_mtime_ns)
        redo = next(r for r in requests if r.model_id == redo_model)
        with worker(url, queue, root, tmp_path / "logs"):
            again = http.post("/scenes", json=redo.model_dump(mode="json"))
            assert again.status_code == 202 and again.json()["model_id"] == redo_model
            wait_all_terminal(http, [again.json()["job_id"]], timeout_s=60)
        assert (manifest_path.read_bytes(), manifest_path.stat().st_mtime_ns) == before
        assert {m.model_id for m in registry.list_models()} == set(published)


def wait_all_terminal(
    http: httpx.Client, job_ids: list[str], timeout_s: float
) -> dict[str, dict[str, object]]:
    deadline = time.monotonic() + timeout_s
    while True:
        infos = {job_id: http.get(f"/jobs/{job_id}").json() for job_id in job_ids}
        pending = [j for j, info in infos.items() if info["status"] not in ("finished", "failed")]
        if not pending:
            return infos
        assert time.monotonic() < deadline, json.dumps({j: infos[j] for j in pending})[:2000]
        time.sleep(0.25)


def assert_one_terminal_state_each(
    redis: Redis, queue: str, job_ids: list[str], final: dict[str, dict[str, object]]
) -> None:
    started = set(StartedJobRegistry(queue, connection=redis).get_job_ids())
    finished = set(FinishedJobRegistry(queue, connection=redis).get_job_ids())
    failed = set(FailedJobRegistry(queue, connection=redis).get_job_ids())
    assert not started & set(job_ids), "a job is stuck in started"
    for job_id in job_ids:
        assert (job_id in finished) != (job_id in failed), job_id  # exactly one of the two
        rq_says = "finished" if job_id in finished else "failed"
        service_says = final[job_id]["status"]
        # The service may only upgrade RQ's "failed" when the model is published anyway.
        assert service_says == rq_says or (rq_says, service_says) == ("failed", "finished")
