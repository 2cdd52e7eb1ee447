"""Plan a motion with OMPL's RRTConnect, every state and edge checked by a DeepCollide model.

    python examples/ompl_plan.py --registry registry --model-id m-...          # in this process
    python examples/ompl_plan.py --url http://127.0.0.1:8000 --model-id m-...  # over HTTP

Locally the model answers each edge in one `Predictor.check_segments` call; with `--url` each
edge is one `POST /predict/segments` (`.npy`) to a running service, and this process needs
neither torch's threads nor PyBullet. `--verify` (the default) has PyBullet re-check what the
model is unsure of, `--safety 0.995` asks for a certified level; a bare threshold lets the
planner find the model's mistakes (peers.md §2). `--budget` is CPU seconds of this process
(over HTTP the server's time is not in it).
"""

from __future__ import annotations

import argparse

import numpy as np
from ompl import util as ou

from deepcollide_core.planners import (
    PLANNERS,
    EdgeChecker,
    ModelEdges,
    RemoteEdges,
    plan,
    space_information,
)
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry

parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
where = parser.add_mutually_exclusive_group(required=True)
where.add_argument("--url", help="a running service")
where.add_argument("--registry", help="a registry directory, to load the model here")
parser.add_argument("--model-id", required=True)
parser.add_argument("--api-key")
parser.add_argument("--safety", type=float, help="a certified target TPR, such as 0.995")
parser.add_argument("--verify", action=argparse.BooleanOptionalAction, default=True)
parser.add_argument("--planner", choices=sorted(PLANNERS), default="RRTConnect")
parser.add_argument("--budget", type=float, default=10.0, help="CPU seconds")
parser.add_argument("--resolution", type=float, default=0.05, help="rad per joint along edges")
parser.add_argument("--seed", type=int, default=0)
args = parser.parse_args()
ou.setLogLevel(ou.LOG_WARN)
ou.RNG.setSeed(args.seed + 1)  # OMPL's seeds are positive

if args.url:

    def checker(resolution: float) -> EdgeChecker:
        """The model's edge checks at `resolution` rad per joint, over HTTP."""
        return RemoteEdges(
            args.url,
            args.model_id,
            resolution,
            safety=args.safety,
            verify=args.verify,
            api_key=args.api_key,
        )

else:
    predictor = Predictor.load(Registry(args.registry), args.model_id)

    def checker(resolution: float) -> EdgeChecker:
        """The model's edge checks at `resolution` rad per joint, in this process."""
        return ModelEdges(predictor, resolution, safety=args.safety, verify=args.verify)


edges = checker(args.resolution)
si = space_information(edges)

# Start and goal: uniform configurations the model calls free, as far apart as found.
rng = np.random.default_rng(args.seed)
candidates = rng.uniform(edges.lower, edges.upper, (100, edges.dof))
free = np.array([q for q in candidates if edges.is_free(q)])
if len(free) < 2:
    raise SystemExit(f"the model calls {100 - len(free)} of 100 random configurations colliding")
start = free[0]
goal = free[np.argmax(np.linalg.norm(free - start, axis=1))]

result = plan(si, start, goal, planner=args.planner, budget=args.budget)
if result.path is None:
    raise SystemExit(f"no path: {result.status} after {result.seconds:.1f} CPU s")
print(
    f"path: {len(result.path)} waypoints, {result.length:.2f} rad from start to goal "
    f"({np.linalg.norm(goal - start):.2f} rad straight); {result.status} by {args.planner} in "
    f"{result.seconds:.2f} CPU s, {si.getMotionValidator().motions} edges checked"
)
fine = checker(0.01)
path_edges = zip(result.path[:-1], result.path[1:], strict=True)
hits = sum(fine.first_collision(a, b) is not None for a, b in path_edges)
verdict = f"{hits} edges COLLIDE between its points at {args.resolution} rad" if hits else "free"
print(f"re-checked every 0.01 rad by the model: {verdict}")
