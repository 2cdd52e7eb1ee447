"""A planner's unit of work, timed: edges and small batches, beside PyBullet on the same work.

On the paper's seed-0 21-DoF scene (3 Kuka arms, 25 obstacles) with the 30k-label default
kind (`deepcollide-links`, trained here once and kept in benchmarks/out/registry, the model
`benchmarks/precision.py` trains for that row), one thread, public API only:

- one edge: `Predictor.check_segments(edge[None], 0.05, …)` on 1.5 rad straight segments
  from configurations PyBullet calls free toward random targets (largest joint move 1.5 rad,
  31 points at 0.05 rad), median over the edges: "free?" (`earliest=False`, what a
  planner's `checkMotion` asks: the first colliding point found ends the edge) at threshold
  0.5 and at the certified safety level 0.995, and "first collision" (`earliest=True`: the
  smallest colliding fraction, as `/predict/segments` reports by default); PyBullet on the
  same edges one point at a time from the start, stopping at the first collision (what an
  exact checker with early exit does);
- 64 such edges in one call, per edge (PyBullet: its mean over the same 64 edges);
- `predict_proba` at batch 1, 20 and 5 000, per configuration, against PyBullet one
  configuration at a time on the same rows.

With `--widths 128 64` the same row is trained with narrower pair networks and every width is
timed in the same run, with its test-split accuracy and its TPR/TNR at the certified safety
level (its manifest): the trade between the networks' arithmetic and the free space kept.

Every ratio is PyBullet's time over ours in the same run. Results go to
benchmarks/out/edges.json (rendered into docs/PERFORMANCE.md by benchmarks/report.py).

    python benchmarks/edges.py                  # ~6 min on 2 cores (training ~5 min the first time)
    python benchmarks/edges.py --widths 128 64  # + ~4 min a width
    python benchmarks/edges.py --quick          # a smoke run: a tiny model, 64 edges
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from precision import requests
from report import machine

from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.segments import interpolate
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import LinksParams, TrainingRequest

OUT = Path(__file__).parent / "out"
SAFETY = 0.995
DEFAULT_HIDDEN: int = LinksParams.model_fields["hidden"].default
"""The links kind's default pair-network width."""
EDGE_RAD = 1.5
RESOLUTION = 0.05


def request(quick: bool, hidden: int | None) -> TrainingRequest:
    """precision.py's 30k row on seed 0 (`hidden`: its variant with pair networks that wide),
    or a tiny one-epoch model for a smoke run."""
    if quick:
        params: dict[str, Any] = {"epochs": 1} | ({} if hidden is None else {"hidden": hidden})
        return TrainingRequest.model_validate(
            {
                "scene": {"generate": {"robots": 3, "obstacles": 25, "seed": 0}},
                "dataset": {"train": 3_000, "test": 500, "calibration": 2_000, "seed": 0},
                "model": {"kind": "deepcollide-links", "params": params},
            }
        )
    suffix = "" if hidden is None else f", hidden {hidden}"
    widths = () if hidden is None else (hidden,)
    return requests(0, hidden=widths)[f"deepcollide-links, 30k labels{suffix}"]


def planner_edges(world: CollisionWorld, count: int, seed: int) -> np.ndarray:
    """Edges (count, 2, dof) from free configurations toward targets 1.5 rad away."""
    rng = np.random.default_rng(seed)
    starts: list[np.ndarray] = []
    while len(starts) < count:
        q = rng.uniform(world.lower, world.upper, (4 * count, world.dof))
        starts.extend(q[~world.label(q).collision.astype(bool)])
    start = np.array(starts[:count])
    direction = rng.normal(size=start.shape)
    direction *= EDGE_RAD / np.abs(direction).max(axis=1, keepdims=True)
    end = np.clip(start + direction, world.lower, world.upper)
    return np.stack([start, end], axis=1)


def pybullet_edge(world: CollisionWorld, edge: np.ndarray) -> bool:
    """Free? One point at a time from the start, stopping at the first collision."""
    points = interpolate(edge[None], RESOLUTION).q
    return not any(world.label(q[None]).collision[0] for q in points)


