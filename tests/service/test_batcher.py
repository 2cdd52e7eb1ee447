"""The micro-batcher with a real numpy function: coalescing, splitting, bounds, failures."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable, Coroutine
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.batcher import BatcherClosed, BatcherFull, BatcherPool, MicroBatcher
from tests.helpers import submit_staggered

T = TypeVar("T")


def score(q: np.ndarray) -> np.ndarray:
    """Row-wise and elementwise (no BLAS: bitwise equal whatever the batch), order-sensitive."""
    return np.tanh(q[:, 0] - 2.0 * q[:, 1] + 0.5 * q[:, 2])


class Recorder:
    """Wraps `score`, remembering each batch's size (called from the worker thread)."""

    def __init__(self, gate: threading.Event | None = None) -> None:
        self.sizes: list[int] = []
        self.gate = gate

    def __call__(self, q: np.ndarray) -> np.ndarray:
        if self.gate is not None:
            assert self.gate.wait(10), "test gate never opened"
        self.sizes.append(len(q))
        return score(q)


def run(main: Callable[[ThreadPoolExecutor], Coroutine[None, None, T]]) -> T:
    with ThreadPoolExecutor(1) as executor:
        return asyncio.run(main(executor))


class Passes(list[tuple[int, int]]):
    """(requests, configurations) of each forward pass: the batcher's `on_batch`."""

    def __call__(self, requests: int, configurations: int, _seconds: float) -> None:
        self.append((requests, configurations))


def make_batcher(
    fn: Callable[[np.ndarray], np.ndarray],
    executor: ThreadPoolExecutor,
    batch: int,
    wait: float,
    queue: int = 10,
    inline: int = 0,
    on_batch: Callable[[int, int, float], None] | None = None,
) -> MicroBatcher:
    """A batcher of at most `batch` configurations a pass, waiting `wait` s for company, with
    `queue` requests waiting at most and requests of up to `inline` configurations answered
    inline when nothing waits."""
    return MicroBatcher(
        fn,
        executor=executor,
        max_batch_configurations=batch,
        max_wait_s=wait,
        max_queue_requests=queue,
        max_inline_configurations=inline,
        on_batch=on_batch,
    )


def rows(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, 3)).astype(np.float32)


def test_concurrent_requests_share_one_pass_and_get_their_own_rows() -> None:
    recorder = Recorder()
    observed = Passes()
    inputs = [rows(n, seed) for seed, n in enumerate([1, 4, 2, 7, 3])]

    async def main(executor: ThreadPoolExecutor) -> list[np.ndarray]:
        batcher = make_batcher(recorder, executor, 1000, 0.2, queue=100, on_batch=observed)
        results = await asyncio.gather(*(batcher.submit(q) for q in inputs))
        await batcher.close()
        assert all(r.batch_requests == 5 for r in results)
        return [r.values for r in results]

    answers = run(main)
    assert recorder.sizes == [17]
    assert observed == [(5, 17)]
    for q, answer in zip(inputs, answers, strict=True):
        np.testing.assert_array_equal(answer, score(q))


def test_batches_stop_at_the_configuration_cap_and_big_requests_run_alone() -> None:
    recorder = Recorder()
    inputs = [rows(3, 0), rows(3, 1), rows(3, 2), rows(10, 3), rows(3, 4)]

    async def main(executor: ThreadPoolExecutor) -> list[np.ndarray]:
        batcher = make_batcher(recorder, executor, 7, 0.2, queue=100)
        results = await asyncio.gather(*(batcher.submit(q) for q in inputs))
        await batcher.close()
        return [r.values for r in results]

    answers = run(main)
    assert recorder.sizes == [6, 3, 10, 3]
    for q, answer in zip(inputs, answers, strict=True):
        np.testing.assert_array_equal(answer, score(q))


def test_a_full_batch_does_not_wait_for_the_deadline() -> None:
    async def main(executor: ThreadPoolExecutor) -> float:
        batcher = make_batcher(score, executor, 4, 30.0)
        started = time.perf_counter()
        await batcher.submit(rows(4, 0))
        elapsed = time.perf_counter() - started
        await batcher.close()
        return elapsed

    assert run(main) < 5.0


