"""Point clouds and meshes: a geometric checker's cost grows with the points or triangles, a
learned one's not.

Per cloud size (the `cell-points` arrangement of `--robots` iiwas and `--furniture` pieces,
seed 0, the camera's points set to 1 000 … 100 000) or, with `--triangles`, per mesh size (the
`cell` arrangement's furniture and, between the arms, one uploaded object of 1 000 … 100 000
triangles: a tessellated ellipsoid, one convex piece, the same shape at every size, as a dense
scan would give), on the same uniform configurations:

- the labeler (`CollisionWorld.label`: PyBullet for the arms, clouds.py's exact k-d tree and
  hull contacts for the points), batch `--rows`;
- PyBullet with one sphere body per point (what a user of PyBullet alone would build), up to
  `--bodies-max` points, on the first `--bodies-rows` rows (for meshes the labeler is PyBullet);
- Coal (a sphere per point in the obstacles' AABB tree, or the mesh's convex piece,
  `planners.coalworld`);
- the sphere checker (`spheres` kind: each point a sphere obstacle, each convex piece of a
  mesh its bounding box), up to `--spheres-max` points: µs per configuration and the
  collisions it misses (none: it is conservative);
- one planner edge each (`--edges` 1.5 rad edges from free configurations, as
  benchmarks/edges.py draws them, checked every 0.05 rad with early exit: PyBullet's and
  Coal's point by point, the network's through `Predictor.check_segments` at 0.5), median µs;
- each learned kind of `--kinds` trained through the pipeline on `--train` labelled rows of
  that scene: the paper's network (`deepcollide`, "net" columns) and the pair networks
  (`deepcollide-links`, "links" columns: its object network learns the cloud or mesh): accuracy
  against the labeler on `--rows` fresh rows, one edge, batch 1 and batch 5 000
  (`Predictor.predict_proba`, torch threads as set); for the pair kind also TPR and TNR at
  the certified safety level 0.995 on those rows (certified on its `--calibration`-row
  split, no term top-up).

Prints one table, writes benchmarks/out/clouds.json (meshes.json with `--triangles`). Timings
are single runs on a shared machine: run alone and quote ratios measured in the same run.

    python benchmarks/clouds.py --points 1000 10000 100000 --train 5000 --epochs 20 --rows 1000
    python benchmarks/clouds.py --points 4096        # the paper's 30 000 labels, default recipes
    python benchmarks/clouds.py --triangles 1000 10000 100000 --train 5000 --epochs 20 --rows 1000
    python benchmarks/clouds.py --plot   # docs/figures/clouds-meshes-scaling.png from the JSONs
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pybullet
import torch
from edges import RESOLUTION, planner_edges, pybullet_edge

from deepcollide_core.cells import generate_cell
from deepcollide_core.meshfiles import check_mesh, use_mesh_dir
from deepcollide_core.pipeline import run_training
from deepcollide_core.planners.coalworld import CoalEdges, CoalWorld
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.scene import (
    GenerateSpec,
    MeshObstacle,
    PointsObstacle,
    Scene,
    SphereObstacle,
)
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.spheres import SphereChecker

OUT = Path(__file__).parent / "out" / "clouds.json"
ROUNDS = 5


def _per_config_us(call: Callable[[Any], object], q: Any, repeats: int = 1) -> float:
    """Median µs per configuration of `call(q)` over `repeats` calls, after one warm-up call
    (first calls pay one-off costs: torch's kernels, Coal's trees)."""
    call(q[:2])
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call(q)
        times.append(time.perf_counter() - start)
    return float(np.median(times)) / len(q) * 1e6


def _median_us(call: Callable[[Any], object], items: np.ndarray) -> float:
    """Median µs of `call(item)` over the items (one warm-up call first)."""
    call(items[0])
    times = []
    for item in items:
        start = time.perf_counter()
        call(item)
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1e6


def _pybullet_bodies_us(
    scene: Scene, cloud: PointsObstacle, q: np.ndarray, edges: np.ndarray
) -> tuple[float, float]:
    """µs per configuration and per edge (early exit) with a PyBullet sphere body per point
    (bodies added in batches)."""
    bodies = Scene(
        robots=scene.robots, obstacles=[SphereObstacle(radius=cloud.radius, position=(9, 9, 9))]
    )
    with CollisionWorld(bodies) as world:
        shape = pybullet.createCollisionShape(
            pybullet.GEOM_SPHERE, radius=cloud.radius, physicsClientId=world.client
        )
        points = [list(p) for p in cloud.points]
        for start in range(0, len(points), 4096):
            pybullet.createMultiBody(
                0, shape, batchPositions=points[start : start + 4096], physicsClientId=world.client
            )
        return _per_config_us(world.label, q), _median_us(partial(pybullet_edge, world), edges)


KINDS = {"deepcollide": "net", "deepcollide-links": "links"}
"""Each learned kind and the prefix of its columns."""
SAFETY = 0.995
CALIBRATION = 8000
"""Rows (`--calibration`): enough positives to certify `SAFETY` on the mesh cell (21 %
colliding); the cloud cell, 8 % colliding, needs about 12 000."""


def _train(
    scene: dict[str, Any], kind: str, args: argparse.Namespace, registry: Registry
) -> Predictor:
    request = TrainingRequest.model_validate(
        {
            "scene": scene,
            "dataset": {
                "train": args.train,
                "test": 1000,
                "calibration": args.calibration,
                "term_positives": 0,
            },
            "model": {
                "kind": kind,
                "params": {} if args.epochs is None else {"epochs": args.epochs},
            },
        }
    )
    return Predictor.load(registry, run_training(request, registry))


def _model_columns(
    predictor: Predictor, tag: str, q: np.ndarray, truth: np.ndarray, edges: np.ndarray
) -> dict[str, float]:
    """A trained kind's accuracy and edge time; the pair kind's certified TPR and TNR too."""
    row = {f"{tag}_accuracy": float(((predictor.predict_proba(q) >= 0.5) == truth).mean())}
    row[f"{tag}_edge_us"] = _median_us(
        lambda e: predictor.check_segments(e[None], RESOLUTION, threshold=0.5), edges
    )
    if tag == "links":
        called = predictor.predict_proba(q, margined=True) >= predictor.threshold_for(SAFETY, None)
        row["links_tpr"] = float((called & truth).sum() / max(truth.sum(), 1))
        row["links_tnr"] = float((~called & ~truth).sum() / max((~truth).sum(), 1))
    return row


def _cloud_scene(
    size: int, args: argparse.Namespace, registry: Registry
) -> tuple[Scene, dict[str, Any]]:
    """The `cell-points` cell with `size` points, and the request's scene that generates it."""
    spec = GenerateSpec(
        robots=args.robots, obstacles=args.furniture, arrangement="cell-points", seed=0, points=size
    )
    return generate_cell(spec), {"generate": spec.model_dump()}


