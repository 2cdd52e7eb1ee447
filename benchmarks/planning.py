"""Planning benchmark: OMPL planners on the paper's scenes, exact and learned checkers side by side.

A checker is judged by the planner that uses it (../shared/reference/peers.md §2). Per seed
(3 Kukas, 25 obstacles, 21 DoF), `--queries` start/goal pairs, both free by PyBullet and at
least `MIN_DISTANCE` rad apart (Euclidean, joint space), are planned with every oracle as
OMPL's state and motion validator (`deepcollide_core.planners`: one edge = one check), by
two OMPL planners with the same `--budget` of CPU seconds per query:

- `RRTConnect` (range `STEP` rad), its path then shortened by OMPL's path simplifier until the
  same deadline (the simplifier checks its shortcuts with the same validator);
- `AORRTC`, asymptotically optimal: it shortens its path until the budget is spent, so its
  path length shows what a faster checker buys at equal time.

Oracles, every edge checked at `EDGE_RESOLUTION` rad per joint (the points of
`segments.interpolate`, which `/predict/segments` answers):

- `pybullet`: exact, early exit: the points labelled one at a time, in order, until one collides;
- `coal`: exact on the same convex hulls and margin PyBullet collides, Coal's broadphase and
  GJK, the library's forward kinematics (once per edge), early exit;
- `spheres`: the geometric `spheres` kind (precision.py's "spheres (margin 0)");
- `model@0.5`, `model@safety` (the certified 0.995 level; a start or goal it calls colliding
  is asked of PyBullet, `ModelEdges(exact_endpoints=True)`), `model+verify` (0.5, PyBullet
  re-checks the model's uncertain band): the default model (`POST /scenes` without a `model`
  or `dataset` block: precision.py's "deepcollide-links, default dataset"), one
  `Predictor.check_segments` call per edge.

A motion's start is a state the planner has checked: every oracle answers a motion on its
other points, as OMPL's own discrete motion validator does, and a query's start and goal,
once admitted, are trusted (`EdgeChecker.motion_collision`, `planners.plan`).

Every returned path is re-checked by PyBullet every `RECHECK_RESOLUTION` rad. Per oracle,
planner and seed: queries solved, of PyBullet's solved, paths truly collision-free (of those
solved), RRTConnect's planning CPU time as a ratio to PyBullet's on the same queries (a
failed query counts its whole budget) and its median, µs of CPU per edge check and edges per
query, median path length and its ratio to PyBullet's on the queries both solved, start or goal
called colliding. CPU time is `time.process_time()` of this one process: every torch thread
counts (`--threads`, default 1); PyBullet and Coal run on one thread. OMPL's random seed is
fixed (`OMPL_SEED`), so a run repeats up to where the CPU-time budget cuts it.

The models come from the shared registry (benchmarks/out/registry): precision.py's are reused,
missing ones trained here. `--quick` trains its own small ones (3k labels; the spheres kind at
the quick fit).

    python benchmarks/planning.py             # seeds 0–2, 30 queries, 5 s: ~1.5 h on 2 cores
                                              # (+ training the models precision.py has not)
    python benchmarks/planning.py --quick     # seed 0, 4 queries, 2 s, small models: ~5 min
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from ompl import util as ou
from precision import requests as precision_requests

from deepcollide_core.errors import DeepCollideError
from deepcollide_core.labeling import label_options
from deepcollide_core.pipeline import run_training
from deepcollide_core.planners import (
    PLANNERS,
    CoalEdges,
    CoalWorld,
    EdgeChecker,
    ModelEdges,
    PyBulletEdges,
    plan,
    recheck,
    space_information,
)
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.scene import CELL_ARRANGEMENTS
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest

# isort: split
# torch after deepcollide_core, whose import sets OMP_WAIT_POLICY=PASSIVE: spinning OpenMP
# threads on a busy 2-core machine made each small model call cost 10-70x more CPU time.
import torch

OUT = Path(__file__).parent / "out"
EDGE_RESOLUTION = 0.05
"""Largest joint step (rad) between the points an oracle checks along an edge (peers.md)."""
RECHECK_RESOLUTION = 0.01
"""Largest joint step (rad) of the dense PyBullet re-check of a returned path."""
MIN_DISTANCE = 5.0
"""Least start–goal distance (rad, Euclidean over 21 joints)."""
STEP = 1.5
"""The planners' range (rad, Euclidean): the longest edge they ask about."""
SAFETY = 0.995
OMPL_SEED = 1
ORACLES = ["pybullet", "coal", "spheres", "model@0.5", "model@safety", "model+verify"]
MODELS = {"links": "deepcollide-links, default dataset", "spheres": "spheres (margin 0)"}
"""The models the oracles need, by their precision.py row (shared registry, reused)."""


