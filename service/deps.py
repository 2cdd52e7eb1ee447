"""What routes receive: the app's state pieces and the API-key guard, as `Annotated` aliases.

Everything lives on one `ServiceState`, built by the app's lifespan and hung on `app.state`;
nothing is a module global, so several apps (tests) coexist in one process.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security
from fastapi.security import APIKeyHeader

from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from service.batcher import BatcherPool, MicroBatcher
from service.jobs import JobBackend
from service.metrics import ServiceMetrics
from service.middleware import InFlight
from service.model_cache import ModelCache
from service.settings import ServiceSettings

API_KEY_HEADER = "X-API-Key"


def key_digest(key: str) -> bytes:
    """What the service keeps of a key: its sha256 (equal-length inputs for compare_digest)."""
    return hashlib.sha256(key.encode()).digest()


@dataclass
class ServiceState:
    """The live parts of one app; created at startup, closed at shutdown."""

    settings: ServiceSettings
    registry: Registry
    jobs: JobBackend
    cache: ModelCache
    metrics: ServiceMetrics
    executor: ThreadPoolExecutor
    batchers: BatcherPool = field(default_factory=BatcherPool)
    in_flight: InFlight = field(default_factory=InFlight)
    """The concurrency limit's count of requests being handled (shared with the middleware)."""
    warm: threading.Event = field(default_factory=threading.Event)
    """Set once the start-up warm-up has finished (or had nothing to do)."""
    admission: asyncio.Lock = field(default_factory=asyncio.Lock)
    """Held around "count the queue, then enqueue" by every route that submits jobs: without
    it N concurrent submissions all see room and the cap lets N through (measured: 14 of 16
    accepted with a cap of 2). Exact within one API process; each replica admits up to the
    cap."""
    api_key_digest: bytes | None = None
    read_key_digest: bytes | None = None
    """Set when reads need a key too (`read_api_key`); the admin key also opens them."""

    def batcher(self, predictor: Predictor, margined: bool = False) -> MicroBatcher:
        """The micro-batcher bound to `predictor`: its batches run `predictor.predict_proba`,
        `margined` as the safety levels answer (for requests naming one)."""
        key = (predictor.model_id, predictor.device, margined)
        settings = self.settings

        def create() -> MicroBatcher:
            return MicroBatcher(
                partial(predictor.predict_proba, validated=True, margined=margined),
                executor=self.executor,
                max_batch_configurations=settings.micro_batch_max_configurations,
                max_wait_s=settings.max_wait_ms / 1e3,
                max_queue_requests=settings.batcher_queue_requests,
                max_inline_configurations=settings.inline_max_configurations,
                on_batch=partial(self.metrics.observe_batch, *key[:2]),
            )

        return self.batchers.get(key, predictor, create)

    async def alone(self) -> bool:
        """No request but the caller's is being handled, so none could join its batch. Asked
        after one turn of the event loop: requests that arrived together with the caller's
        (their first steps scheduled behind it) have been counted by then."""
        await asyncio.sleep(0)
        return self.in_flight.count <= 1


def state_of(request: Request) -> ServiceState:
    """The `ServiceState` of the app answering `request`."""
    state: ServiceState = request.app.state.service
    return state


# The dependencies are coroutines: FastAPI runs a plain `def` dependency in a worker thread,
# a thread hop per dependency and request for nothing.
async def get_state(request: Request) -> ServiceState:
    return state_of(request)


StateDep = Annotated[ServiceState, Depends(get_state)]

_api_key_header = APIKeyHeader(name=API_KEY_HEADER, auto_error=False)


def _matches(provided: str | None, *digests: bytes | None) -> bool:
    if provided is None:
        return False
    sent = key_digest(provided)
    return any(d is not None and hmac.compare_digest(sent, d) for d in digests)


def _refuse() -> HTTPException:
    return HTTPException(
        status_code=401,
        detail=f"missing or invalid {API_KEY_HEADER} header",
        headers={"WWW-Authenticate": "APIKey"},
    )


async def require_api_key(
    state: StateDep, provided: Annotated[str | None, Security(_api_key_header)]
) -> None:
    """401 unless the configured key was sent; open when no key is configured."""
    if state.api_key_digest is not None and not _matches(provided, state.api_key_digest):
        raise _refuse()


def check_read_key(state: ServiceState, provided: str | None) -> None:
    """401 unless the read key or the admin key was sent; open when no read key is set."""
    expected = state.read_key_digest
    if expected is not None and not _matches(provided, expected, state.api_key_digest):
        raise _refuse()


async def require_read_key(
    state: StateDep, provided: Annotated[str | None, Security(_api_key_header)]
) -> None:
    check_read_key(state, provided)


def reader_state(request: Request) -> ServiceState:
    """`state_of(request)` once `check_read_key` passes: what the predict routes call instead
    of depending on `StateDep` and `ReadKeyDep`, whose resolution by FastAPI costs as much as a
    batch-1 forward pass. Such a route declares `READ_KEY_SECURITY` for its OpenAPI entry."""
    state = state_of(request)
    check_read_key(state, request.headers.get(API_KEY_HEADER))
    return state


ApiKeyDep = Depends(require_api_key)
"""Use as `dependencies=[ApiKeyDep]` on mutating routes."""
ReadKeyDep = Depends(require_read_key)
"""Use as `dependencies=[ReadKeyDep]` on the routers of reading routes."""
READ_KEY_SECURITY: list[dict[str, list[str]]] = [{_api_key_header.scheme_name: []}]
"""The OpenAPI `security` of a route guarded by `ReadKeyDep`, for routes that call
`reader_state` instead."""
