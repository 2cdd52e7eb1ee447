"""`deepcollide` command line: generate and look at scenes, label, train, evaluate, render.

`main` is the console script: a mistake (a missing file, malformed JSON, an unknown kind, a
registry that does not exist) is one line on stderr saying why, exit code 2; `--debug` adds
the traceback. Timings are warm and repeated, and name their batch size and thread counts.
"""

from __future__ import annotations

import json
import sys
import time
import traceback
import zipfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import torch
import typer
from pydantic import ValidationError
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table
from typer.exceptions import TyperException

from deepcollide_core.decision import collides
from deepcollide_core.errors import DeepCollideError, InvalidInput
from deepcollide_core.evaluation import confusion
from deepcollide_core.geometry.obstacles import obstacle_size
from deepcollide_core.labeling import Labeler, Rows, label_options
from deepcollide_core.manifest import Evaluation, InferenceSeconds
from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.render import render_scene_png
from deepcollide_core.sampling import uniform
from deepcollide_core.scene import Arrangement, GenerateSpec, Scene
from deepcollide_core.simulation import CollisionWorld, LabelOptions
from deepcollide_core.spec import GeneratedScene, TrainingRequest, resolve_scene
from deepcollide_core.spheres import (
    FIT_PRESETS,
    SHIPPED_COVERINGS,
    SHIPPED_URDFS,
    fit_sphere_model,
    write_fit,
)
from deepcollide_core.timing import median_seconds
from deepcollide_core.uploads import check_upload, complete_request

__all__ = [
    "EXIT_ERROR",
    "TIMING_REPEATS",
    "RegistryOption",
    "app",
    "console",
    "coverings",
    "evaluate",
    "label",
    "load_scene",
    "main",
    "metrics_table",
    "models",
    "progress_bar",
    "render",
    "scene_app",
    "scene_generate",
    "scene_show",
    "scene_table",
    "train",
    "warm_seconds",
]

app = typer.Typer(
    help="DeepCollide: learned collision checking for multi-arm scenes.",
    pretty_exceptions_enable=False,
)
scene_app = typer.Typer(help="Generate and inspect scenes.")
app.add_typer(scene_app, name="scene")
console = Console()

EXIT_ERROR = 2
"""Exit code of a refused command (what click uses for usage errors too)."""
TIMING_REPEATS = 5
"""Warm timed passes of the model (the median is reported); PyBullet gets three."""

RegistryOption = Annotated[
    Path, typer.Option(envvar="DEEPCOLLIDE_REGISTRY", help="Registry directory.")
]


@app.callback()
def _global_options(
    debug: Annotated[
        bool, typer.Option("--debug", help="Print the traceback of an error.")
    ] = False,
) -> None:
    """DeepCollide: learned collision checking for multi-arm scenes."""


def _reason(error: BaseException) -> str:
    """One line saying what went wrong, without a traceback."""
    if isinstance(error, ValidationError):
        return f"{error.title}: " + "; ".join(
            f"{'.'.join(str(part) for part in item['loc']) or 'value'}: {item['msg']}"
            for item in error.errors(include_input=False)
        )
    if isinstance(error, json.JSONDecodeError):
        return f"not JSON: {error}"
    if isinstance(error, OSError) and error.filename is not None:
        return f"{error.filename}: {error.strerror or error}"
    return " ".join(str(error).split()) or type(error).__name__


def main(argv: Sequence[str] | None = None) -> int:
    """The `deepcollide` console script: run a command; refusals are one line, exit 2."""
    args = list(sys.argv[1:] if argv is None else argv)
    command = typer.main.get_command(app)
    try:
        result = command.main(args, prog_name="deepcollide", standalone_mode=False)
    except typer.Abort:
        print("deepcollide: aborted", file=sys.stderr)
        return 130
    except TyperException as error:  # a usage error (bad option, missing argument): typer's words
        show = getattr(error, "show", None)
        if callable(show):
            show()
        else:
            print(f"deepcollide: {error.format_message()}", file=sys.stderr)
        return error.exit_code
    except (DeepCollideError, ValidationError, OSError, ValueError, zipfile.BadZipFile) as error:
        if "--debug" in args:
            traceback.print_exc()
        print(f"deepcollide: error: {_reason(error)}", file=sys.stderr)
        return EXIT_ERROR
    return result if isinstance(result, int) else 0


