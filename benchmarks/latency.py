"""Speed as a planner and an operator see it: per-call latency, throughput, training, labels.

On the paper's seed-0 21-DoF scene (3 Kuka arms, 25 obstacles), FK included, every figure
beside PyBullet on the same configurations in the same run:

- library calls (`Predictor.predict_proba`: validation + the serving path) at batch 1, 20 and
  5 000, for the default kind and the existing kinds; µs per call and per configuration,
  median of repeats after warm-up, torch threads stated; each measured on the idle machine and
  again beside one busy process (a Python loop holding a core) — "contention";
- HTTP through `python -m service` on loopback: JSON batch 1 (one client, p50) and .npy batch
  20 000 (configurations/s), for the default kind;
- training the default kind on 30 000 labels, and labelling 30 000 configurations with
  PyBullet on both cores (the contact labeler and the pair-distance labeler);
- with `--default-run`: label + train + evaluate the default dataset end to end.

Models come from `--registry` (e.g. benchmarks/out/registry after precision.py) by kind, or
are trained here briefly (speed depends on a model's size, not on its accuracy).

    python benchmarks/latency.py                   # ~10 min on 2 cores, machine otherwise idle
    python benchmarks/latency.py --default-run     # + the default job, end to end
"""

from __future__ import annotations

import argparse
import cProfile
import json
import os
import pstats
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
from local_service import running_service
from report import machine as machine_info
from serving import predict_call, run_cell

from deepcollide_core.clearance import ClearanceWorld
from deepcollide_core.fastlinks import FastLinks
from deepcollide_core.labeling import Labeler, Rows
from deepcollide_core.models import import_model
from deepcollide_core.models.links import LinksHead, proven_colliding
from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.sampling import uniform
from deepcollide_core.simulation import CollisionWorld, LabelOptions
from deepcollide_core.spec import DEFAULT_MODEL_KIND, TrainingRequest, resolve_scene
from deepcollide_core.timing import median_seconds
from deepcollide_core.training import fit_model
from deepcollide_core.training.context import FitContext

OUT = Path(__file__).parent / "out"
SCENE = {"generate": {"robots": 3, "obstacles": 25, "seed": 0}}
KINDS = {
    "deepcollide-links": {"kind": "deepcollide-links", "params": {"epochs": 2}},
    "deepcollide": {"kind": "deepcollide", "params": {"frequencies": 12, "epochs": 1}},
    "deepcollide-composite": {"kind": "deepcollide-composite", "params": {"epochs": 1}},
    "spheres": {"kind": "spheres", "params": {}},
}
BATCHES = (1, 20, 5_000)
WARMUP_CALLS = 5
"""Untimed calls before each timed batch size: the first pay for allocation and caches."""


@contextmanager
def busy_core(active: bool) -> Iterator[None]:
    """One process spinning on a core for the duration (a competing CPU-bound job)."""
    if not active:
        yield
        return
    process = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        time.sleep(0.5)
        yield
    finally:
        process.terminate()
        process.wait()


def model_ids(registry: Registry, train: int) -> dict[str, str]:
    """A published model of every kind: the newest in the registry, else trained here."""
    found = {m.kind: m.model_id for m in registry.list_models() if m.request.scene == SCENE_SOURCE}
    ids = {}
    for kind, model in KINDS.items():
        if kind in found:
            ids[kind] = found[kind]
            continue
        request = TrainingRequest.model_validate(
            {
                "scene": SCENE,
                "dataset": {"train": train, "test": 2000, "calibration": 2000},
                "model": model,
            }
        )
        print(
            f"training a {kind} model briefly (speed does not depend on accuracy) ...", flush=True
        )
        ids[kind] = run_training(request, registry)
    return ids


SCENE_SOURCE = TrainingRequest.model_validate({"scene": SCENE, "model": KINDS["deepcollide"]}).scene


def library_rows(registry: Registry, ids: dict[str, str], q: np.ndarray) -> list[dict[str, Any]]:
    rows = []
    with CollisionWorld(resolve_scene(SCENE_SOURCE)) as world:
        pybullet_us = world.seconds_per_configuration(q[:2000]) * 1e6
    for kind, model_id in ids.items():
        predictor = Predictor.load(registry, model_id, "cpu")
        for loaded in (False, True):
            with busy_core(loaded):
                for batch in BATCHES:
                    rows_q = q[:batch]
                    repeats = 200 if batch < 100 else 7
                    seconds = median_seconds(
                        partial(predictor.predict_proba, rows_q), repeats, warmup=WARMUP_CALLS
                    )
                    rows.append(
                        {
                            "kind": kind,
                            "contention": loaded,
                            "batch": batch,
                            "us_per_call": seconds * 1e6,
                            "us_per_config": seconds / batch * 1e6,
                            "pybullet_us_per_config": pybullet_us,
                            "speedup": pybullet_us / (seconds / batch * 1e6),
                            "threads": torch.get_num_threads(),
                        }
                    )
                    print(
                        f"{kind:>22} {'busy' if loaded else 'idle'} batch {batch:>5}: "
                        f"{seconds * 1e6:9.1f} µs/call, {rows[-1]['speedup']:.1f}× PyBullet",
                        flush=True,
                    )
        predictor.close()
    return rows