SCAN_RADII = (0.3, 0.22, 0.18)
"""Metres: the half-axes of the tessellated object the mesh family places between the arms."""


def tessellated_ellipsoid(triangles: int, radii: tuple[float, float, float]) -> bytes:
    """An OBJ of an ellipsoid in about `triangles` triangles: a cube's faces cut into an n × n
    grid (12 n² triangles), pushed onto the surface. No vertex has more than six neighbours
    (a latitude grid's poles would have hundreds, past what Coal's hulls take)."""
    n = max(1, round(math.sqrt(triangles / 12)))
    steps = np.linspace(-1.0, 1.0, n + 1)
    u, v = (a.ravel() for a in np.meshgrid(steps, steps, indexing="ij"))
    corner = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()  # cell (i, j)'s
    quads = np.stack([corner, corner + n + 1, corner + n + 2, corner + 1], axis=1)
    points: list[np.ndarray] = []
    faces: list[np.ndarray] = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            face = np.empty((len(u), 3))
            face[:, axis] = sign
            face[:, (axis + 1) % 3], face[:, (axis + 2) % 3] = sign * u, v  # outward winding
            faces.append(quads + len(points) * len(u))
            points.append(face)
    cube = np.concatenate(points)
    unique, index = np.unique(np.round(cube, 9), axis=0, return_inverse=True)
    vertices = unique / np.linalg.norm(unique, axis=1, keepdims=True) * radii
    quad = index.reshape(-1)[np.concatenate(faces)] + 1  # OBJ counts from 1
    triangles_ = np.concatenate([quad[:, [0, 1, 2]], quad[:, [0, 2, 3]]])
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in triangles_]
    return ("\n".join(lines) + "\n").encode()


def _mesh_scene(
    size: int, args: argparse.Namespace, registry: Registry
) -> tuple[Scene, dict[str, Any]]:
    """The `cell` cell with an uploaded ellipsoid of about `size` triangles between its first
    two arms (or beside the one), and that scene as a request names it."""
    cell = generate_cell(
        GenerateSpec(robots=args.robots, obstacles=args.furniture, arrangement="cell", seed=0)
    )
    upload = check_mesh(tessellated_ellipsoid(size, SCAN_RADII), "obj")
    registry.put_mesh(upload)
    bases = np.array([robot.base_position for robot in cell.robots])
    centre = bases[:2].mean(axis=0) if len(bases) > 1 else bases[0] + (0.6, 0, 0)
    scan = MeshObstacle(mesh=upload.mesh_id, position=(centre[0], centre[1], 0.45))
    scene = Scene(robots=cell.robots, obstacles=[*cell.obstacles, scan])
    return scene, scene.model_dump(mode="json")


