"""SIGTERM to `python -m service` under load: nothing the server had received is dropped.

16 client threads keep posting predictions, one connection per request, each held ~150 ms
in the micro-batcher (`max_wait_ms`), so a dozen are in flight at any moment. Then SIGTERM:
uvicorn stops listening, lets in-flight requests finish, runs the lifespan shutdown (which
drains the batchers) and ends by re-raising the signal. Every request whose last byte left
before the signal must get its 200; after the signal a request either gets its 200 or is
refused at the connection — never a 5xx, never a half answer, never a hang.
"""

from __future__ import annotations

import json
import signal
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from deepcollide_core.registry import Registry
from tests.fault.processes import read_response, registry_copy, start_service
from tests.helpers import TinyModel

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]

CLIENTS = 16
GRACE_S = 10


@dataclass(frozen=True)
class Outcome:
    sent_at: float
    """When the request's last byte was handed to the kernel (monotonic)."""
    status: int | None
    """The HTTP status, or None when the connection was refused or closed unanswered."""
    error: str | None = None


def one_request(port: int, payload: bytes) -> Outcome:
    """One request on its own connection.

    A connection the kernel had queued but uvicorn never accepted is reset when the listening
    socket closes, so `connect` or `sendall` can fail with a reset as well as a refusal; either
    way the request never reached the server, and it counts as refused.
    """
    try:
        sock = socket.create_connection(("127.0.0.1", port), timeout=10)
    except (ConnectionRefusedError, ConnectionResetError) as exc:
        return Outcome(time.monotonic(), None, f"refused: {exc}")
    with sock:
        try:
            sock.sendall(payload)
        except (BrokenPipeError, ConnectionResetError) as exc:
            return Outcome(time.monotonic(), None, f"refused: {exc}")
        sent_at = time.monotonic()
        try:
            return Outcome(sent_at, read_response(sock).status)
        except OSError as exc:  # closed unanswered: reset, or EOF before a status line
            return Outcome(sent_at, None, f"{type(exc).__name__}: {exc}")


def test_sigterm_under_load_drops_nothing_the_server_had_received(
    tmp_path_factory: pytest.TempPathFactory, tiny_model: TinyModel
) -> None:
    root, model_id = tiny_model
    workdir = tmp_path_factory.mktemp("fault-shutdown")
    root = registry_copy(root, workdir / "registry")
    limits = Registry(root).get_manifest(model_id).joint_limits
    q = np.random.default_rng(2).uniform(limits.lower, limits.upper, (8, 7))
    body = json.dumps({"model_id": model_id, "configurations": q.tolist()}).encode()
    env = {"DEEPCOLLIDE_MAX_WAIT_MS": "150", "DEEPCOLLIDE_GRACEFUL_SHUTDOWN_S": str(GRACE_S)}
    api = start_service(root, workdir, env)
    port = api.port
    payload = (
        b"POST /predict HTTP/1.1\r\nHost: test\r\nContent-Type: application/json\r\n"
        b"Connection: close\r\nContent-Length: %d\r\n\r\n%s" % (len(body), body)
    )
    outcomes: list[list[Outcome]] = [[] for _ in range(CLIENTS)]
    stop = threading.Event()

    def client(mine: list[Outcome]) -> None:
        refused = 0
        while not stop.is_set() and refused < 3:
            outcome = one_request(port, payload)
            mine.append(outcome)
            refused += outcome.error is not None and outcome.error.startswith("refused")

    try:
        assert one_request(port, payload).status == 200  # model loaded before the load starts
        threads = [threading.Thread(target=client, args=(mine,)) for mine in outcomes]
        for thread in threads:
            thread.start()
        time.sleep(2.0)
        signalled = time.monotonic()
        api.process.send_signal(signal.SIGTERM)
        exit_code = api.process.wait(GRACE_S + 10)
        exited_s = time.monotonic() - signalled
        stop.set()
        for thread in threads:
            thread.join(30)
            assert not thread.is_alive(), "a client hung"
    finally:
        api.terminate(5)

    every = [outcome for mine in outcomes for outcome in mine]
    before = [o for o in every if o.sent_at < signalled]
    after = [o for o in every if o.sent_at >= signalled]
    answered_after = [o for o in after if o.status is not None]
    print(
        f"SIGTERM under load ({CLIENTS} clients): {len(before)} requests sent before the signal, "
        f"{sum(o.status == 200 for o in before)} answered 200; {len(after)} after it: "
        f"{len(answered_after)} answered 200, {len(after) - len(answered_after)} refused; "
        f"server exited {exit_code} after {exited_s:.2f} s"
    )
    # uvicorn drains, runs the lifespan shutdown, then re-raises the signal it caught, so the
    # exit status says "terminated by SIGTERM" to a supervisor.
    assert exit_code == -signal.SIGTERM
    assert "Application shutdown complete." in api.log()
    assert exited_s < GRACE_S
    assert len(before) > 2 * CLIENTS
    dropped = [o for o in before if o.status != 200]
    assert not dropped, dropped[:5]
    assert all(o.status == 200 for o in answered_after), answered_after[:5]
    with pytest.raises(ConnectionRefusedError):
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
    assert "Traceback" not in api.log(), api.log()[-3000:]
