"""Mesh and point-cloud obstacles: their schema, PyBullet's and Coal's labels of them, the
exact cloud contacts, the work-cell generator, and which kinds accept them."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from deepcollide_core import linkskernel
from deepcollide_core.cells import generate_cell
from deepcollide_core.clearance import MAX_DISTANCE, ClearanceWorld
from deepcollide_core.clouds import CloudDistances, point_triangle_distance
from deepcollide_core.fastlinks import FastLinks
from deepcollide_core.geometry.links import link_geometries
from deepcollide_core.geometry.obstacles import (
    PART_SIZE,
    bounding_boxes,
    covering_parts,
    object_pieces,
    placed_vertices,
)
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.linkpairs import BROADPHASE_MARGIN, PairLayout
from deepcollide_core.meshfiles import MESH_DIR_ENV, check_mesh
from deepcollide_core.models.links import PROVEN_OFFSET, LinksHead
from deepcollide_core.pipeline import run_training
from deepcollide_core.planners.coalworld import CoalWorld
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import Registry
from deepcollide_core.render import render_scene_png
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import (
    MAX_CELL_FURNITURE,
    MAX_POINTS,
    GenerateSpec,
    MeshObstacle,
    PointsObstacle,
    Robot,
    Scene,
    SphereObstacle,
    resolve_urdf,
)
from deepcollide_core.segments import MAX_SEGMENT_POINTS, interpolate, summarise
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.spheres import SphereChecker

CELL = GenerateSpec(robots=2, obstacles=4, arrangement="cell", seed=3)


def _configurations(world: CollisionWorld, n: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(world.lower, world.upper, (n, world.dof))


def test_point_triangle_distance_is_the_nearest_point_of_the_triangle() -> None:
    rng = np.random.default_rng(0)
    triangles = rng.normal(size=(5, 3, 3))
    points = rng.normal(size=(40, 3)) * 2
    u, v = np.meshgrid(np.linspace(0, 1, 301), np.linspace(0, 1, 301))
    keep = (u + v) <= 1
    u, v = u[keep], v[keep]
    for a, b, c in triangles:
        found = point_triangle_distance(points, np.broadcast_to([a, b, c], (len(points), 3, 3)))
        dense = a + u[:, None] * (b - a) + v[:, None] * (c - a)
        brute = np.linalg.norm(points[:, None] - dense[None], axis=2).min(axis=1)
        assert np.all(found <= brute + 1e-9)  # never farther than a point of it
        assert np.all(brute - found < 0.02)  # the grid's own spacing


def test_cloud_labels_equal_pybullet_with_a_body_per_point() -> None:
    rng = np.random.default_rng(1)
    points = rng.uniform([0.3, -0.5, 0.3], [0.8, 0.5, 0.5], (150, 3))
    cloud = Scene(robots=[Robot()], obstacles=[PointsObstacle(points=points.tolist(), radius=0.02)])
    bodies = Scene(
        robots=[Robot()],
        obstacles=[SphereObstacle(radius=0.02, position=tuple(p)) for p in points],
    )
    with CollisionWorld(cloud) as ours, CollisionWorld(bodies) as pybullet_bodies:
        q = _configurations(ours, 600)
        mine, theirs = ours.label(q), pybullet_bodies.label(q)
    assert 0.05 < theirs.collision.mean() < 0.95
    np.testing.assert_array_equal(mine.collision, theirs.collision)
    np.testing.assert_allclose(mine.penetration, theirs.penetration, atol=1e-4)


@pytest.mark.parametrize("arrangement", ["cell", "cell-points"])
def test_coal_agrees_with_the_labeler_on_a_cell(arrangement: str) -> None:
    scene = generate_cell(CELL.model_copy(update={"arrangement": arrangement, "points": 1500}))
    with CollisionWorld(scene) as world:
        q = _configurations(world, 400, seed=2)
        labels = world.label(q)
    coal = CoalWorld(scene).label(q)
    assert 0.05 < labels.collision.mean() < 0.95
    disagree = np.flatnonzero(coal != labels.collision.astype(bool))
    assert len(disagree) <= 2  # contacts within float round-off of touching


def test_cell_generator_is_seeded_and_places_furniture_on_the_floor_clear_of_the_arms() -> None:
    scene = generate_cell(CELL)
    assert scene.scene_id == generate_cell(CELL).scene_id
    assert scene.scene_id != generate_cell(CELL.model_copy(update={"seed": 4})).scene_id
    assert all(isinstance(o, MeshObstacle) for o in scene.obstacles)
    assert len(scene.obstacles) == 4
    bases = np.array([r.base_position for r in scene.robots])
    for obstacle in scene.obstacles:
        assert isinstance(obstacle, MeshObstacle)
        vertices = np.concatenate(placed_vertices(obstacle))
        assert vertices[:, 2].min() > -1e-6  # nothing below the floor
        horizontal = np.linalg.norm(vertices[:, None, :2] - bases[None, :, :2], axis=2)
        assert horizontal.min() > 0.2  # no piece over an arm's base
    cloud = generate_cell(CELL.model_copy(update={"arrangement": "cell-points", "points": 900}))
    (points,) = cloud.obstacles
    assert isinstance(points, PointsObstacle) and len(points.points) == 900


def test_mesh_and_points_obstacles_are_checked_on_input() -> None:
    with pytest.raises(ValidationError, match="exactly one of"):
        MeshObstacle(urdf="table/table.urdf", mesh="tray/tray_textured4.obj", position=(0, 0, 0))
    with pytest.raises(ValidationError, match="inside pybullet_data"):
        MeshObstacle(mesh="../../etc/passwd.obj", position=(0, 0, 0))
    arm_as_obstacle = MeshObstacle(urdf="kuka_iiwa/model.urdf", position=(1, 0, 0))
    scene = Scene(robots=[Robot()], obstacles=[arm_as_obstacle])
    with pytest.raises(ValidationError, match="has 8 links"):
        TrainingRequest.model_validate({"scene": scene.model_dump(), "model": {"kind": "fastron"}})
    with pytest.raises(ValidationError, match=f"at most {MAX_POINTS}"):
        half = [(0.0, 0.0, float(i)) for i in range(MAX_POINTS // 2 + 1)]
        Scene(
            robots=[Robot()],
            obstacles=[PointsObstacle(points=half), PointsObstacle(points=half)],
        )
    with pytest.raises(ValidationError, match=f"at most {MAX_CELL_FURNITURE}"):
        GenerateSpec(arrangement="cell", obstacles=MAX_CELL_FURNITURE + 1)


@pytest.mark.parametrize("arrangement", ["cell", "cell-points"])
def test_pair_distances_label_meshes_and_clouds_as_the_contact_labeler_does(
    arrangement: str,
) -> None:
    scene = generate_cell(CELL.model_copy(update={"arrangement": arrangement, "points": 1500}))
    with CollisionWorld(scene) as contacts, ClearanceWorld(scene) as pairs:
        q = _configurations(contacts, 300, seed=4)
        truth, measured = contacts.label(q), pairs.label(q)
    assert 0.05 < truth.collision.mean() < 0.95
    np.testing.assert_array_equal(measured.collision, truth.collision)
    np.testing.assert_allclose(measured.penetration, truth.penetration, atol=1e-5)
    assert measured.clearances is not None
    assert np.any((measured.clearances.b < 0) & (measured.clearances.distance > 0.01))


def test_cloud_distances_are_the_nearest_point_of_every_hull() -> None:
    rng = np.random.default_rng(2)
    points = rng.uniform([0.2, -0.6, 0.1], [0.9, 0.6, 0.9], (300, 3))
    cloud = PointsObstacle(points=points.tolist(), radius=0.015)
    scene = Scene(robots=[Robot()], obstacles=[cloud])
    kinematics = SceneKinematics.from_scene(scene)
    layout = PairLayout(scene, kinematics)
    distances = CloudDistances(scene)
    q = rng.uniform(kinematics.lower.numpy(), kinematics.upper.numpy(), (12, kinematics.dof))
    rot, pos = layout.with_bases(*kinematics.link_frames(torch.tensor(q)))
    rot_np, pos_np = rot.numpy(), pos.numpy()
    grid = np.meshgrid(np.arange(len(q)), np.arange(layout.num_links), indexing="ij")
    row, link = grid[0].ravel(), grid[1].ravel()
    found = distances.distances(rot_np, pos_np, (row, link, np.zeros_like(row)), 0.15)
    brute = np.full(len(row), 0.15)
    for k, (r, g) in enumerate(zip(row, link, strict=True)):
        for piece in link_geometries(resolve_urdf(scene.robots[0].urdf))[g].pieces:
            local = (points - pos_np[r, g]) @ rot_np[r, g]
            plane = (local @ piece.outer.planes[:, :3].T + piece.outer.planes[:, 3]).max(axis=1)
            gap = plane.copy()  # inside: the deepest plane; outside: every triangle
            outside = np.flatnonzero((plane > 0) & (plane < 0.17))  # beyond: past the cap
            triangles = piece.outer.triangles
            every = point_triangle_distance(
                np.repeat(local[outside], len(triangles), axis=0),
                np.tile(triangles, (len(outside), 1, 1)),
            )
            gap[outside] = every.reshape(len(outside), len(triangles)).min(axis=1)
            brute[k] = min(brute[k], (gap - cloud.radius - piece.margin).min())
    assert (found < 0).any() and ((found > 0) & (found < 0.15)).any()
    np.testing.assert_allclose(found, brute, atol=1e-6)


@pytest.mark.parametrize("arrangement", ["cell", "cell-points"])
def test_an_objects_parts_hold_all_of_it_as_it_collides(arrangement: str) -> None:
    """The pair kind's broadphase tests links against the parts' spheres, and its mid-phase
    proves pairs free against the parts' boxes: a point of the object (inflated by its margin
    or point radius) outside a part's sphere and box both would be a missed pair."""
    scene = generate_cell(CELL.model_copy(update={"arrangement": arrangement, "points": 1500}))
    rng = np.random.default_rng(0)
    thinnest = np.inf
    for obstacle in scene.obstacles:
        assert isinstance(obstacle, MeshObstacle | PointsObstacle)
        parts = covering_parts(obstacle)
        radii = parts.radii
        inflation = obstacle.radius if isinstance(obstacle, PointsObstacle) else 0.0
        # Parts about PART_SIZE across (a cell's or a split's half diagonal at most): the
        # broadphase's selectivity rests on it, not on one sphere round the whole object.
        assert len(radii) > 1 and (radii <= PART_SIZE * math.sqrt(3) / 2 + inflation).all()
        if isinstance(obstacle, PointsObstacle):
            points = np.asarray(obstacle.points)
            reach = np.full(len(points), obstacle.radius)
        else:
            rotation = rotation_from_quaternion(obstacle.orientation)
            chunks = []
            for piece, box in zip(object_pieces(obstacle), bounding_boxes(obstacle), strict=True):
                grid = rng.uniform(-1, 1, (4000, 3)) * box.half_extents @ box.rotation.T
                world = grid + box.centre
                local = (world - np.asarray(obstacle.position)) @ rotation
                chunks.append(world[piece.outer.within(local, piece.margin)])
            points = np.concatenate(chunks)
            reach = np.zeros(len(points))
        gap = np.linalg.norm(points[:, None] - parts.centres[None], axis=2) + reach[:, None]
        in_sphere = gap <= radii[None] + 1e-9
        local = np.einsum(
            "psj,sjk->psk", points[:, None] - parts.box_centres[None], parts.rotations
        )
        in_box = (np.abs(local) + reach[:, None, None] <= parts.half_extents[None] + 1e-9).all(
            axis=2
        )
        assert len(points) > 100 and (in_sphere & in_box).any(axis=1).all()
        thinnest = min(thinnest, float((parts.half_extents.min(axis=1) / radii).min()))
    # The boxes are what settles pairs: on a flat piece they are thinner than the spheres.
    assert thinnest < 0.5


