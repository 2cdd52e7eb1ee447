"""Real processes for the reliability tests: redis-server, `python -m service`, `python -m worker`.

Every process is started on a free loopback port with its output in a log file (a full pipe
would block it), and every context manager stops what it started, killing it if it does not
stop in time. Also: a bare HTTP/1.1 client on a socket, for what httpx will not send (chunked
garbage, half-sent bodies) and for timing exactly when a request's last byte left.
"""

from __future__ import annotations

import contextlib
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path

import httpx
import psutil
from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError

from tests.helpers import REPO_ROOT, free_port, skip_unless_ci

STARTUP_TIMEOUT_S = 90.0
"""`python -m service` imports torch before it listens: seconds on a loaded 2-core machine."""


def clean_environment(**overrides: str) -> dict[str, str]:
    """This process's environment without any `DEEPCOLLIDE_*` variable, plus `overrides`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("DEEPCOLLIDE_")}
    return env | overrides


def registry_copy(source: Path, target: Path) -> Path:
    """A private copy of a registry, for a test that corrupts or deletes models."""
    shutil.copytree(source, target)
    return target


def _stop(process: subprocess.Popen[bytes], timeout_s: float) -> int:
    """SIGTERM, then SIGKILL the process group if it is still there after `timeout_s`."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
        try:
            return process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            pass
    kill_tree(process.pid)
    return process.wait(10)


def kill_tree(pid: int) -> list[int]:
    """SIGKILL `pid` and every descendant (an RQ work horse runs in its own process group, so
    a process-group kill would miss it); returns the pids killed."""
    try:
        root = psutil.Process(pid)
        family = [*root.children(recursive=True), root]
    except psutil.NoSuchProcess:
        return []
    for member in family:
        with contextlib.suppress(psutil.NoSuchProcess):
            member.kill()
    psutil.wait_procs(family, timeout=10)
    return [member.pid for member in family]


class RedisServer:
    """Our own `redis-server` on a free port (no persistence), to kill and restart at will."""

    def __init__(self, workdir: Path) -> None:
        if shutil.which("redis-server") is None:
            skip_unless_ci("redis-server is not installed")
        self.port = free_port()
        self.workdir = workdir
        self.process: subprocess.Popen[bytes] | None = None

    def url(self, db: int = 0) -> str:
        return f"redis://127.0.0.1:{self.port}/{db}"

    def start(self) -> None:
        self.workdir.mkdir(parents=True, exist_ok=True)
        log = open(self.workdir / "redis.log", "ab")  # noqa: SIM115 (owned by the process)
        self.process = subprocess.Popen(
            [
                "redis-server",
                "--port",
                str(self.port),
                "--bind",
                "127.0.0.1",
                "--save",
                "",
                "--appendonly",
                "no",
                "--dir",
                str(self.workdir),
            ],  # fmt: skip
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        log.close()
        client = Redis(port=self.port, socket_connect_timeout=0.2)
        deadline = time.monotonic() + 20
        while True:
            try:
                client.ping()
                break
            except RedisConnectionError:
                assert self.process.poll() is None, "redis-server exited at start"
                assert time.monotonic() < deadline, "redis-server did not answer in 20 s"
                time.sleep(0.05)
        client.close()

    def kill(self) -> None:
        """SIGKILL: what a crashed or OOM-killed Redis looks like to its clients."""
        assert self.process is not None
        self.process.kill()
        self.process.wait(10)
        self.process = None

    def close(self) -> None:
        if self.process is not None:
            self.kill()


@contextlib.contextmanager
def redis_server(workdir: Path) -> Iterator[RedisServer]:
    server = RedisServer(workdir)
    server.start()
    try:
        yield server
    finally:
        server.close()


@dataclass
class ServiceProcess:
    """A running `python -m service` (the real entry point: settings from the environment)."""

    process: subprocess.Popen[bytes]
    port: int
    log_path: Path

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def terminate(self, timeout_s: float = 30.0) -> int:
        """SIGTERM (uvicorn drains in-flight requests, then runs the lifespan shutdown)."""
        return _stop(self.process, timeout_s)


def start_service(
    registry: Path, log_dir: Path, env: Mapping[str, str] | None = None
) -> ServiceProcess:
    """Start `python -m service` on a free port and wait until `/healthz` answers."""
    port = free_port()
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"service-{port}.log"
    environment = clean_environment(
        DEEPCOLLIDE_REGISTRY=str(registry),
        DEEPCOLLIDE_PORT=str(port),
        DEEPCOLLIDE_HOST="127.0.0.1",
        DEEPCOLLIDE_WARM_MODELS="0",  # ready as soon as /healthz answers
        **dict(env or {}),
    )
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "service"],
            cwd=REPO_ROOT,
            env=environment,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    service = ServiceProcess(process, port, log_path)
    deadline = time.monotonic() + STARTUP_TIMEOUT_S
    while True:
        if process.poll() is not None:
            raise AssertionError(f"service exited at start:\n{service.log()}")
        with contextlib.suppress(httpx.TransportError):
            if httpx.get(f"{service.url}/healthz", timeout=1.0).status_code == 200:
                return service
        if time.monotonic() > deadline:
            service.terminate(5)
            raise AssertionError(f"service did not answer in {STARTUP_TIMEOUT_S} s")
        time.sleep(0.1)


