"""Start the real processes on this machine for a script: `python -m service` (+ a worker).

Used by demo.py and serving.py: a free loopback port, the environment the processes read,
readiness polling, and a clean stop (SIGTERM, then wait) whatever happens in between.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx

from service.client import ApiError, DeepCollideClient

START_TIMEOUT_S = 60


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def running_service(
    registry: Path, *, redis_url: str | None = None, quiet: bool = False
) -> Iterator[str]:
    """The base URL of a ready API over `registry`; with `redis_url`, jobs go through RQ to a
    `python -m worker` started beside it, otherwise they run inside the API process."""
    port = free_port()
    env = {
        **os.environ,
        "DEEPCOLLIDE_REGISTRY": str(registry),
        "DEEPCOLLIDE_PORT": str(port),
        "DEEPCOLLIDE_HOST": "127.0.0.1",
    }
    env.pop("DEEPCOLLIDE_API_KEY", None)
    env.pop("DEEPCOLLIDE_REDIS_URL", None)
    if redis_url:
        env["DEEPCOLLIDE_REDIS_URL"] = redis_url
    output = subprocess.DEVNULL if quiet else None
    commands = [[sys.executable, "-m", "service"]]
    if redis_url:
        commands.append([sys.executable, "-m", "worker"])
    processes = [subprocess.Popen(c, env=env, stdout=output, stderr=output) for c in commands]
    url = f"http://127.0.0.1:{port}"
    try:
        _wait_ready(url, processes)
        yield url
    finally:
        for process in processes:
            process.terminate()
        for process in processes:
            process.wait(timeout=30)


def _wait_ready(url: str, processes: list[subprocess.Popen[bytes]]) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    with DeepCollideClient(url, timeout=2) as client:
        while time.monotonic() < deadline:
            if any(p.poll() is not None for p in processes):
                raise RuntimeError("a DeepCollide process exited during start-up")
            try:
                if client.ready():
                    return
            except (ApiError, httpx.TransportError):
                pass  # not listening yet
            time.sleep(0.2)
    raise RuntimeError(f"the API at {url} was not ready within {START_TIMEOUT_S} s")