@pytest.mark.parametrize("arrangement", ["cell", "cell-points"])
def test_the_sphere_checker_covers_meshes_and_clouds_without_missing_a_contact(
    arrangement: str,
) -> None:
    scene = generate_cell(CELL.model_copy(update={"arrangement": arrangement, "points": 1500}))
    checker = SphereChecker.for_scene(scene)
    with CollisionWorld(scene) as world:
        q = _configurations(world, 400, seed=3)
        truth = world.label(q).collision.astype(bool)
    with torch.inference_mode():
        called = checker(torch.as_tensor(q)).collision.numpy()
    assert truth.any() and not (truth & ~called).any()  # conservative: every contact seen
    assert (called & ~truth).mean() < 0.3  # and not everything called colliding


@pytest.mark.parametrize(
    "model",
    [{"kind": "deepcollide", "params": {"epochs": 15, "hidden": 64}}, {"kind": "fastron"}],
    ids=["deepcollide", "fastron"],
)
def test_the_configuration_space_kinds_learn_a_point_cloud_cell(
    tmp_path: object, model: dict[str, object]
) -> None:
    spec = CELL.model_copy(update={"arrangement": "cell-points", "points": 1000, "robots": 1})
    request = TrainingRequest.model_validate(
        {
            "scene": {"generate": spec.model_dump()},
            "dataset": {"train": 3000, "test": 300, "calibration": 1000},
            "model": model,
        }
    )
    registry = Registry(tmp_path)  # type: ignore[arg-type]
    model_id = run_training(request, registry)
    manifest = registry.get_manifest(model_id)
    accuracy = manifest.evaluation.accuracy
    assert accuracy is not None and accuracy > 0.85
    predictor = Predictor.load(registry, model_id)
    assert predictor.scene is not None
    with CollisionWorld(predictor.scene) as world:
        q = _configurations(world, 300, seed=5)
        truth = world.label(q).collision
    answered = predictor.predict_proba(q) >= 0.5
    majority = max(truth.mean(), 1 - truth.mean())
    assert (answered == truth.astype(bool)).mean() > majority + 0.1  # learned, not guessed


