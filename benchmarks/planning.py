"""Planning benchmark: our RRT-Connect on the paper's scenes, PyBullet or a model as its checker.

A checker is judged by the planner that uses it (../shared/reference/peers.md §2): a planner
hunts for what the checker calls free, and asks about short chains of edges. Per seed (3 Kukas,
25 obstacles, 21 DoF), `--queries` start/goal pairs, both collision-free by PyBullet and at
least `MIN_DISTANCE` rad apart (Euclidean, joint space), are planned by
`deepcollide_core.planning.rrt_connect` (step 1.5 rad Euclidean) with every oracle, each query
with the same RRT seed and a `--budget` of CPU seconds:

- `pybullet`: exact, early exit: each edge's points (`segments.interpolate` at
  `EDGE_RESOLUTION`, the points the model's segment check answers) are labelled one at a time,
  in order, and the first collision ends the call;
- `model@0.5`, `model@safety` (the certified 0.995 operating point), `model+verify` (threshold
  0.5, PyBullet re-checks the model's uncertain band): `Predictor.check_segments`.

Every returned path is re-checked by PyBullet at `RECHECK_RESOLUTION` rad. Per oracle and seed:
queries solved, paths truly collision-free (of those solved), median and total planning CPU
time and the total's ratio to PyBullet's on the same queries (failed queries count their whole
budget, as they would in a planner), configurations per checker call. CPU time is
`time.process_time()` in this one process: all of torch's threads count (`--threads`,
default 1); PyBullet runs on one thread. The model is the one `POST /scenes` trains for the
seed's scene without a `model` or `dataset` block — the same request as precision.py's
default-dataset row, so in the shared registry (benchmarks/out/registry) precision.py's models
are reused and nothing is retrained; `--kind`, `--train`, `--test` train another (through
`pipeline.run_training`, reused on a re-run), or `--model-id` (one per seed) names existing
models in `--registry`.

    python benchmarks/planning.py             # seeds 0–2, 30 queries, 5 s: ~15 min on 2 cores
                                              # with precision.py's models (+ their training)
    python benchmarks/planning.py --quick     # seed 0, 4 queries, 2 s, 3k labels: a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import typing
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from deepcollide_core.errors import DeepCollideError
from deepcollide_core.labeling import label_options
from deepcollide_core.pipeline import run_training
from deepcollide_core.planning import EdgeChecker, dense_points, rrt_connect
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.scene import GenerateSpec, Scene, generate_scene
from deepcollide_core.segments import interpolate
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import ModelKind, TrainingRequest, resolve_scene

# isort: split
# torch after deepcollide_core, whose import sets OMP_WAIT_POLICY=PASSIVE: spinning OpenMP
# threads on a busy 2-core machine made each small model call cost 10-70x more CPU time.
import torch

OUT = Path(__file__).parent / "out"
EDGE_RESOLUTION = 0.05
"""Largest joint step (rad) between the points an oracle checks along an edge (peers.md)."""
RECHECK_RESOLUTION = 0.01
"""Largest joint step (rad) of the dense PyBullet re-check of a returned path."""
MIN_DISTANCE = 10.0
"""Least start–goal distance (rad, Euclidean over 21 joints): about the median distance of two
uniform collision-free configurations of seed 0 (5–95 %: 7.9–12.0 rad)."""
STEP = 1.5
SAFETY = 0.995
ORACLES = ["pybullet", "model@0.5", "model@safety", "model+verify"]


@dataclass(frozen=True)
class Query:
    index: int
    start: np.ndarray
    goal: np.ndarray


class PyBulletEdges:
    """Exact edges with early exit: the points of `segments.interpolate` (those the model's
    segment check answers) labelled one at a time, in order, until the first collision; the
    segments after it answer False unchecked (the planner keeps only the free prefix)."""

    def __init__(self, world: CollisionWorld) -> None:
        self.world = world
        self.configurations = 0
        self.verified = 0  # configurations PyBullet labelled: all of them

    def __call__(self, segments: np.ndarray) -> np.ndarray:
        points = interpolate(segments, EDGE_RESOLUTION)
        free = np.zeros(len(segments), dtype=bool)
        for q, segment in zip(points.q, points.segment, strict=True):
            self.configurations += 1
            self.verified += 1
            if self.world.label(q[None]).collision[0]:
                return free
            free[:segment] = True
        free[:] = True
        return free


class ModelEdges:
    """A model's segment check at one operating point: all of a call's points in one batch."""

    def __init__(self, predictor: Predictor, **options: Any) -> None:
        self.predictor = predictor
        self.options = options
        self.configurations = 0
        self.verified = 0

    def __call__(self, segments: np.ndarray) -> np.ndarray:
        answer = self.predictor.check_segments(segments, EDGE_RESOLUTION, **self.options)
        self.configurations += answer.configurations
        self.verified += answer.verified
        return np.asarray(answer.free, dtype=bool)


Oracle = PyBulletEdges | ModelEdges


def oracles(world: CollisionWorld, predictor: Predictor) -> dict[str, Callable[[], Oracle]]:
    """A fresh, zero-counted checker per query, for each oracle name."""
    return {
        "pybullet": lambda: PyBulletEdges(world),
        "model@0.5": lambda: ModelEdges(predictor, threshold=0.5),
        "model@safety": lambda: ModelEdges(predictor, safety=SAFETY),
        "model+verify": lambda: ModelEdges(predictor, threshold=0.5, verify=True),
    }


def make_queries(world: CollisionWorld, count: int, seed: int) -> list[Query]:
    """`count` start/goal pairs: consecutive uniform configurations, both free by PyBullet, kept
    when at least MIN_DISTANCE apart. Seeded by the scene seed alone, so every oracle (and every
    run) gets the same queries."""
    rng = np.random.default_rng([seed, 1])
    found: list[Query] = []
    while len(found) < count:
        q = rng.uniform(world.lower, world.upper, (2, world.dof))
        if world.label(q).collision.any() or np.linalg.norm(q[1] - q[0]) < MIN_DISTANCE:
            continue
        found.append(Query(len(found), q[0], q[1]))
    return found


def plan_one(
    query: Query, seed: int, checker: EdgeChecker, budget: float, world: CollisionWorld
) -> dict[str, Any]:
    """One query with one oracle, its path re-checked densely by PyBullet: a raw record."""
    rng = np.random.default_rng([seed, query.index, 2])
    result = rrt_connect(
        query.start,
        query.goal,
        world.lower,
        world.upper,
        checker,
        rng=rng,
        step=STEP,
        max_seconds=budget,
    )
    record: dict[str, Any] = {
        "query": query.index,
        "solved": result.path is not None,
        "endpoints_called_colliding": result.path is None and result.iterations == 0,
        "seconds": result.seconds,
        "iterations": result.iterations,
        "checker_calls": result.checker_calls,
        "edges_checked": result.edges_checked,
    }
    if result.path is not None:
        labels = world.label(dense_points(result.path, RECHECK_RESOLUTION))
        record |= {
            "path_vertices": len(result.path),
            "path_length_rad": float(np.linalg.norm(np.diff(result.path, axis=0), axis=1).sum()),
            "dense_points": len(labels.collision),
            "colliding_dense_points": int(labels.collision.sum()),
            "max_penetration_m": float(labels.penetration.max()),
            "truly_free": not labels.collision.any(),
        }
    return record


def model_for(seed: int, args: argparse.Namespace, index: int) -> tuple[Registry, str]:
    """The given model of this seed (checked against its scene), or one trained here."""
    if args.model_id:
        registry = Registry(args.registry)
        model_id = args.model_id[index]
        trained_on = resolve_scene(registry.get_manifest(model_id).request.scene)
        if trained_on != scene_of(seed):
            raise SystemExit(f"model {model_id} was not trained on the seed-{seed} scene")
        return registry, model_id
    body: dict[str, Any] = {"scene": {"generate": {"robots": 3, "obstacles": 25, "seed": seed}}}
    if args.kind is not None:
        body["model"] = {"kind": args.kind}
    sizes = {k: v for k, v in {"train": args.train, "test": args.test}.items() if v is not None}
    if sizes:  # else the request a user sends without a dataset block (precision.py's too)
        dataset = TrainingRequest.model_validate(body).dataset  # the kind's default dataset
        body["dataset"] = dataset.model_dump() | {"seed": seed} | sizes
    registry = Registry(args.registry)
    model_id = run_training(TrainingRequest.model_validate(body), registry)
    return registry, model_id


def scene_of(seed: int) -> Scene:
    return generate_scene(GenerateSpec(robots=3, obstacles=25, seed=seed))


def run_oracle(
    name: str,
    make: Callable[[], Oracle],
    queries: list[Query],
    seed: int,
    args: argparse.Namespace,
    world: CollisionWorld,
) -> list[dict[str, Any]]:
    """One oracle on every query, or one `unavailable` record saying why it cannot answer."""
    try:
        make()(np.stack([queries[0].start, queries[0].start])[None])  # also warms the model up
    except DeepCollideError as error:  # e.g. a safety target the model cannot certify
        return [{"seed": seed, "oracle": name, "unavailable": str(error)}]
    records = []
    for query in queries:
        checker = make()
        record = plan_one(query, seed, checker, args.budget, world)
        counts = {"configurations": checker.configurations, "verified": checker.verified}
        records.append({"seed": seed, "oracle": name, **record, **counts})
    return records


def run_seed(seed: int, args: argparse.Namespace, index: int) -> list[dict[str, Any]]:
    """Every oracle on this seed's queries; the raw records."""
    registry, model_id = model_for(seed, args, index)
    manifest = registry.get_manifest(model_id)
    print(
        f"seed {seed}: model {model_id} ({manifest.kind}, {manifest.sizes.train} train rows, "
        f"test accuracy {manifest.evaluation.accuracy:.4f})",
        flush=True,
    )
    predictor = Predictor.load(registry, model_id, "cpu")
    predictor.exact_labels((predictor.lower + predictor.upper)[None] / 2)  # opens verify's world
    records: list[dict[str, Any]] = []
    rule = label_options(manifest.request)  # the contacts that count for this model
    with CollisionWorld(scene_of(seed), rule) as world:
        queries = make_queries(world, args.queries, seed)
        for name, make in oracles(world, predictor).items():
            if name in args.oracles:
                mine = run_oracle(name, make, queries, seed, args, world)
                records += mine
                print(f"  {name}: {progress(mine, pybullet_records(records))}", flush=True)
    predictor.close()
    for record in records:
        record["model_id"] = model_id
    return records


