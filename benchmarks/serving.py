"""HTTP latency and throughput of the default model through uvicorn, beside PyBullet.

Starts `python -m service` (uvicorn, one process, default settings) on a free loopback port
over benchmarks/out/registry, serving the 30k-label default model of the paper's seed-0 21-DoF
scene (`deepcollide-links`, the model `benchmarks/edges.py` and `benchmarks/precision.py` train
for that row; trained here if missing). Clients are keep-alive httpx clients (the typed
`DeepCollideClient`) on the same machine. Two parts:

- latency, one client: `/predict` batch 1 as JSON and as `.npy`, and `/predict/segments` with
  one planner edge (1.5 rad from a free configuration, 0.05 rad, safety 0.995 (threshold 0.5
  with `--quick`), `earliest` off: a planner's "free?"), p50/p99 over the window; PyBullet on
  the same work (one configuration; the same edge point by point with early exit);
- throughput: JSON and `.npy` bodies, batches 64/1k/20k, 1/8/32 concurrent clients.

Results go to benchmarks/out/serving.json (rendered into docs/PERFORMANCE.md by
benchmarks/report.py).

    python benchmarks/serving.py            # every cell, ~4 min on 2 cores once the model exists
    python benchmarks/serving.py --quick    # a tiny model, fewer cells: a smoke run
"""

from __future__ import annotations

import argparse
import asyncio
import io
import json
import os
import statistics
import sys
import threading
import time
from collections.abc import Callable, MutableMapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from edges import RESOLUTION, planner_edges, pybullet_edge, request
from local_service import running_service
from report import machine

from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.simulation import CollisionWorld
from service.app import create_app
from service.client import DeepCollideClient
from service.settings import ServiceSettings

OUT = Path(__file__).parent / "out"
PYBULLET_ROWS = 2000
SAFETY = 0.995
NPY = "application/x-npy"
Call = Callable[[DeepCollideClient], int]
"""One request; returns how many items (configurations or edges) it answered."""


def predict_call(model_id: str, q: np.ndarray, binary: bool) -> Call:
    def call(client: DeepCollideClient) -> int:
        answer = client.predict(model_id, q, binary=binary)
        if answer.shape != (len(q),):
            raise AssertionError(f"{answer.shape} answers for {len(q)} rows")
        return len(q)

    return call


def segments_call(model_id: str, edges: np.ndarray, safety: float | None) -> Call:
    def call(client: DeepCollideClient) -> int:
        answer = client.check_segments(
            model_id, edges, RESOLUTION, safety=safety, earliest=False, binary=True
        )
        if answer.free.shape != (len(edges),):
            raise AssertionError(f"{answer.free.shape} answers for {len(edges)} edges")
        return len(edges)

    return call


def run_cell(url: str, call: Call, concurrency: int, seconds: float) -> dict[str, float]:
    """`concurrency` clients send `call` back to back for `seconds`; every answer is checked.

    Each client first sends one untimed request (connection, model load), then all start
    together; throughput is configurations answered over the timed wall-clock window.
    """
    latencies: list[float] = []
    answered: list[int] = []
    lock = threading.Lock()
    window: dict[str, float] = {}

    def open_window() -> None:  # runs once, when every client is warm, before any is released
        window["began"] = time.perf_counter()
        window["stop"] = window["began"] + seconds

    start = threading.Barrier(concurrency, action=open_window)
    errors: list[BaseException] = []

    def client_loop() -> None:
        with DeepCollideClient(url, timeout=120) as client:
            try:
                call(client)
                start.wait()
            except Exception as error:  # a failed warm-up breaks the barrier for everyone
                errors.append(error)
                start.abort()
                return
            while time.perf_counter() < window["stop"]:
                began = time.perf_counter()
                try:
                    items = call(client)
                except Exception as error:  # reported after the cell
                    errors.append(error)
                    return
                elapsed = time.perf_counter() - began
                with lock:
                    latencies.append(elapsed)
                    answered.append(items)

    threads = [threading.Thread(target=client_loop) for _ in range(concurrency)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if errors or not latencies:
        raise RuntimeError(f"{len(errors)} client errors, first: {errors[:1]!r}")
    wall = time.perf_counter() - window["began"]
    configs = sum(answered)
    ordered = sorted(latencies)
    return {
        "requests": len(latencies),
        "configs_per_s": configs / wall,
        "us_per_config": wall / configs * 1e6,
        "p50_ms": statistics.median(ordered) * 1e3,
        "p99_ms": ordered[min(len(ordered) - 1, int(0.99 * len(ordered)))] * 1e3,
    }


@dataclass(frozen=True)
class RawRequest:
    """One HTTP request as bytes, for timing the app without a socket or a client."""

    name: str
    path: str
    query: str
    content_type: str
    body: bytes


def npy_bytes(array: np.ndarray) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=False)
    return buffer.getvalue()