def verified_rows(registry: Registry, model_id: str, q: np.ndarray) -> dict[str, float]:
    """Verified mode (`verify=True`): µs per configuration at batch 20 and 5 000 (PyBullet
    re-checking the uncertain band included), and its agreement with PyBullet and share
    re-checked on 5 000 fresh configurations."""
    predictor = Predictor.load(registry, model_id, "cpu")
    rows = q[:5_000]
    with CollisionWorld(resolve_scene(SCENE_SOURCE)) as world:
        truth = world.label(rows).collision.astype(bool)
        pybullet_us = world.seconds_per_configuration(rows[:2_000]) * 1e6

    def answer(batch: np.ndarray) -> np.ndarray:
        probability = predictor.predict_proba(batch)
        return predictor.decide(batch.astype(np.float32), probability, 0.5, verify=True).collision

    out: dict[str, float] = {"pybullet_us_per_config": pybullet_us}
    for batch in (20, 5_000):
        chunk = rows[:batch]
        seconds = median_seconds(
            partial(answer, chunk), 100 if batch < 100 else 5, warmup=WARMUP_CALLS
        )
        out[f"us_per_config_batch{batch}"] = seconds / batch * 1e6
    full = predictor.decide(rows.astype(np.float32), predictor.predict_proba(rows), 0.5, True)
    out["agreement"] = float(np.mean(full.collision == truth))
    out["fraction_verified"] = float(full.verified.mean())
    predictor.close()
    print(f"verified mode: {out}", flush=True)
    return out


def http_rows(root: Path, model_id: str, q: np.ndarray) -> dict[str, float]:
    with running_service(root, quiet=True) as url:
        json_one = run_cell(url, predict_call(model_id, q[:1], binary=False), 1, seconds=3.0)
        npy_big = run_cell(url, predict_call(model_id, q[:20_000], binary=True), 1, seconds=6.0)
    return {
        "json_batch1_p50_ms": json_one["p50_ms"],
        "npy_batch20000_configs_per_s": npy_big["configs_per_s"],
    }


def labeling_rows(scene_request: TrainingRequest) -> dict[str, float]:
    """Seconds to label 30 000 uniform configurations on every core, by each labeler."""
    scene = resolve_scene(scene_request.scene)
    rows = Rows.of(scene_request.dataset, "train", 0, 30_000)
    out = {}
    for name, factory in (("contacts", CollisionWorld), ("pair distances", ClearanceWorld)):
        with Labeler(scene, LabelOptions(), open_world=factory) as labeler:
            labeler.rows(Rows.of(scene_request.dataset, "train", 0, 2_000))  # start the pool
            began = time.perf_counter()
            labeler.rows(rows)
            out[name] = time.perf_counter() - began
        print(f"label 30 000 ({name}): {out[name]:.1f} s on {os.cpu_count()} cores", flush=True)
    return out


def training_seconds(registry: Registry) -> float:
    """Fit the default kind on 30 000 labels (labels cached first, so only training counts)."""
    request = TrainingRequest.model_validate(
        {"scene": SCENE, "dataset": {"train": 30_000, "test": 0, "calibration": 0}}
    )
    scene = resolve_scene(request.scene)
    factory = ClearanceWorld
    with Labeler(scene, LabelOptions(), open_world=factory) as labeler:
        data = labeler.rows(Rows.of(request.dataset, "train", 0, 30_000))
    train, validation = data.split(request.dataset.validation_fraction)
    kinematics = ClearanceWorld(scene).kinematics
    began = time.perf_counter()
    fit_model(request.model, kinematics, train, validation, context=FitContext(scene))
    seconds = time.perf_counter() - began
    print(f"train {DEFAULT_MODEL_KIND} on 30 000 labels: {seconds:.0f} s", flush=True)
    return seconds


def default_run() -> dict[str, float]:
    """The default job end to end in a fresh registry: label, train, evaluate, publish."""
    root = Path(tempfile.mkdtemp(prefix="deepcollide-default-"))
    request = TrainingRequest.model_validate({"scene": SCENE})
    stages: dict[str, float] = {}
    began = time.perf_counter()

    def progress(stage: str, fraction: float) -> None:
        stages.setdefault(stage, time.perf_counter() - began)

    run_training(request, Registry(root), progress=progress)
    total = time.perf_counter() - began
    print(f"default job ({request.dataset.train} train labels): {total:.0f} s", flush=True)
    return {"total_s": total, **{f"{k}_started_s": v for k, v in stages.items()}}


