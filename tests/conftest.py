"""Fixtures every suite shares: the tiny trained model, its predictor, a clean environment,
the worker suites' Redis database."""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
from redis import Redis

from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from tests.helpers import WORKER_REDIS_URL, TinyModel, flushed_database, tiny_request


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> TinyModel:
    """Labelled and trained once per session (real PyBullet, real torch). Read it; a test that
    writes to a registry works on a copy (`shutil.copytree(tiny_model.root, ...)`)."""
    root = tmp_path_factory.mktemp("tiny-model")
    return TinyModel(root, run_training(tiny_request(), Registry(root)))


@pytest.fixture(scope="session")
def tiny_predictor(tiny_model: TinyModel) -> Predictor:
    """The tiny model loaded directly on the CPU: the unbatched reference answers."""
    return Predictor.load(Registry(tiny_model.root), tiny_model.model_id, "cpu")


@pytest.fixture
def no_deepcollide_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    """No `DEEPCOLLIDE_*` variable for this test: settings read only what the test gives."""
    for name in list(os.environ):
        if name.startswith("DEEPCOLLIDE_"):
            monkeypatch.delenv(name)


@pytest.fixture
def worker_redis() -> Iterator[Redis]:
    """The database of the worker and job-backend tests, flushed before and after."""
    with flushed_database(WORKER_REDIS_URL) as client:
        yield client
