"""Procedural scenes, the scene scanners and the scene metrics (training/scenes.py,
training/scene_scanner.py, training/scene_metrics.py) on small scenes and coarse sweeps."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from training import scene_metrics, scene_scanner, scenes
from training.scene_metrics import SceneTruth, score_scene
from training.scene_scanner import DroneConfig, TerrestrialConfig, drone_scan, terrestrial_scan

COARSE = TerrestrialConfig(angular_step_deg=1.0)
SIGMA = COARSE.range_noise
METRIC_SAMPLES = 100_000
STATION = np.array([0.0, -2.0, 1.7])
WALL_LO, WALL_HI = np.array([-3.0, 1.0, -0.1]), np.array([3.0, 1.2, 3.0])


def flat_scene(wall: bool, size: float = 16.0) -> scenes.Scene:
    """Flat ground at z = 0, and optionally a plain wall (no openings) in front of STATION."""
    cells = int(size / scenes.GROUND_SPACING)
    ground = scenes.Heightfield((-size / 2, -size / 2), size / cells,
                                np.zeros((cells + 1, cells + 1)))
    solids = {"ground": scenes.ground_slab(ground, -0.5)}
    if wall:
        box = trimesh.creation.box(bounds=np.stack([WALL_LO, WALL_HI]))
        solids["wall_0"] = box
    solid = (trimesh.boolean.union(list(solids.values()), engine="manifold")
             if wall else solids["ground"])
    half = size / 2 - 1
    return scenes.Scene(kind="test", seed=0, size=size, solids=solids, solid=solid, truth=solid,
                        ground=ground, walkable=(-half, -half, half, half), indoor=False)


def square(z: float = 0.0, half: float = 2.0) -> trimesh.Trimesh:
    corners = np.array([[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]])
    return trimesh.Trimesh(corners, [[0, 1, 2], [0, 2, 3]], process=False)


@pytest.fixture(scope="module")
def stairs_scene() -> scenes.Scene:
    return scenes.build_scene("stairs", 11)


@pytest.fixture(scope="module")
def stairs_scan(stairs_scene) -> scene_scanner.Scan:
    return terrestrial_scan(stairs_scene, 2, np.random.default_rng(0), COARSE)


# --- scenes ------------------------------------------------------------------------------------

@pytest.mark.parametrize("kind", sorted(scenes.KINDS))
def test_scenes_are_deterministic_per_seed_and_differ_across_seeds(kind):
    size = scenes.KINDS[kind].min_size
    first, again = scenes.build_scene(kind, 3, size), scenes.build_scene(kind, 3, size)
    other = scenes.build_scene(kind, 4, size)
    assert np.array_equal(first.solid.vertices, again.solid.vertices)
    assert np.array_equal(first.truth.faces, again.truth.faces)
    assert (len(other.solid.vertices) != len(first.solid.vertices)
            or not np.allclose(other.solid.vertices, first.solid.vertices))
    assert first.solid.is_watertight and all(m.is_watertight for m in first.solids.values())
    assert 0 < len(first.truth.faces) < len(first.solid.faces)


def test_yard_and_room_have_their_sizes_and_objects():
    yard = scenes.build_scene("yard", 5)
    extent = yard.truth.bounds[1] - yard.truth.bounds[0]
    assert extent[0] >= 25 and extent[1] >= 25
    families = {name.rsplit("_", 1)[0] for name in yard.solids} - {"ground"}
    assert {"facade", "stairs", "kerb", "fence", "pole", "box"} <= families
    assert families & {"bench", "table"}
    assert len(yard.solids) - 1 >= scenes.MIN_YARD_OBJECTS
    room = scenes.build_scene("room", 5)
    lo, hi = room.truth.bounds
    assert hi[0] - lo[0] >= 6 and hi[1] - lo[1] >= 5
    families = {name.rsplit("_", 1)[0] for name in room.solids}
    assert {"shell", "table", "chair"} <= families and families & {"shelf", "cabinet"}


def test_truth_surface_leaves_out_the_hidden_faces():
    yard = scenes.build_scene("yard", 6, 12.0)
    bottom = yard.ground.heights.min() - scenes.SLAB_THICKNESS
    assert yard.truth.vertices[:, 2].min() > bottom + 0.1   # no slab bottom
    assert np.abs(yard.truth.vertices[:, :2]).max() <= 6.0
    assert not (np.abs(np.abs(yard.truth.triangles_center[:, :2]) - 6.0) < 1e-6).any()  # no sides
    room = scenes.build_scene("room", 6, 5.0)
    # every truth face lies within the interior: the shell's outside is gone
    inside = room.solids["shell"].bounds
    centres = room.truth.triangles_center
    assert (centres > inside[0] + 0.1).all() and (centres < inside[1] - 0.1).all()


def test_the_seed_split_is_enforced():
    assert scenes.seed_split(0) == scenes.TRAINING
    assert scenes.seed_split(scenes.BENCHMARK_SEED_START) == scenes.BENCHMARK
    assert scenes.benchmark_seed(0) == scenes.BENCHMARK_SEED_START
    with pytest.raises(ValueError, match="benchmark"):
        scenes.build_scene("kerb", scenes.BENCHMARK_SEED_START)   # training is the default split
    with pytest.raises(ValueError, match="training"):
        scenes.build_scene("kerb", 12, split=scenes.BENCHMARK)
    with pytest.raises(ValueError):
        scenes.check_seed(-1, scenes.TRAINING)
    scenes.build_scene("kerb", scenes.BENCHMARK_SEED_START, split=scenes.BENCHMARK)


# --- terrestrial scanner -----------------------------------------------------------------------

def test_scan_points_lie_on_the_truth_within_the_noise(stairs_scene, stairs_scan):
    distance = scene_metrics.surface_distance(stairs_scene.truth.vertices,
                                              stairs_scene.truth.faces, stairs_scan.points)
    assert len(stairs_scan.points) > 10_000
    assert stairs_scan.points.dtype == np.float64
    assert np.median(distance) < SIGMA
    assert distance.max() < 6 * SIGMA
    assert set(np.unique(stairs_scan.station_index)) == {0, 1}


def test_stations_stand_1_5_to_2_m_above_the_ground():
    yard = scenes.build_scene("yard", 8, 12.0)
    stations = scene_scanner.place_stations(yard, 4, np.random.default_rng(1))
    above = stations[:, 2] - yard.ground.height(stations[:, :2])
    lo, hi = scene_scanner.STATION_HEIGHT_RANGE
    assert lo == 1.5 and hi == 2.0
    assert ((above >= lo) & (above <= hi)).all()
    xmin, ymin, xmax, ymax = yard.walkable
    assert ((stations[:, 0] >= xmin) & (stations[:, 0] <= xmax)
            & (stations[:, 1] >= ymin) & (stations[:, 1] <= ymax)).all()
    assert len(np.unique(stations.round(3), axis=0)) == 4


def test_nothing_is_scanned_in_the_shadow_of_a_wall():
    scene = flat_scene(wall=True)
    scan = terrestrial_scan(scene, STATION[None], np.random.default_rng(2), COARSE)
    ray = scan.points - STATION
    # where each point's line of sight crosses the wall's front plane (y = WALL_LO[1])
    f = (WALL_LO[1] - STATION[1]) / ray[:, 1]
    crossing = STATION + f[:, None] * ray
    beyond = ray[:, 1] > 0
    beyond &= scan.points[:, 1] > WALL_LO[1] + 0.02
    blocked = (beyond & (np.abs(crossing[:, 0]) < WALL_HI[0] - 0.02)
               & (crossing[:, 2] < WALL_HI[2] - 0.02))
    assert blocked.sum() == 0
    # the wall's front is seen, and so is the ground beside and beyond the wall's ends
    front = (np.abs(scan.points[:, 1] - WALL_LO[1]) < 0.02) & (scan.points[:, 2] > 0.1)
    assert front.sum() > 500
    assert (beyond & (scan.points[:, 2] < 0.05)).sum() > 100
    # with the wall gone the shadowed ground is scanned
    open_scan = terrestrial_scan(flat_scene(wall=False), STATION[None],
                                 np.random.default_rng(2), COARSE)
    behind = (open_scan.points[:, 1] > 2.0) & (np.abs(open_scan.points[:, 0]) < 1.0)
    assert behind.sum() > 100


def test_density_falls_with_range_and_stops_at_the_maximum_range():
    scene = flat_scene(wall=False)
    config = TerrestrialConfig(angular_step_deg=0.5, max_range=6.0)
    scan = terrestrial_scan(scene, STATION[None], np.random.default_rng(3), config)
    horizontal = np.linalg.norm(scan.points[:, :2] - STATION[:2], axis=1)

    def density(r0: float, r1: float) -> float:
        return ((horizontal >= r0) & (horizontal < r1)).sum() / (math.pi * (r1 ** 2 - r0 ** 2))
    assert density(1.5, 2.0) > 2 * density(3.0, 3.5) > 4 * density(5.0, 5.5) > 0
    assert np.linalg.norm(scan.points - STATION, axis=1).max() < config.max_range + 6 * SIGMA
    below = np.linalg.norm(scan.points - STATION, axis=1) < config.min_range
    assert not below.any()


def test_the_range_noise_must_be_2_to_5_mm():
    with pytest.raises(ValueError):
        TerrestrialConfig(range_noise=0.01)
    with pytest.raises(ValueError):
        TerrestrialConfig(range_noise=0.001)


# --- drone -------------------------------------------------------------------------------------

def test_drone_sees_the_ground_from_above():
    scene = scenes.build_scene("facade", 9, 8.0)
    config = DroneConfig(altitude=20.0, waypoint_spacing=4.0, rays_across=40)
    scan = drone_scan(scene, np.random.default_rng(4), config)
    station_z = scan.stations[scan.station_index, 2]
    assert (scan.points[:, 2] < station_z - 10).all()
    on_ground = np.abs(scan.points[:, 2] - scene.ground.height(scan.points[:, :2])) < 0.05
    assert on_ground.mean() > 0.5
    # the oblique views add points on the walls' vertical faces
    nadir = drone_scan(scene, np.random.default_rng(4),
                       DroneConfig(altitude=20.0, waypoint_spacing=4.0, rays_across=40,
                                   oblique=False))
    assert len(scan.points) > 2 * len(nadir.points)
    wall = scene.solids["facade_0"]

    def on_wall_below_its_top(points: np.ndarray) -> int:
        near = scene_metrics.surface_distance(wall.vertices, wall.faces, points) < 0.05
        above_ground = points[:, 2] > scene.ground.height(points[:, :2]) + 0.1
        return int((near & above_ground & (points[:, 2] < wall.bounds[1, 2] - 0.1)).sum())
    assert on_wall_below_its_top(scan.points) > 4 * max(1, on_wall_below_its_top(nadir.points))


# --- metrics -----------------------------------------------------------------------------------

def test_the_truth_scored_against_itself_is_perfect(stairs_scene, stairs_scan):
    truth = SceneTruth.from_scan(stairs_scene.truth, stairs_scan.points, METRIC_SAMPLES)
    scores = score_scene(stairs_scene.truth.vertices, stairs_scene.truth.faces, truth)
    assert not scores.failed
    assert scores.accuracy_cm == pytest.approx(0.0, abs=1e-3)
    assert scores.completeness_cm == pytest.approx(0.0, abs=1e-3)
    assert scores.f_score == {"2cm": 1.0, "5cm": 1.0}


def test_a_mesh_shifted_by_3_cm_scores_3_cm():
    rng = np.random.default_rng(5)
    cloud = np.column_stack([rng.uniform(-2, 2, (20_000, 2)), rng.normal(0, SIGMA, 20_000)])
    truth = SceneTruth.from_scan(square(), cloud, METRIC_SAMPLES)
    shifted = square(z=0.03)
    scores = score_scene(shifted.vertices, shifted.faces, truth)
    assert scores.accuracy_cm == pytest.approx(3.0, abs=0.01)
    assert scores.completeness_cm == pytest.approx(3.0, abs=0.01)
    assert scores.f_score["2cm"] < 0.05
    assert scores.f_score["5cm"] == 1.0


def test_only_the_box_and_the_seen_truth_are_judged():
    rng = np.random.default_rng(6)
    half_cloud = np.column_stack([rng.uniform(0, 2, 20_000), rng.uniform(-2, 2, 20_000),
                                  np.zeros(20_000)])
    truth = SceneTruth.from_scan(square(), half_cloud, METRIC_SAMPLES)
    assert (truth.seen[:, 0] > -scene_metrics.SEEN_RADIUS - 1e-6).all()
    edge = -scene_metrics.SEEN_RADIUS   # the truth seen reaches SEEN_RADIUS past the scan
    seen_half = trimesh.Trimesh([[edge, -2, 0], [2, -2, 0], [2, 2, 0], [edge, 2, 0]],
                                [[0, 1, 2], [0, 2, 3]])
    far = trimesh.Trimesh([[50, 50, 0], [60, 50, 0], [50, 60, 0]], [[0, 1, 2]])
    both = trimesh.util.concatenate([seen_half, far])
    scores = score_scene(both.vertices, both.faces, truth)
    assert scores.completeness_cm < 0.01    # the unseen half of the truth is not missed
    assert scores.accuracy_cm < 0.01        # the triangle far outside the scan is not judged
    assert scores.f_score["2cm"] > 0.99


@pytest.mark.parametrize("vertices, faces", [(None, None),
                                             (np.zeros((0, 3)), np.zeros((0, 3), dtype=int)),
                                             (np.zeros((3, 3)), np.array([[0, 1, 2]])),
                                             ([[90, 90, 0], [91, 90, 0], [90, 91, 0]],
                                              [[0, 1, 2]])])
def test_a_missing_empty_or_out_of_box_reconstruction_is_a_failure(vertices, faces):
    grid = np.stack(np.meshgrid(np.linspace(-2, 2, 41), np.linspace(-2, 2, 41)), -1).reshape(-1, 2)
    truth = SceneTruth.from_scan(square(), np.column_stack([grid, np.zeros(len(grid))]), 1000)
    scores = score_scene(vertices, faces, truth)
    assert scores.failed
    assert math.isnan(scores.accuracy_cm) and math.isnan(scores.f_score["2cm"])
    assert scores.to_dict()["failure"] == scores.failure