def profile_rows(registry: Registry, model_id: str, q: np.ndarray) -> str:
    """Where a small call's time goes: torch operations per call and their CPU time, for the
    torch serving path (GPUs, gradients) and for the compiled pass the CPU serves with
    (torch.profiler, batch 1/20)."""
    from torch.profiler import ProfilerActivity, profile

    predictor = Predictor.load(registry, model_id, "cpu")
    module = predictor.module
    if not isinstance(module, FastLinks):
        return f"the {DEFAULT_MODEL_KIND} serving path is {type(module).__name__}, not FastLinks"
    lines = ["| path | batch | torch ops per call | their CPU µs per call | top operations |"]
    lines.append("|---|---|---|---|---|")
    for batch in (1, 20):
        x = torch.from_numpy(q[:batch]).float()
        paths = [("torch", partial(module.clearance, x))]
        if module.tables is not None:
            paths.append(("compiled", partial(module.compiled_clearance, x)))
        for name, call in paths:
            with torch.inference_mode():
                for _ in range(10):
                    call()
                with profile(activities=[ProfilerActivity.CPU]) as trace:
                    for _ in range(20):
                        call()
            events = [e for e in trace.key_averages() if e.key.startswith("aten::")]
            ops = sum(e.count for e in events) / 20
            cpu = sum(e.self_cpu_time_total for e in events) / 20
            top = sorted(events, key=lambda e: -e.self_cpu_time_total)[:4]
            names = ", ".join(f"{e.key[6:]} ×{e.count // 20}" for e in top)
            lines.append(f"| {name} | {batch} | {ops:.0f} | {cpu:.0f} | {names} |")
    return "\n".join(lines)


def pair_rows(registry: Registry, model_id: str, q: np.ndarray) -> str:
    """Which pairs a call's networks see: per configuration, the broadphase's candidates, the
    mid-phase's settled ones, and the ambiguous ones with and without a configuration
    already proved colliding (those ask no network), 5 000 uniform configurations."""
    tensors, manifest = registry.load_model(model_id)
    model = import_model(tensors, manifest.architecture)
    head = model.head
    assert isinstance(head, LinksHead)
    with torch.inference_mode():
        rot, pos = head.frames(model.features(torch.from_numpy(q[:5_000]).float()))
        row, a, b = head.layout.candidates(rot, pos).pairs()
        lb, ub = head.pair_bounds(rot, pos, row, a, b)
    n = min(len(q), 5_000)
    ambiguous = (lb <= 0) & (ub >= 0)
    proven = proven_colliding(row, ub, n)[row]
    counts = {
        "candidate pairs": len(row),
        "proved free (lb > 0)": int((lb > 0).sum()),
        "proved penetrating (ub < 0)": int((ub < 0).sum()),
        "ambiguous": int(ambiguous.sum()),
        "ambiguous, in a configuration proved colliding (no network)": int(
            (ambiguous & proven).sum()
        ),
        "ambiguous, asked of a network": int((ambiguous & ~proven).sum()),
    }
    lines = [
        f"pairs per configuration ({n} uniform configurations; "
        f"{float(proven_colliding(row, ub, n).float().mean()):.1%} of them proved colliding)",
        "",
        "| pairs | per configuration |",
        "|---|---|",
    ]
    lines += [f"| {name} | {count / n:.2f} |" for name, count in counts.items()]
    return "\n".join(lines)