def progress(records: list[dict[str, Any]], exact: list[dict[str, Any]]) -> str:
    if "unavailable" in records[0]:
        return f"unavailable: {records[0]['unavailable']}"
    cells = summary(records, exact)
    return ", ".join(f"{column} {cell}" for column, cell in zip(COLUMNS[2:], cells, strict=True))


def summary(records: list[dict[str, Any]], baseline: list[dict[str, Any]]) -> list[str]:
    """The table cells of one oracle's records (one seed or all); `baseline` is PyBullet's
    records of the same queries, or empty when PyBullet did not run."""
    solved = [r for r in records if r["solved"]]
    free = sum(r["truly_free"] for r in solved)
    seconds = [r["seconds"] for r in records]
    ratio, of_baseline = "–", "–"
    if baseline:
        base = {(r["seed"], r["query"]): r for r in baseline}
        base_seconds = sum(base[(r["seed"], r["query"])]["seconds"] for r in records)
        ratio = f"{sum(seconds) / base_seconds:.2f}×"
        both = sum(base[(r["seed"], r["query"])]["solved"] for r in solved)
        of_baseline = f"{both}/{sum(r['solved'] for r in baseline)}"
    calls = sum(r["checker_calls"] for r in records)
    configurations = sum(r["configurations"] for r in records)
    verified = 100 * sum(r["verified"] for r in records) / max(configurations, 1)
    return [
        f"{100 * len(solved) / len(records):.0f} % ({len(solved)}/{len(records)})",
        of_baseline,
        f"{free}/{len(solved)}",
        f"{statistics.median(seconds):.2f}",
        f"{sum(seconds):.1f}",
        ratio,
        f"{configurations / max(calls, 1):.1f}",
        f"{verified:.1f} %",
        str(sum(r["endpoints_called_colliding"] for r in records)),
    ]


