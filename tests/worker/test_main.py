"""`python -m worker`: a torch- and pybullet-free parent, `--help` without Redis, and prompt
exits of burst workers (the test Redis, database 7)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from redis import Redis

from tests.helpers import REPO_ROOT, WORKER_REDIS_URL, run_worker, unique_queue

pytestmark = pytest.mark.timeout(300)


def test_worker_modules_do_not_import_torch() -> None:
    code = (
        "import sys, worker, worker.__main__, worker.jobs, worker.settings; "
        "print(sorted(m for m in ('torch', 'pybullet') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


def test_help_runs_without_redis() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "worker", "--help"],
        cwd=REPO_ROOT,
        capture_output=True,
        text=True,
        check=True,
        env={"PATH": "/usr/bin", "DEEPCOLLIDE_REDIS_URL": "redis://127.0.0.1:1/0"},
    )
    assert "--burst" in out.stdout


def test_burst_worker_on_empty_queues_exits_promptly(worker_redis: Redis, tmp_path: Path) -> None:
    # RQ's own 60 s command poll made about every other exit wait a minute (PUBSUB_POLL_S).
    for _ in range(3):
        started = time.perf_counter()
        run_worker(tmp_path, unique_queue(), redis=WORKER_REDIS_URL)
        assert time.perf_counter() - started < 30  # well before RQ's 60 s poll
