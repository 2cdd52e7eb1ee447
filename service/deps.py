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

    def batcher(self, predictor: Predictor, safety: bool = False) -> MicroBatcher:
        """The micro-batcher bound to `predictor`: its batches run `predictor.predict_proba`,
        as the safety levels answer with `safety` (requests naming one)."""
        key = (predictor.model_id, predictor.device, safety)
        settings = self.settings

        def create() -> MicroBatcher:
            return MicroBatcher(
                partial(predictor.predict_proba, validated=True, safety=safety),
                executor=self.executor,
                max_batch_configurations=settings.micro_batch_max_configurations,
                max_wait_s=settings.max_wait_ms / 1e3,
                max_queue_requests=settings.batcher_queue_requests,
                on_batch=partial(self.metrics.observe_batch, *key[:2]),
            )

        return self.batchers.get(key, predictor, create)


def get_state(request: Request) -> ServiceState:
    state: ServiceState = request.app.state.service
    return state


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


def require_api_key(
    state: StateDep, provided: Annotated[str | None, Security(_api_key_header)]
) -> None:
    """401 unless the configured key was sent; open when no key is configured."""
    if state.api_key_digest is not None and not _matches(provided, state.api_key_digest):
        raise _refuse()


def require_read_key(
    state: StateDep, provided: Annotated[str | None, Security(_api_key_header)]
) -> None:
    """401 unless the read key or the admin key was sent; open when no read key is set."""
    expected = state.read_key_digest
    if expected is not None and not _matches(provided, expected, state.api_key_digest):
        raise _refuse()


ApiKeyDep = Depends(require_api_key)
"""Use as `dependencies=[ApiKeyDep]` on mutating routes."""
ReadKeyDep = Depends(require_read_key)
"""Use as `dependencies=[ReadKeyDep]` on the routers of reading routes."""