def in_process_ms(root: Path, requests: list[RawRequest], repeats: int = 2000) -> dict[str, float]:
    """Median ms per request through the whole ASGI app (middlewares, routing, decoding, the
    model, encoding) called directly on this event loop: the server's share of a round trip,
    the rest being uvicorn, the socket and the client."""
    app = create_app(ServiceSettings(registry=root, warm_models=0))  # warmed below, by the calls

    async def call(raw: RawRequest) -> int:
        headers = [(b"host", b"bench"), (b"content-type", raw.content_type.encode())]
        headers.append((b"content-length", str(len(raw.body)).encode()))
        scope = {
            "type": "http",
            "asgi": {"version": "3.0"},
            "http_version": "1.1",
            "method": "POST",
            "scheme": "http",
            "path": raw.path,
            "raw_path": raw.path.encode(),
            "query_string": raw.query.encode(),
            "root_path": "",
            "headers": headers,
            "client": ("127.0.0.1", 1),
            "server": ("127.0.0.1", 80),
        }
        messages = [{"type": "http.request", "body": raw.body, "more_body": False}]
        status: list[int] = []

        async def receive() -> dict[str, Any]:
            return messages.pop() if messages else {"type": "http.disconnect"}

        async def send(message: MutableMapping[str, Any]) -> None:
            if message["type"] == "http.response.start":
                status.append(message["status"])

        await app(scope, receive, send)
        return status[0]

    async def run() -> dict[str, float]:
        medians = {}
        async with app.router.lifespan_context(app):
            for raw in requests:
                for _ in range(100):  # warm: the model loaded, the compiled pass entered
                    if await call(raw) != 200:
                        raise RuntimeError(f"{raw.name}: HTTP error in process")
                seconds = []
                for _ in range(repeats):
                    began = time.perf_counter()
                    await call(raw)
                    seconds.append(time.perf_counter() - began)
                medians[raw.name] = statistics.median(seconds) * 1e3
        return medians

    return asyncio.run(run())


