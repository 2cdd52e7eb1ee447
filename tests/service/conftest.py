"""Fixtures of the service tests: no `DEEPCOLLIDE_*` environment, an app serving the tiny model."""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from tests.helpers import TinyModel, serve, settings_for


@pytest.fixture(autouse=True)
def clean_environment(no_deepcollide_environment: None) -> None:
    """Every service test builds its settings explicitly."""


@pytest.fixture
def client(tiny_model: TinyModel) -> Iterator[TestClient]:
    """The app on the tiny model's registry (read only), at most 500 configurations a request."""
    with serve(settings_for(tiny_model.root, max_batch_configurations=500)) as test_client:
        yield test_client


@pytest.fixture
def model_id(tiny_model: TinyModel) -> str:
    return tiny_model.model_id


@pytest.fixture
def writable_root(tiny_model: TinyModel, tmp_path: Path) -> Path:
    """A private copy of the tiny model's registry, for a test that deletes, rewrites or adds
    models (the session's own registry stays read only)."""
    root = tmp_path / "registry"
    shutil.copytree(tiny_model.root, root)
    return root