@pytest.mark.parametrize("arrangement", ["cell", "cell-points"])
def test_the_pair_kind_learns_meshes_and_clouds_through_its_object_network(
    tmp_path: object, arrangement: str
) -> None:
    spec = CELL.model_copy(update={"arrangement": arrangement, "points": 1000, "robots": 1})
    request = TrainingRequest.model_validate(
        {
            "scene": {"generate": spec.model_dump()},
            "dataset": {"train": 3000, "test": 300, "calibration": 1000},
            "model": {"kind": "deepcollide-links", "params": {"epochs": 8, "hidden": 64}},
        }
    )
    registry = Registry(tmp_path)  # type: ignore[arg-type]
    model_id = run_training(request, registry)
    manifest = registry.get_manifest(model_id)
    assert manifest.training["history"]["nets"]["object"]["train_pairs"] > 1000
    predictor = Predictor.load(registry, model_id)
    assert predictor.scene is not None and predictor.operating_points
    with CollisionWorld(predictor.scene) as world:
        q = _configurations(world, 400, seed=5)
        truth = world.label(q).collision.astype(bool)
    answered = predictor.predict_proba(q) >= 0.5
    majority = max(truth.mean(), 1 - truth.mean())
    assert (answered == truth).mean() > majority + 0.05  # learned, not guessed
    model = predictor.model
    assert isinstance(model.head, LinksHead)
    fast = FastLinks(model)
    assert fast.compiled is not None  # the object network is compiled with the others
    rows = torch.from_numpy(q)
    with torch.no_grad():
        reference = model.head.clearance(model.features(rows).float())
        torch.testing.assert_close(fast.clearance(rows.float()), reference, atol=1e-5, rtol=0)
    compiled = linkskernel.clearances(fast.compiled, q, MAX_DISTANCE, PROVEN_OFFSET)
    np.testing.assert_allclose(compiled, reference.double().numpy(), atol=1e-5)
    # The parts' boxes and spheres prove link–object pairs free, never one in contact.
    with ClearanceWorld(predictor.scene) as pairs:
        labelled = pairs.label(q).clearances
    assert labelled is not None
    row, a, b = (
        torch.from_numpy(v.astype(np.int64)) for v in (labelled.row, labelled.a, labelled.b)
    )
    with torch.no_grad():
        lb, ub = model.head.pair_bounds(*model.head.frames(model.features(rows).float()), row, a, b)
    objects = ((b < 0) & model.head.layout.obstacle_is_object[(-1 - b).clamp(min=0)]).numpy()
    lower, exact = lb.double().numpy()[objects], labelled.distance[objects]
    assert objects.sum() > 100 and np.isinf(ub.numpy()[objects]).all()
    # Never free in contact; a lower bound on a free pair's clearance up to BROADPHASE_MARGIN
    # (the parts not near the link are farther than it).
    free = exact >= 0
    assert (lower[~free] <= 0).all()
    assert (np.minimum(lower, BROADPHASE_MARGIN)[free] <= exact[free] + 1e-5).all()
    assert 0.3 < (lower > 0).mean() < (exact > 0).mean()
    edges = np.stack([q[:20], q[20:40]], axis=1)  # the edge walk answers as its points do
    walked = predictor.check_segments(edges, 0.1, threshold=0.5)
    points = interpolate(edges, 0.1, MAX_SEGMENT_POINTS)
    free, _ = summarise(points, predictor.predict_proba(points.q) >= 0.5)
    np.testing.assert_array_equal(walked.free, free)


