"""What every study script shares: run its sweeps, select on validation, write tables and plots.

A study is a list of named sweeps (`deepcollide_core.sweep.SweepRequest`): the same grids the
worker runs through `POST /sweeps`. Here they run in this process, cell after cell, through
`pipeline.run_training` into a registry under `benchmarks/out/registry`, so a re-run (or the
full mode after the quick one) reuses every finished cell.

Labels are computed once per scene, seed and test set and kept on disk (`LabelStore`, under
`benchmarks/out/labels`), so every study and every re-run shares them. Uniform training sets
are prefix-stable (seeded blocks, `sampling.label_rows`): the largest train size is labelled
and cut for the others, and a later study that needs more rows labels only the missing ones.
Each stored labelling is made by `clearance.ClearanceWorld` (pair distances; its labels equal
the contact labeler's, `tests/core/test_clearance.py`), so the pair kind and the contact kinds
read the same rows; a labelling without pair distances is never served to a kind that needs
them (`clearance.world_factory`), and the contact kinds get the rows without them.

Modes: `--quick` (tiny grids, seed 0, 10 epochs: checks the path), `--paper` (the paper's data
sizes and epochs, seeds 0-2, its fixed configuration plus the smallest grid that tests each
claim, and our default model on the same training rows; sized for about 90 minutes on 2 cores)
and `--full` (the paper's whole grids: a worker pool's job). Cells run in tiers: the fixed
configurations and the default model of seed 0 first, then the other seeds, then the rest of
the grid, so `--budget-minutes` (90 by default in paper mode) cuts the grid, never the core, and
the summary lists what did not run. A re-run trains only the cells still missing.

Reported per group (the study's x-value): the configuration with the best *validation*
accuracy, mean over seeds, with its test metrics reported once (docs/RESULTS.md, top), the
paper's fixed configuration (|L|=12, σ=1, β=1; Fastron γ=1, β=1), the majority rule and PyBullet's
µs per configuration on the same test configurations.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import os
import platform
import subprocess
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import torch
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from deepcollide_core.clearance import ClearanceWorld, world_factory
from deepcollide_core.dataset import Dataset
from deepcollide_core.labeling import Labeler, Rows, WorldFactory, label_options
from deepcollide_core.pipeline import run_training
from deepcollide_core.registry import Registry
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import DEFAULT_MODEL_KIND, TrainingRequest, resolve_scene
from deepcollide_core.sweep import (
    SweepRequest,
    best_by_validation,
    collect,
    expand,
    summarize,
)

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "benchmarks" / "out"
LABELS = OUT / "labels"
FIGURES = ROOT / "docs" / "figures"
RESULTS = ROOT / "docs" / "results"
"""Where `--paper` tables go (benchmarks/out is not versioned)."""

Mode = Literal["quick", "paper", "full"]
PAPER_SEEDS = [0, 1, 2]
"""The authors' three 21-DoF environments (seeds of their generator, `generate_environment.py`)."""
PAPER_BUDGET_MINUTES = 90.0
DEFAULT_SERIES = f"default ({DEFAULT_MODEL_KIND})"
"""Our default model: the kind a request gets without `model`, at its default parameters, on
the same training rows as the paper's models of the cell (not its own default dataset)."""

PAPER_DEEPCOLLIDE = {"frequencies": 12, "sigma": 1.0, "beta": 1.0}
PAPER_FASTRON = {"gamma": 1.0, "beta": 1.0}
FIXED = {"deepcollide": PAPER_DEEPCOLLIDE, "fastron": PAPER_FASTRON}
"""The paper's fixed configurations (docs/RESULTS.md, top), matched on these parameters
only."""

