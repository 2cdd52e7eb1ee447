"""Redis dies and comes back, under a real `python -m service` and a real `python -m worker`.

Our own `redis-server` on a free port (the machine's shared Redis is never touched), killed
with SIGKILL and restarted empty, as after a crash without persistence. Predictions never touch
Redis and keep answering; submissions and job reads answer 503 + Retry-After at once (no
hang); the service needs no restart; a job it accepted but Redis lost is reported failed, not
silently missing; an idle worker reconnects by itself and processes new work.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from deepcollide_core.registry import Registry
from tests.fault.processes import redis_server, registry_copy, service, worker
from tests.helpers import TinyModel, tiny_request

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

RUNNING = ("labeling", "training", "evaluating")


@pytest.fixture
def http() -> Iterator[httpx.Client]:
    with httpx.Client(timeout=5.0) as client:
        yield client


def timed(call: object) -> tuple[httpx.Response, float]:
    assert callable(call)
    started = time.perf_counter()
    response = call()
    assert isinstance(response, httpx.Response)
    return response, time.perf_counter() - started


def wait_status(http: httpx.Client, url: str, status: str, timeout_s: float) -> float:
    started = time.monotonic()
    while True:
        answer = http.get(url)
        if answer.status_code == 200 and answer.json()["status"] == status:
            return time.monotonic() - started
        assert answer.status_code in (200, 503), answer.text
        if answer.status_code == 200:
            assert answer.json()["status"] != "failed", answer.json()
        assert time.monotonic() - started < timeout_s, f"{url} not {status} in {timeout_s} s"
        time.sleep(0.1)


def wait_stage(http: httpx.Client, url: str, stages: tuple[str, ...], timeout_s: float) -> None:
    started = time.monotonic()
    while http.get(url).json().get("stage") not in stages:
        assert time.monotonic() - started < timeout_s, f"{url} never reached {stages}"
        time.sleep(0.05)


def test_redis_outage_and_recovery_without_restarting_anything(
    tmp_path: Path, tiny_model: TinyModel, http: httpx.Client
) -> None:
    root = registry_copy(tiny_model.root, tmp_path / "registry")
    model_id = Registry(root).list_models()[0].model_id
    limits = Registry(root).get_manifest(model_id).joint_limits
    q = np.random.default_rng(0).uniform(limits.lower, limits.upper, (8, 7))
    body = {"model_id": model_id, "configurations": q.tolist()}
    first, second, third = (tiny_request(seed=s).model_dump(mode="json") for s in (51, 52, 53))

    with redis_server(tmp_path / "redis") as redis:
        env = {"DEEPCOLLIDE_REDIS_URL": redis.url(0), "DEEPCOLLIDE_QUEUE": "outage",
               "DEEPCOLLIDE_JOB_RETRIES": "0"}  # fmt: skip
        with service(root, tmp_path / "logs", env) as api:
            assert http.post(f"{api.url}/predict", json=body).status_code == 200
            lost = http.post(f"{api.url}/scenes", json=first)
            assert lost.status_code == 202  # no worker yet: it waits in the queue
            lost_job = f"{api.url}/jobs/{lost.json()['job_id']}"

            redis.kill()
            answers = [http.post(f"{api.url}/predict", json=body) for _ in range(20)]
            assert [a.status_code for a in answers] == [200] * 20
            submitted, submit_s = timed(lambda: http.post(f"{api.url}/scenes", json=second))
            assert submitted.status_code == 503 and submitted.headers["retry-after"] == "1"
            assert "unavailable" in submitted.json()["detail"]
            polled, poll_s = timed(lambda: http.get(lost_job))
            assert polled.status_code == 503
            ready, ready_s = timed(lambda: http.get(f"{api.url}/readyz/training"))
            assert ready.status_code == 503 and ready.json()["checks"]["queue"] is False
            assert http.get(f"{api.url}/readyz").status_code == 200  # predictions still go
            assert http.get(f"{api.url}/healthz").status_code == 200
            print(f"Redis down: 20/20 predictions 200; POST /scenes 503 in {submit_s:.3f} s, "
                  f"GET /jobs 503 in {poll_s:.3f} s, "
                  f"/readyz/training 503 in {ready_s:.3f} s")  # fmt: skip
            # A refused connection is reported at once; redis-py's default retries took ~4 s
            # (service.jobs.REDIS_SOCKET_TIMEOUT_S), a hang would reach the client's 5 s timeout.
            assert max(submit_s, poll_s, ready_s) < 3.0

            redis.start()  # same port, empty: the queued job is gone with the old process
            accepted = http.post(f"{api.url}/scenes", json=second)
            assert accepted.status_code == 202, accepted.text
            assert http.get(f"{api.url}/readyz/training").status_code == 200
            reconciled = http.get(lost_job).json()
            assert reconciled["status"] == "failed"
            assert "no longer known to the queue" in reconciled["error"]

            job = f"{api.url}/jobs/{accepted.json()['job_id']}"
            recovered: dict[str, float] = {}
            with worker(redis.url(0), "outage", root, tmp_path / "logs") as running:
                wait_status(http, job, "finished", 120.0)
                for moment in ("idle", "mid-job"):
                    if moment == "mid-job":  # Redis dies under a training horse
                        busy = http.post(f"{api.url}/scenes", json=third).json()["job_id"]
                        wait_stage(http, f"{api.url}/jobs/{busy}", RUNNING, 120.0)
                    redis.kill()
                    time.sleep(2.0)
                    redis.start()
                    restarted = time.monotonic()
                    again = http.post(f"{api.url}/scenes", json=second)
                    assert again.status_code == 202  # published already: the job only checks
                    wait_status(http, f"{api.url}/jobs/{again.json()['job_id']}", "finished", 90)
                    recovered[moment] = time.monotonic() - restarted
                    assert running.process.poll() is None, "the worker died with Redis"
                lost_busy = http.get(f"{api.url}/jobs/{busy}").json()
            print(
                "worker kept serving after a 2 s Redis outage: next job finished "
                + ", ".join(f"{s:.1f} s after the restart ({m})" for m, s in recovered.items())
                + f"; the job training during the outage: {lost_busy['status']}"
            )
            assert max(recovered.values()) < 60.0
            # Its record died with Redis: reported failed (or finished, if it published).
            assert lost_busy["status"] in ("failed", "finished"), lost_busy
