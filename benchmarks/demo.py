"""The whole product in one command: start the API, train a scene through HTTP, predict.

1. starts `python -m service` on a free loopback port, access log off (jobs in-process;
   with `--redis URL` it also starts `python -m worker` and jobs go through RQ),
2. posts a generated 2-arm scene to `POST /scenes` with no `model`, so it trains the default
   (most accurate) kind, on a small dataset (20 000 train rows instead of that kind's
   200 000) to finish in a minute or two, and follows the job's progress,
3. saves the scene's picture from `GET /scenes/{id}/image`,
4. asks `POST /predict` (binary .npy body) about fresh random configurations, checks the
   answers against PyBullet, and times both warm and repeated on the same batch,
5. prints `GET /models/{id}/metrics` (offline evaluation + live serving latency).

    python benchmarks/demo.py                     # ~1–2 min on 2 cores
    python benchmarks/demo.py --redis redis://127.0.0.1:6379/0
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np
from local_service import running_service

from deepcollide_core.sampling import uniform
from deepcollide_core.scene import Scene
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.timing import median_seconds
from service.client import DeepCollideClient

REQUEST = {
    "scene": {"generate": {"robots": 2, "obstacles": 10, "seed": 0}},
    # No "model": the service's default kind. Its default dataset is 200 000 rows (minutes of
    # labelling); 20 000 keep the demo short; 5 000 calibration rows certify 99 % and 99.5 % TPR.
    "dataset": {"train": 20000, "test": 2000, "calibration": 5000, "seed": 0},
}
FRESH_CONFIGURATIONS = 2000
README_EXAMPLES = np.array([[0.0] * 14, [0, -0.5, 0, 1, 0, 0, 0] * 2])
"""The README's curl example: both arms upright (they collide here), then a free pose."""
HTTP_REPEATS = 5
PYBULLET_REPEATS = 3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--redis", help="Redis URL: run jobs through RQ with a local worker")
    parser.add_argument("--registry", type=Path, default=Path("demo-out/registry"))
    parser.add_argument("--out", type=Path, default=Path("demo-out"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("DEEPCOLLIDE_ACCESS_LOG", "false")  # our own lines, not one per request
    mode = "an RQ worker" if args.redis else "in-process jobs"
    with (
        running_service(args.registry, redis_url=args.redis) as url,
        DeepCollideClient(url, timeout=60) as client,
    ):
        print(f"API ready at {url} ({mode})")
        created = client.create_scene(REQUEST)
        print(f"POST /scenes → {created}")
        shown: set[tuple[str, str, int]] = set()

        def show(info: dict[str, Any]) -> None:
            """One line per stage and per tenth of progress, not one per poll."""
            progress = float(info["progress"] or 0)
            key = (str(info["status"]), str(info["stage"] or ""), int(progress * 10))
            if key not in shown:
                shown.add(key)
                print(f"  job {key[0]:>8} {key[1]:<11} {100 * progress:5.1f} %", flush=True)

        job = client.wait(created["job_id"], timeout=1800, poll=1.0, on_progress=show)
        model_id = job["model_id"]
        scene_info = client.scene(created["scene_id"])
        image = args.out / "scene.png"
        image.write_bytes(client.scene_image(created["scene_id"]))
        print(f"scene {created['scene_id']}: {scene_info['dof']} DoF, picture in {image}")

        manifest = client.model(model_id)
        print(f"model {model_id}: kind {manifest['kind']} (the default), {manifest['sizes']}")

        lower = np.asarray(scene_info["joint_limits"]["lower"])
        upper = np.asarray(scene_info["joint_limits"]["upper"])
        q = uniform(np.random.default_rng(2026), lower, upper, FRESH_CONFIGURATIONS)
        predicted = client.predict(model_id, q)  # also the warm-up: the model is loaded now
        http_s = median_seconds(lambda: client.predict(model_id, q), HTTP_REPEATS)
        with CollisionWorld(Scene.model_validate(scene_info["scene"])) as world:
            truth = world.label(q).collision.astype(bool)  # also PyBullet's warm-up
            pybullet_s = median_seconds(lambda: world.label(q), PYBULLET_REPEATS)
            examples = world.label(README_EXAMPLES).collision.astype(int).tolist()
        example_p = client.predict(model_id, README_EXAMPLES, probabilities=True)
        print(
            f"the README's example configurations: P(collision) "
            f"{[round(float(v), 3) for v in example_p]}, PyBullet says {examples}"
        )
        agreement = float((predicted == truth).mean())
        print(f"\nfirst configurations: predicted {predicted[:8].astype(int).tolist()}")
        print(f"                      PyBullet  {truth[:8].astype(int).tolist()}")
        print(
            f"{FRESH_CONFIGURATIONS} fresh configurations: {agreement:.1%} agree with PyBullet "
            f"(majority rule {max(truth.mean(), 1 - truth.mean()):.1%})"
        )
        print(
            f"timing, warm, one batch of {FRESH_CONFIGURATIONS} on this {os.cpu_count()}-core "
            f"machine: POST /predict (.npy, server and client here, torch's default threads) "
            f"median of {HTTP_REPEATS} requests {http_s * 1e3:.1f} ms = "
            f"{http_s / FRESH_CONFIGURATIONS * 1e6:.1f} µs/config; PyBullet (one thread) median "
            f"of {PYBULLET_REPEATS} {pybullet_s * 1e3:.1f} ms = "
            f"{pybullet_s / FRESH_CONFIGURATIONS * 1e6:.1f} µs/config; speed-up "
            f"{pybullet_s / http_s:.1f}x"
        )
        metrics = client.metrics(model_id)
        evaluation = {
            k: metrics["evaluation"][k]
            for k in ("accuracy", "tpr", "tnr", "train_seconds", "pybullet_seconds_per_config")
        }
        print("\nGET /models/{id}/metrics (abridged):")
        print(json.dumps({"evaluation": evaluation, "serving": metrics["serving"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
