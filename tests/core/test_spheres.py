"""Known answers for the sphere-covering checker (deepcollide_core.spheres).

One quick fit of the Kuka (the certificate holds whatever the fit's effort) serves every test;
PyBullet labels a small two-arm scene. Each guarantee is checked where it could break: hull
placement against PyBullet's own distances, coverage on fresh samples, no missed contact and
no false certain contact against PyBullet, and exact clearances against a brute force that
skips all pruning.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pybullet
import pytest
import torch

from deepcollide_core.errors import InvalidInput
from deepcollide_core.geometry.distances import sphere_box_distance, sphere_sphere_distance
from deepcollide_core.geometry.fitting import FitOptions, covering_field, fit_link
from deepcollide_core.geometry.hulls import Hull, sample_inside
from deepcollide_core.geometry.links import HULL_MARGIN, link_geometries
from deepcollide_core.geometry.meshes import read_obj, read_stl
from deepcollide_core.geometry.reach import static_reach
from deepcollide_core.kinematics import SceneKinematics
from deepcollide_core.models.base import CollisionModel, export_model, import_model
from deepcollide_core.models.features import FeatureMap
from deepcollide_core.models.spheres import SpheresConfig, SpheresHead
from deepcollide_core.rotations import rotation_from_quaternion
from deepcollide_core.scene import (
    BoxObstacle,
    GenerateSpec,
    Robot,
    Scene,
    SphereObstacle,
    generate_scene,
    quaternion_from_euler,
    resolve_urdf,
)
from deepcollide_core.simulation import CollisionWorld
from deepcollide_core.spheres import (
    FIT_PRESETS,
    SHIPPED_URDFS,
    SphereChecker,
    SphereModel,
    cache_key,
    fit_sphere_model,
    load_or_fit,
    urdf_content_hash,
)
from deepcollide_core.urdf import parse_urdf

KUKA = "kuka_iiwa/model.urdf"
QUICK = FIT_PRESETS["quick"]
CONFIGURATIONS = 600


@pytest.fixture(scope="module")
def model() -> SphereModel:
    return fit_sphere_model(KUKA, QUICK)


@pytest.fixture(scope="module")
def scene() -> Scene:
    """Two Kukas within reach of each other and six obstacles around them (26 % collide)."""
    return Scene(
        robots=[
            Robot(),
            Robot(
                base_position=(0.75, 0.1, 0.0), base_orientation=quaternion_from_euler(0, 0, 2.5)
            ),
        ],
        obstacles=[
            BoxObstacle(
                half_extents=(0.1, 0.1, 0.1),
                position=(0.35, -0.45, 0.6),
                orientation=quaternion_from_euler(0.3, 0.5, 0.7),
            ),
            SphereObstacle(radius=0.1, position=(-0.45, 0.25, 0.7)),
            BoxObstacle(
                half_extents=(0.15, 0.05, 0.1),
                position=(0.35, 0.55, 0.4),
                orientation=quaternion_from_euler(1.0, 0.2, -0.4),
            ),
            SphereObstacle(radius=0.12, position=(1.1, -0.4, 0.8)),
            BoxObstacle(half_extents=(0.1, 0.1, 0.1), position=(0.3, 0.1, 1.2)),
            SphereObstacle(radius=0.08, position=(-0.2, -0.5, 0.3)),
        ],
    )


@pytest.fixture(scope="module")
def labelled(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Uniform configurations (n, 14) and PyBullet's per-term labels (n, 3) bool."""
    with CollisionWorld(scene) as world:
        rng = np.random.default_rng(7)
        q = rng.uniform(world.lower, world.upper, size=(CONFIGURATIONS, world.dof))
        labels = world.label(q)
    return q, labels.terms.astype(bool)


@pytest.fixture(scope="module")
def checker(scene: Scene, model: SphereModel) -> SphereChecker:
    return SphereChecker(scene, {KUKA: model})