def cell_row(
    route: str, body: str, batch: int, clients: int, cell: dict[str, float]
) -> dict[str, Any]:
    return {"route": route, "body": body, "batch": batch, "clients": clients, **cell}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--batches", type=int, nargs="+", default=[64, 1000, 20000])
    parser.add_argument("--concurrency", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--bodies", nargs="+", choices=["json", "npy"], default=["json", "npy"])
    parser.add_argument("--seconds", type=float, default=3.0, help="per cell")
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args(argv)
    if args.quick:
        args.batches, args.concurrency, args.seconds = [64, 1000], [1, 8], 1.5
    # A client that waits at the start barrier longer than uvicorn's 5 s keep-alive (32 clients
    # of 20k-row JSON requests do) would find its connection closed as it sends.
    os.environ.setdefault("DEEPCOLLIDE_KEEP_ALIVE_S", "120")
    root = OUT / ("registry-quick" if args.quick else "registry")
    model_id = run_training(request(args.quick, None), Registry(root))
    predictor = Predictor.load(Registry(root), model_id)
    assert predictor.scene is not None
    rng = np.random.default_rng(7)
    with CollisionWorld(predictor.scene) as world:
        exact_rows = rng.uniform(predictor.lower, predictor.upper, (PYBULLET_ROWS, predictor.dof))
        pybullet_us = world.seconds_per_configuration(exact_rows) * 1e6
        edges = planner_edges(world, 200, seed=3)
        began = time.perf_counter()
        for edge in edges:
            pybullet_edge(world, edge)
        pybullet_edge_us = (time.perf_counter() - began) / len(edges) * 1e6
    safety = None if args.quick else SAFETY  # the quick model's calibration certifies none
    one = rng.uniform(predictor.lower, predictor.upper, (1, predictor.dof))
    latency = [
        ("/predict", "json", predict_call(model_id, one, False), pybullet_us),
        ("/predict", "npy", predict_call(model_id, one, True), pybullet_us),
        ("/predict/segments", "npy", segments_call(model_id, edges[:1], safety), pybullet_edge_us),
    ]
    segment_query = f"model_id={model_id}&resolution={RESOLUTION}&earliest=false"
    if safety is not None:
        segment_query += f"&safety={safety}"
    raw = [
        RawRequest(
            "/predict json",
            "/predict",
            "",
            "application/json",
            json.dumps({"model_id": model_id, "configurations": one.tolist()}).encode(),
        ),
        RawRequest("/predict npy", "/predict", f"model_id={model_id}", NPY, npy_bytes(one)),
        RawRequest(
            "/predict/segments npy", "/predict/segments", segment_query, NPY, npy_bytes(edges[:1])
        ),
    ]
    in_process = in_process_ms(root, raw)
    for name, ms in in_process.items():
        print(f"{name} batch 1 in process (no socket, no client): {ms:.3f} ms", flush=True)
    rows = []
    with running_service(root, quiet=True) as url:
        for route, body, call, exact_us in latency:
            cell = run_cell(url, call, 1, args.seconds)
            rows.append(cell_row(route, body, 1, 1, cell) | {"pybullet_us": exact_us})
            print(f"{route} {body} batch 1: p50 {cell['p50_ms']:.3f} ms", flush=True)
        for binary in [body == "npy" for body in args.bodies]:
            for batch in args.batches:
                q = rng.uniform(predictor.lower, predictor.upper, (batch, predictor.dof))
                for concurrency in args.concurrency:
                    cell = run_cell(
                        url, predict_call(model_id, q, binary), concurrency, args.seconds
                    )
                    body = "npy" if binary else "json"
                    rows.append(cell_row("/predict", body, batch, concurrency, cell))
                    print(
                        f"{body:>4} batch {batch:>6} × {concurrency:>2} clients: "
                        f"{cell['us_per_config']:8.2f} µs/config, p50 {cell['p50_ms']:.1f} ms",
                        flush=True,
                    )
    results = {
        "command": "python benchmarks/serving.py" + (" --quick" if args.quick else ""),
        "machine": machine(),
        "model": f"{model_id} (deepcollide-links, 30k labels, seed-0 21-DoF scene)",
        "pybullet_us_per_config": pybullet_us,
        "pybullet_us_per_edge": pybullet_edge_us,
        "seconds_per_cell": args.seconds,
        "in_process_ms": in_process,
        "cells": rows,
    }
    OUT.mkdir(exist_ok=True)
    out = OUT / ("serving-quick.json" if args.quick else "serving.json")
    out.write_text(json.dumps(results, indent=1))
    for row in rows:
        exact = row.get("pybullet_us", pybullet_us)
        print(
            f"{row['route']:>18} {row['body']:>4} batch {row['batch']:>6} × {row['clients']:>2}: "
            f"p50 {row['p50_ms']:.3f} ms, p99 {row['p99_ms']:.3f} ms, "
            f"{row['us_per_config']:.2f} µs/item, ×{exact / row['us_per_config']:.1f} PyBullet"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
