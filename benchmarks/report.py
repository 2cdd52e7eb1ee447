"""Write docs/PERFORMANCE.md's tables from the benchmarks' results files.

The tables sit between marker comments in the page, `<!-- report:NAME -->` and
`<!-- /report:NAME -->`; everything outside the markers is hand-written prose and stays as it
is. Each table is rendered from one results file, with a line under it naming the command that
wrote the file, the machine, the batch sizes and the file itself:

| region | results file | written by |
|---|---|---|
| `latency`, `targets` | `latency.json` | `benchmarks/latency.py` |
| `profile` | `latency-profile.json` | `benchmarks/latency.py --profile` |
| `scaling` | `precision.json` (its `results.scaling`) | `benchmarks/precision.py --obstacles …` |
| `serving` | `serving.json` | `benchmarks/serving.py` |
| `edges` | `edges.json` | `benchmarks/edges.py` |
| `widths` | `edges.json` (its `widths`) | `benchmarks/edges.py --widths 128 64` |

A region whose file is missing is left as it is (and named on stderr), so `make bench` can run
a subset. The files a table was rendered from are copied to `--keep` (docs/results/bench by
default), so the repository holds the data behind every table it shows.

    python benchmarks/report.py                           # benchmarks/out → docs/PERFORMANCE.md
    python benchmarks/report.py --results docs/results/bench   # re-render from the kept files
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
RESULTS = Path(__file__).parent / "out"
DOC = ROOT / "docs" / "PERFORMANCE.md"
KEEP = ROOT / "docs" / "results" / "bench"
DEFAULT_KIND = "deepcollide-links"
REGION = re.compile(r"(<!-- report:([a-z-]+) -->\n)(.*?)(<!-- /report:\2 -->)", re.DOTALL)
OPENING = re.compile(r"<!-- report:([a-z-]+) -->")


def machine() -> dict[str, Any]:
    """What a results file should record about the machine it ran on (benchmarks call this
    when they write one): CPU model and the vector units that change our speed, cores, torch
    version and threads."""
    import torch

    cpu = platform.processor() or platform.machine()
    flags: set[str] = set()
    try:
        with open("/proc/cpuinfo") as info:
            for line in info:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
                if cpu and flags:
                    break
    except OSError:
        pass
    units = [name for name in ("amx_bf16", "avx512_bf16", "avx512f", "avx2") if name in flags]
    return {
        "cpu": cpu,
        "vector_units": units,
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
    }


def describe_machine(info: Any) -> str:
    """One line for a results file's `machine` (a dict from `machine()`, or an older string)."""
    if info is None:
        return "machine not recorded"
    if not isinstance(info, dict):
        return str(info)
    units = ", ".join(info.get("vector_units") or []) or "vector units not recorded"
    text = f"{info.get('cpu', 'CPU not recorded')} ({units}), {info.get('cores')} cores"
    if info.get("torch"):
        text += f", torch {info['torch']}"
    if info.get("torch_threads"):
        text += f", {info['torch_threads']} torch threads"
    if info.get("conditions"):
        text += f", {info['conditions']}"
    return text


def number(value: float, digits: int = 1) -> str:
    """`12 345.6`: thousands apart by a space, as the docs write them."""
    return f"{value:,.{digits}f}".replace(",", " ")


def milliseconds(value: float) -> str:
    """Latencies: two decimals below 10 ms, where a batch-1 answer lives."""
    return number(value, 2 if value < 10 else 1)


def batch_label(batch: int) -> str:
    return number(batch, 0)


def provenance(data: dict[str, Any], path: Path, details: str) -> str:
    """The line under a table: command, machine, setting, results file (and where the file
    came from, when it says)."""
    command = data.get("command") or "command not recorded"
    line = f"*`{command}` · {describe_machine(data.get('machine'))} · {details} · `{path}`"
    if data.get("source"):
        line += f" ({data['source']})"
    return line + "*"


def table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def _library(data: dict[str, Any]) -> dict[tuple[str, int, bool], dict[str, Any]]:
    return {(r["kind"], int(r["batch"]), bool(r["contention"])): r for r in data["library"]}


def _kinds(data: dict[str, Any]) -> list[str]:
    kinds: list[str] = []
    for row in data["library"]:
        if row["kind"] not in kinds:
            kinds.append(row["kind"])
    return kinds


def _pybullet(data: dict[str, Any]) -> float:
    return float(data["library"][0]["pybullet_us_per_config"])