def test_hulls_sit_where_pybullet_collides_them() -> None:
    """A small sphere outside each link's hull: PyBullet's distance is our exact hull distance
    minus its collision margin, in the frames `link_frames` returns."""
    scene = Scene(
        robots=[Robot(base_position=(0.3, -0.2, 0), base_orientation=(0, 0, 0.4, 0.9165))]
    )
    geometries = link_geometries(resolve_urdf(KUKA))
    kinematics = SceneKinematics.from_scene(scene)
    base_rot = rotation_from_quaternion(scene.robots[0].base_orientation)
    rng = np.random.default_rng(3)
    checked = 0
    with CollisionWorld(scene) as world:
        shape = pybullet.createCollisionShape(
            pybullet.GEOM_SPHERE, radius=0.01, physicsClientId=world.client
        )
        probe = pybullet.createMultiBody(0, shape, physicsClientId=world.client)
        for _ in range(2):
            q = rng.uniform(world.lower, world.upper)
            world.set_configuration(q)
            rot, pos = (t[0].numpy() for t in kinematics.link_frames(torch.from_numpy(q)[None]))
            for geometry in geometries:
                hull = geometry.pieces[0].outer
                frame_rot, frame_pos = (
                    (base_rot, np.array(scene.robots[0].base_position))
                    if geometry.link < 0
                    else (rot[geometry.link], pos[geometry.link])
                )
                for face in rng.choice(len(hull.planes), size=3, replace=False):
                    local = hull.triangles[face].mean(axis=0) + 0.02 * hull.planes[face, :3]
                    world_point = frame_rot @ local + frame_pos
                    pybullet.resetBasePositionAndOrientation(
                        probe, world_point.tolist(), [0, 0, 0, 1], physicsClientId=world.client
                    )
                    points = pybullet.getClosestPoints(
                        world.robots[0],
                        probe,
                        0.2,
                        linkIndexA=geometry.link,
                        physicsClientId=world.client,
                    )
                    theirs = min(p[8] for p in points)
                    ours = _point_hull_distance(local, hull) - 0.01 - HULL_MARGIN
                    assert theirs == pytest.approx(ours, abs=1e-4)
                    checked += 1
    assert checked == 2 * 8 * 3


def assert_outer_covers(urdf: str, model: SphereModel) -> None:
    """Fresh samples of every hull (surface pushed out by PyBullet's margin, interior,
    vertices) are inside the union; 2 mm thinner spheres would miss some."""
    rng = np.random.default_rng(11)
    for geometry, spheres in zip(link_geometries(resolve_urdf(urdf)), model.links, strict=True):
        hulls = [piece.outer for piece in geometry.pieces]
        if not hulls:
            continue
        surface = [h.sample_surface(rng, 20000) for h in hulls]
        pushed = [
            s
            + HULL_MARGIN * h.planes[np.argmax(s @ h.planes[:, :3].T + h.planes[:, 3], axis=1), :3]
            for s, h in zip(surface, hulls, strict=True)
        ]
        points = np.concatenate(
            [*pushed, sample_inside(hulls, rng, 5000), *(h.vertices for h in hulls)]
        )
        centres, radii = spheres.outer_centres, spheres.outer_radii
        assert covering_field(points, centres, radii).max() <= 0
        assert covering_field(points, centres, radii - 0.002).max() > 0
        bound = np.linalg.norm(centres - spheres.bound_centre, axis=1) + radii
        assert bound.max() <= spheres.bound_radius + 1e-12


def assert_inner_inside(urdf: str, model: SphereModel) -> None:
    for geometry, spheres in zip(link_geometries(resolve_urdf(urdf)), model.links, strict=True):
        if not geometry.pieces:
            continue
        depth = np.max(
            [-p.inner.plane_value(spheres.inner_centres) for p in geometry.pieces], axis=0
        )
        assert (spheres.inner_radii <= depth).all()
        assert spheres.inner_fill > 0.5 and spheres.inner_radii.min() > 0


def test_outer_covering_contains_every_hull_point(model: SphereModel) -> None:
    assert_outer_covers(KUKA, model)


def test_inner_spheres_lie_inside_the_hull(model: SphereModel) -> None:
    assert_inner_inside(KUKA, model)