def test_a_full_queue_is_refused_and_later_requests_succeed() -> None:
    gate = threading.Event()
    recorder = Recorder(gate)

    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(recorder, executor, 1, 0.0, queue=2)
        first = asyncio.ensure_future(batcher.submit(rows(1, 0)))
        await asyncio.sleep(0)  # let it enqueue
        while batcher.queued:  # the first request leaves the queue and blocks at the gate
            await asyncio.sleep(0.001)
        waiting = [asyncio.ensure_future(batcher.submit(rows(1, i))) for i in (1, 2)]
        await asyncio.sleep(0.01)
        assert batcher.queued == 2
        with pytest.raises(BatcherFull):
            await batcher.submit(rows(1, 3))
        gate.set()
        await asyncio.gather(first, *waiting)
        again = await batcher.submit(rows(1, 4))
        np.testing.assert_array_equal(again.values, score(rows(1, 4)))
        await batcher.close()

    run(main)
    assert recorder.sizes == [1, 1, 1, 1]


class FailsOnce:
    """A forward pass whose first call raises (a device falling over) and whose later calls
    score; `calls` holds each call's row count."""

    def __init__(self) -> None:
        self.calls: list[int] = []

    def __call__(self, q: np.ndarray) -> np.ndarray:
        self.calls.append(len(q))
        if len(self.calls) == 1:
            raise RuntimeError("device fell over")
        return score(q)


def test_a_failing_pass_fails_only_its_own_batch() -> None:
    flaky = FailsOnce()

    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(flaky, executor, 100, 0.05)
        failed = await asyncio.gather(
            batcher.submit(rows(2, 0)), batcher.submit(rows(2, 1)), return_exceptions=True
        )
        assert all(isinstance(f, RuntimeError) for f in failed)
        ok = await batcher.submit(rows(2, 2))
        np.testing.assert_array_equal(ok.values, score(rows(2, 2)))
        await batcher.close()

    run(main)
    assert flaky.calls == [4, 2]


def test_close_finishes_queued_requests_then_refuses() -> None:
    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(score, executor, 2, 10.0)
        pending = [asyncio.ensure_future(batcher.submit(rows(1, i))) for i in range(5)]
        await asyncio.sleep(0)
        await batcher.close()
        for i, task in enumerate(pending):
            np.testing.assert_array_equal(task.result().values, score(rows(1, i)))
        with pytest.raises(BatcherClosed):
            await batcher.submit(rows(1, 0))

    run(main)


def test_a_caller_that_goes_away_does_not_disturb_the_others() -> None:
    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(score, executor, 100, 0.05)
        leaving = asyncio.ensure_future(batcher.submit(rows(3, 0)))
        staying = asyncio.ensure_future(batcher.submit(rows(2, 1)))
        await asyncio.sleep(0)
        leaving.cancel()
        result = await staying
        np.testing.assert_array_equal(result.values, score(rows(2, 1)))
        await batcher.close()

    run(main)


def test_pool_creates_once_per_key_and_owner_and_removes_by_predicate() -> None:
    async def main(executor: ThreadPoolExecutor) -> None:
        pool = BatcherPool()
        created: list[str] = []
        owner, reloaded = object(), object()

        def factory(name: str) -> Callable[[], MicroBatcher]:
            def make() -> MicroBatcher:
                created.append(name)
                return make_batcher(score, executor, 10, 0.0)

            return make

        a = pool.get(("m-a", "cpu"), owner, factory("a"))
        assert pool.get(("m-a", "cpu"), owner, factory("again")) is a
        b = pool.get(("m-b", "cpu"), owner, factory("b"))
        await pool.remove(lambda key: isinstance(key, tuple) and key[0] == "m-a")
        with pytest.raises(BatcherClosed):
            await a.submit(rows(1, 0))
        assert (await b.submit(rows(1, 0))).values.shape == (1,)
        # A reloaded owner gets a new batcher; the old one is retired after draining.
        c = pool.get(("m-b", "cpu"), reloaded, factory("c"))
        assert c is not b
        pool.discard(("m-b", "cpu"), owner)  # no longer b's key: nothing happens
        assert pool.get(("m-b", "cpu"), reloaded, factory("again")) is c
        pool.discard(("m-b", "cpu"), reloaded)
        assert pool.get(("m-b", "cpu"), reloaded, factory("d")) is not c
        await pool.close()
        for retired in (b, c):
            with pytest.raises(BatcherClosed):
                await retired.submit(rows(1, 0))
        assert created == ["a", "b", "c", "d"]

    run(main)


@settings(max_examples=25, deadline=None)
@given(
    sizes=st.lists(st.integers(1, 9), min_size=1, max_size=12),
    delays=st.lists(st.sampled_from([0.0, 0.0, 0.001, 0.003]), min_size=12, max_size=12),
    cap=st.integers(1, 20),
)
def test_any_arrival_order_answers_each_request_with_its_own_rows(
    sizes: list[int], delays: list[float], cap: int
) -> None:
    inputs = [rows(n, seed) for seed, n in enumerate(sizes)]

    async def main(executor: ThreadPoolExecutor) -> list[np.ndarray]:
        batcher = make_batcher(score, executor, cap, 0.002, queue=100)
        return await submit_staggered(batcher, inputs, delays)

    for q, answer in zip(inputs, run(main), strict=True):
        assert answer.shape == (len(q),)
        np.testing.assert_array_equal(answer, score(q))