def render_latency(data: dict[str, Any], path: Path) -> str:
    """Library calls by kind and batch, idle and beside a busy core (latency.py)."""
    rows = _library(data)
    batches = sorted({batch for _, batch, _ in rows})
    body = []
    for kind in _kinds(data):
        for batch in batches:
            idle, busy = rows.get((kind, batch, False)), rows.get((kind, batch, True))
            if idle is None:
                continue
            name = f"{kind} (default)" if kind == DEFAULT_KIND else kind
            cells = [
                name,
                batch_label(batch),
                number(idle["us_per_call"], 0),
                number(idle["us_per_config"]),
                f"{idle['speedup']:.1f}×",
            ]
            if busy is None:
                cells += ["–", "–"]
            else:
                slowdown = busy["us_per_config"] / idle["us_per_config"]
                cells += [number(busy["us_per_config"]), f"{slowdown:.1f}×"]
            body.append(cells)
    header = ["kind", "batch", "µs/call", "µs/config", "× PyBullet"]
    header += ["beside a busy core µs/config", "slowdown"]
    details = (
        f"`Predictor.predict_proba` (validation + serving path, FK included), median of repeats, "
        f"batches {', '.join(batch_label(b) for b in batches)}; PyBullet (contact labeler, one "
        f"thread) {_pybullet(data):.0f} µs/config on the same rows in the same run; beside a busy "
        "core: the same call while one other process spins on a core"
    )
    return "\n".join([*table(header, body), "", provenance(data, path, details)])


@dataclass(frozen=True)
class Target:
    """A speed goal of the project: `at_most` (or at least) `goal`, `unit`, of what `measure`
    reads from latency.json (None: not in this run)."""

    figure: str
    goal: float
    unit: str
    measure: Callable[[dict[str, Any]], float | None]
    at_most: bool = True
    detail: Callable[[dict[str, Any]], str] | None = None
    """What the measured figure rests on (e.g. the two timings of a ratio)."""


def _call(batch: int, per: str = "us_per_config") -> Callable[[dict[str, Any]], float | None]:
    def measure(data: dict[str, Any]) -> float | None:
        row = _library(data).get((DEFAULT_KIND, batch, False))
        return None if row is None else float(row[per])

    return measure


def _worst_slowdown(data: dict[str, Any]) -> float | None:
    rows = _library(data)
    ratios = [
        rows[(kind, batch, True)]["us_per_config"] / rows[(kind, batch, False)]["us_per_config"]
        for kind, batch, busy in rows
        if kind == DEFAULT_KIND and not busy and (kind, batch, True) in rows
    ]
    return max(ratios) if ratios else None


def _verified_speedup(batch: int) -> Callable[[dict[str, Any]], float | None]:
    def measure(data: dict[str, Any]) -> float | None:
        verified = data.get("verified") or {}
        us = verified.get(f"us_per_config_batch{batch}")
        return None if not us else float(verified["pybullet_us_per_config"]) / float(us)

    return measure


def _verified_timings(batch: int) -> Callable[[dict[str, Any]], str]:
    def detail(data: dict[str, Any]) -> str:
        verified = data["verified"]
        us, pybullet = verified[f"us_per_config_batch{batch}"], verified["pybullet_us_per_config"]
        return f"{number(us)} vs PyBullet's {pybullet:.0f} µs/config"

    return detail


def _get(*keys: str, scale: float = 1.0) -> Callable[[dict[str, Any]], float | None]:
    def measure(data: dict[str, Any]) -> float | None:
        value: Any = data
        for key in keys:
            if not isinstance(value, dict) or key not in value:
                return None
            value = value[key]
        return float(value) * scale

    return measure


TARGETS = [
    Target("library call, batch 1", 100.0, "µs", _call(1, "us_per_call")),
    Target("library, batch 20, per configuration", 5.0, "µs", _call(20)),
    Target("library, batch 5 000, per configuration", 3.0, "µs", _call(5_000)),
    Target("beside a busy core, worst slowdown over the batches", 2.0, "×", _worst_slowdown),
    Target("HTTP JSON, batch 1, one client, p50", 1.0, "ms", _get("http", "json_batch1_p50_ms")),
    Target(
        "HTTP .npy, batch 20 000",
        150_000.0,
        "configurations/s",
        _get("http", "npy_batch20000_configs_per_s"),
        at_most=False,
    ),
    Target("train on 30 000 labels", 60.0, "s", _get("train_30k_s")),
    Target(
        "verified mode: agreement with PyBullet",
        99.95,
        "%",
        _get("verified", "agreement", scale=100.0),
        at_most=False,
    ),
    Target(
        "verified mode: rows re-checked",
        5.0,
        "%",
        _get("verified", "fraction_verified", scale=100.0),
    ),
    Target(
        "verified mode vs PyBullet, batch 20",
        10.0,
        "×",
        _verified_speedup(20),
        False,
        _verified_timings(20),
    ),
    Target(
        "verified mode vs PyBullet, batch 5 000",
        10.0,
        "×",
        _verified_speedup(5_000),
        False,
        _verified_timings(5_000),
    ),
    Target("the default job end to end", 180.0, "s", _get("default_run", "total_s")),
]


