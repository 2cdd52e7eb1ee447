"""OMPL adapters: plan with OMPL's planners, the checker as their state and motion validator.

Behind the optional extra `deepcollide[ompl]` (the `ompl` and `coal` wheels):

    predictor = Predictor.load(Registry("registry"), model_id)
    si = space_information(ModelEdges(predictor, safety=0.995))
    result = plan(si, start, goal, planner="RRTConnect", budget=5.0)

`ModelEdges` answers with a loaded model, `RemoteEdges` with a running service's
`/predict/segments`; `PyBulletEdges` and `CoalEdges` are the exact peers the benchmark plans
with; `recheck` labels a returned path densely with PyBullet.
"""

from deepcollide_core.planners.adapters import (
    DEFAULT_RANGE,
    PLANNERS,
    EdgeMotionValidator,
    EdgeStateValidityChecker,
    LastValid,
    PlanResult,
    plan,
    space_information,
    state,
    vector,
)
from deepcollide_core.planners.coalworld import CoalEdges, CoalWorld
from deepcollide_core.planners.edges import (
    DEFAULT_RESOLUTION,
    EdgeChecker,
    ExactEdges,
    ModelEdges,
    PyBulletEdges,
    dense_points,
    recheck,
)
from deepcollide_core.planners.remote import RemoteEdges, ServiceError

__all__ = [
    "DEFAULT_RANGE",
    "DEFAULT_RESOLUTION",
    "PLANNERS",
    "CoalEdges",
    "CoalWorld",
    "EdgeChecker",
    "EdgeMotionValidator",
    "EdgeStateValidityChecker",
    "ExactEdges",
    "LastValid",
    "ModelEdges",
    "PlanResult",
    "PyBulletEdges",
    "RemoteEdges",
    "ServiceError",
    "dense_points",
    "plan",
    "recheck",
    "space_information",
    "state",
    "vector",
]
