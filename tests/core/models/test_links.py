"""`deepcollide-links`: its geometry summaries, broadphase, box frames and a trained model."""

from __future__ import annotations

import math
import multiprocessing
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from deepcollide_core import linkedges, linkskernel
from deepcollide_core.calibration import OVERALL_POSITIVES, TERM_TPR_TARGET
from deepcollide_core.clearance import MAX_DISTANCE
from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import IncompatibleModel, InvalidInput
from deepcollide_core.fastlinks import FastLinks
from deepcollide_core.geometry.distances import point_box_distance
from deepcollide_core.geometry.links import link_geometries
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.labeling import TERM_TOP_UP_FACTOR, Labeler, Rows, label_options
from deepcollide_core.linkpairs import PairLayout, link_shapes
from deepcollide_core.manifest import Manifest
from deepcollide_core.models import CollisionModel, export_model, import_model
from deepcollide_core.models.links import (
    CLEARANCE_UNIT,
    LOGIT_METRES,
    PROVEN_OFFSET,
    LinksConfig,
    LinksHead,
    canonical_box_frame,
    clearance_of_probability,
    proven_colliding,
    with_term_margins,
)
from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.scene import resolve_urdf
from deepcollide_core.segments import (
    SegmentAnswer,
    interpolate,
    intervals,
    intervals_within,
    points_needed,
    summarise,
)
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import DatasetSpec, TrainingRequest
from deepcollide_core.spheres import SphereChecker
from deepcollide_core.termmargins import calibration_parts, proven_colliding_rows
from deepcollide_core.training.links import focus
from tests.helpers import two_arm_scene

pytestmark = pytest.mark.slow

KUKA = "kuka_iiwa/model.urdf"


def test_bounding_spheres_contain_every_hull_vertex() -> None:
    shapes = link_shapes(KUKA)
    geometries = link_geometries(resolve_urdf(KUKA))
    assert [s.link for s in shapes] == [g.link for g in geometries] == list(range(-1, 7))
    for shape, geometry in zip(shapes, geometries, strict=True):
        points = np.concatenate([piece.outer.vertices for piece in geometry.pieces])
        gap = np.linalg.norm(points - np.array(shape.centre), axis=1).max()
        assert gap <= shape.radius - 0.001 + 1e-9  # the collision margin is inside it too
        assert len(shape.keypoints) == 7
    assert link_shapes(KUKA) == shapes  # deterministic (and cached)


def test_canonical_box_frame_is_a_box_symmetry_into_one_domain() -> None:
    rng = np.random.default_rng(0)
    points = torch.from_numpy(rng.normal(0, 0.3, (500, 7, 3)))
    for cube, half in ((True, (0.1, 0.1, 0.1)), (False, (0.05, 0.2, 0.1))):
        flags = torch.full((500,), cube)
        out = canonical_box_frame(points, flags)
        extents = torch.tensor(half, dtype=points.dtype).expand(500, 7, 3)
        torch.testing.assert_close(
            point_box_distance(out, extents), point_box_distance(points, extents)
        )
        first = out[:, 0]
        if cube:
            assert bool((first[:, 0] >= first[:, 1]).all())
            assert bool((first[:, 1] >= first[:, 2].abs()).all())
        else:
            assert bool((first[:, :2] >= 0).all())
        # a rotation: distances between points and the handedness of triangles are kept
        torch.testing.assert_close(torch.cdist(out, out), torch.cdist(points, points))
        a, b, c = (points[:, i] - points[:, 0] for i in (1, 2, 3))
        x, y, z = (out[:, i] - out[:, 0] for i in (1, 2, 3))
        volume = torch.linalg.det(torch.stack([a, b, c], dim=1))
        torch.testing.assert_close(torch.linalg.det(torch.stack([x, y, z], dim=1)), volume)