def _size_key(args: argparse.Namespace) -> str:
    return "triangles" if args.triangles else "points"


def measure(
    size: int, args: argparse.Namespace, registry: Registry
) -> tuple[dict[str, float], dict[str, Predictor], np.ndarray]:
    """One cloud or mesh size's row, its trained predictors (by column prefix) and the rows it
    was measured on."""
    scene, request_scene = (_mesh_scene if args.triangles else _cloud_scene)(size, args, registry)
    with CollisionWorld(scene) as world:
        q = np.random.default_rng(7).uniform(world.lower, world.upper, (args.rows, world.dof))
        labeler_us = _per_config_us(world.label, q)
        truth = world.label(q).collision.astype(bool)
        edges = planner_edges(world, args.edges, seed=3)
        labeler_edge_us = _median_us(partial(pybullet_edge, world), edges)
    row: dict[str, float] = {_size_key(args): size, "collision_rate": float(truth.mean())}
    row["labeler_us"], row["labeler_edge_us"] = labeler_us, labeler_edge_us
    clouds = [o for o in scene.obstacles if isinstance(o, PointsObstacle)]
    if clouds and size <= args.bodies_max:
        row["pybullet_bodies_us"], row["pybullet_bodies_edge_us"] = _pybullet_bodies_us(
            scene, clouds[0], q[: args.bodies_rows], edges
        )
    start = time.perf_counter()
    coal = CoalWorld(scene)
    row["coal_setup_s"] = time.perf_counter() - start
    coal_rows = q[: args.coal_rows]
    row["coal_us"] = _per_config_us(coal.label, coal_rows)
    coal_agrees = float((coal.label(coal_rows) == truth[: args.coal_rows]).mean())
    row["coal_agreement"] = coal_agrees
    coal_edges = CoalEdges(coal, RESOLUTION)
    row["coal_edge_us"] = _median_us(lambda e: coal_edges.first_collision(e[0], e[1]), edges)
    if args.triangles or size <= args.spheres_max:  # a mesh is a box per piece at any size
        checker = SphereChecker.for_scene(scene)
        with torch.inference_mode():
            tensor = torch.as_tensor(q)
            called = checker(tensor).collision.numpy()
            row["spheres_us"] = _per_config_us(checker, tensor)
        row["spheres_missed"] = float((truth & ~called).sum())
        row["spheres_tnr"] = float((~called & ~truth).sum() / max((~truth).sum(), 1))
    predictors = {}
    for kind in args.kinds:
        predictor = predictors[KINDS[kind]] = _train(request_scene, kind, args, registry)
        row.update(_model_columns(predictor, KINDS[kind], q, truth, edges))
    return row, predictors, q


def time_models(measured: list[tuple[dict[str, float], dict[str, Predictor], np.ndarray]]) -> None:
    """Each size's models at batch 1 and 5 000, timed round-robin in `ROUNDS` rounds after
    every size is trained (so drift of the machine's speed over the run hits all alike); the
    median round is kept."""
    times: dict[tuple[int, str, str], list[float]] = {}
    for _ in range(ROUNDS):
        for i, (_, predictors, q) in enumerate(measured):
            big = np.resize(q, (5000, q.shape[1]))
            for tag, predictor in predictors.items():
                one = _per_config_us(predictor.predict_proba, q[:1], repeats=100)
                many = _per_config_us(predictor.predict_proba, big, repeats=2)
                times.setdefault((i, tag, "batch1"), []).append(one)
                times.setdefault((i, tag, "batch5000"), []).append(many)
    for (i, tag, batch), samples in times.items():
        measured[i][0][f"{tag}_{batch}_us"] = float(np.median(samples))


COLUMNS = [
    ("points", "points", "{:.0f}"),
    ("triangles", "triangles", "{:.0f}"),
    ("collision_rate", "collides", "{:.1%}"),
    ("labeler_us", "labeler µs", "{:.0f}"),
    ("pybullet_bodies_us", "PyBullet bodies µs", "{:.0f}"),
    ("coal_us", "Coal µs", "{:.0f}"),
    ("coal_agreement", "Coal = labels", "{:.2%}"),
    ("labeler_edge_us", "labeler edge µs", "{:.0f}"),
    ("pybullet_bodies_edge_us", "PyBullet bodies edge µs", "{:.0f}"),
    ("coal_edge_us", "Coal edge µs", "{:.0f}"),
    ("net_edge_us", "net edge µs", "{:.0f}"),
    ("links_edge_us", "links edge µs", "{:.0f}"),
    ("spheres_us", "spheres µs", "{:.0f}"),
    ("spheres_missed", "spheres missed", "{:.0f}"),
    ("spheres_tnr", "spheres TNR", "{:.1%}"),
    ("net_accuracy", "net acc.", "{:.2%}"),
    ("net_batch1_us", "net b1 µs", "{:.0f}"),
    ("net_batch5000_us", "net b5000 µs", "{:.1f}"),
    ("links_accuracy", "links acc.", "{:.2%}"),
    ("links_tpr", f"links TPR @{SAFETY}", "{:.2%}"),
    ("links_tnr", f"links TNR @{SAFETY}", "{:.2%}"),
    ("links_batch1_us", "links b1 µs", "{:.0f}"),
    ("links_batch5000_us", "links b5000 µs", "{:.1f}"),
]