DEEPCOLLIDE_GRID: dict[str, list[Any]] = {
    "frequencies": [4, 8, 12],
    "sigma": [0.5, 1.0, 2.0],
    "beta": [1.0, 2.0, 5.0],
}
"""The paper's 27 DeepCollide configurations (the authors' `run_models.sh`)."""
FASTRON_GRID: dict[str, list[Any]] = {
    "gamma": [1.0, 5.0, 10.0],
    "beta": [1.0, 500.0, 1000.0],
    "max_updates": [5_000, 30_000],
    "max_support": [3_000, 10_000, 30_000],
}
"""The paper's 54 Fastron FK configurations (the authors' `run_models.sh`)."""
PARETO_DEEPCOLLIDE_GRID: dict[str, list[Any]] = {
    "frequencies": [4, 8, 12],
    "sigma": [0.5, 1.0, 2.0],
    "beta": [1.0],
}
"""`--paper`: the β = 1 plane of the paper's grid, where its accuracy front lies (§F.2)."""
QUICK_EPOCHS = 10


@dataclass(frozen=True)
class NamedSweep:
    """A sweep and the series its rows belong to (several sweeps may share one series)."""

    series: str
    sweep: SweepRequest


Plot = Callable[["Study", list[dict[str, Any]]], list[tuple[str, Figure]]]
"""A study's figures as (file-name suffix, figure): one figure per claim."""


@dataclass
class Study:
    """One of the paper's experiments, in quick, paper or full mode."""

    name: str
    title: str
    sweeps: list[NamedSweep]
    group_by: tuple[str, ...]
    """Columns whose rows compete for "best" (the x-value); seeds are averaged unless listed."""
    plot: Plot
    notes: list[str] = field(default_factory=list)


def sweep_of(
    kind: str,
    params: dict[str, list[Any]],
    *,
    robots: Sequence[int] = (3,),
    obstacles: Sequence[int] = (25,),
    arrangement: Sequence[str] = ("default",),
    seeds: Sequence[int] = (0,),
    train: Sequence[int] = (30_000,),
    test: int = 5_000,
    sampling: Sequence[str] = ("uniform",),
) -> SweepRequest:
    return SweepRequest.model_validate(
        {
            "scenes": {
                "robots": list(robots),
                "obstacles": list(obstacles),
                "arrangement": list(arrangement),
                "seeds": list(seeds),
            },
            "dataset": {"train": list(train), "test": test, "sampling": list(sampling)},
            "model": {"kind": kind, "params": params},
        }
    )


def deepcollide_params(mode: Mode, grid: dict[str, list[Any]]) -> dict[str, list[Any]]:
    """The paper's recipe (L1 loss, SGD, output BN, 50 epochs); quick mode trains 10 epochs."""
    return {"recipe": ["paper"], **grid, **({"epochs": [QUICK_EPOCHS]} if mode == "quick" else {})}


def fixed(grid: dict[str, Any]) -> dict[str, list[Any]]:
    """A one-cell grid of fixed parameters."""
    return {name: [value] for name, value in grid.items()}


def default_model(**data: Any) -> NamedSweep:
    """Our default kind at its default parameters, on `data` (the cell's own training set)."""
    return NamedSweep(DEFAULT_SERIES, sweep_of(DEFAULT_MODEL_KIND, {}, **data))


def cell_sweeps(
    mode: Mode,
    deepcollide: dict[str, list[Any]],
    fastron: dict[str, list[Any]],
    *,
    default: bool,
    composite: bool = False,
    **data: Any,
) -> list[NamedSweep]:
    """The series of one cell of `data`: the paper's two models, DeepCollide on the paper's
    recipe (`deepcollide_params`) and Fastron FK; then, with `default`, our default model on
    the same rows (what the claims compare them with) and, with `composite`, the
    compositional model at `QUICK_EPOCHS` (a quick run's stand-in for it)."""
    sweeps = [
        NamedSweep(
            "deepcollide", sweep_of("deepcollide", deepcollide_params(mode, deepcollide), **data)
        ),
        NamedSweep("fastron", sweep_of("fastron", fastron, **data)),
    ]
    if default:
        sweeps.append(default_model(**data))
    if composite:
        quick = {"epochs": [QUICK_EPOCHS]}
        sweeps.append(NamedSweep("composite", sweep_of("deepcollide-composite", quick, **data)))
    return sweeps