def _amount(value: float, unit: str) -> str:
    if unit == "%":
        return f"{value:.2f} %"
    digits = 0 if value >= 100 or unit in {"s", "configurations/s"} else 1
    return f"{number(value, digits)}{'' if unit == '×' else ' '}{unit}"


def render_targets(data: dict[str, Any], path: Path) -> str:
    """The project's speed targets for the default kind against this run (latency.py)."""
    rows = []
    for target in TARGETS:
        value = target.measure(data)
        if value is None:
            continue
        met = value <= target.goal if target.at_most else value >= target.goal
        factor = value / target.goal if target.at_most else target.goal / value
        verdict = "met" if met else f"missed ({factor:.1f}×)"
        sign = "≤" if target.at_most else "≥"
        measured = _amount(value, target.unit)
        if target.detail is not None:
            measured += f" ({target.detail(data)})"
        rows.append(
            [target.figure, f"{sign} {_amount(target.goal, target.unit)}", measured, verdict]
        )
    for name, seconds in (data.get("label_30k_s") or {}).items():
        rows.append(
            [
                f"label 30 000 with PyBullet on every core ({name})",
                "report",
                f"{seconds:.1f} s",
                "reported",
            ]
        )
    details = (
        f"default kind ({DEFAULT_KIND}), the same run as the table above; the batch is in each "
        "figure's name; HTTP through `python -m service` on loopback, one client on the same "
        "machine; verified mode's agreement and share re-checked on 5 000 fresh configurations"
    )
    header = ["figure", "target", "measured", "verdict"]
    return "\n".join([*table(header, rows), "", provenance(data, path, details)])


def render_profile(data: dict[str, Any], path: Path) -> str:
    """Which pairs reach a network, and torch operations per small call
    (latency.py --profile writes both tables as it prints them)."""
    parts = [data["pairs"], "", data["torch_ops"], ""]
    details = "the default kind's seed-0 model; the batch is in each table"
    return "\n".join([*parts, provenance(data, path, details)])


def _per_batch(timings: dict[str, Any], batch: int) -> float:
    """µs at `batch` of a `{batch: µs}` mapping (its keys are strings once read from JSON)."""
    return float(timings[str(batch)])


def _change(first: float, last: float) -> str:
    return f"{(last / first - 1) * 100:+.0f} %"


def render_scaling(data: dict[str, Any], path: Path) -> str:
    """µs per configuration against the obstacle count (precision.py --obstacles)."""
    scaling = data["results"]["scaling"]
    counts = scaling["obstacles"]
    accuracy = scaling["accuracy"]
    timings = scaling["us_per_config"]
    links, spheres, bullet = (timings[k] for k in (DEFAULT_KIND, "spheres", "pybullet"))
    rows = []
    for i, count in enumerate(counts):
        rows.append(
            [
                str(count),
                f"{accuracy[DEFAULT_KIND][i] * 100:.2f}",
                f"{accuracy['spheres'][i] * 100:.2f}",
                f"{_per_batch(links[i], 5_000):.1f} / {_per_batch(links[i], 20):.1f}",
                f"{_per_batch(spheres[i], 5_000):.1f} / {_per_batch(spheres[i], 20):.1f}",
                f"{_per_batch(bullet[i], 5_000):.0f}",
                f"{_per_batch(bullet[i], 5_000) / _per_batch(links[i], 5_000):.1f}×",
            ]
        )
    first, last = 0, len(counts) - 1
    if last > first:

        def grew(series: list[Any]) -> str:
            return _change(_per_batch(series[first], 5_000), _per_batch(series[last], 5_000))

        rows.append(
            [
                f"{counts[first]} → {counts[last]}",
                "",
                "",
                f"{grew(links)} (batch 5 000)",
                f"{grew(spheres)} (batch 5 000)",
                grew(bullet),
                "",
            ]
        )
    header = [
        "obstacles",
        f"{DEFAULT_KIND} accuracy %",
        "spheres accuracy %",
        f"{DEFAULT_KIND} µs/config (batch 5 000 / 20)",
        "spheres µs/config (5 000 / 20)",
        "PyBullet µs/config",
        f"{DEFAULT_KIND} × PyBullet (5 000)",
    ]
    details = (
        f"seed {scaling.get('seed', 0)}, 3 Kuka arms, {number(scaling.get('labels', 30_000), 0)}-"
        "label models, serving module alone (no input validation), batches 5 000 and 20, every "
        "model and PyBullet re-timed back to back on the same test rows"
    )
    results = data["results"]
    meta = {
        "command": results.get("command"),
        "machine": results.get("machine") or data.get("machine"),
        "source": data.get("source"),
    }
    return "\n".join([*table(header, rows), "", provenance(meta, path, details)])