@dataclass(frozen=True)
class Query:
    index: int
    start: np.ndarray
    goal: np.ndarray


class Timed(EdgeChecker):
    """An oracle with the CPU time of its edge checks (not its state checks) added up."""

    def __init__(self, inner: EdgeChecker) -> None:
        super().__init__(inner.lower, inner.upper, inner.resolution)
        self.inner = inner
        self.edges = 0
        self.edge_seconds = 0.0

    def first_collision(
        self, start: np.ndarray, end: np.ndarray, earliest: bool = True
    ) -> float | None:
        began = time.process_time()
        hit = self.inner.first_collision(start, end, earliest)
        self.edge_seconds += time.process_time() - began
        self.edges += 1
        return hit

    def is_free(self, q: np.ndarray) -> bool:
        return self.inner.is_free(q)

    def endpoint_is_free(self, q: np.ndarray) -> bool:
        return self.inner.endpoint_is_free(q)


def model_requests(seed: int, quick: bool, arrangement: str) -> dict[str, TrainingRequest]:
    """The default model and the spheres checker of a seed's scene (the generator's
    `arrangement`): precision.py's rows, or with `quick` small ones (3k labels; the spheres
    kind at the quick fit) that train in about a minute."""
    rows = precision_requests(seed, arrangement=arrangement)
    if not quick:
        return {name: rows[row] for name, row in MODELS.items()}
    scene = rows[MODELS["links"]].scene.model_dump(mode="json")
    small = {"train": 3_000, "test": 1_000, "seed": seed}
    spheres = {"kind": "spheres", "params": {"fit": "quick"}}
    return {
        "links": TrainingRequest.model_validate({"scene": scene, "dataset": small}),
        "spheres": TrainingRequest.model_validate(
            {"scene": scene, "dataset": {**small, "train": 1_000}, "model": spheres}
        ),
    }


def oracles(
    world: CollisionWorld, coal: CoalWorld, links: Predictor, spheres: Predictor
) -> dict[str, Callable[[], EdgeChecker]]:
    """A fresh, zero-counted checker per query, for each oracle name."""
    return {
        "pybullet": lambda: PyBulletEdges(world, EDGE_RESOLUTION),
        "coal": lambda: CoalEdges(coal, EDGE_RESOLUTION),
        "spheres": lambda: ModelEdges(spheres, EDGE_RESOLUTION),
        "model@0.5": lambda: ModelEdges(links, EDGE_RESOLUTION),
        "model@safety": lambda: ModelEdges(
            links, EDGE_RESOLUTION, safety=SAFETY, exact_endpoints=True
        ),
        "model+verify": lambda: ModelEdges(links, EDGE_RESOLUTION, verify=True),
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
    query: Query, planner: str, checker: Timed, budget: float, world: CollisionWorld
) -> dict[str, Any]:
    """One query, one planner, one oracle; its path re-checked densely by PyBullet."""
    si = space_information(checker)
    result = plan(
        si,
        query.start,
        query.goal,
        planner=planner,
        budget=budget,
        step=STEP,
        simplify=planner == "RRTConnect",
    )
    solved = result.path is not None
    record: dict[str, Any] = {
        "query": query.index,
        "planner": planner,
        "status": result.status,
        "solved": solved,
        "endpoints_called_colliding": result.status in ("Invalid start", "Invalid goal"),
        "seconds": result.seconds if solved else max(result.seconds, budget),
        "edges": checker.edges,
        "edge_seconds": checker.edge_seconds,
        "states": si.getStateValidityChecker().states,
        "configurations": checker.inner.configurations,
        "verified": checker.inner.verified,
    }
    if result.path is not None:
        labels = recheck(result.path, world, RECHECK_RESOLUTION)
        record |= {
            "path_vertices": len(result.path),
            "path_length_rad": result.length,
            "dense_points": len(labels.collision),
            "colliding_dense_points": int(labels.collision.sum()),
            "max_penetration_m": float(labels.penetration.max()),
            "truly_free": not labels.collision.any(),
        }
    return record