class ThreadRecorder(Recorder):
    """A `Recorder` that also remembers which thread ran each batch."""

    def __init__(self) -> None:
        super().__init__()
        self.threads: list[threading.Thread] = []

    def __call__(self, q: np.ndarray) -> np.ndarray:
        self.threads.append(threading.current_thread())
        return super().__call__(q)


def test_a_small_request_alone_is_answered_inline_as_a_batch_of_its_own() -> None:
    recorder = ThreadRecorder()
    observed = Passes()
    q = rows(3, 0)

    async def main(executor: ThreadPoolExecutor) -> None:
        # a batched request would wait 30 s for company
        batcher = make_batcher(recorder, executor, 100, 30.0, inline=3, on_batch=observed)
        result = await batcher.submit(q, alone=True)
        np.testing.assert_array_equal(result.values, score(q))
        assert (result.queue_wait_s, result.batch_requests, result.batch_configurations) == (
            0.0,
            1,
            3,
        )
        assert result.compute_s > 0
        await batcher.close()

    run(main)
    assert recorder.threads == [threading.current_thread()]  # the loop's thread: no hop
    assert observed == [(1, 3)]


def test_inline_needs_the_caller_alone_a_small_request_and_an_idle_batcher() -> None:
    """Too large, not alone, or arriving while a batch waits for company or computes: the
    request joins the batcher and its pass runs in the executor."""
    gate = threading.Event()
    recorder = ThreadRecorder()
    recorder.gate = gate

    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(recorder, executor, 100, 0.0, inline=3)
        gate.set()
        await batcher.submit(rows(4, 0), alone=True)  # over the inline cap
        await batcher.submit(rows(1, 1), alone=False)  # others are in flight
        gate.clear()
        computing = asyncio.ensure_future(batcher.submit(rows(1, 2)))
        while batcher.queued or not recorder.threads[2:]:  # its pass is in the executor
            await asyncio.sleep(0.001)
        behind = asyncio.ensure_future(batcher.submit(rows(1, 3), alone=True))
        await asyncio.sleep(0.01)
        assert not behind.done()  # queued behind the running pass, not answered inline
        gate.set()
        np.testing.assert_array_equal((await behind).values, score(rows(1, 3)))
        await computing
        await batcher.close()

    run(main)
    assert recorder.sizes == [4, 1, 1, 1]
    assert threading.current_thread() not in recorder.threads


def test_an_inline_failure_is_the_callers_and_the_batcher_goes_on() -> None:
    flaky = FailsOnce()

    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(flaky, executor, 100, 0.0, inline=10)
        with pytest.raises(RuntimeError, match="fell over"):
            await batcher.submit(rows(2, 0), alone=True)
        ok = await batcher.submit(rows(2, 1), alone=True)
        np.testing.assert_array_equal(ok.values, score(rows(2, 1)))
        await batcher.close()
        with pytest.raises(BatcherClosed):
            await batcher.submit(rows(1, 0), alone=True)

    run(main)
    assert flaky.calls == [2, 2]


def test_a_request_alone_joins_a_batch_that_waits_for_company() -> None:
    recorder = ThreadRecorder()

    async def main(executor: ThreadPoolExecutor) -> None:
        batcher = make_batcher(recorder, executor, 100, 0.2, inline=10)
        waiting = asyncio.ensure_future(batcher.submit(rows(1, 0)))
        await asyncio.sleep(0)  # queued: its batch is open
        joined = await batcher.submit(rows(2, 1), alone=True)
        assert joined.batch_requests == (await waiting).batch_requests == 2
        await batcher.close()

    run(main)
    assert recorder.sizes == [3]


def test_a_request_alone_too_large_for_inline_opens_a_batch_that_waits_for_nobody() -> None:
    recorder = ThreadRecorder()

    async def main(executor: ThreadPoolExecutor) -> float:
        batcher = make_batcher(recorder, executor, 100, 30.0, inline=1)
        started = time.perf_counter()
        result = await batcher.submit(rows(2, 0), alone=True)
        elapsed = time.perf_counter() - started
        assert result.batch_requests == 1
        await batcher.close()
        return elapsed

    assert run(main) < 5.0  # not the 30 s a batch waits for company
    assert recorder.sizes == [2]
    assert threading.current_thread() not in recorder.threads  # in the executor