COLUMNS = [
    "seed", "oracle", "queries solved", "of PyBullet's solved",
    "paths truly collision-free (of solved)", "median CPU s", "total CPU s",
    "CPU time vs PyBullet", "configurations per call", "configurations PyBullet labelled",
    "start/goal called colliding",
]  # fmt: skip


def pybullet_records(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if r["oracle"] == "pybullet" and "unavailable" not in r]


def table(records: list[dict[str, Any]], seeds: list[int]) -> str:
    """Markdown: one row per seed and oracle, then all seeds together when there are several."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    groups = [(str(s), [s]) for s in seeds] + ([("all", seeds)] if len(seeds) > 1 else [])
    for label, members in groups:
        mine = [r for r in records if r["seed"] in members]
        exact = pybullet_records(mine)
        for name in ORACLES:
            rows = [r for r in mine if r["oracle"] == name]
            if not rows:
                continue
            if any("unavailable" in r for r in rows):
                reason = next(r["unavailable"] for r in rows if "unavailable" in r)
                cells = [f"unavailable: {reason}"] + [""] * (len(COLUMNS) - 3)
            else:
                cells = summary(rows, exact)
            lines.append(f"| {label} | {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--budget", type=float, default=5.0, help="CPU seconds per query")
    parser.add_argument("--oracles", nargs="+", default=ORACLES, choices=ORACLES)
    parser.add_argument("--train", type=int, help="labels to train on (default: the kind's)")
    parser.add_argument("--test", type=int, help="test labels (default: the kind's)")
    parser.add_argument(
        "--kind",
        choices=typing.get_args(ModelKind),
        default=None,
        help="model kind to train (default: TrainingRequest's default)",
    )
    parser.add_argument("--model-id", nargs="+", help="existing models, one per seed")
    parser.add_argument("--registry", type=Path, default=OUT / "registry")
    parser.add_argument("--quick", action="store_true", help="seed 0, 4 queries, 2 s, 3k labels")
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads: 1, what a planner sending ~20 configurations a call should use "
        "(a second thread only adds wake-up costs at that size; benchmarks/latency.py)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.quick:
        args.seeds, args.queries, args.budget, args.train, args.test = [0], 4, 2.0, 3_000, 1_000
    if args.model_id and len(args.model_id) != len(args.seeds):
        parser.error(f"give one --model-id per seed ({len(args.seeds)})")
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch threads (CPU time counts all of them; OMP_WAIT_POLICY "
        f"{os.environ.get('OMP_WAIT_POLICY')}), PyBullet on one thread, torch {torch.__version__}"
    )
    setting = (
        f"seeds {args.seeds}, {args.queries} queries per seed (start–goal ≥ {MIN_DISTANCE} rad), "
        f"{args.budget} CPU s per query, RRT-Connect step {STEP} rad, edges checked every "
        f"{EDGE_RESOLUTION} rad, paths re-checked every {RECHECK_RESOLUTION} rad"
    )
    print(f"{setting}\n{machine}", flush=True)
    records = [r for i, seed in enumerate(args.seeds) for r in run_seed(seed, args, i)]
    text = table(records, args.seeds)
    print(f"\n{text}")
    OUT.mkdir(exist_ok=True)
    (OUT / "planning.md").write_text(f"{setting}; {machine}\n\n{text}\n")
    payload = {"args": {k: str(v) for k, v in vars(args).items()}, "machine": machine}
    (OUT / "planning.json").write_text(json.dumps({**payload, "records": records}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