# Running -------------------------------------------------------------------------------------


def _label_key(request: TrainingRequest) -> str:
    """Cells with equal keys share one labelling: the scene, how the rows are drawn and what
    counts as a collision. A uniform training set is prefix-stable (seeded blocks), so its size
    is left out; a rejection or combo one is not, so it stays. The validation fraction and the
    calibration size do not change the train and test rows."""
    uniform = request.dataset.sampling == "uniform"
    dataset = request.dataset.model_dump(
        exclude={"validation_fraction", "calibration", *(("train",) if uniform else ())}
    )
    return json.dumps([request.scene.model_dump(mode="json"), dataset], sort_keys=True)


def _shared_labeler(request: TrainingRequest) -> tuple[str, WorldFactory]:
    """The labeler of a shared labelling: pair distances wherever they can be computed (their
    labels are the contact labels plus the distances), so every kind can read the rows."""
    options = label_options(request)
    if options.self_collision or options.floor:
        return "contact", CollisionWorld
    return "clearance", ClearanceWorld


def _without_clearances(data: Dataset) -> Dataset:
    return Dataset(data.q, data.y, data.terms, data.term_names, data.penetration)


@dataclass
class _Labelled:
    labeler: str
    train: Dataset
    test: Dataset
    seconds: float


class LabelStore:
    """PyBullet labels per scene × sampling × test set, on disk (`root`) and shared by every
    study and re-run; each request gets exactly the rows its own labelling would give.

    A request whose kind learns from pair distances (`clearance.world_factory`) is served only
    from a labelling that has them; the other kinds get the rows without them.
    """

    def __init__(self, cells: Iterable[TrainingRequest], root: Path = LABELS) -> None:
        self.root = root
        self._largest: dict[str, int] = {}
        for request in cells:
            key = _label_key(request)
            self._largest[key] = max(self._largest.get(key, 0), request.dataset.train)
        self._key: str | None = None
        self._held: _Labelled | None = None
        self.labelled_seconds = 0.0
        """PyBullet labelling done by this store (rows read from disk cost nothing)."""

    def _paths(self, key: str) -> tuple[Path, Path, Path]:
        digest = hashlib.sha256(key.encode()).hexdigest()[:16]
        base = self.root / digest
        return base.with_suffix(".json"), Path(f"{base}.train.npz"), Path(f"{base}.test.npz")

    def _load(self, key: str) -> _Labelled | None:
        meta_path, train_path, test_path = self._paths(key)
        if not meta_path.is_file():
            return None
        meta = json.loads(meta_path.read_text())
        if meta["key"] != key:  # a digest collision: treat as absent
            return None
        return _Labelled(
            meta["labeler"],
            Dataset.load_npz(train_path),
            Dataset.load_npz(test_path),
            float(meta["seconds"]),
        )

    def _save(self, key: str, held: _Labelled) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        meta_path, train_path, test_path = self._paths(key)
        for data, path in ((held.train, train_path), (held.test, test_path)):
            temp = path.with_name(f".{path.stem}.{os.getpid()}.npz")
            data.save_npz(temp)
            os.replace(temp, path)
        meta = {
            "key": key,
            "labeler": held.labeler,
            "train_rows": len(held.train),
            "test_rows": len(held.test),
            "seconds": held.seconds,
            "written_at": datetime.now(timezone.utc).isoformat(),
        }
        temp = meta_path.with_name(f".{meta_path.name}.{os.getpid()}")
        temp.write_text(json.dumps(meta, indent=2))
        os.replace(temp, meta_path)  # the meta last: its presence means the arrays are whole

    def _label(self, request: TrainingRequest, held: _Labelled | None, rows: int) -> _Labelled:
        """`held` grown to `rows` training rows (uniform), or a fresh labelling."""
        name, factory = _shared_labeler(request)
        dataset, scene = request.dataset, resolve_scene(request.scene)
        began = time.perf_counter()
        with Labeler(scene, label_options(request), open_world=factory) as labeler:
            if held is not None and held.labeler == name and dataset.sampling == "uniform":
                extra = labeler.rows(Rows.of(dataset, "train", len(held.train), rows))
                train, test = Dataset.concatenate([held.train, extra]), held.test
                seconds = held.seconds
            else:
                train = labeler.rows(Rows.of(dataset, "train", 0, rows))
                test = labeler.rows(Rows.of(dataset, "test", 0, dataset.test))
                seconds = 0.0
        spent = time.perf_counter() - began
        self.labelled_seconds += spent
        print(f"  labelled {name} {rows} train rows in {spent:.0f} s", flush=True)
        return _Labelled(name, train, test, seconds + spent)

    def get(self, request: TrainingRequest) -> dict[str, Dataset]:
        """Labelled splits for `request`: exactly the rows its own labelling would give."""
        key = _label_key(request)
        if key != self._key:  # cells come grouped by key: keep one labelling in memory
            self._held, self._key = self._load(key), key
        rows = max(self._largest.get(key, 0), request.dataset.train)
        held = self._held
        needs_distances = world_factory(request) is ClearanceWorld
        usable = held is not None and (held.labeler == "clearance" or not needs_distances)
        if held is None or not usable or len(held.train) < request.dataset.train:
            held = self._label(request, held if usable else None, rows)
            self._save(key, held)
            self._held = held
        train = held.train.rows(slice(0, request.dataset.train))
        test = held.test
        if not needs_distances and train.clearances is not None:
            train, test = _without_clearances(train), _without_clearances(test)
        return {"train": train, "test": test}


