"""Asyncio micro-batching: concurrent predict requests share one forward pass.

One `MicroBatcher` per (model, device). Requests arrive already validated (a bad request is
rejected before it can join, so it cannot fail anyone else's batch). The first request of a
batch waits at most `max_wait_s` for company; the batch closes earlier once it holds
`max_batch_configurations`. The forward pass runs in a worker thread, so the event loop keeps
accepting requests meanwhile, and each caller gets back exactly the rows of its own input.

A request that its caller knows to be alone (no other request in flight) has nobody to wait
for: its batch starts at once. If it is small and finds the batcher idle it is computed on the
event loop itself, without the thread hop either (together, most of a batch-1 answer's time);
its metrics are those of a batch of one that waited for nothing.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections import deque
from collections.abc import Callable, Hashable
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np

BatchFn = Callable[[np.ndarray], np.ndarray]
"""(n, dof) float32 → (n,) results, run in a worker thread."""


class BatcherFull(Exception):
    """The waiting queue is at its bound: the caller should retry later (HTTP 503)."""


class BatcherClosed(Exception):
    """The batcher is shutting down (the model was deleted or the app is stopping)."""


@dataclass(frozen=True)
class BatchResult:
    """One request's share of a batch, with the timings the metrics need."""

    values: np.ndarray
    queue_wait_s: float
    compute_s: float
    batch_requests: int
    batch_configurations: int


BatchObserver = Callable[[int, int, float], None]
"""Called once per forward pass with (requests, configurations, compute seconds)."""


@dataclass
class _Pending:
    q: np.ndarray
    future: asyncio.Future[BatchResult]
    enqueued_at: float
    alone: bool
    """Its caller was alone: a batch it opens waits for nobody."""


class MicroBatcher:
    """Coalesces `submit` calls into batched calls of `fn`; create and use inside one loop."""

    def __init__(
        self,
        fn: BatchFn,
        *,
        executor: Executor,
        max_batch_configurations: int,
        max_wait_s: float,
        max_queue_requests: int,
        max_inline_configurations: int = 0,
        on_batch: BatchObserver | None = None,
    ) -> None:
        self._fn = fn
        self._executor = executor
        self._max_batch = max_batch_configurations
        self._max_wait_s = max_wait_s
        self._max_queue = max_queue_requests
        self._max_inline = max_inline_configurations
        self._on_batch = on_batch
        self._pending: deque[_Pending] = deque()
        self._pending_configurations = 0
        self._computing = False
        self._wakeup = asyncio.Event()
        self._closing = False
        self._task = asyncio.get_running_loop().create_task(self._run())

    @property
    def queued(self) -> int:
        """Requests waiting for a batch (not counting the one being computed)."""
        return len(self._pending)

    async def submit(self, q: np.ndarray, *, alone: bool = False) -> BatchResult:
        """Queue `q` (n, dof) for the next batch and wait for its n results; when the caller
        is `alone`, that batch starts without waiting, or with the batcher idle and n at most
        the inline cap, `q` is computed here and now."""
        if self._closing:
            raise BatcherClosed("the model is being unloaded")
        if alone and len(q) <= self._max_inline and not (self._pending or self._computing):
            return self._inline(q)
        if len(self._pending) >= self._max_queue:
            raise BatcherFull(f"{len(self._pending)} requests already waiting for this model")
        future: asyncio.Future[BatchResult] = asyncio.get_running_loop().create_future()
        self._pending.append(_Pending(q, future, time.perf_counter(), alone))
        self._pending_configurations += len(q)
        self._wakeup.set()
        return await future

    async def close(self) -> None:
        """Finish every queued request, then stop the loop task."""
        self._closing = True
        self._wakeup.set()
        await self._task

    async def _run(self) -> None:
        while True:
            while not self._pending:
                if self._closing:
                    return
                self._wakeup.clear()
                await self._wakeup.wait()
            await self._wait_for_company()
            await self._compute(self._take_batch())

    async def _wait_for_company(self) -> None:
        """Hold the batch open until it is full or its oldest request has waited long enough
        (at once for a request that came alone)."""
        if self._pending[0].alone:
            return
        deadline = self._pending[0].enqueued_at + self._max_wait_s
        while self._pending_configurations < self._max_batch and not self._closing:
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return
            self._wakeup.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wakeup.wait(), remaining)

    def _take_batch(self) -> list[_Pending]:
        """Oldest requests up to the configuration cap; always at least one."""
        batch = [self._pending.popleft()]
        total = len(batch[0].q)
        while self._pending and total + len(self._pending[0].q) <= self._max_batch:
            item = self._pending.popleft()
            batch.append(item)
            total += len(item.q)
        self._pending_configurations -= total
        return batch

    def _inline(self, q: np.ndarray) -> BatchResult:
        """`q` as a batch of its own, on the calling thread (the model's error raises here)."""
        started = time.perf_counter()
        values = self._fn(q)
        compute_s = time.perf_counter() - started
        self._observe(1, len(q), compute_s)
        return BatchResult(values, 0.0, compute_s, batch_requests=1, batch_configurations=len(q))

    def _observe(self, requests: int, configurations: int, compute_s: float) -> None:
        if self._on_batch is not None:
            self._on_batch(requests, configurations, compute_s)

    async def _compute(self, batch: list[_Pending]) -> None:
        started = time.perf_counter()
        stacked = batch[0].q if len(batch) == 1 else np.concatenate([item.q for item in batch])
        loop = asyncio.get_running_loop()
        self._computing = True
        try:
            values = await loop.run_in_executor(self._executor, self._fn, stacked)
        except Exception as exc:  # the model failed: every request of this batch gets the error
            for item in batch:
                if not item.future.done():
                    item.future.set_exception(exc)
            return
        finally:
            self._computing = False
        compute_s = time.perf_counter() - started
        self._observe(len(batch), len(stacked), compute_s)
        offset = 0
        for item in batch:
            n = len(item.q)
            if not item.future.done():  # a caller that went away has a cancelled future
                item.future.set_result(
                    BatchResult(
                        values=values[offset : offset + n],
                        queue_wait_s=started - item.enqueued_at,
                        compute_s=compute_s,
                        batch_requests=len(batch),
                        batch_configurations=len(stacked),
                    )
                )
            offset += n


