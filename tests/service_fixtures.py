"""Shared by the API and client tests: a tiny trained model, apps with chosen settings, Redis.

Redis tests of the service use database 12 (flushed before and after), apart from the worker
tests' database 7, so both suites can run at the same time.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import AbstractContextManager, contextmanager
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from redis import Redis

from deepcollide_core.pipeline import run_training
from deepcollide_core.registry import Registry
from service.app import create_app
from service.settings import ServiceSettings
from tests.redis_fixtures import flushed_database, tiny_request

SERVICE_REDIS_URL = "redis://127.0.0.1:6379/12"
DEAD_REDIS_URL = "redis://127.0.0.1:1/0"
"""Nothing listens on port 1: every connection is refused at once."""
API_KEY = "test-key-7f3a9c"


def train_tiny_model(root: Path) -> str:
    """Label, train and publish `tiny_request()` into a registry at `root`; its model id."""
    return run_training(tiny_request(), Registry(root))


def settings_for(root: Path, **overrides: Any) -> ServiceSettings:
    """Settings for a test app: explicit registry, no Redis unless asked, no environment."""
    values: dict[str, Any] = {
        "registry": root,
        "redis_url": None,
        "api_key": None,
        "warm_models": 0,  # readiness right away; tests of the warm-up ask for it
    }
    return ServiceSettings(**(values | overrides))


@contextmanager
def serve(settings: ServiceSettings) -> Iterator[TestClient]:
    """A TestClient with the app's lifespan running (startup on enter, shutdown on exit)."""
    with TestClient(create_app(settings)) as client:
        yield client


def clear_deepcollide_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("DEEPCOLLIDE_"):
            monkeypatch.delenv(name)


def flushed_service_redis() -> AbstractContextManager[Redis]:
    """Database 12, flushed before and after; skips when no Redis runs here."""
    return flushed_database(SERVICE_REDIS_URL)