LabelCache = LabelStore
"""The former name."""


def is_core(request: TrainingRequest) -> bool:
    """The paper's fixed configuration or our default model: run before the rest of a grid."""
    kind, params = request.model.kind, request.model.params.model_dump()
    if kind == DEFAULT_MODEL_KIND:
        return True
    return kind in FIXED and all(params.get(k) == v for k, v in FIXED[kind].items())


def tier(request: TrainingRequest) -> int:
    """0: core cells of the first seed; 1: core cells of the other seeds; 2: the rest."""
    if not is_core(request):
        return 2
    return 0 if request.dataset.seed == min(PAPER_SEEDS) else 1


@dataclass
class RunStats:
    """What one invocation did: cells trained, reused from the registry, or left out."""

    trained: int = 0
    reused: int = 0
    skipped: list[str] = field(default_factory=list)
    labelling_seconds: float = 0.0
    cell_seconds: dict[str, float] = field(default_factory=dict)


def run_sweeps(
    sweeps: Sequence[NamedSweep],
    registry: Registry,
    *,
    budget_seconds: float | None = None,
    stats: RunStats | None = None,
    labels: Path = LABELS,
) -> list[dict[str, Any]]:
    """Train every unpublished cell (by `tier`; none started after `budget_seconds`), store
    each sweep and its collected table in the registry, and return all rows tagged with their
    series (a cell in several sweeps of one series is one row)."""
    stats = stats if stats is not None else RunStats()
    cells = [request for named in sweeps for request in expand(named.sweep)]
    unique = {r.model_id: r for r in cells}
    todo = [r for r in unique.values() if not registry.has_model(r.model_id)]
    stats.reused = len(unique) - len(todo)
    todo.sort(key=lambda r: (tier(r), _label_key(r)))  # stable: order within a labelling kept
    store = LabelStore(todo, labels)
    began = time.perf_counter()
    for index, request in enumerate(todo, 1):
        if budget_seconds is not None and time.perf_counter() - began > budget_seconds:
            stats.skipped = [r.model_id for r in todo[index - 1 :]]
            print(f"  budget spent: {len(stats.skipped)} cells left for a re-run", flush=True)
            break
        started = time.perf_counter()
        run_training(request, registry, labelled=store.get(request))
        stats.trained += 1
        stats.cell_seconds[request.model_id] = time.perf_counter() - started
        print(
            f"  [{index}/{len(todo)}] {request.model.kind} {request.model_id} "
            f"{time.perf_counter() - started:.1f} s (total {time.perf_counter() - began:.0f} s)",
            flush=True,
        )
    stats.labelling_seconds = store.labelled_seconds
    rows: list[dict[str, Any]] = []
    seen: set[tuple[str, str]] = set()
    for named in sweeps:
        sweep_id = named.sweep.sweep_id
        registry.put_sweep(
            sweep_id,
            {"sweep_id": sweep_id, "request": named.sweep.model_dump(mode="json"), "job_ids": []},
        )
        summarize(named.sweep, registry)
        for row in collect(named.sweep, registry):
            if (named.series, row["model_id"]) not in seen:
                seen.add((named.series, row["model_id"]))
                rows.append({"series": named.series, **row})
    return rows