def test_a_cell_renders_with_its_cloud() -> None:
    scene = generate_cell(CELL.model_copy(update={"arrangement": "cell-points", "points": 300}))
    image = render_scene_png(scene, width=64, height=48)
    assert image.startswith(b"\x89PNG\r\n\x1a\n")


def test_an_uploaded_stl_is_read_as_pybullet_collides_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    corners = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    faces = corners[[[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]]]
    records = np.zeros(4, dtype=[("normal", "<f4", 3), ("v", "<f4", (3, 3)), ("a", "<u2")])
    records["v"] = faces
    binary = b"solid-looking header".ljust(80) + np.uint32(4).tobytes() + records.tobytes()
    upload = check_mesh(binary, "stl")
    assert (upload.pieces, upload.vertices, upload.triangles) == (1, 12, 4)
    monkeypatch.delenv(MESH_DIR_ENV, raising=False)
    with pytest.raises(ValidationError, match="no mesh directory"):
        MeshObstacle(mesh=upload.mesh_id, position=(0.6, 0, 0.3))
    monkeypatch.setenv(MESH_DIR_ENV, str(tmp_path))
    Registry(tmp_path / "registry").put_mesh(upload)
    with pytest.raises(ValidationError, match="has not been uploaded"):
        MeshObstacle(mesh=upload.mesh_id, position=(0.6, 0, 0.3))
    monkeypatch.setenv(MESH_DIR_ENV, str(tmp_path / "registry" / "meshes"))
    tetrahedron = MeshObstacle(mesh=upload.mesh_id, scale=0.3, position=(0.6, 0, 0.3))
    (piece,) = object_pieces(tetrahedron)
    np.testing.assert_allclose(
        np.sort(piece.outer.vertices, axis=0), np.sort(corners * 0.3, axis=0)
    )