def best_seconds(call: Callable[[], Any], repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        began = time.perf_counter()
        call()
        best = min(best, time.perf_counter() - began)
    return best


def edge_rows(
    predictor: Predictor, world: CollisionWorld, edges: np.ndarray
) -> list[dict[str, Any]]:
    """One edge per call (median over the edges) and 64 per call (per edge), against
    PyBullet's early exit on the same edges."""
    exact = [best_seconds(partial(pybullet_edge, world, e), 1) for e in edges]
    batches = [edges[i : i + 64] for i in range(0, len(edges) - 63, 64)]
    exact_batches = [sum(exact[i : i + 64]) / 64 for i in range(0, len(edges) - 63, 64)]
    rows = []
    for label, options in (
        ("free?, threshold 0.5", {"earliest": False}),
        ("free?, safety 0.995", {"earliest": False, "safety": 0.995}),
        ("first collision, safety 0.995", {"earliest": True, "safety": 0.995}),
    ):

        def check(segments: np.ndarray, options: dict[str, Any] = options) -> Any:
            return predictor.check_segments(segments, RESOLUTION, **options)

        check(edges[:2])  # compiled and warm
        one = [best_seconds(partial(check, e[None]), 3) for e in edges]
        rows.append(row(f"one edge, {label}", statistics.median(one), statistics.median(exact)))
        if batches:
            many = statistics.median([best_seconds(partial(check, b), 3) / 64 for b in batches])
            rows.append(
                row(f"64 edges per call, per edge, {label}", many, statistics.median(exact_batches))
            )
    return rows


def batch_rows(predictor: Predictor, world: CollisionWorld) -> list[dict[str, Any]]:
    """`predict_proba` per configuration at batch 1, 20 and 5 000 against PyBullet one
    configuration at a time on the same rows."""
    q = np.random.default_rng(1).uniform(predictor.lower, predictor.upper, (5_000, predictor.dof))
    q = q.astype(np.float32)
    exact = statistics.median([best_seconds(partial(world.label, r[None]), 1) for r in q[:300]])
    rows = []
    for batch in (1, 20, 5_000):
        chunks = [q[i : i + batch] for i in range(0, min(len(q), 300 * batch), batch)]
        seconds = statistics.median(
            [best_seconds(partial(predictor.predict_proba, c), 3) for c in chunks]
        )
        rows.append(row(f"predict_proba, batch {batch}, per configuration", seconds / batch, exact))
    return rows


def rejected_row(predictor: Predictor, world: CollisionWorld, edges: np.ndarray) -> dict[str, Any]:
    """How many of the edges the certified level rejects, and how many PyBullet does."""
    answer = predictor.check_segments(edges, RESOLUTION, safety=0.995, earliest=False)
    exact = sum(not pybullet_edge(world, edge) for edge in edges)
    return {
        "call": "edges rejected at safety 0.995 / by PyBullet",
        "ours_us": int((~answer.free).sum()),
        "pybullet_us": int(exact),
        "ratio": None,
    }


def row(call: str, ours: float, exact: float) -> dict[str, Any]:
    return {"call": call, "ours_us": ours * 1e6, "pybullet_us": exact * 1e6, "ratio": exact / ours}


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| call | ours µs | PyBullet µs | ratio |", "|---|---|---|---|"]
    for r in rows:
        if r["ratio"] is None:
            lines.append(f"| {r['call']} | {r['ours_us']} | {r['pybullet_us']} | |")
        else:
            lines.append(
                f"| {r['call']} | {r['ours_us']:.1f} | {r['pybullet_us']:.1f} | ×{r['ratio']:.1f} |"
            )
    return "\n".join(lines)


def quality(registry: Registry, model_id: str) -> dict[str, Any]:
    """The model's test-split accuracy and its TPR/TNR at the certified safety level (its
    manifest: evaluated at training, on the 5 000 test rows)."""
    evaluation = registry.get_manifest(model_id).evaluation.model_dump()
    point = next(p for p in evaluation["operating_points"] if p["target_tpr"] == SAFETY)
    test = point.get("test") or {}
    return {"accuracy": evaluation["accuracy"], "tpr_at_safety": test.get("tpr")} | {
        "tnr_at_safety": test.get("tnr")
    }


def measure(
    registry: Registry, model_id: str, world: CollisionWorld, edges: np.ndarray
) -> list[dict[str, Any]]:
    predictor = Predictor.load(registry, model_id)
    rows = edge_rows(predictor, world, edges)
    return rows + batch_rows(predictor, world) + [rejected_row(predictor, world, edges)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny model, 64 edges")
    parser.add_argument("--edges", type=int, default=300)
    parser.add_argument(
        "--widths",
        type=int,
        nargs="*",
        default=[],
        help="also the same row with pair networks this wide (the default is 256), timed in "
        "the same run: the width trade",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    registry = Registry(OUT / ("registry-quick" if args.quick else "registry"))
    model_id = run_training(request(args.quick, None), registry)
    wider = {width: run_training(request(args.quick, width), registry) for width in args.widths}
    predictor = Predictor.load(registry, model_id)
    assert predictor.scene is not None
    with CollisionWorld(predictor.scene) as world:
        edges = planner_edges(world, 64 if args.quick else args.edges, seed=0)
        rows = measure(registry, model_id, world, edges)
        widths: list[dict[str, Any]] = [
            {"hidden": DEFAULT_HIDDEN, "model_id": model_id, "rows": rows}
        ]
        for width, other in wider.items():
            widths.append({"hidden": width, "model_id": other})
            widths[-1]["rows"] = measure(registry, other, world, edges)
    for entry in widths:
        entry |= quality(registry, entry["model_id"])
    print(f"model {model_id}, {len(edges)} edges, one thread, CPU: {machine()['cpu']}")
    print(table(rows))
    for entry in widths[1:]:
        print(f"\nhidden {entry['hidden']} ({entry['model_id']}):")
        print(table(entry["rows"]))
    out = OUT / ("edges-quick.json" if args.quick else "edges.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    command = " ".join(
        ["python benchmarks/edges.py", *(argv if argv is not None else sys.argv[1:])]
    )
    results = {"command": command, "machine": machine(), "model_id": model_id}
    results |= {"edges": len(edges), "rows": rows, "widths": widths}
    out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