def select(
    rows: Sequence[dict[str, Any]], group_by: Sequence[str]
) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """(validation-selected best per series × group, the fixed configuration per group; our
    default model, which has one configuration, is in both)."""
    keys = ["series", *group_by]
    best = best_by_validation(rows, group_by=keys)
    fixed_rows = [
        row
        for row in rows
        if row["kind"] == DEFAULT_MODEL_KIND
        or (row["kind"] in FIXED and all(row.get(k) == v for k, v in FIXED[row["kind"]].items()))
    ]
    fixed = best_by_validation(fixed_rows, group_by=keys)
    return best, fixed


def per_config(rows: Sequence[dict[str, Any]], group_by: Sequence[str]) -> list[dict[str, Any]]:
    """One row per series × group × configuration: its metrics averaged over the seeds."""
    return best_by_validation(rows, group_by=["series", *group_by, "config"])


def complete_seeds(rows: Sequence[dict[str, Any]], group_by: Sequence[str]) -> list[int]:
    """The seeds every cell (series, configuration and `group_by` values) has run on (else the
    first seed alone): figures average over these only, so that a budget-cut grid does not
    draw a 3-seed mean beside 1-seed points. Rows of other seeds stay in the tables."""
    configs: dict[tuple[Any, ...], set[int]] = {}
    for row in rows:
        key = (row["series"], row["config"], *(row[k] for k in group_by))
        configs.setdefault(key, set()).add(row["seed"])
    common = set.intersection(*configs.values()) if configs else set()
    if not common and configs:  # a cut grid: the first seed, and the configurations it has
        common = {min(min(seeds) for seeds in configs.values())}
    return sorted(common)


def seeds_label(seeds: Sequence[int]) -> str:
    return f"seed{'s' if len(seeds) != 1 else ''} {', '.join(str(s) for s in seeds)}"


# Tables --------------------------------------------------------------------------------------


def _fmt(value: Any, scale: float = 1.0, digits: int = 1) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value * scale:.{digits}f}"
    return str(value)