def python_profile_rows(registry: Registry, model_id: str, q: np.ndarray, batch: int = 20) -> str:
    """Where a planner-sized `Predictor.predict_proba` call spends its time by Python-level
    function (cProfile, 200 calls after warm-up): the compiled pass's stages, the products,
    validation and the glue between them."""
    predictor = Predictor.load(registry, model_id, "cpu")
    calls = 200
    chunks = [q[i * batch : (i + 1) * batch] for i in range(calls)]
    for chunk in chunks[:20]:
        predictor.predict_proba(chunk)
    profiler = cProfile.Profile()
    profiler.enable()
    for chunk in chunks:
        predictor.predict_proba(chunk)
    profiler.disable()
    predictor.close()
    stats = pstats.Stats(profiler)
    total = stats.total_tt  # type: ignore[attr-defined]
    rows = sorted(stats.stats.items(), key=lambda item: -item[1][2])  # type: ignore[attr-defined]
    lines = [
        f"cProfile, batch {batch}, {calls} calls: {total / calls * 1e3:.2f} ms per call "
        "under the profiler",
        "",
        "| function | calls per call | own ms per call | share |",
        "|---|---|---|---|",
    ]
    for (path, line, name), (_, ncalls, own, _, _) in rows[:12]:
        where = f"{Path(path).name}:{line}({name})" if line else name
        lines.append(
            f"| `{where}` | {ncalls / calls:.1f} | {own / calls * 1e3:.3f} | {own / total:.0%} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--registry", type=Path, default=None)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--train", type=int, default=3_000, help="rows for briefly trained models")
    parser.add_argument("--default-run", action="store_true")
    parser.add_argument("--profile", action="store_true", help="only the op profile of calls")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    root = args.registry or Path(tempfile.mkdtemp(prefix="deepcollide-latency-"))
    registry = Registry(root)
    ids = model_ids(registry, args.train)
    manifest = registry.get_manifest(ids[DEFAULT_MODEL_KIND])
    rng = np.random.default_rng(11)
    q = uniform(
        rng,
        np.asarray(manifest.joint_limits.lower),
        np.asarray(manifest.joint_limits.upper),
        20_000,
    )
    command = " ".join(["python benchmarks/latency.py", *(sys.argv[1:] if argv is None else argv)])
    if args.profile:
        model_id = ids[DEFAULT_MODEL_KIND]
        pairs, torch_ops = pair_rows(registry, model_id, q), profile_rows(registry, model_id, q)
        python = {b: python_profile_rows(registry, model_id, q, b) for b in (1, 20)}
        print(f"{pairs}\n{torch_ops}")
        for text in python.values():
            print(f"\n{text}")
        OUT.mkdir(exist_ok=True)
        profile: dict[str, Any] = {"command": command, "machine": machine_info(), "models": ids}
        profile.update(pairs=pairs, torch_ops=torch_ops, python=python)
        (OUT / "latency-profile.json").write_text(json.dumps(profile, indent=2))  # report.py
        return 0
    results: dict[str, Any] = {"models": ids, "threads": args.threads}
    results["library"] = library_rows(registry, ids, q)
    results["verified"] = verified_rows(registry, ids[DEFAULT_MODEL_KIND], q)
    results["http"] = http_rows(root, ids[DEFAULT_MODEL_KIND], q)
    results["train_30k_s"] = training_seconds(registry)
    results["label_30k_s"] = labeling_rows(TrainingRequest.model_validate({"scene": SCENE}))
    if args.default_run:
        results["default_run"] = default_run()
    lines = [
        "| kind | batch | idle µs/call | idle µs/config | × PyBullet "
        "| beside a busy core µs/config | slowdown |",
        "|---|---|---|---|---|---|---|",
    ]
    by_key = {(r["kind"], r["batch"], r["contention"]): r for r in results["library"]}
    for kind in ids:
        for batch in BATCHES:
            idle, busy = by_key[(kind, batch, False)], by_key[(kind, batch, True)]
            lines.append(
                f"| {kind} | {batch} | {idle['us_per_call']:.0f} | {idle['us_per_config']:.2f} "
                f"| {idle['speedup']:.1f}× | {busy['us_per_config']:.2f} "
                f"| {busy['us_per_config'] / idle['us_per_config']:.1f}× |"
            )
    pybullet = results["library"][0]["pybullet_us_per_config"]
    verified = results["verified"]
    lines += [
        "",
        f"PyBullet (contact labeler, one thread): {pybullet:.0f} µs/config on the same rows.",
        f"Verified mode, default kind: {verified['us_per_config_batch20']:.1f} µs/config at "
        f"batch 20, {verified['us_per_config_batch5000']:.1f} at batch 5 000 (PyBullet "
        f"{verified['pybullet_us_per_config']:.0f}); agreement with PyBullet "
        f"{verified['agreement'] * 100:.2f} %, {verified['fraction_verified'] * 100:.1f} % "
        "re-checked, on 5 000 fresh configurations.",
        f"HTTP, default kind: JSON batch 1 p50 {results['http']['json_batch1_p50_ms']:.2f} ms; "
        f".npy batch 20 000 {results['http']['npy_batch20000_configs_per_s']:,.0f} configs/s.",
        f"Train {DEFAULT_MODEL_KIND} on 30 000 labels: {results['train_30k_s']:.0f} s.",
        "Label 30 000 configurations on both cores: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in results["label_30k_s"].items())
        + ".",
    ]
    if args.default_run:
        lines.append(f"Default job end to end: {results['default_run']['total_s']:.0f} s.")
    text = "\n".join(lines)
    machine = f"{os.cpu_count()} cores, torch {torch.__version__}, {args.threads} torch threads"
    print(f"\n{machine}\n\n{text}")
    OUT.mkdir(exist_ok=True)
    (OUT / "latency.md").write_text(f"{machine}\n\n{text}\n")
    results.update(command=command, machine=machine_info())  # what report.py names under its tables
    (OUT / "latency.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