def test_candidates_contain_every_pair_pybullet_sees_touching() -> None:
    scene = two_arm_scene()
    kinematics = SceneKinematics.from_scene(scene)
    layout = PairLayout(scene, kinematics)
    with CollisionWorld(scene) as world:
        q = np.random.default_rng(2).uniform(world.lower, world.upper, (400, world.dof))
        colliding = world.label(q).collision.astype(bool)
    rot, pos = layout.with_bases(*kinematics.link_frames(torch.from_numpy(q)))
    row, _, _ = layout.candidates(rot, pos).pairs()
    has_candidate = np.zeros(len(q), dtype=bool)
    has_candidate[row.numpy()] = True
    assert colliding.any() and bool(np.all(has_candidate[colliding]))


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> tuple[Registry, str]:
    root = tmp_path_factory.mktemp("links")
    request = TrainingRequest.model_validate(
        {
            "scene": two_arm_scene().model_dump(),
            "dataset": {"train": 3000, "test": 1000, "calibration": 4000, "seed": 3},
            "model": {"kind": "deepcollide-links", "params": {"epochs": 6, "hidden": 64}},
        }
    )
    registry = Registry(root)
    return registry, run_training(request, registry)


def _uniform_rows(
    registry: Registry, model_id: str, seed: int
) -> tuple[CollisionModel, Manifest, torch.Tensor]:
    """A stored model, its manifest and 2 000 uniform configurations of its scene."""
    tensors, manifest = registry.load_model(model_id)
    model = import_model(tensors, manifest.architecture)
    q = np.random.default_rng(seed).uniform(
        manifest.joint_limits.lower, manifest.joint_limits.upper, (2000, manifest.dof)
    )
    return model, manifest, torch.from_numpy(q).float()


def _calibration_split(registry: Registry, manifest: Manifest) -> Dataset:
    """A stored model's calibration split, labelled again (seeded rows: the same ones)."""
    dataset = manifest.request.dataset
    scene = registry.get_scene(manifest.scene_id)
    with Labeler(scene, label_options(manifest.request), workers=1) as labeler:
        return labeler.rows(Rows.of(dataset, "calibration", 0, dataset.calibration))


def test_trained_model_beats_the_majority_rule_and_reports_its_nets(
    trained: tuple[Registry, str],
) -> None:
    registry, model_id = trained
    manifest = registry.get_manifest(model_id)
    evaluation = manifest.evaluation
    assert manifest.kind == "deepcollide-links"
    assert evaluation.accuracy is not None and evaluation.majority_accuracy is not None
    assert evaluation.accuracy > evaluation.majority_accuracy + 0.03
    nets = manifest.training["history"]["nets"]
    assert set(nets) == {"box", "sphere", "object", "link"}
    assert nets.pop("object")["train_pairs"] == 0  # no mesh or cloud in this scene
    assert all(net["train_pairs"] > 0 for net in nets.values())
    tensors, _ = registry.load_model(model_id)
    assert not [name for name in tensors if ".object." in name]  # stored as before meshes
    head = import_model(tensors, manifest.architecture).head
    assert isinstance(head, LinksHead)
    older = head.config.to_dict()  # a config stored before object obstacles existed
    older["trained"] = {k: v for k, v in older["trained"].items() if k != "object"}
    assert LinksConfig.from_dict(older).trained == {**older["trained"], "object": False}