def markdown(rows: Sequence[dict[str, Any]], group_by: Sequence[str]) -> str:
    """A selection table: group, series, chosen configuration and its metrics (% and µs)."""
    columns: list[tuple[str, Callable[[dict[str, Any]], str]]] = [
        *((g, lambda r, g=g: _fmt(r.get(g), digits=3)) for g in group_by),
        ("series", lambda r: str(r["series"])),
        ("configuration", lambda r: str(r["config"]).split(" ", 1)[-1]),
        ("seeds", lambda r: str(r["n"])),
        ("val acc %", lambda r: _fmt(r["validation_accuracy"], 100)),
        (
            "test acc %",
            lambda r: (
                _fmt(r["accuracy"], 100)
                + (f" ± {r['accuracy_std'] * 100:.1f}" if r.get("accuracy_std") else "")
            ),
        ),
        ("TPR %", lambda r: _fmt(r["tpr"], 100)),
        ("TNR %", lambda r: _fmt(r["tnr"], 100)),
        ("bal. acc %", lambda r: _fmt(r["balanced_accuracy"], 100)),
        ("majority %", lambda r: _fmt(r["majority_accuracy"], 100)),
        ("train s", lambda r: _fmt(r["train_seconds"], digits=1)),
        ("µs/config", lambda r: _fmt(r["us_per_config"], digits=1)),
        ("PyBullet µs/config", lambda r: _fmt(r["pybullet_us_per_config"], digits=0)),
    ]
    header = "| " + " | ".join(name for name, _ in columns) + " |"
    lines = [header, "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row) for _, cell in columns) + " |" for row in rows]
    return "\n".join(lines)


def machine() -> str:
    return (
        f"{platform.machine()}, {os.cpu_count()} CPU cores, {torch.get_num_threads()} torch "
        f"threads, torch {torch.__version__}, Python {platform.python_version()}"
    )


# Plots ---------------------------------------------------------------------------------------

SERIES_STYLE = {
    "deepcollide": ("tab:blue", "o"),
    "fastron": ("tab:orange", "s"),
    "composite": ("tab:green", "^"),
    "default": ("tab:green", "^"),
}
PAPER_MARKER = {"marker": "*", "s": 220, "edgecolors": "black", "linewidths": 0.8, "zorder": 5}
"""The paper's reported points: a black-edged star in the series' colour."""


def style(series: str) -> tuple[str, str]:
    if series.startswith("default"):
        return SERIES_STYLE["default"]
    return SERIES_STYLE.get(series.split("-")[0], ("tab:gray", "D"))


def figure(columns: int, title: str) -> tuple[Figure, list[Axes]]:
    fig, axes = plt.subplots(1, columns, figsize=(max(5.2 * columns, 8.0), 4.2), squeeze=False)
    fig.suptitle(title, fontsize=11)
    return fig, list(axes[0])


def claim_figure(title: str, columns: int = 1, width: float = 9.0) -> tuple[Figure, list[Axes]]:
    """One claim's figure, README-sized, with room on the right for the legend."""
    fig, axes = plt.subplots(1, columns, figsize=(width, 4.4), squeeze=False)
    fig.suptitle(title, fontsize=11)
    return fig, list(axes[0])


def outside_legend(ax: Axes, **kwargs: Any) -> None:
    """The legend right of the axes, clear of the data (deduplicated labels)."""
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles, strict=True))
    ax.legend(
        unique.values(),
        unique.keys(),
        loc="upper left",
        bbox_to_anchor=(1.02, 1.0),
        fontsize=8,
        frameon=False,
        borderaxespad=0.0,
        **kwargs,
    )


def scatter(
    ax: Axes,
    rows: Sequence[dict[str, Any]],
    x: str,
    y: str,
    chosen: Sequence[dict[str, Any]] = (),
    *,
    scale: tuple[float, float] = (1.0, 100.0),
    what: str = "all configs",
) -> None:
    """Every row's test point per series (`what` they are); the `chosen` ones ringed."""
    for series in dict.fromkeys(r["series"] for r in rows):
        color, marker = style(series)
        points = [(r[x], r[y]) for r in rows if r["series"] == series and r[x] is not None]
        ax.scatter(
            [p[0] * scale[0] for p in points],
            [p[1] * scale[1] for p in points],
            c=color,
            marker=marker,
            alpha=0.55,
            label=f"{series} ({what})",
        )
    for row in chosen:
        color, marker = style(row["series"])
        ax.scatter(
            row[x] * scale[0],
            row[y] * scale[1],
            s=160,
            facecolors="none",
            edgecolors=color,
            linewidths=2,
            marker=marker,
            label=f"{row['series']}: chosen on validation",
        )
    ax.grid(alpha=0.3)


