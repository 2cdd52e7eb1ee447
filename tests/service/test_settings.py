"""Service settings: the DEEPCOLLIDE_ environment, defaults, and the placeholder-key guard."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import ValidationError

from service.settings import JobPolicy, ServiceSettings


@pytest.fixture(autouse=True)
def clean_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in list(os.environ):
        if name.startswith("DEEPCOLLIDE_"):
            monkeypatch.delenv(name)


def test_defaults_are_the_documented_ones() -> None:
    settings = ServiceSettings()
    assert (settings.host, settings.port) == ("127.0.0.1", 8000)
    assert settings.registry == Path("registry")
    assert settings.redis_url is None
    assert settings.api_key is None
    assert settings.device == "cpu"
    assert settings.max_body_bytes == 8 * 1024 * 1024
    assert settings.max_wait_ms == 2.0


def test_environment_is_read_with_the_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEEPCOLLIDE_PORT", "9123")
    monkeypatch.setenv("DEEPCOLLIDE_REGISTRY", "/tmp/elsewhere")
    monkeypatch.setenv("DEEPCOLLIDE_REDIS_URL", "redis://127.0.0.1:6379/3")
    monkeypatch.setenv("DEEPCOLLIDE_MAX_QUEUED_JOBS", "3")
    monkeypatch.setenv("DEEPCOLLIDE_API_KEY", "a-real-secret-value")
    monkeypatch.setenv("DEEPCOLLIDE_HOST", "")  # empty means unset
    settings = ServiceSettings()
    assert settings.port == 9123
    assert settings.registry == Path("/tmp/elsewhere")
    assert settings.redis_url == "redis://127.0.0.1:6379/3"
    assert settings.max_queued_jobs == 3
    assert settings.host == "127.0.0.1"
    assert settings.api_key is not None
    assert settings.api_key.get_secret_value() == "a-real-secret-value"
    assert "a-real-secret-value" not in repr(settings)


def test_the_job_policy_is_part_of_the_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    assert ServiceSettings().job_policy == JobPolicy()
    monkeypatch.setenv("DEEPCOLLIDE_JOB_RETRIES", "3")
    monkeypatch.setenv("DEEPCOLLIDE_JOB_TIMEOUT_S", "60")
    policy = ServiceSettings().job_policy
    assert (policy.retries, policy.timeout_s) == (3, 60)
    assert ServiceSettings(job_policy=JobPolicy(retries=0)).job_policy.retries == 0


@pytest.mark.parametrize("key", ["changeme", "ChangeMe", " changethis "])
def test_placeholder_key_is_refused_outside_dev(key: str) -> None:
    with pytest.raises(ValidationError, match="placeholder"):
        ServiceSettings(api_key=key)


def test_placeholder_key_is_allowed_in_dev() -> None:
    assert ServiceSettings(api_key="changeme", env="dev").env == "dev"


@pytest.mark.parametrize(
    ("field", "value"),
    [("port", 0), ("max_wait_ms", -1.0), ("device", "tpu"), ("model_cache_size", 0)],
)
def test_invalid_values_are_refused(field: str, value: object) -> None:
    with pytest.raises(ValidationError):
        ServiceSettings.model_validate({field: value})


@pytest.mark.slow
def test_python_m_service_refuses_to_start_with_a_placeholder_key(tmp_path: Path) -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DEEPCOLLIDE_")}
    env |= {"DEEPCOLLIDE_API_KEY": "changeme", "DEEPCOLLIDE_REGISTRY": str(tmp_path)}
    result = subprocess.run(
        [sys.executable, "-m", "service"],
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert result.returncode != 0
    assert "placeholder" in result.stderr
    assert "changeme" not in result.stderr.replace("DEEPCOLLIDE_API_KEY", "")


def test_python_m_service_hands_uvicorn_its_timeouts(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    """`python -m service` passes the keep-alive and graceful-shutdown settings to uvicorn."""
    import uvicorn

    from service import __main__ as entry

    passed: dict[str, object] = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **options: passed.update(options))
    monkeypatch.setenv("DEEPCOLLIDE_REGISTRY", str(tmp_path))
    monkeypatch.setenv("DEEPCOLLIDE_KEEP_ALIVE_S", "42")
    monkeypatch.setenv("DEEPCOLLIDE_GRACEFUL_SHUTDOWN_S", "7")
    entry.main()
    assert passed["timeout_keep_alive"] == 42
    assert passed["timeout_graceful_shutdown"] == 7
    assert ServiceSettings().keep_alive_s == 42