def run_oracle(
    name: str,
    make: Callable[[], EdgeChecker],
    queries: list[Query],
    args: argparse.Namespace,
    world: CollisionWorld,
) -> list[dict[str, Any]]:
    """One oracle on every query with every planner, or one `unavailable` record saying why
    it cannot answer (a safety level the model cannot certify)."""
    try:
        make().first_collision(queries[0].start, queries[0].goal)  # also warms the model up
    except DeepCollideError as error:
        return [{"oracle": name, "unavailable": str(error)}]
    records = []
    for query in queries:
        for planner in args.planners:
            record = plan_one(query, planner, Timed(make()), args.budget, world)
            records.append({"oracle": name, **record})
    return records


def trained(registry: Registry, request: TrainingRequest) -> Predictor:
    """The request's model from the registry, trained there first when missing."""
    model_id = run_training(request, registry)
    manifest = registry.get_manifest(model_id)
    print(
        f"  model {model_id} ({manifest.kind}, {manifest.sizes.train} train rows, "
        f"test accuracy {manifest.evaluation.accuracy:.4f})",
        flush=True,
    )
    return Predictor.load(registry, model_id, "cpu")


def run_seed(seed: int, args: argparse.Namespace) -> list[dict[str, Any]]:
    """Every oracle on this seed's queries; the raw records."""
    print(f"seed {seed}:", flush=True)
    registry = Registry(args.registry)
    requests = model_requests(seed, args.quick, args.arrangement)
    models = {name: trained(registry, r) for name, r in requests.items()}
    links = models["links"]
    links.exact_labels((links.lower + links.upper)[None] / 2)  # opens verify's world
    scene = links.scene
    assert scene is not None  # a generated scene: the model keeps it
    rule = label_options(links.manifest.request)  # the contacts that count for the model
    records: list[dict[str, Any]] = []
    with CollisionWorld(scene, rule) as world:
        queries = make_queries(world, args.queries, seed)
        coal = CoalWorld(scene, rule)
        for name, make in oracles(world, coal, links, models["spheres"]).items():
            if name in args.oracles:
                mine = [{"seed": seed, **r} for r in run_oracle(name, make, queries, args, world)]
                records += mine
                for planner in args.planners:
                    line = progress(mine, pybullet_records(records), planner)
                    print(f"  {name}, {planner}: {line}", flush=True)
    for predictor in models.values():
        predictor.close()
    return records


def progress(records: list[dict[str, Any]], exact: list[dict[str, Any]], planner: str) -> str:
    if "unavailable" in records[0]:
        return f"unavailable: {records[0]['unavailable']}"
    cells = summary([r for r in records if r["planner"] == planner], exact)
    return ", ".join(f"{column} {cell}" for column, cell in zip(COLUMNS[3:], cells, strict=True))


def summary(records: list[dict[str, Any]], baseline: list[dict[str, Any]]) -> list[str]:
    """The table cells of one oracle's records with one planner (one seed or all);
    `baseline`: PyBullet's records (any planner; matched by seed, query and planner)."""
    base = {(r["seed"], r["query"], r["planner"]): r for r in baseline}
    matched = [base.get((r["seed"], r["query"], r["planner"])) for r in records]
    solved = [r for r in records if r["solved"]]
    seconds = [r["seconds"] for r in records]
    edges = sum(r["edges"] for r in records)
    lengths = [r["path_length_rad"] for r in solved]
    ratio, of_baseline, length_ratio = "–", "–", "–"
    if baseline and all(m is not None for m in matched):
        pairs = [(r, m) for r, m in zip(records, matched, strict=True) if m is not None]
        if records[0]["planner"] == "AORRTC":
            ratio = "fixed budget"
        else:
            ratio = f"{sum(seconds) / sum(m['seconds'] for _, m in pairs):.2f}×"
        both = [(r, m) for r, m in pairs if r["solved"] and m["solved"]]
        of_baseline = f"{len(both)}/{sum(m['solved'] for _, m in pairs)}"
        if both:
            mine = sum(r["path_length_rad"] for r, _ in both)
            length_ratio = f"{mine / sum(m['path_length_rad'] for _, m in both):.2f}×"
    return [
        f"{len(solved)}/{len(records)}",
        of_baseline,
        f"{sum(r['truly_free'] for r in solved)}/{len(solved)}",
        ratio,
        f"{statistics.median(seconds):.2f}",
        f"{1e6 * sum(r['edge_seconds'] for r in records) / max(edges, 1):.0f}",
        f"{edges / len(records):.0f}",
        f"{statistics.median(lengths):.1f}" if lengths else "–",
        length_ratio,
        str(sum(r["endpoints_called_colliding"] for r in records)),
    ]