def table(rows: list[dict[str, float]]) -> str:
    """The columns some row has, one line per row ("–" where a row lacks one)."""
    columns = [c for c in COLUMNS if any(c[0] in row for row in rows)]
    lines = ["| " + " | ".join(title for _, title, _ in columns) + " |"]
    lines.append("|" + "---|" * len(columns))
    for row in rows:
        cells = [fmt.format(row[key]) if key in row else "–" for key, _, fmt in columns]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


FIGURE = Path(__file__).parent.parent / "docs" / "figures" / "clouds-meshes-scaling.png"
SERIES = [
    ("pybullet_bodies_us", "PyBullet, a body per point"),
    ("labeler_us", "PyBullet (meshes) / our exact contacts (clouds)"),
    ("coal_us", "Coal"),
    ("spheres_us", "spheres (conservative)"),
    ("net_batch5000_us", "paper's network, batch 5 000"),
    ("links_batch5000_us", "pair networks (deepcollide-links), batch 5 000"),
]


def plot_scaling() -> None:
    """The figure of every family measured so far (clouds.json, meshes.json): µs per
    configuration against points or triangles, one line per checker."""
    families = [
        (key, json.loads(path.read_text())["rows"])
        for key, path in (("points", OUT), ("triangles", OUT.with_name("meshes.json")))
        if path.is_file()
    ]
    figure, axes = plt.subplots(1, len(families), figsize=(5.2 * len(families), 3.8), squeeze=False)
    for axis, (key, rows) in zip(axes[0], families, strict=True):
        for index, (column, label) in enumerate(SERIES):
            points = [(row[key], row[column]) for row in rows if column in row]
            if points:  # one colour per checker in every panel
                axis.plot(*zip(*points, strict=True), marker="o", color=f"C{index}", label=label)
        axis.set_xscale("log")
        axis.set_yscale("log")
        axis.set_xlabel(f"{key} of one object (2 iiwas, seed 0)")
        axis.set_ylabel("µs per configuration")
    handles = {h.get_label(): h for axis in axes[0] for h in axis.get_lines()}
    axes[0][-1].legend(
        handles.values(), handles.keys(), loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8
    )
    figure.tight_layout()
    FIGURE.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(FIGURE, dpi=120)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, nargs="+", default=[1000, 10_000, 100_000])
    parser.add_argument(
        "--triangles", type=int, nargs="+", help="measure meshes of these sizes instead of clouds"
    )
    parser.add_argument("--robots", type=int, default=2)
    parser.add_argument("--furniture", type=int, default=4)
    parser.add_argument("--rows", type=int, default=2000)
    parser.add_argument("--coal-rows", type=int, default=300)
    parser.add_argument("--edges", type=int, default=30, help="1.5 rad edges from free starts")
    parser.add_argument("--bodies-rows", type=int, default=100)
    parser.add_argument("--bodies-max", type=int, default=10_000)
    parser.add_argument("--spheres-max", type=int, default=10_000)
    parser.add_argument("--train", type=int, default=30_000, help="default: the paper's")
    parser.add_argument("--epochs", type=int, default=None, help="default: the recipe's")
    parser.add_argument("--calibration", type=int, default=CALIBRATION)
    parser.add_argument("--kinds", nargs="+", choices=list(KINDS), default=list(KINDS))
    parser.add_argument("--plot", action="store_true", help="only redraw the figure from the JSON")
    args = parser.parse_args()
    if args.plot:
        plot_scaling()
        return
    with tempfile.TemporaryDirectory() as directory:
        registry = Registry(Path(directory))
        use_mesh_dir(registry.meshes_dir)
        measured = []
        for size in args.triangles or args.points:
            measured.append(measure(size, args, registry))
            print(table([measured[-1][0]]), flush=True)
        time_models(measured)
    rows = [row for row, _, _ in measured]
    print(table(rows))
    out = OUT.with_name("meshes.json") if args.triangles else OUT
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"args": vars(args), "rows": rows}, indent=2))
    plot_scaling()


if __name__ == "__main__":
    main()
