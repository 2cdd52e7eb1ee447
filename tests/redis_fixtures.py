"""Real Redis (database 7, flushed around each test) and real `python -m worker` processes.

Also holds importable job functions for the worker tests (RQ imports jobs by path, and a
worker started with the repository root as its working directory can import `tests.…`).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError

from deepcollide_core.spec import TrainingRequest
from tests.helpers import one_arm_scene

REDIS_URL = "redis://127.0.0.1:6379/7"
REPO_ROOT = Path(__file__).resolve().parent.parent
WORKER_TIMEOUT_S = 240


@contextlib.contextmanager
def flushed_database(url: str) -> Iterator[Redis]:
    """A client on `url`'s database, flushed before and after (each test file owns its own
    database number); skips when no Redis runs here."""
    client = Redis.from_url(url, socket_connect_timeout=1.0)
    try:
        client.ping()
    except RedisConnectionError:
        pytest.skip(f"no Redis server at {url}")
    client.flushdb()
    try:
        yield client
    finally:
        client.flushdb()
        client.close()


def flushed_redis() -> Iterator[Redis]:
    """Database 7 for the worker and job-backend tests, as a fixture body."""
    with flushed_database(REDIS_URL) as client:
        yield client


def unique_queue() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


def run_worker(
    registry: Path, queue: str, *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """`python -m worker --burst` as a real subprocess on database 7; returns when it exits."""
    environment = {
        **os.environ,
        "DEEPCOLLIDE_REDIS_URL": REDIS_URL,
        "DEEPCOLLIDE_REGISTRY": str(registry),
        "DEEPCOLLIDE_QUEUE": queue,
        "DEEPCOLLIDE_PROGRESS_INTERVAL_S": "0",
        **(env or {}),
    }
    process = subprocess.run(
        [sys.executable, "-m", "worker", "--burst", "--log-level", "WARNING", *args],
        cwd=REPO_ROOT,
        env=environment,
        capture_output=True,
        text=True,
        timeout=WORKER_TIMEOUT_S,
    )
    assert process.returncode == 0, process.stderr
    return process


def tiny_request(train: int = 200, test: int = 100, seed: int = 0) -> TrainingRequest:
    """1 arm, 2 obstacles, a 32-wide net trained for one epoch: seconds end to end."""
    return TrainingRequest.model_validate(
        {
            "scene": one_arm_scene().model_dump(),
            "dataset": {"train": train, "test": test, "seed": seed},
            "model": {
                "kind": "deepcollide",
                "params": {"epochs": 1, "hidden": 32, "frequencies": 2},
            },
        }
    )


def torch_in_worker_parent() -> bool:
    """Job: whether torch is imported at the start of a work horse — a fork of the worker
    parent, so its modules are the parent's."""
    return "torch" in sys.modules
