"""The FastAPI application factory; `uvicorn --factory service.app:create_app` serves it.

Nothing is built at import time: `create_app(settings)` wires routes, error handlers and
middleware, and its lifespan opens the registry, the job backend (RQ when
`DEEPCOLLIDE_REDIS_URL` is set, in-process otherwise), the compute threads and the model
cache, and closes them in reverse order (queued predictions are finished first). A registry
or job backend passed to `create_app` is used instead of building one, and stays the caller's
to close.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import threading
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager

import anyio.to_thread
from fastapi import FastAPI
from fastapi_offline import FastAPIOffline

from deepcollide_core import __version__
from deepcollide_core.errors import DeepCollideError
from deepcollide_core.meshfiles import MAX_MESH_BYTES, use_mesh_dir
from deepcollide_core.predictor import Predictor, resolve_device
from deepcollide_core.registry import Registry
from service.batcher import BatcherPool
from service.deps import ServiceState, key_digest
from service.errors import error_responses, install_error_handlers
from service.jobs import InProcessJobBackend, JobBackend, RQJobBackend
from service.metrics import ServiceMetrics
from service.middleware import (
    BodyLimitMiddleware,
    ConcurrencyLimitMiddleware,
    InFlight,
    ResponseCounterMiddleware,
)
from service.model_cache import CacheKey, Evicted, ModelCache
from service.routes import ROUTERS
from service.settings import ServiceSettings

logger = logging.getLogger(__name__)

UNLIMITED_PATHS = frozenset({"/healthz", "/readyz", "/readyz/training", "/metrics"})
"""Answered even at the concurrency limit: a busy replica is alive, and says so."""


def _job_backend(settings: ServiceSettings) -> JobBackend:
    if settings.redis_url:
        return RQJobBackend(
            settings.redis_url,
            queue_name=settings.queue,
            policy=settings.job_policy,
            registry_root=settings.registry,
            gpu_min_train_rows=settings.gpu_min_train_rows,
        )
    return InProcessJobBackend(settings.registry, max_workers=1)


def _warm_up(state: ServiceState) -> None:
    """Load the newest models onto the default device (Predictor.load runs every bucket size
    once); a model that fails to load is skipped here and reported when it is asked for."""
    try:
        device = resolve_device(state.settings.device)
        newest = state.registry.list_models()[-state.settings.warm_models :]
        for manifest in newest:
            try:
                state.cache.get(manifest.model_id, device)
            except DeepCollideError as exc:
                logger.warning("warm-up skipped model %s: %s", manifest.model_id, exc)
    except (DeepCollideError, OSError) as exc:
        logger.warning("warm-up stopped: %s", exc)
    finally:
        state.warm.set()


def _unbind_on_evict(batchers: BatcherPool) -> Evicted:
    """A cache eviction hook that retires the evicted predictor's batcher (which holds it) on
    the running event loop, from whichever thread the cache evicts in."""
    loop = asyncio.get_running_loop()

    def unbind(key: CacheKey, predictor: Predictor) -> None:
        with contextlib.suppress(RuntimeError):  # the loop has closed: the app is gone
            for safety in (False, True):  # its default and its safety-level batcher
                loop.call_soon_threadsafe(batchers.discard, (*key, safety), predictor)

    return unbind


def create_app(
    settings: ServiceSettings | None = None,
    *,
    registry: Registry | None = None,
    jobs: JobBackend | None = None,
) -> FastAPI:
    """A new app; `settings` defaults to the `DEEPCOLLIDE_*` environment, `registry` and
    `jobs` to the ones the settings describe."""
    settings = settings if settings is not None else ServiceSettings()
    metrics = ServiceMetrics(settings.serving_latency_window)
    in_flight = InFlight()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        store = registry
        if store is None:
            store = await anyio.to_thread.run_sync(Registry, settings.registry)
        use_mesh_dir(store.meshes_dir)  # scenes in requests may name its uploaded meshes
        job_backend = jobs if jobs is not None else _job_backend(settings)
        executor = ThreadPoolExecutor(settings.compute_threads, thread_name_prefix="predict")
        batchers = BatcherPool()
        key, read_key = settings.api_key, settings.read_api_key
        state = ServiceState(
            settings=settings,
            registry=store,
            jobs=job_backend,
            cache=ModelCache(store, settings.model_cache_size, _unbind_on_evict(batchers)),
            metrics=metrics,
            executor=executor,
            batchers=batchers,
            in_flight=in_flight,
            api_key_digest=key_digest(key.get_secret_value()) if key is not None else None,
            read_key_digest=(
                key_digest(read_key.get_secret_value()) if read_key is not None else None
            ),
        )
        app.state.service = state
        if settings.warm_models:
            threading.Thread(target=_warm_up, args=(state,), name="warm-up", daemon=True).start()
        else:  # nothing to warm: ready at once, not after a thread has listed the registry
            state.warm.set()
        try:
            yield
        finally:
            await state.batchers.close()
            executor.shutdown(wait=True)
            if jobs is None:
                job_backend.close()

    # /docs and /redoc from assets the fastapi-offline package ships: they work offline.
    app = FastAPIOffline(
        title="DeepCollide",
        version=__version__,
        summary="Learned collision detection for robot arms: train per scene, predict in batches.",
        lifespan=lifespan,
        responses=error_responses(413),  # BodyLimitMiddleware guards every route
    )
    install_error_handlers(app, settings.retry_after_s)
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        path_limits={"/datasets": settings.max_dataset_bytes, "/meshes": MAX_MESH_BYTES},
    )
    app.add_middleware(
        ConcurrencyLimitMiddleware,
        max_requests=settings.max_concurrent_requests,
        retry_after_s=settings.retry_after_s,
        exempt=UNLIMITED_PATHS,
        in_flight=in_flight,
    )
    app.add_middleware(ResponseCounterMiddleware, metrics=metrics)  # outermost: sees every 413
    for router in ROUTERS:
        app.include_router(router)
    return app
