"""A missing Redis or redis-server skips a test locally and fails it in CI (`CI=true`)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from tests.fault.processes import RedisServer
from tests.helpers import DEAD_REDIS_URL, flushed_database


@pytest.mark.parametrize(
    ("ci", "outcome"), [("true", pytest.fail.Exception), ("", pytest.skip.Exception)]
)
def test_no_redis_server_fails_in_ci_and_skips_locally(
    monkeypatch: pytest.MonkeyPatch, ci: str, outcome: type[BaseException]
) -> None:
    monkeypatch.setenv("CI", ci)
    with pytest.raises(outcome, match="no Redis server at"), flushed_database(DEAD_REDIS_URL):
        pass


@pytest.mark.parametrize(
    ("ci", "outcome"), [("true", pytest.fail.Exception), ("", pytest.skip.Exception)]
)
def test_no_redis_server_binary_fails_in_ci_and_skips_locally(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, ci: str, outcome: type[BaseException]
) -> None:
    monkeypatch.setenv("CI", ci)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(outcome, match="redis-server is not installed"):
        RedisServer(tmp_path)