@pytest.mark.parametrize("urdf", SHIPPED_URDFS)
def test_a_shipped_robot_is_not_fitted_again_and_its_fit_covers_it(
    urdf: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A registry without a fit of a robot the package ships takes the package's (its key,
    content hash and options match today's pybullet_data), writes it into the registry, and it
    is a covering like a fresh one; after a pybullet_data change this fails until
    `deepcollide coverings` refits them."""

    def no_fit(urdf: str, options: FitOptions | None = None) -> SphereModel:
        raise AssertionError(f"fitted {urdf}, which the package ships")

    monkeypatch.setattr("deepcollide_core.spheres.fit_sphere_model", no_fit)
    shipped = load_or_fit(urdf, tmp_path, FIT_PRESETS["full"])
    assert (tmp_path / f"{shipped.key}.json").is_file()
    assert shipped.urdf_hash == urdf_content_hash(urdf) and shipped.options == FitOptions()
    uncached = load_or_fit(urdf, None, FIT_PRESETS["full"])  # no registry: still not fitted
    assert uncached.to_dict() == shipped.to_dict()
    assert_outer_covers(urdf, shipped)
    assert_inner_inside(urdf, shipped)


def test_outer_checker_misses_no_pybullet_collision(
    checker: SphereChecker, labelled: tuple[np.ndarray, np.ndarray]
) -> None:
    q, terms = labelled
    result = checker(torch.from_numpy(q))
    assert result.term_names == ["arm0-env", "arm1-env", "arm0-arm1"]
    ours = result.terms.numpy()
    assert terms.any(axis=0).all()  # every term occurs, so each one is tested
    assert not (terms & ~ours).any()  # TPR = 1 per term
    free = ~terms.any(axis=1)
    assert (~result.collision.numpy()[free]).mean() > 0.7  # and it is not "always collides"
    assert (result.collision.numpy() == (result.clearance.numpy() < 0)).all()


def test_inner_checker_reports_only_true_collisions(
    checker: SphereChecker, labelled: tuple[np.ndarray, np.ndarray]
) -> None:
    q, terms = labelled
    certain = checker(torch.from_numpy(q), inner=True).terms.numpy()
    assert not (certain & ~terms).any()
    assert certain.sum() > 0.6 * terms.sum()


def test_panda_obj_meshes_fixed_and_prismatic_joints_agree_with_pybullet() -> None:
    """The Franka: OBJ collision meshes behind package://, fixed joints, finger slides and
    links without geometry; outer misses nothing, inner reports nothing false."""
    panda = "franka_panda/panda.urdf"
    scene = generate_scene(GenerateSpec(robots=2, obstacles=10, seed=3, urdf=panda))
    checker = SphereChecker(scene, {panda: fit_sphere_model(panda, QUICK)})
    with CollisionWorld(scene) as world:
        q = np.random.default_rng(1).uniform(world.lower, world.upper, size=(400, world.dof))
        terms = world.label(q).terms.astype(bool)
    outer = checker(torch.from_numpy(q)).terms.numpy()
    inner = checker(torch.from_numpy(q), inner=True).terms.numpy()
    assert terms.sum() > 50
    assert not (terms & ~outer).any() and not (inner & ~terms).any()
    assert inner.sum() > 0.6 * terms.sum()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_gives_the_cpu_answers(
    checker: SphereChecker, labelled: tuple[np.ndarray, np.ndarray]
) -> None:
    q = torch.from_numpy(labelled[0])
    on_cpu = checker(q)
    on_gpu = checker.to("cuda")(q.cuda())
    checker.to("cpu")
    assert on_gpu.collision.device.type == "cuda"
    assert (on_gpu.terms.cpu() == on_cpu.terms).float().mean() > 0.999
    assert torch.allclose(on_gpu.clearance.cpu(), on_cpu.clearance, atol=1e-5)


@pytest.mark.parametrize("margin", [-0.005, 0.0, 0.005])
@pytest.mark.parametrize("kind", ["outer", "inner"])
def test_clearance_matches_brute_force_over_every_sphere_pair(
    scene: Scene,
    model: SphereModel,
    checker: SphereChecker,
    labelled: tuple[np.ndarray, np.ndarray],
    margin: float,
    kind: str,
) -> None:
    """No pruning, float64: overlaps are exact, positive clearances are lower bounds."""
    q = labelled[0][:200]
    brute = _brute_force_terms(scene, model, q, kind, margin)  # (n, 3)
    result = checker(torch.from_numpy(q), margin=margin, inner=kind == "inner")
    clearance = result.clearance.double().numpy()
    deepest = brute.min(axis=1)
    hit = deepest < -1e-5
    assert hit.sum() > 20 and (~hit).sum() > 20
    assert np.abs(clearance[hit] - deepest[hit]).max() < 1e-5
    assert (clearance[~hit] <= deepest[~hit] + 1e-5).all()
    clear = np.abs(brute) > 1e-5
    assert (result.terms.numpy()[clear] == (brute < 0)[clear]).all()


def test_margin_grows_and_shrinks_the_collision_set(
    checker: SphereChecker, labelled: tuple[np.ndarray, np.ndarray]
) -> None:
    q = torch.from_numpy(labelled[0])
    thin, plain, thick = (checker(q, margin=m).collision for m in (-0.01, 0.0, 0.01))
    assert (thin <= plain).all() and (plain <= thick).all()
    assert thin.sum() < plain.sum() < thick.sum()
    assert (
        checker(q, margin=-0.01, inner=True).collision <= checker(q, inner=True).collision
    ).all()


def test_bad_shapes_are_refused_and_nan_counts_as_collision(checker: SphereChecker) -> None:
    with pytest.raises(InvalidInput):
        checker(torch.zeros(3, 7))
    q = torch.zeros(2, 14)
    q[1, 3] = math.nan
    assert checker(q).collision.tolist() == [False, True]


def test_static_reach_contains_the_link_in_every_configuration(model: SphereModel) -> None:
    _, joints = parse_urdf(resolve_urdf(KUKA))
    kinematics = SceneKinematics.from_scene(Scene(robots=[Robot()]))
    q = torch.from_numpy(np.random.default_rng(5).uniform(-3, 3, size=(500, 7)))
    rot, pos = (t.numpy() for t in kinematics.link_frames(q))
    rest_rot, rest_pos = (
        t[0].numpy() for t in kinematics.link_frames(torch.zeros(1, 7, dtype=torch.float64))
    )
    for link in range(7):
        spheres = model.links[link + 1]
        frame, point, reach = static_reach(joints, link, spheres.bound_centre, spheres.bound_radius)
        anchor = point if frame < 0 else rest_rot[frame] @ point + rest_pos[frame]
        centres = np.einsum("nij,j->ni", rot[:, link], spheres.bound_centre) + pos[:, link]
        assert (
            np.linalg.norm(centres - anchor, axis=1) + spheres.bound_radius <= reach + 1e-9
        ).all()
        assert reach < 1.3  # and it is a real bound, not infinity


@pytest.mark.parametrize("margin", [-0.005, 0.0, 0.005])  # some arm pairs' gaps are ±1 cm
def test_static_pruning_keeps_every_pair_whose_reach_spheres_can_meet(
    scene: Scene, model: SphereModel, checker: SphereChecker, margin: float
) -> None:
    """Pairs recounted from `static_reach` alone: grown reach spheres that overlap."""
    kinematics = SceneKinematics.from_scene(scene)
    rest_rot, rest_pos = (
        t[0].numpy() for t in kinematics.link_frames(torch.zeros(1, 14, dtype=torch.float64))
    )
    _, joints = parse_urdf(resolve_urdf(KUKA))
    anchors, reaches, robots = [], [], []
    for r, robot in enumerate(scene.robots):
        base = rotation_from_quaternion(robot.base_orientation), np.array(robot.base_position)
        for link, spheres in enumerate(model.links, start=-1):
            frame, point, reach = static_reach(
                joints, link, spheres.bound_centre, spheres.bound_radius
            )
            rot, pos = base if frame < 0 else (rest_rot[7 * r + frame], rest_pos[7 * r + frame])
            anchors.append(rot @ point + pos)
            reaches.append(reach)
            robots.append(r)
    at, far, arm = np.array(anchors), np.array(reaches), np.array(robots)
    gaps = np.linalg.norm(at[:, None] - at[None], axis=2) - far[:, None] - far
    apart = np.triu(arm[:, None] != arm[None], k=1)
    sphere_obstacles = [o for o in scene.obstacles if isinstance(o, SphereObstacle)]
    sphere_gaps = [
        np.linalg.norm(at - s.position, axis=1) - s.radius - far for s in sphere_obstacles
    ]
    counts = checker.pair_counts(margin)
    assert counts["arms"] == (int((gaps[apart] < 2 * margin).sum()), int(apart.sum()))
    assert counts["spheres"] == (int((np.array(sphere_gaps) < margin).sum()), 3 * 16)
    assert 0 < counts["boxes"][0] < counts["boxes"][1] == 3 * 16


def test_sphere_box_distance_known_answers() -> None:
    """Face, edge, corner and inside cases of a (0.1, 0.2, 0.3) box, also rotated."""
    half = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64)
    centres = torch.tensor(
        [[0.3, 0.0, 0.0], [0.2, 0.3, 0.0], [0.2, 0.3, 0.5], [0.05, 0.0, 0.0], [0.0, 0.19, 0.1]],
        dtype=torch.float64,
    )
    expected = torch.tensor(
        [0.15, math.sqrt(0.02) - 0.05, math.sqrt(0.01 + 0.01 + 0.04) - 0.05, -0.1, -0.06],
        dtype=torch.float64,
    )
    radius = torch.full((5,), 0.05, dtype=torch.float64)
    eye = torch.eye(3, dtype=torch.float64)
    zero = torch.zeros(3, dtype=torch.float64)
    assert torch.allclose(sphere_box_distance(centres, radius, eye, zero, half), expected)
    turn = torch.as_tensor(rotation_from_quaternion(quaternion_from_euler(0.4, -1.1, 2.0)))
    shift = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    moved = centres @ turn.T + shift
    assert torch.allclose(sphere_box_distance(moved, radius, turn, shift, half), expected)


def test_sphere_box_distance_matches_a_sampled_box() -> None:
    rng = np.random.default_rng(2)
    half = np.array([0.1, 0.2, 0.3])
    axes = [np.linspace(-h, h, 61) for h in half]
    surface = np.concatenate(
        [
            np.stack(
                np.meshgrid(
                    *[a if d != k else np.array([s * half[k]]) for d, a in enumerate(axes)]
                ),
                -1,
            ).reshape(-1, 3)
            for k in range(3)
            for s in (-1, 1)
        ]
    )
    centres = rng.uniform(-0.5, 0.5, size=(200, 3))
    nearest = np.linalg.norm(centres[:, None] - surface[None], axis=2).min(axis=1)
    inside = (np.abs(centres) <= half).all(axis=1)
    brute = np.where(inside, -nearest, nearest) - 0.04
    ours = sphere_box_distance(
        torch.as_tensor(centres),
        torch.full((200,), 0.04, dtype=torch.float64),
        torch.eye(3, dtype=torch.float64),
        torch.zeros(3, dtype=torch.float64),
        torch.as_tensor(half),
    ).numpy()
    assert np.abs(ours - brute).max() < 0.004  # the grid's spacing
    assert (np.sign(ours) == np.sign(brute))[np.abs(brute) > 0.004].all()


def test_sphere_sphere_distance_known_answers() -> None:
    a = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]])
    b = torch.tensor([[0.3, 0.4, 0.0], [1.0, 1.0, 1.1]])
    got = sphere_sphere_distance(a, torch.tensor([0.1, 0.2]), b, torch.tensor([0.15, 0.3]))
    assert torch.allclose(got, torch.tensor([0.25, -0.4]))


def test_fit_round_trips_through_json_exactly(model: SphereModel) -> None:
    back = SphereModel.from_dict(json.loads(json.dumps(model.to_dict())))
    assert back.to_dict() == model.to_dict()
    assert back.options == model.options and back.key == model.key
    for ours, theirs in zip(model.links, back.links, strict=True):
        for name in (
            "outer_centres",
            "outer_radii",
            "inner_centres",
            "inner_radii",
            "bound_centre",
        ):
            assert np.array_equal(getattr(ours, name), getattr(theirs, name))
        assert ours.bound_radius == theirs.bound_radius


def test_a_spheres_model_stored_with_ball_tensor_names_still_loads(
    scene: Scene, model: SphereModel, labelled: tuple[np.ndarray, np.ndarray]
) -> None:
    """Files written before the sphere obstacles' buffers were renamed (`ball_positions`,
    `ball_radii`) load under today's names and answer as before."""
    kinematics = SceneKinematics.from_scene(scene)
    config = SpheresConfig(scene.model_dump(mode="json"), {KUKA: model.to_dict()}, 0.0)
    stored = CollisionModel(
        "spheres", FeatureMap(kinematics, "frames"), SpheresHead(config, kinematics), {}
    )
    tensors, model_config = export_model(stored)
    prefix = "head.checker."
    old = {
        name.replace(f"{prefix}obstacle_sphere_", f"{prefix}ball_"): value
        for name, value in tensors.items()
    }
    assert {f"{prefix}ball_positions", f"{prefix}ball_radii"} <= old.keys()
    q = torch.as_tensor(labelled[0][:50], dtype=torch.float32)
    with torch.no_grad():
        assert torch.equal(import_model(old, model_config)(q), stored.eval()(q))