def test_export_import_round_trip_is_exact(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    tensors, manifest = registry.load_model(model_id)
    model = import_model(tensors, manifest.architecture)
    again = import_model(*export_model(model))
    q = torch.from_numpy(
        np.random.default_rng(4).uniform(
            manifest.joint_limits.lower, manifest.joint_limits.upper, (300, manifest.dof)
        )
    ).float()
    with torch.no_grad():
        torch.testing.assert_close(again(q), model(q), rtol=0, atol=0)
        head = model.head
        assert isinstance(head, LinksHead)
        clearance = head.clearance(model.features(q))
        torch.testing.assert_close(model(q), -clearance / LOGIT_METRES)


def test_gradient_matches_finite_differences(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    predictor = Predictor.load(registry, model_id)
    rng = np.random.default_rng(5)
    q = rng.uniform(predictor.lower * 0.8, predictor.upper * 0.8, (40, predictor.dof))
    logits, gradient = predictor.logit_gradient(q)
    assert gradient.shape == q.shape and np.isfinite(gradient).all()
    step = 1e-3
    checked = 0
    for i in range(len(q)):
        direction = rng.normal(size=predictor.dof)
        direction /= np.linalg.norm(direction)
        ahead, _ = predictor.logit_gradient((q[i] + step * direction)[None])
        behind, _ = predictor.logit_gradient((q[i] - step * direction)[None])
        numeric = (ahead[0] - behind[0]) / (2 * step)
        if abs(logits[i]) > 1e3:  # no candidate pair: the logit is a constant
            continue
        # piecewise smooth (the nearest pair can switch): most points match closely
        checked += math.isclose(numeric, gradient[i] @ direction, rel_tol=0.05, abs_tol=0.5)
    assert checked >= 25


def test_segments_agree_with_the_points_they_check(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    predictor = Predictor.load(registry, model_id)
    rng = np.random.default_rng(6)
    segments = rng.uniform(predictor.lower, predictor.upper, (30, 2, predictor.dof))
    answer = predictor.check_segments(segments, resolution=0.1)
    for m, segment in enumerate(segments):
        steps = max(1, math.ceil(np.abs(segment[1] - segment[0]).max() / 0.1 - 1e-9))
        points = segment[0] + np.linspace(0, 1, steps + 1)[:, None] * (segment[1] - segment[0])
        hits = predictor.predict_proba(points) >= 0.5
        assert bool(answer.free[m]) == (not hits.any())
        first = answer.first_collision[m]
        assert (first is None) == (not hits.any())
        if first is not None:
            assert first == pytest.approx(np.argmax(hits) / steps)


def test_model_is_the_default_kind(tmp_path: Path) -> None:
    request = TrainingRequest.model_validate({"scene": two_arm_scene().model_dump()})
    assert request.model.kind == "deepcollide-links"
    assert request.dataset.train == 200_000  # the kind's default dataset
    explicit = TrainingRequest.model_validate(
        {"scene": two_arm_scene().model_dump(), "model": {"kind": "deepcollide-links"}}
    )
    assert explicit.model_id == request.model_id


def test_fast_path_answers_as_the_model(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    threads = torch.get_num_threads()
    tensors, manifest = registry.load_model(model_id)
    model = import_model(tensors, manifest.architecture)
    q = torch.from_numpy(
        np.random.default_rng(7).uniform(
            manifest.joint_limits.lower, manifest.joint_limits.upper, (2000, manifest.dof)
        )
    ).float()
    with torch.no_grad():
        reference = model(q)
        fast = FastLinks(model).eval()
        assert fast.tables is not None  # numba is there: the CPU answers by the compiled pass
        try:
            for count in (2, 1):  # the batch split across two threads, and whole
                torch.set_num_threads(count)
                torch.testing.assert_close(fast(q), reference, atol=2e-3, rtol=1e-4)
        finally:
            torch.set_num_threads(threads)
        torch.testing.assert_close(  # the torch path (GPUs, gradients)
            -fast.clearance(q) / LOGIT_METRES, reference, atol=2e-3, rtol=1e-4
        )
        for batch in (1, 3):  # batches too small to hold every kind of pair
            torch.testing.assert_close(fast(q[:batch]), reference[:batch], atol=2e-3, rtol=1e-4)
            torch.testing.assert_close(
                -fast.clearance(q[:batch]) / LOGIT_METRES, reference[:batch], atol=2e-3, rtol=1e-4
            )
        bf16 = FastLinks(model, torch.bfloat16)(q)
        assert float(((bf16 > 0) == (reference > 0)).float().mean()) > 0.995


def test_compiled_pass_equals_the_torch_pass(trained: tuple[Registry, str]) -> None:
    """The compiled CPU pass (what serves, certifies and walks edges) is the torch pass
    (GPUs, gradients) within 1e-5 m of clearance, with and without term margins, whole and
    split across threads."""
    registry, model_id = trained
    tensors, manifest = registry.load_model(model_id)
    model = import_model(tensors, manifest.architecture)
    rng = np.random.default_rng(12)
    q = rng.uniform(manifest.joint_limits.lower, manifest.joint_limits.upper, (1000, manifest.dof))
    q32 = torch.from_numpy(q).float()
    for margins in (False, True):
        fast = FastLinks(model, margins=margins).eval()
        assert fast.compiled is not None
        compiled = linkskernel.clearances(fast.compiled, q, MAX_DISTANCE, PROVEN_OFFSET)
        split = linkskernel.clearances(fast.compiled, q, MAX_DISTANCE, PROVEN_OFFSET, 2)
        with torch.no_grad():
            eager = fast.clearance(q32).double().numpy()
        np.testing.assert_allclose(compiled, eager, atol=1e-5)
        np.testing.assert_array_equal(split, compiled)
        assert (compiled < MAX_DISTANCE).mean() > 0.2  # the rows reach pairs, not just the cap


def test_rake_visits_every_point_once_spread_out_first() -> None:
    for steps in (1, 2, 7, 30, 64):
        order = np.empty(steps + 1, dtype=np.int64)
        linkedges._rake(steps, order)
        assert sorted(order.tolist()) == list(range(steps + 1))
        assert order[0] == steps and order[-1] == 0  # the new state first, the known one last
        if steps >= 8:  # then the middle, and the next two split the halves
            assert order[1] == steps // 2
            assert order[2] < steps // 2 < order[3]
            # after 2^k interior points no gap between visited points exceeds steps / 2^k
            for k in (2, 3):
                seen = np.sort(np.concatenate([[0], order[: 2**k]]))
                assert np.diff(seen).max() <= math.ceil(steps / 2**k)


def test_compiled_edge_intervals_count_as_the_interpolation_does() -> None:
    """The walk's step counts are `segments.intervals` (else its fractions and point counts
    would differ from answering every point), and it refuses what `intervals_within` refuses."""
    rng = np.random.default_rng(4)
    start = rng.uniform(-2, 2, (200, 7))
    end = start + rng.normal(scale=0.4, size=start.shape) * (rng.random((200, 1)) < 0.9)
    end[:4] = start[:4]  # zero-length edges count one interval
    end[3, 0] += 0.3  # a step of six resolutions (within rounding)
    segments = np.stack([start, end], axis=1)
    for resolution in (0.05, 0.013, 0.3, 10.0):
        steps = linkedges.edge_intervals(segments, resolution, 10**9)
        assert steps is not None and steps.dtype == np.int64
        np.testing.assert_array_equal(steps, intervals(segments, resolution).astype(np.int64))
    assert linkedges.edge_intervals(segments[3:4], 0.05, 10**9).tolist() == [6]  # type: ignore[union-attr]
    needed = points_needed(segments, 0.05)
    assert linkedges.edge_intervals(segments, 0.05, needed) is not None
    for resolution, cap in ((0.05, needed - 1), (0.0, 10**9), (-1.0, 10**9), (math.nan, 10**9)):
        assert linkedges.edge_intervals(segments, resolution, cap) is None
        with pytest.raises(InvalidInput):  # (TooManyPoints is an InvalidInput)
            intervals_within(segments, resolution, cap)
    assert linkedges.edge_intervals(segments, 1e-300, 10**9) is None  # more than any cap


def _planner_edges(predictor: Predictor, count: int, seed: int) -> np.ndarray:
    """Edges as a planner asks them: from configurations PyBullet calls free toward random
    targets 1.5 rad away (clipped to the limits)."""
    rng = np.random.default_rng(seed)
    assert predictor.scene is not None
    with CollisionWorld(predictor.scene) as world:
        q = rng.uniform(predictor.lower, predictor.upper, (8 * count, predictor.dof))
        start = q[~world.label(q).collision.astype(bool)][:count]
    direction = rng.normal(size=start.shape)
    direction *= 1.5 / np.abs(direction).max(axis=1, keepdims=True)
    end = np.clip(start + direction, predictor.lower, predictor.upper)
    return np.stack([start, end], axis=1)


def _batch_answer(predictor: Predictor, segments: np.ndarray, **options: object) -> SegmentAnswer:
    """The batch path's answer: every point interpolated and answered in one call."""
    cut = predictor.threshold_for(options.get("safety"), options.get("threshold"))  # type: ignore[arg-type]
    points = interpolate(segments, 0.05)
    q = points.q.astype(np.float32)
    probability = predictor.predict_proba(q, margined=options.get("safety") is not None)
    answer = predictor.decide(q, probability, cut, bool(options.get("verify", False)))
    free, first = summarise(points, answer.collision)
    return SegmentAnswer(free, first, len(q), int(answer.verified.sum()), cut)


@pytest.mark.parametrize(
    "options",
    [{}, {"threshold": 0.2}, {"threshold": 0.9}, {"safety": 0.995}, {"verify": True}],
    ids=["default", "threshold-0.2", "threshold-0.9", "safety", "verify"],
)
def test_edge_walk_answers_as_every_point_would(
    trained: tuple[Registry, str], options: dict[str, object]
) -> None:
    """The compiled walk (rake order, early exit) decides every edge as answering all its
    points in one batch does, reports the same first collision, and checks fewer points."""
    registry, model_id = trained
    predictor = Predictor.load(registry, model_id)
    segments = _planner_edges(predictor, 60, seed=13)
    expected = _batch_answer(predictor, segments, **options)
    walked = predictor.check_segments(segments, 0.05, **options)  # type: ignore[arg-type]
    assert 5 <= int((~expected.free).sum()) <= 55  # both kinds of edge are asked
    np.testing.assert_array_equal(walked.free, expected.free)
    assert walked.first_collision == pytest.approx(expected.first_collision)
    assert walked.threshold == expected.threshold
    if options.get("verify"):  # PyBullet re-checks fewer points: each edge stops at its first
        assert 0 < walked.verified < expected.verified  # exact collision
    else:  # colliding edges stopped early
        assert walked.configurations < expected.configurations
        assert walked.verified == 0
    quick = predictor.check_segments(segments, 0.05, earliest=False, **options)  # type: ignore[arg-type]
    np.testing.assert_array_equal(quick.free, expected.free)
    assert quick.configurations <= walked.configurations
    for first, earliest in zip(quick.first_collision, walked.first_collision, strict=True):
        assert (first is None) == (earliest is None)
        if first is not None and earliest is not None:
            assert first >= earliest  # a colliding point, maybe not the first


def test_configurations_proven_colliding_ask_no_network(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    model, manifest, q = _uniform_rows(registry, model_id, seed=9)
    head = model.head
    assert isinstance(head, LinksHead)
    asked: list[int] = []
    hooks = [
        net.register_forward_hook(lambda _m, args, _out: asked.append(len(args[0])))
        for net in head.nets.values()
    ]
    with torch.no_grad():
        features = model.features(q)
        rot, pos = head.frames(features)
        row, a, b = head.layout.candidates(rot, pos).pairs()
        lb, ub = head.pair_bounds(rot, pos, row, a, b)
        proven = proven_colliding(row, ub, len(q))
        ambiguous = (lb <= 0) & (ub >= 0)
        assert proven.any() and (~proven).any() and ambiguous[proven[row]].any()
        answer = head.clearance(features)
        for hook in hooks:
            hook.remove()
        # the networks saw the ambiguous pairs of the other configurations, and only those
        assert sum(asked) == int((ambiguous & ~proven[row]).sum())
        settled = torch.full((len(q),), MAX_DISTANCE).scatter_reduce(
            0, row, torch.where(ub < 0, ub - PROVEN_OFFSET, MAX_DISTANCE), "amin"
        )
        torch.testing.assert_close(answer[proven], settled[proven])
        # a certain collision at every threshold: below the margin of P = 0.999 9
        assert bool((answer[proven] < clearance_of_probability(0.9999)).all())
        assert bool((answer[~proven] > -PROVEN_OFFSET).all())
        fast = FastLinks(model)
        assert fast.compiled is not None
        compiled = linkskernel.clearances(
            fast.compiled, q[:60].numpy(), MAX_DISTANCE, PROVEN_OFFSET
        )
        torch.testing.assert_close(  # the compiled pass answers them as settled too
            torch.from_numpy(compiled[proven[:60].numpy()]).float(), answer[:60][proven[:60]]
        )


def test_compiled_pass_splits_batches_in_a_forked_child(trained: tuple[Registry, str]) -> None:
    """An RQ job is a forked child: the parent's kernel threads are not there, and a batch
    split across threads must not wait for them. (Only the compiled pass runs in the child:
    torch's own OpenMP threads are not fork-safe once the parent has used them.)"""
    registry, model_id = trained
    tensors, manifest = registry.load_model(model_id)
    fast = FastLinks(import_model(tensors, manifest.architecture))
    assert fast.compiled is not None
    model = fast.compiled
    q = np.random.default_rng(10).uniform(
        manifest.joint_limits.lower, manifest.joint_limits.upper, (2000, manifest.dof)
    )
    reference = linkskernel.clearances(model, q, MAX_DISTANCE, PROVEN_OFFSET, 2)  # pool

    def child() -> None:
        again = linkskernel.clearances(model, q, MAX_DISTANCE, PROVEN_OFFSET, 2)
        os._exit(0 if np.array_equal(again, reference) else 1)

    process = multiprocessing.get_context("fork").Process(target=child)
    process.start()
    process.join(60)
    if process.is_alive():
        process.kill()
    assert process.exitcode == 0


def test_operating_points_say_their_clearance_margin(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    for point in registry.get_manifest(model_id).evaluation.operating_points:
        if point.threshold is None:
            continue
        margin = (point.model_extra or {})["clearance_margin_m"]
        # a threshold p calls "collides" below that predicted clearance: logit(p) = −margin / scale
        assert math.isclose(
            -margin / LOGIT_METRES,
            math.log(point.threshold / (1 - point.threshold)),
            rel_tol=1e-6,
            abs_tol=1e-6,
        )


def test_operating_points_are_certified_on_the_unproven_positives(
    trained: tuple[Registry, str],
) -> None:
    """The certify half's proved collisions are truly colliding (the inner coverings lie
    inside the collision shapes) and none of them counts toward a point's bound."""
    registry, model_id = trained
    model, manifest, _ = _uniform_rows(registry, model_id, seed=0)
    _, calibration = calibration_parts(model, _calibration_split(registry, manifest))
    proven = proven_colliding_rows(model, calibration.q)
    assert proven.any() and (calibration.y[proven] == 1).all()
    unproven = int(((calibration.y == 1) & ~proven).sum())
    assert unproven < OVERALL_POSITIVES  # so the overall bound was topped up
    certify = (manifest.evaluation.certification or {})["certify"]
    topped_up = certify["top_up_rows"]
    assert 0 < certify["top_up_labels"] < topped_up  # the proved collisions cost no label
    points = [p for p in manifest.evaluation.operating_points if p.threshold is not None]
    assert points
    for point in points:
        extra = point.model_extra or {}
        assert point.positives is not None and point.positives > unproven
        assert point.positives >= OVERALL_POSITIVES or topped_up == TERM_TOP_UP_FACTOR * len(
            calibration
        )
        assert extra["proven_positives"] == int(proven.sum())
        assert extra["tpr_lower_bound"] >= point.target_tpr


def test_what_the_sphere_checker_calls_free_is_free_at_every_safety_level(
    trained: tuple[Registry, str],
) -> None:
    """The mid-phase's coverings are the sphere checker's own full fit, and a pair they prove
    free answers free whatever the level's threshold and term margins: so the certified answer
    keeps at least the free space the sphere checker at margin 0 keeps, on any rows."""
    registry, model_id = trained
    manifest = registry.get_manifest(model_id)
    scene = registry.get_scene(manifest.scene_id)
    checker = SphereChecker.for_scene(scene, cache_dir=registry.geometry_dir)
    _, _, q = _uniform_rows(registry, model_id, seed=5)
    with torch.inference_mode():
        sphere_free = ~checker(q.double()).collision.cpu().numpy()
    assert 0.1 < sphere_free.mean() < 0.9
    predictor = Predictor.load(registry, model_id, "cpu")
    for point in manifest.evaluation.operating_points:
        if point.threshold is None:
            continue
        probability = predictor.predict_proba(q.numpy(), margined=True)
        called = probability >= predictor.threshold_for(point.target_tpr, None)
        assert not called[sphere_free].any(), point.target_tpr
    predictor.close()


def test_focus_visits_every_near_pair_and_weights_the_thinned_far_ones() -> None:
    clearance = torch.tensor([-0.03, -0.01, 0.0, 0.015, 0.05, 0.1, 0.12, 0.14]) / CLEARANCE_UNIT
    targets = torch.stack([(clearance < 0).float(), clearance, torch.ones(8)], dim=1)
    rows = focus(targets, far_fraction=0.5)
    assert rows is not None
    picked = rows(np.random.default_rng(0))
    near = {1, 2, 3}  # within 2 cm of contact
    assert near <= set(picked.tolist()) and len(picked) == 3 + round(0.5 * 5)
    torch.testing.assert_close(targets[:, 2], torch.tensor([2.0, 1, 1, 1, 2, 2, 2, 2]))
    assert focus(targets.clone(), far_fraction=1.0) is None


def test_rare_terms_get_top_up_rows_and_are_certified(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    manifest = registry.get_manifest(model_id)
    evaluation = manifest.evaluation
    assert evaluation.term_top_up_rows  # 4 000 calibration rows hold < 1 000 positives a term
    wanted = DatasetSpec().term_positives
    model, _, _ = _uniform_rows(registry, model_id, seed=0)
    _, split = calibration_parts(model, _calibration_split(registry, manifest))
    certify = (evaluation.certification or {})["certify"]
    capped = certify["top_up_rows"] == TERM_TOP_UP_FACTOR * len(split)  # its half of the cap
    own = (split.terms == 1) & ~proven_colliding_rows(model, split.q)[:, None]
    split_positives = dict(zip(split.term_names, own.sum(axis=0).tolist(), strict=True))
    for point in evaluation.operating_points:
        if point.threshold is None:
            continue
        extra = point.model_extra or {}
        terms = extra["calibration"]["terms"]
        assert capped or all(term["positives"] >= wanted for term in terms.values())
        assert all(term["positives"] > split_positives[name] for name, term in terms.items())
        rare = point.terms_too_rare_to_certify
        assert rare is not None
        certified = [name for name in terms if name not in rare]
        assert certified  # topped-up terms certify on their own positives
        for name in certified:
            assert (
                terms[name]["tpr_lower_bound"]
                >= extra["term_target_tpr"]
                == min(point.target_tpr, TERM_TPR_TARGET)
            )


def test_term_margins_lower_their_terms_pairs_on_every_path(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    model, manifest, q = _uniform_rows(registry, model_id, seed=8)
    head = model.head
    assert isinstance(head, LinksHead)
    margins = {"arm0-arm1": 0.02, "arm1-env": 0.005}
    head.set_term_margins(margins)
    with torch.no_grad():
        features = model.features(q)
        terms = head.term_clearance(features)
        assert head.term_names == ["arm0-env", "arm1-env", "arm0-arm1"]
        torch.testing.assert_close(terms.min(dim=1).values, head.clearance(features))  # plain
        lowered = torch.tensor([margins.get(name, 0.0) for name in head.term_names])
        expected = (terms - lowered).min(dim=1).values
        near = expected < MAX_DISTANCE - 0.02  # farther, distances are censored at the cap
        margined = head.clearance(features, margins=True)
        torch.testing.assert_close(margined[near], expected[near])
        assert (expected[near] < terms.min(dim=1).values[near]).any()  # answers changed
        at_safety = with_term_margins(model)
        reference = at_safety(q)
        torch.testing.assert_close(reference, -margined / LOGIT_METRES)
        again = import_model(*export_model(model))  # the stored model keeps them
        assert again.head.to_config()["term_margins"] == margins
        torch.testing.assert_close(with_term_margins(again)(q), reference, rtol=0, atol=0)
        fast = FastLinks(model, margins=True).eval()
        plain = FastLinks(model).eval()
        torch.testing.assert_close(fast(q), reference, atol=2e-3, rtol=1e-4)
        torch.testing.assert_close(
            -fast.clearance(q) / LOGIT_METRES, reference, atol=2e-3, rtol=1e-4
        )
        torch.testing.assert_close(plain(q), model(q), atol=2e-3, rtol=1e-4)
        for batch in (1, 3, 40):  # small batches
            torch.testing.assert_close(fast(q[:batch]), reference[:batch], atol=2e-3, rtol=1e-4)
    predictor = Predictor(model_id, model, manifest, "cpu")
    rows = q[:40].numpy()
    np.testing.assert_allclose(
        predictor.predict_proba(rows, margined=True),
        torch.sigmoid(reference[:40]).numpy(),
        atol=1e-4,
    )
    np.testing.assert_allclose(
        predictor.predict_proba(rows), torch.sigmoid(model(q[:40])).detach().numpy(), atol=1e-4
    )
    with pytest.raises(IncompatibleModel, match="arm2-env"):
        head.set_term_margins({"arm2-env": 0.01})
    assert head.to_config()["term_margins"] == margins  # a refused change changes nothing


def test_trained_model_serves_the_term_margins_it_reports(trained: tuple[Registry, str]) -> None:
    registry, model_id = trained
    manifest = registry.get_manifest(model_id)
    margins = manifest.evaluation.term_margins_m
    assert margins is not None  # chosen on the calibration split, possibly none needed
    assert manifest.architecture["head"]["term_margins"] == margins
    assert all(0 < m < 0.1 for m in margins.values())