def lines(
    ax: Axes,
    rows: Sequence[dict[str, Any]],
    x: str,
    y: str,
    *,
    label: str,
    dashed: bool = False,
    scale: float = 100.0,
) -> None:
    """One line per series through (x, y) of already-aggregated rows."""
    for series in dict.fromkeys(r["series"] for r in rows):
        color, marker = style(series)
        points = sorted(
            (r[x], r[y] * scale) for r in rows if r["series"] == series and r[y] is not None
        )
        ax.plot(
            [p[0] for p in points],
            [p[1] for p in points],
            color=color,
            marker=marker,
            linestyle="--" if dashed else "-",
            label=f"{series} {label}",
        )
    ax.grid(alpha=0.3)


def majority(ax: Axes, rows: Sequence[dict[str, Any]], x: str) -> None:
    points = sorted({(r[x], r["majority_accuracy"] * 100) for r in rows})
    ax.plot([p[0] for p in points], [p[1] for p in points], color="black", linestyle=":",
            label="majority rule")  # fmt: skip


def save(fig: Figure, path: Path) -> None:
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


# Entry point ---------------------------------------------------------------------------------


def _commit() -> str:
    """The checkout's commit, "+dirty" when tracked files differ from it (the code that ran)."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "diff", "--quiet", "HEAD", "--", "deepcollide_core"], cwd=ROOT
        ).returncode
    except OSError:
        return "unknown"
    return head + ("+dirty" if dirty else "")


def _mode(args: argparse.Namespace) -> Mode:
    return "paper" if args.paper else "full" if args.full else "quick"


def main(build: Callable[[Mode], Study], argv: Sequence[str] | None = None) -> int:
    """`--quick` (default: small grids, 1 seed, minutes), `--paper` (the paper's sizes and
    epochs, seeds 0-2, the smallest grids that test its claims: about 90 min on 2 cores) or
    `--full` (the paper's whole grids: a worker pool's job)."""
    parser = argparse.ArgumentParser(description=build.__doc__)
    mode_flag = parser.add_mutually_exclusive_group()
    mode_flag.add_argument("--quick", action="store_true", help="small grids, seed 0 (default)")
    mode_flag.add_argument(
        "--paper", action="store_true", help="paper sizes, seeds 0-2, the claims' grids (~90 min)"
    )
    mode_flag.add_argument("--full", action="store_true", help="the paper's grids, seeds 0-2")
    parser.add_argument(
        "--registry",
        type=Path,
        default=None,
        help="default: benchmarks/out/paper-registry in paper mode (its own: other benchmarks "
        "retrain their models in benchmarks/out/registry), benchmarks/out/registry otherwise",
    )
    parser.add_argument("--labels", type=Path, default=LABELS, help="the shared label store")
    parser.add_argument(
        "--budget-minutes",
        type=float,
        default=None,
        help=f"start no cell after this long (paper mode: {PAPER_BUDGET_MINUTES:.0f}); cells "
        "run core first (fixed configurations and the default model, seed 0, then seeds 1-2)",
    )
    parser.add_argument(
        "--report-only", action="store_true", help="train nothing: tables and plots of what is done"
    )
    args = parser.parse_args(argv)
    mode = _mode(args)
    budget = args.budget_minutes
    if budget is None and mode == "paper":
        budget = PAPER_BUDGET_MINUTES
    registry = args.registry or OUT / ("paper-registry" if mode == "paper" else "registry")
    study = build(mode)
    tag = f"{study.name}-{mode}"
    cells = len({r.model_id for s in study.sweeps for r in expand(s.sweep)})
    load_before, started_at = os.getloadavg(), datetime.now(timezone.utc).isoformat()
    print(f"{tag}: {len(study.sweeps)} sweeps, {cells} cells; {machine()}; load {load_before}")
    began = time.perf_counter()
    stats = RunStats()
    rows = run_sweeps(
        study.sweeps,
        Registry(registry),
        budget_seconds=0.0 if args.report_only else None if budget is None else budget * 60,
        stats=stats,
        labels=args.labels,
    )
    seconds = time.perf_counter() - began
    run = {
        "started_at": started_at,
        "wall_seconds": seconds,
        "labelling_seconds": stats.labelling_seconds,
        "cells": cells,
        "trained": stats.trained,
        "reused": stats.reused,
        "skipped": len(stats.skipped),
        "budget_minutes": budget,
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "machine": machine(),
        "commit": _commit(),
    }
    out = (RESULTS if mode == "paper" else OUT) / tag
    out.mkdir(parents=True, exist_ok=True)
    runs_path = out / "runs.json"
    runs = json.loads(runs_path.read_text()) if runs_path.is_file() else []
    if not args.report_only:
        runs.append(run)
        runs_path.write_text(json.dumps(runs, indent=2) + "\n")
    compute = sum(r["wall_seconds"] for r in runs)
    done = {r["model_id"] for r in rows}
    missing = [
        f"{s.series}: {r.dataset.model_dump(include={'train', 'sampling'})} "
        f"{r.scene.model_dump(mode='json')['generate']} {r.model.params.model_dump()}"
        for s in study.sweeps
        for r in expand(s.sweep)
        if r.model_id not in done
    ]
    best, fixed_rows = select(rows, study.group_by)
    FIGURES.mkdir(parents=True, exist_ok=True)
    figures = []
    seeds = complete_seeds(rows, study.group_by)
    for suffix, fig in study.plot(study, [r for r in rows if r["seed"] in seeds]):
        path = FIGURES / f"{tag}{f'-{suffix}' if suffix else ''}.png"
        save(fig, path)
        figures.append(str(path.relative_to(ROOT)))
    summary = "\n\n".join(
        [
            f"## {study.title} ({mode} mode)",
            f"Machine: {machine()} (load average "
            f"{run['load_average_before'][0]:.1f} before, {run['load_average_after'][0]:.1f} "
            f"after this run). Cells: {len(done)} of {cells} done. Compute over "
            f"{len(runs)} run(s): {compute / 60:.1f} min wall; this run {seconds / 60:.1f} min, "
            f"{stats.trained} cells trained, {stats.reused} reused from the registry, "
            f"{stats.labelling_seconds:.0f} s of PyBullet labelling (the rest read from the "
            "label store).",
            *study.notes,
            *(["### Not run (budget)", "\n".join(f"* {m}" for m in missing)] if missing else []),
            "### Chosen on validation accuracy (test metrics reported once)",
            markdown(best, study.group_by),
            "### The paper's fixed configuration",
            markdown(fixed_rows, study.group_by),
            "Figures: " + ", ".join(figures),
        ]
    )
    (out / "summary.md").write_text(summary + "\n")
    (out / "table.json").write_text(
        json.dumps(
            {
                "study": study.name,
                "mode": mode,
                "machine": machine(),
                "wall_seconds_total": compute,
                "runs": runs,
                "cells": cells,
                "cells_done": len(done),
                "missing": missing,
                "sweep_ids": [s.sweep.sweep_id for s in study.sweeps],
                "rows": rows,
                "best": best,
                "fixed": fixed_rows,
                "figures": figures,
            },
            indent=2,
        )
        + "\n"
    )
    with open(out / "table.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(k for r in rows for k in r)))
        writer.writeheader()
        writer.writerows(rows)
    print("\n" + summary, flush=True)
    return 0


def validation_front(rows: Sequence[dict[str, Any]], cost: str) -> list[dict[str, Any]]:
    """Rows no other row beats on both lower `cost` and higher *validation* accuracy, by cost:
    the front is chosen without the test set; plot it at its test accuracy."""
    ranked = sorted(
        (r for r in rows if r[cost] is not None and r["validation_accuracy"] is not None),
        key=lambda r: (r[cost], -r["validation_accuracy"]),
    )
    front: list[dict[str, Any]] = []
    for row in ranked:
        if not front or row["validation_accuracy"] > front[-1]["validation_accuracy"]:
            front.append(row)
    return front
