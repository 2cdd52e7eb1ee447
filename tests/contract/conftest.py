"""Fixtures of the contract suites: `python -m service` on a private copy of the tiny model."""

from __future__ import annotations

from collections.abc import Mapping
from contextlib import AbstractContextManager

import pytest

from tests.fault.processes import ServiceProcess, StartService, service_on_copy
from tests.helpers import TinyModel


@pytest.fixture(scope="module")
def tiny_service(tiny_model: TinyModel, tmp_path_factory: pytest.TempPathFactory) -> StartService:
    """Starts `python -m service` on its own copy of the tiny model's registry, its log in
    the work dir: each module passes the settings of the server it tests."""

    def start(name: str, env: Mapping[str, str]) -> AbstractContextManager[ServiceProcess]:
        return service_on_copy(tiny_model.root, tmp_path_factory.mktemp(name), env)

    return start