@contextlib.contextmanager
def service(
    registry: Path, log_dir: Path, env: Mapping[str, str] | None = None
) -> Iterator[ServiceProcess]:
    running = start_service(registry, log_dir, env)
    try:
        yield running
    finally:
        running.terminate()


StartService = Callable[[str, Mapping[str, str]], contextlib.AbstractContextManager[ServiceProcess]]
"""`start(name, env)`: a running service in a new work dir `name`, with `env` as settings (the
contract suites' `tiny_service` fixture)."""


@contextlib.contextmanager
def service_on_copy(
    source: Path, workdir: Path, env: Mapping[str, str] | None = None
) -> Iterator[ServiceProcess]:
    """`service` on a private copy of the registry `source` (`workdir/registry`), its log in
    `workdir`: what the service writes or a test breaks stays out of the shared registry."""
    with service(registry_copy(source, workdir / "registry"), workdir, env) as running:
        yield running


@dataclass
class WorkerProcess:
    """A running `python -m worker` in its own session, so a test can kill all of it."""

    process: subprocess.Popen[bytes]
    log_path: Path

    def log(self) -> str:
        return self.log_path.read_text(errors="replace")

    def horse_pids(self) -> list[int]:
        """The work horses: children that RQ moved into a process group of their own (the
        scheduler child stays in the worker's group)."""
        horses = []
        with contextlib.suppress(psutil.NoSuchProcess):
            for child in psutil.Process(self.process.pid).children():
                with contextlib.suppress(ProcessLookupError, psutil.NoSuchProcess):
                    if os.getpgid(child.pid) == child.pid:
                        horses.append(child.pid)
        return horses

    def wait_for_horse(self, timeout_s: float = 60.0, not_pid: int | None = None) -> int:
        deadline = time.monotonic() + timeout_s
        while True:
            horses = [pid for pid in self.horse_pids() if pid != not_pid]
            if horses:
                return horses[0]
            assert self.process.poll() is None, f"worker exited:\n{self.log()}"
            assert time.monotonic() < deadline, "no work horse appeared"
            time.sleep(0.01)

    def kill_everything(self) -> list[int]:
        """SIGKILL the worker, its scheduler and its horse: a machine or container dying."""
        killed = kill_tree(self.process.pid)
        self.process.wait(10)
        return killed

    def stop(self, timeout_s: float = 30.0) -> int:
        return _stop(self.process, timeout_s)


