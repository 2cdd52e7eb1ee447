"""OMPL's validators backed by an edge checker, the `SpaceInformation` they live in, and `plan`.

OMPL asks a `StateValidityChecker` about states and a `MotionValidator` about motions; both
call an `EdgeChecker` (edges.py), so one motion is one edge check: one `check_segments` call
for a model, one `/predict/segments` request remotely, an early-exit walk for PyBullet and Coal.

OMPL's C++ `checkMotion(s1, s2, lastValid)` (used by the KPIECE family, not by RRTConnect,
RRT* or AORRTC) cannot be overridden through the ompl 2.0.1 bindings: their trampoline answers
it with the two-argument `checkMotion` and leaves `lastValid` as the caller set it (fraction 0,
"nothing valid"), which is safe but uninformed. From Python, `checkMotion(s1, s2, last_valid)`
fills a `LastValid` the way OMPL's discrete validator fills `lastValid`.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from ompl import base as ob
from ompl import geometric as og

from deepcollide_core.planners.edges import EdgeChecker

__all__ = [
    "DEFAULT_RANGE",
    "PLANNERS",
    "EdgeMotionValidator",
    "EdgeStateValidityChecker",
    "LastValid",
    "PlanResult",
    "plan",
    "space_information",
    "state",
    "vector",
]

DEFAULT_RANGE = 1.5
"""The planners' step (rad, Euclidean in joint space): the longest edge they ask about."""
PLANNERS: dict[str, Callable[[ob.SpaceInformation], ob.Planner]] = {
    "RRTConnect": og.RRTConnect,
    "AORRTC": og.AORRTC,
}
"""What `plan` runs: a feasible planner (returns its first path) and an asymptotically optimal
one (shortens its path until the budget is spent). Both take `setRange`."""


def vector(value: ob.State, dof: int) -> np.ndarray:
    """A real-vector state's joint values, (dof,) float64."""
    return np.array(value[0:dof], dtype=np.float64)


def state(si: ob.SpaceInformation, q: np.ndarray) -> ob.State:
    """A new state of `si` holding `q` (dof,); Python owns it (OMPL copies what it keeps)."""
    new = si.allocState()
    new[0 : si.getStateDimension()] = [float(v) for v in q]
    return new


@dataclass
class LastValid:
    """OMPL's `lastValid` out-parameter: `state` gets the last valid point of a motion found
    invalid, `fraction` its place along the motion (0..1)."""

    state: ob.State
    fraction: float = 0.0


class EdgeStateValidityChecker(ob.StateValidityChecker):
    """A state is valid iff the edge checker calls it free."""

    def __init__(self, si: ob.SpaceInformation, checker: EdgeChecker) -> None:
        super().__init__(si)
        self.checker = checker
        self.states = 0

    def isValid(self, value: ob.State) -> bool:
        self.states += 1
        q = vector(value, self.checker.dof)
        return self.checker.is_trusted(q) or self.checker.is_free(q)


class EdgeMotionValidator(ob.MotionValidator):
    """A motion is valid iff the edge checker calls the straight edge free: one check per call.

    Holds no reference to its `SpaceInformation`, which owns it (a cycle through C++ that
    Python's collector cannot see)."""

    def __init__(self, si: ob.SpaceInformation, checker: EdgeChecker) -> None:
        super().__init__(si)
        self.checker = checker
        self.motions = 0
        self.invalid = 0

    def checkMotion(self, s1: ob.State, s2: ob.State, last_valid: LastValid | None = None) -> bool:
        dof = self.checker.dof
        start, end = vector(s1, dof), vector(s2, dof)
        self.motions += 1
        # Only a caller that wants the last valid state needs the earliest collision.
        hit = self.checker.motion_collision(start, end, earliest=last_valid is not None)
        if hit is None:
            return True
        self.invalid += 1
        if last_valid is not None:
            fraction = self.checker.last_free_fraction(start, end, hit)
            last_valid.state[0:dof] = [float(v) for v in start + fraction * (end - start)]
            last_valid.fraction = fraction
        return False


