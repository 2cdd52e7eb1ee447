""".ci/run gives the suite its own redis-server (never a Redis already on the machine, which the
suite would flush) and stops it when it exits, also after a failure."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest
from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError

from tests.helpers import REPO_ROOT, skip_unless_ci

PROBE = (
    'phase test bash -c \'echo "$DEEPCOLLIDE_TEST_REDIS_URL" > url; '
    'redis-cli -u "$DEEPCOLLIDE_TEST_REDIS_URL" ping > ping; exit 3\''
)
"""Stands in for `make test`: records the URL the suite would get and pings it, then fails."""


def test_ci_starts_its_own_redis_for_the_suite_and_stops_it(tmp_path: Path) -> None:
    if shutil.which("redis-server") is None:
        skip_unless_ci("redis-server is not installed")  # .ci/run would apt-get it
    lines = []
    for line in (REPO_ROOT / ".ci" / "run").read_text().splitlines():
        if line.startswith("phase test "):
            lines.append(PROBE)
        elif not line.startswith("phase ") or line.startswith("phase redis "):
            lines.append(line)  # tools, install and lint are left out
    assert PROBE in lines
    (tmp_path / ".ci").mkdir()
    (tmp_path / ".ci" / "run").write_text("\n".join(lines) + "\n")

    done = subprocess.run(
        ["bash", str(tmp_path / ".ci" / "run")], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 3, done.stdout + done.stderr  # the test phase's failure is its own
    url = (tmp_path / "url").read_text().strip()
    host, port = url.removeprefix("redis://").split(":")
    assert host == "127.0.0.1" and port != "6379"
    assert (tmp_path / "ping").read_text().strip() == "PONG"
    with pytest.raises(RedisConnectionError):  # stopped at exit
        Redis(host=host, port=int(port), socket_connect_timeout=1.0).ping()