def render_serving(data: dict[str, Any], path: Path) -> str:
    """HTTP throughput and latency by route, body, batch and clients (serving.py)."""
    pybullet = float(data["pybullet_us_per_config"])
    rows = [
        [
            cell.get("route", "/predict"),
            cell["body"],
            batch_label(cell["batch"]),
            str(cell["clients"]),
            str(cell["requests"]),
            number(cell["configs_per_s"], 0),
            number(cell["us_per_config"], 2),
            milliseconds(cell["p50_ms"]),
            milliseconds(cell["p99_ms"]),
            f"{cell.get('pybullet_us', pybullet) / cell['us_per_config']:.1f}×",
        ]
        for cell in data["cells"]
    ]
    header = ["route", "body", "batch", "clients", "requests", "items/s", "µs/item"]
    header += ["p50 ms", "p99 ms", "× PyBullet"]
    details = (
        f"{data.get('model', 'model not recorded')}; one `python -m service` process, clients on "
        f"the same machine (loopback); an item is a configuration (an edge for "
        f"`/predict/segments`); PyBullet {pybullet:.0f} µs/config in the same run"
    )
    if "pybullet_us_per_edge" in data:
        details += f" and {data['pybullet_us_per_edge']:.0f} µs per edge with early exit"
    if data.get("in_process_ms"):
        inside = ", ".join(f"{name} {ms:.2f} ms" for name, ms in data["in_process_ms"].items())
        details += f"; the whole app called in process (no socket, no client), batch 1: {inside}"
    return "\n".join([*table(header, rows), "", provenance(data, path, details)])


def render_edges(data: dict[str, Any], path: Path) -> str:
    """A planner's calls (edges, small batches) against PyBullet on the same work (edges.py)."""
    rows = []
    for row in data["rows"]:
        if row["ratio"] is None:  # a count, not a time
            continue
        rows.append(
            [
                row["call"],
                number(row["ours_us"]),
                number(row["pybullet_us"]),
                f"{row['ratio']:.1f}×",
            ]
        )
    counts = [row for row in data["rows"] if row["ratio"] is None]
    details = f"{data.get('model_id', 'model not recorded')}, one thread, {data.get('edges')} edges"
    details += "".join(
        f"; {row['call']}: {row['ours_us']} / {row['pybullet_us']}" for row in counts
    )
    header = ["call", "ours µs", "PyBullet µs", "× PyBullet"]
    return "\n".join([*table(header, rows), "", provenance(data, path, details)])


WIDTH_CALLS = (
    ("one edge, free?, safety 0.995", "one edge free? at safety 0.995"),
    ("64 edges per call, per edge, free?, safety 0.995", "64 edges a call, per edge"),
    ("predict_proba, batch 1, per configuration", "batch 1"),
    ("predict_proba, batch 5000, per configuration", "batch 5 000, per config"),
)
"""(edges.py row, column) of the width trade: the calls whose time the networks' width sets."""


