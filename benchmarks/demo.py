"""The whole product in one command: start the API, train a scene through HTTP, predict.

1. starts `python -m service` on a free loopback port (jobs in-process; with `--redis URL`
   it also starts `python -m worker` and jobs go through RQ),
2. posts a generated 2-arm scene to `POST /scenes` and follows the job's progress,
3. saves the scene's picture from `GET /scenes/{id}/image`,
4. asks `POST /predict` (binary .npy body) about fresh random configurations and checks the
   answers against PyBullet,
5. prints `GET /models/{id}/metrics` (offline evaluation + live serving latency).

    python benchmarks/demo.py                     # ~1–2 min on 2 cores
    python benchmarks/demo.py --redis redis://127.0.0.1:6379/0
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from local_service import running_service

from deepcollide_core.sampling import uniform
from deepcollide_core.scene import Scene
from deepcollide_core.simulation import CollisionWorld
from service.client import DeepCollideClient

REQUEST = {
    "scene": {"generate": {"robots": 2, "obstacles": 10, "seed": 0}},
    "dataset": {"train": 8000, "test": 2000, "sampling": "uniform", "seed": 0},
    "model": {"kind": "deepcollide", "params": {"frequencies": 8, "epochs": 20}},
}
FRESH_CONFIGURATIONS = 2000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--redis", help="Redis URL: run jobs through RQ with a local worker")
    parser.add_argument("--registry", type=Path, default=Path("demo-out/registry"))
    parser.add_argument("--out", type=Path, default=Path("demo-out"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    mode = "an RQ worker" if args.redis else "in-process jobs"
    with (
        running_service(args.registry, redis_url=args.redis) as url,
        DeepCollideClient(url, timeout=60) as client,
    ):
        print(f"API ready at {url} ({mode})")
        created = client.create_scene(REQUEST)
        print(f"POST /scenes → {created}")
        job = client.wait(
            created["job_id"],
            timeout=1800,
            poll=1.0,
            on_progress=lambda info: print(
                f"  job {info['status']:>8} {info['stage'] or '':<11} "
                f"{100 * (info['progress'] or 0):5.1f} %",
                flush=True,
            ),
        )
        model_id = job["model_id"]
        scene_info = client.scene(created["scene_id"])
        image = args.out / "scene.png"
        image.write_bytes(client.scene_image(created["scene_id"]))
        print(f"scene {created['scene_id']}: {scene_info['dof']} DoF, picture in {image}")

        lower = np.asarray(scene_info["joint_limits"]["lower"])
        upper = np.asarray(scene_info["joint_limits"]["upper"])
        q = uniform(np.random.default_rng(2026), lower, upper, FRESH_CONFIGURATIONS)
        began = time.perf_counter()
        predicted = client.predict(model_id, q)
        http_seconds = time.perf_counter() - began
        with CollisionWorld(Scene.model_validate(scene_info["scene"])) as world:
            began = time.perf_counter()
            truth = world.label(q).collision.astype(bool)
            pybullet_seconds = time.perf_counter() - began
        agreement = float((predicted == truth).mean())
        print(f"\nfirst configurations: predicted {predicted[:8].astype(int).tolist()}")
        print(f"                      PyBullet  {truth[:8].astype(int).tolist()}")
        print(
            f"{FRESH_CONFIGURATIONS} fresh configurations: {agreement:.1%} agree with PyBullet "
            f"(majority rule {max(truth.mean(), 1 - truth.mean()):.1%}); one HTTP request took "
            f"{http_seconds * 1e3:.0f} ms vs PyBullet {pybullet_seconds * 1e3:.0f} ms"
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