def space_information(checker: EdgeChecker) -> ob.SpaceInformation:
    """OMPL's space for `checker`'s scene: a real-vector space bounded by its joint limits, the
    checker as state and motion validator, and OMPL's own checking resolution set to the
    checker's (a fraction of the space's extent; a Euclidean step of `resolution` moves no joint
    further), for whatever OMPL discretises itself."""
    space = ob.RealVectorStateSpace(checker.dof)
    bounds = ob.RealVectorBounds(checker.dof)
    for joint, (low, high) in enumerate(zip(checker.lower, checker.upper, strict=True)):
        bounds.setLow(joint, float(low))
        bounds.setHigh(joint, float(high))
    space.setBounds(bounds)
    si = ob.SpaceInformation(space)
    si.setStateValidityChecker(EdgeStateValidityChecker(si, checker))
    si.setMotionValidator(EdgeMotionValidator(si, checker))
    si.setStateValidityCheckingResolution(min(1.0, checker.resolution / space.getMaximumExtent()))
    si.setup()
    return si


@dataclass(frozen=True)
class PlanResult:
    """One query's outcome. `path` (k, dof), start and goal included, only for an exact
    solution; `status` is OMPL's (e.g. "Exact solution", "Timeout", "Invalid start");
    `seconds` is this process's CPU time (`time.process_time`), simplification included."""

    path: np.ndarray | None
    status: str
    seconds: float

    @property
    def length(self) -> float | None:
        """Joint-space path length (rad, Euclidean): OMPL's path-length objective."""
        if self.path is None:
            return None
        return float(np.linalg.norm(np.diff(self.path, axis=0), axis=1).sum())


_EXACT_SOLUTION = "Exact solution"
"""`PlannerStatus.asString()` of a planner that reached the goal."""


def plan(
    si: ob.SpaceInformation,
    start: np.ndarray,
    goal: np.ndarray,
    *,
    planner: str = "RRTConnect",
    budget: float = 5.0,
    step: float = DEFAULT_RANGE,
    simplify: bool = True,
) -> PlanResult:
    """A path from `start` to `goal` (dof,) by OMPL's `planner` (a `PLANNERS` name) within
    `budget` CPU seconds of this process, then, with `simplify`, shortened by OMPL's path
    simplifier (which checks its shortcuts with the same validators) until the same deadline
    (one pass at least). CPU time, not wall time: a checker that waits on others does not
    spend the budget, one that computes does (`math.inf`: no limit)."""
    began = time.process_time()
    # An `si` of `space_information` has an edge checker; any other is asked through OMPL.
    checker: EdgeChecker | None = getattr(si.getStateValidityChecker(), "checker", None)
    # OMPL sleeps until its deadline on an invalid goal, and a CPU-time deadline never comes
    # while it sleeps: ask first. The endpoints admitted are trusted for this query.
    for name, q in (("start", start), ("goal", goal)):
        if not (checker.endpoint_is_free(q) if checker else si.isValid(state(si, q))):
            return PlanResult(None, f"Invalid {name}", time.process_time() - began)
    if checker is None:
        return _solve(si, start, goal, planner, budget, step, simplify, began)
    checker.trust(start, goal)
    try:
        return _solve(si, start, goal, planner, budget, step, simplify, began)
    finally:
        checker.trust()


def _solve(
    si: ob.SpaceInformation,
    start: np.ndarray,
    goal: np.ndarray,
    planner: str,
    budget: float,
    step: float,
    simplify: bool,
    began: float,
) -> PlanResult:
    ends = {"start": state(si, start), "goal": state(si, goal)}
    if planner == "AORRTC" and si.checkMotion(ends["start"], ends["goal"]):
        # AORRTC (ompl 2.0.1; ompl/ompl#1420) misbuilds the path of its first straight-edge
        # check as goal -> ... -> goal, simplifies it to length 0 and answers "Invalid goal"
        # whenever the start-goal edge is free. That edge is the shortest path: answer it.
        straight = np.stack([start, goal]).astype(np.float64)
        return PlanResult(straight, _EXACT_SOLUTION, time.process_time() - began)
    setup = og.SimpleSetup(si)
    setup.setStartAndGoalStates(ends["start"], ends["goal"])
    chosen = PLANNERS[planner](si)
    chosen.setRange(step)
    setup.setPlanner(chosen)
    deadline = began + budget
    limit = ob.PlannerTerminationCondition(lambda: time.process_time() >= deadline)
    status = setup.solve(limit)
    path = None
    # AORRTC (ompl 2.0.1) may answer "Invalid goal" with a two-state path of length 0 as its
    # "exact" solution (the bug above): only OMPL's word counts.
    if status.asString() == _EXACT_SOLUTION and setup.haveExactSolutionPath():
        if simplify:
            setup.simplifySolution(limit)
        solution = setup.getSolutionPath()
        dof = si.getStateDimension()
        path = np.array([vector(s, dof) for s in solution.getStates()])
    return PlanResult(path, status.asString(), time.process_time() - began)