COLUMNS = [
    "seed", "oracle", "planner", "queries solved", "of PyBullet's solved",
    "paths truly collision-free (of solved)", "CPU time vs PyBullet", "median CPU s",
    "µs per edge", "edges per query", "median path length (rad)", "path length vs PyBullet",
    "start/goal called colliding",
]  # fmt: skip


def pybullet_records(records: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [r for r in records if r["oracle"] == "pybullet" and "unavailable" not in r]


def table(records: list[dict[str, Any]], seeds: list[int], planners: list[str]) -> str:
    """Markdown: one row per seed, planner and oracle, then all seeds together when several."""
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    groups = [(str(s), [s]) for s in seeds] + ([("all", seeds)] if len(seeds) > 1 else [])
    for label, members in groups:
        mine = [r for r in records if r["seed"] in members]
        exact = pybullet_records(mine)
        for planner in planners:
            for name in ORACLES:
                rows = [r for r in mine if r["oracle"] == name]
                if not rows:
                    continue
                if any("unavailable" in r for r in rows):
                    reason = next(r["unavailable"] for r in rows if "unavailable" in r)
                    cells = [f"unavailable: {reason}"] + [""] * (len(COLUMNS) - 4)
                else:
                    cells = summary([r for r in rows if r["planner"] == planner], exact)
                lines.append(f"| {label} | {name} | {planner} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--queries", type=int, default=30)
    parser.add_argument("--budget", type=float, default=5.0, help="CPU seconds per query")
    parser.add_argument("--oracles", nargs="+", default=ORACLES, choices=ORACLES)
    parser.add_argument("--planners", nargs="+", default=list(PLANNERS), choices=list(PLANNERS))
    parser.add_argument("--registry", type=Path, default=OUT / "registry")
    parser.add_argument("--quick", action="store_true", help="seed 0, 4 queries, 2 s, small models")
    parser.add_argument(
        "--arrangement",
        default="default",
        choices=["default", *CELL_ARRANGEMENTS],
        help="the generator's arrangement (a work cell: precision.py's four pieces of furniture)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads: 1, what a planner asking about one edge at a time should use "
        "(a second thread only adds wake-up costs at that size; benchmarks/latency.py)",
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.quick:
        args.seeds, args.queries, args.budget = [0], 4, 2.0
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    ou.setLogLevel(ou.LOG_NONE)  # statuses are recorded; OMPL's per-query chatter is noise
    ou.RNG.setSeed(OMPL_SEED)  # before any planner exists: a repeatable run
    machine = (
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
        f"{torch.get_num_threads()} torch threads (CPU time counts all of them; OMP_WAIT_POLICY "
        f"{os.environ.get('OMP_WAIT_POLICY')}), PyBullet and Coal on one thread, "
        f"torch {torch.__version__}"
    )
    setting = (
        f"seeds {args.seeds}, {args.queries} queries per seed (start–goal ≥ {MIN_DISTANCE} rad), "
        f"{args.budget} CPU s per query and planner, OMPL {', '.join(args.planners)} (range "
        f"{STEP} rad; RRTConnect's path simplified within the budget), edges checked every "
        f"{EDGE_RESOLUTION} rad, paths re-checked every {RECHECK_RESOLUTION} rad"
        + (" (--quick: small models)" if args.quick else "")
        + ("" if args.arrangement == "default" else f", arrangement {args.arrangement}")
    )
    print(f"{setting}\n{machine}", flush=True)
    records = [r for seed in args.seeds for r in run_seed(seed, args)]
    text = table(records, args.seeds, args.planners)
    print(f"\n{text}")
    OUT.mkdir(exist_ok=True)
    name = "planning" if args.arrangement == "default" else f"planning-{args.arrangement}"
    (OUT / f"{name}.md").write_text(f"{setting}; {machine}\n\n{text}\n")
    payload = {"args": {k: str(v) for k, v in vars(args).items()}, "machine": machine}
    (OUT / f"{name}.json").write_text(json.dumps({**payload, "records": records}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