def test_same_seed_same_fit_and_another_seed_another() -> None:
    flange = link_geometries(resolve_urdf(KUKA))[-1]
    first, again = (fit_link(flange, QUICK) for _ in range(2))
    other = fit_link(flange, dataclasses.replace(QUICK, seed=1))
    assert np.array_equal(first.outer_centres, again.outer_centres)
    assert np.array_equal(first.outer_radii, again.outer_radii)
    assert np.array_equal(first.inner_centres, again.inner_centres)
    assert not np.array_equal(first.outer_centres, other.outer_centres)


def test_cache_is_keyed_by_content_and_options(
    model: SphereModel, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    fits: list[str] = []

    def fake_fit(urdf: str, options: FitOptions | None = None) -> SphereModel:
        fits.append(urdf)
        return model

    monkeypatch.setattr("deepcollide_core.spheres.fit_sphere_model", fake_fit)
    first = load_or_fit(KUKA, tmp_path, QUICK)
    path = tmp_path / f"{model.key}.json"
    assert path.is_file() and len(fits) == 1
    again = load_or_fit(KUKA, tmp_path, QUICK)
    assert len(fits) == 1 and again.to_dict() == first.to_dict()
    path.write_text("{not json")
    load_or_fit(KUKA, tmp_path, QUICK)
    assert len(fits) == 2 and SphereModel.from_dict(json.loads(path.read_text())).key == model.key
    assert model.urdf_hash == urdf_content_hash(KUKA)
    assert cache_key(model.urdf_hash, QUICK) != cache_key(model.urdf_hash, FitOptions())


def test_stl_readers_agree_and_obj_groups_are_pieces(tmp_path: Path) -> None:
    binary = read_stl(resolve_urdf(KUKA).parent / "meshes" / "link_7.stl")
    lines = ["solid flange"]
    for triangle in binary.reshape(-1, 3, 3):
        lines += ["facet normal 0 0 0", "outer loop"]
        lines += [f"vertex {x!r} {y!r} {z!r}" for x, y, z in triangle.tolist()]
        lines += ["endloop", "endfacet"]
    ascii_path = tmp_path / "flange.stl"
    ascii_path.write_text("\n".join([*lines, "endsolid flange"]))
    assert np.array_equal(read_stl(ascii_path), binary)
    obj = tmp_path / "two.obj"
    obj.write_text("g one\n" + _obj_cube(0.0, 0) + "o two\n" + _obj_cube(3.0, 8))
    pieces = read_obj(obj)
    assert [len(p) for p in pieces] == [8, 8]
    assert pieces[1][:, 0].min() == 3 and Hull.of_points(pieces[0]).volume == pytest.approx(1)


def _obj_cube(shift: float, first: int) -> str:
    """OBJ lines of a unit cube moved `shift` along x whose vertices follow `first` others."""
    corners = [(x + shift, y, z) for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    faces = [(1, 2, 4, 3), (5, 6, 8, 7), (1, 2, 6, 5), (3, 4, 8, 7), (1, 3, 7, 5), (2, 4, 8, 6)]
    lines = [f"v {x} {y} {z}" for x, y, z in corners]
    lines += ["f " + " ".join(str(first + i) for i in face) for face in faces]
    return "\n".join(lines) + "\n"


def _point_hull_distance(point: np.ndarray, hull: Hull) -> float:
    """Exact distance from a point outside a hull to it: the nearest of its triangles."""
    a, b, c = (hull.triangles[:, i] for i in range(3))
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    height = np.einsum("ij,ij->i", point - a, normal)
    foot = point - height[:, None] * normal
    inside = np.ones(len(a), dtype=bool)
    for p, q in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("ij,ij->i", np.cross(q - p, foot - p), normal) >= 0
    best = np.where(inside, np.abs(height), np.inf)
    for p, q in ((a, b), (b, c), (c, a)):
        t = np.clip(np.einsum("ij,ij->i", point - p, q - p) / ((q - p) ** 2).sum(1), 0, 1)
        best = np.minimum(best, np.linalg.norm(point - (p + t[:, None] * (q - p)), axis=1))
    return float(best.min())


def _brute_force_terms(
    scene: Scene, model: SphereModel, q: np.ndarray, kind: str, margin: float
) -> np.ndarray:
    """Min signed distance per term (n, 3) over every pair of `kind` spheres grown by
    `margin`, float64, no pruning."""
    kinematics = SceneKinematics.from_scene(scene)
    rot, pos = (t.numpy() for t in kinematics.link_frames(torch.from_numpy(q)))
    arms = []
    for r, robot in enumerate(scene.robots):
        base = rotation_from_quaternion(robot.base_orientation), np.array(robot.base_position)
        frames = [(np.broadcast_to(base[0], (len(q), 3, 3)), np.broadcast_to(base[1], (len(q), 3)))]
        frames += [(rot[:, 7 * r + k], pos[:, 7 * r + k]) for k in range(7)]
        centres = np.concatenate(
            [
                np.einsum("nij,kj->nki", fr, getattr(s, f"{kind}_centres")) + fp[:, None]
                for (fr, fp), s in zip(frames, model.links, strict=True)
            ],
            axis=1,
        )
        radii = np.concatenate([getattr(s, f"{kind}_radii") for s in model.links]) + margin
        radii = np.maximum(radii, 0.0)
        arms.append((centres, radii))
    terms = np.full((len(q), 3), np.inf)
    for r, (centres, radii) in enumerate(arms):
        for obstacle in scene.obstacles:
            if isinstance(obstacle, BoxObstacle):
                turn = rotation_from_quaternion(obstacle.orientation)
                local = (centres - np.array(obstacle.position)) @ turn
                excess = np.abs(local) - np.array(obstacle.half_extents)
                signed = np.linalg.norm(np.maximum(excess, 0), axis=2) + np.minimum(
                    excess.max(axis=2), 0
                )
            else:
                assert isinstance(obstacle, SphereObstacle)
                signed = (
                    np.linalg.norm(centres - np.array(obstacle.position), axis=2) - obstacle.radius
                )
            terms[:, r] = np.minimum(terms[:, r], (signed - radii).min(axis=1))
    (a, ra), (b, rb) = arms
    gaps = np.linalg.norm(a[:, :, None] - b[:, None], axis=3) - ra[:, None] - rb[None]
    terms[:, 2] = gaps.reshape(len(q), -1).min(axis=1)
    return terms