def start_worker(
    redis_url: str, queue: str, registry: Path, log_dir: Path, env: Mapping[str, str] | None = None
) -> WorkerProcess:
    """Start `python -m worker` (torch-free parent, one forked horse per job)."""
    log_dir.mkdir(parents=True, exist_ok=True)
    log_path = log_dir / f"worker-{time.monotonic_ns()}.log"
    environment = clean_environment(
        DEEPCOLLIDE_REDIS_URL=redis_url,
        DEEPCOLLIDE_REGISTRY=str(registry),
        DEEPCOLLIDE_QUEUE=queue,
        DEEPCOLLIDE_PROGRESS_INTERVAL_S="0",
        **dict(env or {}),
    )
    with open(log_path, "wb") as log:
        process = subprocess.Popen(
            [sys.executable, "-m", "worker", "--log-level", "INFO"],
            cwd=REPO_ROOT,
            env=environment,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
    return WorkerProcess(process, log_path)


@contextlib.contextmanager
def worker(
    redis_url: str, queue: str, registry: Path, log_dir: Path, env: Mapping[str, str] | None = None
) -> Iterator[WorkerProcess]:
    running = start_worker(redis_url, queue, registry, log_dir, env)
    try:
        yield running
    finally:
        if running.process.poll() is None:
            running.stop(10)
        kill_tree(running.process.pid)  # an orphaned horse, if any


@dataclass(frozen=True)
class RawResponse:
    status: int
    headers: dict[str, str]
    body: bytes


def raw_request(
    port: int,
    head: bytes,
    body_parts: list[bytes] | tuple[bytes, ...] = (),
    timeout_s: float = 10,
    early_answer_s: float = 0.0,
) -> RawResponse:
    """Send `head` (request line + headers, without the blank line) and `body_parts` on a new
    connection with `Connection: close`, and read the whole answer.

    Like a client honouring an early answer, it stops sending once the server has answered
    (a 413 before the body): bytes the server never reads would make its kernel reset the
    connection. `early_answer_s` waits that long for such an answer before the first part.
    """
    with socket.create_connection(("127.0.0.1", port), timeout=timeout_s) as sock:
        sock.sendall(head.rstrip(b"\r\n") + b"\r\nConnection: close\r\n\r\n")
        wait = early_answer_s
        for part in body_parts:
            if select.select([sock], [], [], wait)[0]:
                break  # the server has answered already: read what it said
            wait = 0.0
            try:
                sock.sendall(part)
            except (BrokenPipeError, ConnectionResetError):
                break
        return read_response(sock)


def read_response(sock: socket.socket) -> RawResponse:
    """Read an HTTP/1.1 answer until the server closes the connection."""
    data = b""
    while True:
        try:
            chunk = sock.recv(65536)
        except ConnectionResetError:
            if b"\r\n\r\n" in data:
                break
            raise
        if not chunk:
            break
        data += chunk
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    if not lines or not lines[0].startswith("HTTP/1.1 "):
        raise ConnectionError(f"no HTTP answer: {data[:80]!r}")
    headers = {}
    for line in lines[1:]:
        name, _, value = line.partition(":")
        headers[name.strip().lower()] = value.strip()
    if headers.get("transfer-encoding") == "chunked":
        body = _dechunk(body)
    return RawResponse(int(lines[0].split()[1]), headers, body)


def _dechunk(data: bytes) -> bytes:
    out = b""
    while data:
        size_line, _, rest = data.partition(b"\r\n")
        size = int(size_line.split(b";")[0], 16)
        if size == 0:
            break
        out += rest[:size]
        data = rest[size + 2 :]
    return out


def chunked(body: bytes, chunk_size: int = 16384) -> list[bytes]:
    """`body` in HTTP/1.1 chunked transfer coding, terminating chunk included."""
    parts = [
        b"%x\r\n%s\r\n" % (len(body[i : i + chunk_size]), body[i : i + chunk_size])
        for i in range(0, len(body), chunk_size)
    ]
    return [*parts, b"0\r\n\r\n"]
