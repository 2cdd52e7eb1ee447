"""Fixtures of the worker suites: a queue of the test's own on the worker database."""

from __future__ import annotations

import pytest
from redis import Redis
from rq import Queue

from tests.helpers import unique_queue


@pytest.fixture
def worker_queue(worker_redis: Redis) -> Queue:
    """An RQ queue with a fresh name on the flushed worker database: a test's burst worker
    sees only the jobs that test enqueued."""
    return Queue(unique_queue(), connection=worker_redis)