BatcherFactory = Callable[[], MicroBatcher]


class BatcherPool:
    """The live batchers by key ((model id, device, safety)), each bound to the owner whose forward
    pass it runs (a predictor): asked for with another owner — the model was reloaded — the
    old batcher is retired and a new one bound. Use inside one event loop."""

    def __init__(self) -> None:
        self._batchers: dict[Hashable, tuple[object, MicroBatcher]] = {}
        self._retiring: set[asyncio.Task[None]] = set()

    def get(self, key: Hashable, owner: object, factory: BatcherFactory) -> MicroBatcher:
        entry = self._batchers.get(key)
        if entry is None or entry[0] is not owner:
            if entry is not None:
                self._retire(entry[1])
            entry = self._batchers[key] = (owner, factory())
        return entry[1]

    def discard(self, key: Hashable, owner: object) -> None:
        """Forget `key`'s batcher if `owner` still holds it (the owner was unloaded); it
        finishes its queued requests in the background."""
        entry = self._batchers.get(key)
        if entry is not None and entry[0] is owner:
            del self._batchers[key]
            self._retire(entry[1])

    def _retire(self, batcher: MicroBatcher) -> None:
        task = asyncio.get_running_loop().create_task(batcher.close())
        self._retiring.add(task)
        task.add_done_callback(self._retiring.discard)

    async def remove(self, predicate: Callable[[Hashable], bool]) -> None:
        """Close (after draining) and forget every batcher whose key matches."""
        keys = [key for key in self._batchers if predicate(key)]
        batchers = [self._batchers.pop(key)[1] for key in keys]
        await asyncio.gather(*(batcher.close() for batcher in batchers))

    async def close(self) -> None:
        await self.remove(lambda _key: True)
        await asyncio.gather(*self._retiring)