def render_widths(data: dict[str, Any], path: Path) -> str:
    """The pair networks' width against accuracy, certified TNR and a planner's calls, every
    width timed in one run (edges.py --widths)."""
    widths = data.get("widths") or []
    header = ["pair-network width", "accuracy %", "TPR / TNR % at certified 99.5 %"]
    header += [f"{label} µs (× PyBullet)" for _, label in WIDTH_CALLS]
    rows = []
    for entry in widths:
        timed = {row["call"]: row for row in entry["rows"]}
        cells = [str(entry["hidden"]), number(100 * entry["accuracy"], 2)]
        if entry.get("tnr_at_safety") is None:
            cells.append("not certified")
        else:
            cells.append(f"{100 * entry['tpr_at_safety']:.2f} / {100 * entry['tnr_at_safety']:.1f}")
        for call, _ in WIDTH_CALLS:
            row = timed.get(call)
            cells.append("–" if row is None else f"{number(row['ours_us'])} (×{row['ratio']:.1f})")
        rows.append(cells)
    details = "seed-0 21-DoF scene, 30k labels, test split of 5 000 rows, one thread"
    return "\n".join([*table(header, rows), "", provenance(data, path, details)])


Renderer = Callable[[dict[str, Any], Path], str]
SECTIONS: dict[str, tuple[str, Renderer]] = {
    "latency": ("latency.json", render_latency),
    "targets": ("latency.json", render_targets),
    "profile": ("latency-profile.json", render_profile),
    "scaling": ("precision.json", render_scaling),
    "serving": ("serving.json", render_serving),
    "edges": ("edges.json", render_edges),
    "widths": ("edges.json", render_widths),
}
"""Region name → (results file, renderer)."""


def has_data(name: str, data: dict[str, Any]) -> bool:
    """Whether a results file holds what a region needs (precision.json has no scaling
    without --obstacles)."""
    if name == "scaling":
        results = data.get("results")
        return isinstance(results, dict) and bool(results.get("scaling"))
    return True


def replace_regions(text: str, rendered: dict[str, str]) -> str:
    """`text` with the inside of each `report:NAME` region in `rendered` replaced; the rest,
    and every other region, kept byte for byte. An opening marker without its closing one is
    an error (a typo would otherwise swallow the page)."""
    opened = OPENING.findall(text)
    closed = {match.group(2) for match in REGION.finditer(text)}
    unclosed = [name for name in opened if name not in closed]
    if unclosed:
        raise ValueError(f"report region(s) without a closing marker: {', '.join(unclosed)}")
    if len(opened) != len(set(opened)):
        raise ValueError("a report region appears twice")

    def swap(match: re.Match[str]) -> str:
        name = match.group(2)
        if name not in rendered:
            return match.group(0)
        return f"{match.group(1)}{rendered[name].rstrip()}\n{match.group(4)}"

    return REGION.sub(swap, text)


def render(results: Path, text: str, shown: Path | None = None) -> tuple[str, list[str]]:
    """(the page with every region that has data re-rendered, the files used). `shown` is the
    directory the provenance lines name (default: `results`)."""
    rendered: dict[str, str] = {}
    used: list[str] = []
    for name in OPENING.findall(text):
        if name not in SECTIONS:
            raise ValueError(f"no renderer for report region {name!r}; known: {sorted(SECTIONS)}")
        filename, renderer = SECTIONS[name]
        path = results / filename
        if not path.is_file():
            print(f"report:{name}: {path} not found, region left as it is", file=sys.stderr)
            continue
        data = json.loads(path.read_text())
        if not has_data(name, data):
            print(f"report:{name}: {path} holds no data for it, left as it is", file=sys.stderr)
            continue
        rendered[name] = renderer(data, (shown or results) / filename)
        used.append(filename)
    return replace_regions(text, rendered), sorted(set(used))


def relative(path: Path) -> Path:
    try:
        return path.resolve().relative_to(ROOT)
    except ValueError:
        return path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--results", type=Path, default=RESULTS, help="where the files are")
    parser.add_argument("--doc", type=Path, default=DOC, help="the page to write")
    parser.add_argument("--keep", default=str(KEEP), help="copy the files used here ('' to skip)")
    args = parser.parse_args(argv)
    keep = Path(args.keep) if args.keep else None
    same = keep is not None and keep.resolve() == args.results.resolve()
    shown = relative(keep if keep is not None else args.results)
    text, used = render(args.results, args.doc.read_text(), shown)
    args.doc.write_text(text)
    if keep is not None and not same:
        keep.mkdir(parents=True, exist_ok=True)
        for filename in used:
            shutil.copyfile(args.results / filename, keep / filename)
    print(f"{relative(args.doc)}: regions rendered from {', '.join(used) or 'no files'}")
    return 0


__all__ = ["SECTIONS", "machine", "render", "replace_regions"]

if __name__ == "__main__":
    sys.exit(main())