def _existing(registry: Path) -> Registry:
    """The registry at `registry` for a command that reads one: a mistyped path is refused
    instead of silently becoming a new, empty registry."""
    if not (registry / "models").is_dir():
        raise InvalidInput(
            f"registry {registry} does not exist (no {registry / 'models'}); pass --registry "
            "or set DEEPCOLLIDE_REGISTRY to the directory `deepcollide train` wrote"
        )
    return Registry(registry)


def _json_file(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise InvalidInput(f"{path} is not JSON: {error}") from None


def load_scene(path: Path) -> Scene:
    """A scene file: an explicit scene, or `{"generate": {...}}` for the paper's generator."""
    data = _json_file(path)
    if isinstance(data, dict) and "generate" in data:
        return resolve_scene(GeneratedScene.model_validate(data))
    return Scene.model_validate(data)


def scene_table(scene: Scene) -> Table:
    table = Table(title=f"scene {scene.scene_id}")
    for column in ("#", "body", "shape / urdf", "position (m)", "size (m)"):
        table.add_column(column)
    for i, robot in enumerate(scene.robots):
        position = ", ".join(f"{v:.3f}" for v in robot.base_position)
        table.add_row(str(i), "robot", robot.urdf, position, "")
    for i, obstacle in enumerate(scene.obstacles):
        position = ", ".join(f"{v:.3f}" for v in obstacle.position)
        size = f"{obstacle_size(obstacle):.3f}"
        table.add_row(str(i), "obstacle", obstacle.shape, position, size)
    return table


@scene_app.command("generate")
def scene_generate(
    out: Annotated[Path, typer.Option(help="Where to write the scene JSON.")],
    robots: int = 3,
    obstacles: int = 25,
    arrangement: Arrangement = "default",
    seed: int = 0,
    urdf: str = "kuka_iiwa/model.urdf",
    points: Annotated[int, typer.Option(help="The cameras' points (cell-points).")] = 4096,
) -> None:
    """Run the paper's generator (or a cell's) and write the expanded scene."""
    spec = GenerateSpec(
        robots=robots,
        obstacles=obstacles,
        arrangement=arrangement,
        seed=seed,
        urdf=urdf,
        points=points,
    )
    scene = resolve_scene(GeneratedScene(generate=spec))
    out.write_text(scene.model_dump_json(indent=2))
    console.print(scene_table(scene))
    console.print(f"wrote {out}")


@scene_app.command("show")
def scene_show(path: Path) -> None:
    """Print a scene file as a table."""
    console.print(scene_table(load_scene(path)))


def progress_bar() -> Progress:
    return Progress(
        TextColumn("{task.description:<11}"),
        BarColumn(),
        TextColumn("{task.percentage:>5.1f}%"),
        TimeElapsedColumn(),
        console=console,
    )


@app.command()
def label(
    scene_path: Annotated[Path, typer.Argument(metavar="SCENE")],
    out: Annotated[Path, typer.Option(help="Output .npz (q, y, terms, penetration).")],
    n: Annotated[int, typer.Option(min=1, help="Configurations to label.")] = 1000,
    sampling: str = "uniform",
    seed: int = 0,
    max_penetration: float = 0.075,
    self_collision: bool = False,
    floor: bool = False,
) -> None:
    """Sample configurations and label them with PyBullet."""
    scene = load_scene(scene_path)
    rows = Rows(sampling, seed, "train", 0, n, max_penetration)
    began = time.perf_counter()
    options = LabelOptions(self_collision, floor)
    with Labeler(scene, options, workers=1) as labeler, progress_bar() as bar:
        task = bar.add_task("labeling", total=n)
        data = labeler.rows(rows, lambda count: bar.advance(task, count))
    data.save_npz(out)
    seconds = time.perf_counter() - began
    table = Table(title=f"labelled {len(data)} configurations → {out}")
    table.add_column("term")
    table.add_column("rate", justify="right")
    table.add_row("collision", f"{data.collision_rate:.3f}")
    for i, name in enumerate(data.term_names):
        table.add_row(name, f"{data.terms[:, i].mean():.3f}")
    console.print(table)
    console.print(f"{seconds / len(data) * 1e6:.0f} µs per configuration (sampling + labeling)")


def metrics_table(title: str, evaluation: Evaluation) -> Table:
    table = Table(title=title)
    table.add_column("metric")
    table.add_column("value", justify="right")
    rows: list[tuple[str, float | None, str]] = [
        ("accuracy", evaluation.accuracy, "{:.2%}"),
        ("TPR", evaluation.tpr, "{:.2%}"),
        ("TNR", evaluation.tnr, "{:.2%}"),
        ("majority rule", evaluation.majority_accuracy, "{:.2%}"),
        ("train size", evaluation.train_size, "{}"),
        ("test size", evaluation.test_size, "{}"),
        ("train s", evaluation.train_seconds, "{:.1f}"),
    ]
    for name, value, fmt in rows:
        if value is not None:
            table.add_row(name, fmt.format(value))
    per_config = evaluation.inference_seconds_per_config
    for device, seconds in (per_config.model_dump() if per_config else {}).items():
        if seconds is not None:
            table.add_row(f"µs/config ({device})", f"{seconds * 1e6:.2f}")
    if evaluation.pybullet_seconds_per_config:
        table.add_row("µs/config (PyBullet)", f"{evaluation.pybullet_seconds_per_config * 1e6:.1f}")
    return table


def _uploaded_request(
    data: dict[str, Any], dataset: Path, robots: Path | None, store: Registry
) -> TrainingRequest:
    """Store `dataset` (an .npz with q and collision) for `robots` in the registry, and the
    training request that learns from it (`data`'s model and split sizes, if any)."""
    if robots is None:
        raise InvalidInput("--dataset needs --robots: a JSON file with the robots' list")
    robot_list = _json_file(robots)
    if isinstance(robot_list, dict) and "robots" in robot_list:  # a scene file will do
        robot_list = robot_list["robots"]
    with open(dataset, "rb") as handle, np.load(handle, allow_pickle=False) as arrays:
        missing = [name for name in ("q", "collision") if name not in arrays]
        if missing:
            raise InvalidInput(f"{dataset} lacks {', '.join(missing)} (has {arrays.files})")
        q, collision = arrays["q"], arrays["collision"]
    upload = check_upload(robot_list, q, collision, max_rows=len(q) or 1)
    info = store.put_dataset(upload)
    console.print(
        f"dataset {info['dataset_id']}: {info['rows']} rows, {info['dof']} DoF, "
        f"collision rate {info['collision_rate']:.3f}"
    )
    body = {**data, "dataset": {**data.get("dataset", {}), "from": info["dataset_id"]}}
    return complete_request(body, upload)


@app.command()
def train(
    request_path: Annotated[
        Path | None,
        typer.Argument(metavar="[REQUEST]", help="TrainingRequest JSON (the POST /scenes body)."),
    ] = None,
    registry: RegistryOption = Path("registry"),
    dataset: Annotated[
        Path | None,
        typer.Option(help="Your own labels: an .npz with q (n, dof) and collision (n,) 0/1."),
    ] = None,
    robots: Annotated[
        Path | None,
        typer.Option(help="With --dataset: the robots' JSON (a list, or a scene's robots)."),
    ] = None,
) -> None:
    """Label, train, evaluate and publish the model of a training request; with --dataset,
    learn from your own labels instead of PyBullet's."""
    if request_path is None and dataset is None:
        raise InvalidInput("give a REQUEST file, --dataset data.npz (with --robots), or both")
    data = _json_file(request_path) if request_path is not None else {}
    if not isinstance(data, dict):
        raise InvalidInput(f"{request_path} must hold a JSON object (a training request)")
    store = Registry(registry)
    if dataset is not None:
        request = _uploaded_request(data, dataset, robots, store)
    else:
        request = TrainingRequest.model_validate(data)
    with progress_bar() as bar:
        task = bar.add_task("queued", total=1.0)

        def report(stage: str, fraction: float) -> None:
            bar.update(task, description=stage, completed=fraction)

        model_id = run_training(request, store, progress=report)
    manifest = store.get_manifest(model_id)
    console.print(metrics_table(f"model {model_id}", manifest.evaluation))


def warm_seconds(run: Callable[[], object], repeats: int) -> float:
    """Median wall time of `repeats` calls of `run`, after one untimed warm-up call."""
    return median_seconds(run, repeats, warmup=1)


@app.command()
def evaluate(
    model_id: str,
    registry: RegistryOption = Path("registry"),
    n: Annotated[int, typer.Option(min=1, help="Fresh configurations (one batch).")] = 2000,
    seed: int = 12345,
    device: str = "cpu",
) -> None:
    """Score a stored model on fresh uniform configurations labelled by PyBullet, and time
    both on them: warm, repeated, one batch of `n`, in the same run."""
    store = _existing(registry)
    predictor = Predictor.load(store, model_id, device)
    source = predictor.manifest.request.dataset.source
    if source is not None:
        raise InvalidInput(
            f"model {model_id} learned from uploaded labels (dataset {source}): without the "
            "obstacles PyBullet has no ground truth to score it on; see its stored evaluation "
            "(`deepcollide models`, GET /models/{id}/metrics)"
        )
    scene = store.get_scene(predictor.manifest.scene_id)
    q = uniform(np.random.default_rng(seed), predictor.lower, predictor.upper, n)
    with CollisionWorld(scene, label_options(predictor.manifest.request)) as world:
        truth = world.label(q).collision
        pybullet_seconds = warm_seconds(lambda: world.label(q), 3) / n
    probabilities = predictor.predict_proba(q)
    model_seconds = warm_seconds(lambda: predictor.predict_proba(q), TIMING_REPEATS) / n
    matrix = confusion(truth, collides(probabilities))
    rate = float(truth.mean())
    evaluation = Evaluation(
        accuracy=matrix.accuracy,
        tpr=matrix.tpr,
        tnr=matrix.tnr,
        majority_accuracy=max(rate, 1 - rate),
        test_size=n,
        inference_seconds_per_config=InferenceSeconds.model_validate({device: model_seconds}),
        pybullet_seconds_per_config=pybullet_seconds,
    )
    console.print(metrics_table(f"model {model_id} on {n} fresh configurations", evaluation))
    console.print(
        f"timed warm on these {n} configurations as one batch: the model (device {device}, "
        f"{torch.get_num_threads()} torch threads) median of {TIMING_REPEATS} runs, PyBullet "
        f"(one thread) median of 3; speed-up {pybullet_seconds / model_seconds:.1f}x"
    )


@app.command()
def coverings(
    urdfs: Annotated[
        list[str] | None, typer.Argument(help="pybullet_data URDFs (default: the shipped ones).")
    ] = None,
    out: Annotated[Path, typer.Option(help="Where the fits go.")] = SHIPPED_COVERINGS,
    preset: Annotated[str, typer.Option(help="`spheres.FIT_PRESETS` name.")] = "full",
) -> None:
    """Fit the sphere coverings of URDFs into OUT (default: the package's shipped fits, which
    `load_or_fit` takes before fitting; rerun after a pybullet_data or fitting change)."""
    if preset not in FIT_PRESETS:
        raise InvalidInput(f"preset {preset!r} is not one of {sorted(FIT_PRESETS)}")
    for urdf in urdfs or SHIPPED_URDFS:
        model = fit_sphere_model(urdf, FIT_PRESETS[preset])
        path = write_fit(model, out)
        console.print(f"{urdf}: {len(model.links)} links in {model.fit_seconds:.0f} s → {path}")


@app.command()
def models(registry: RegistryOption = Path("registry")) -> None:
    """List the models in a registry."""
    store = _existing(registry)
    table = Table(title=f"models in {registry}")
    table.add_column("model id", no_wrap=True, min_width=18)  # ids are copied: never elide
    for column in ("kind", "scene", "accuracy", "created"):
        table.add_column(column)
    for manifest in store.list_models():
        accuracy = manifest.evaluation.accuracy
        table.add_row(
            manifest.model_id,
            manifest.kind,
            manifest.scene_id,
            "" if accuracy is None else f"{accuracy:.2%}",
            manifest.created_at or "",
        )
    console.print(table)


@app.command()
def render(
    scene_path: Annotated[Path, typer.Argument(metavar="SCENE")],
    out: Annotated[Path, typer.Option(help="Output PNG.")] = Path("scene.png"),
    width: int = 800,
    height: int = 600,
) -> None:
    """Render a scene to PNG with PyBullet's TinyRenderer."""
    out.write_bytes(render_scene_png(load_scene(scene_path), width, height))
    console.print(f"wrote {out}")
