"""Scene-crop training samples (training/scene_samples.py) on small scenes and coarse sweeps:
the crop is inference's tile cut, the signed distances are the scene's, shards load."""
from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("open3d")
pytest.importorskip("manifold3d")
import trimesh  # noqa: E402

from surfr.core.contract import K, SCALES  # noqa: E402
from surfr.options import DEFAULT_TILES  # noqa: E402
from surfr.scene.plan import plan_tiles  # noqa: E402
from surfr.scene.tiles import TiledEncoding, local_frame  # noqa: E402
from training import scene_samples, scenes  # noqa: E402
from training.dataset import ShardSet  # noqa: E402
from training.samples import signed_distance  # noqa: E402
from training.scene_samples import SceneSampleConfig, scan_samples, tile_plan  # noqa: E402
from training.scene_scanner import TerrestrialConfig, terrestrial_scan  # noqa: E402

SIGMA = 0.003
POINTS = 2048
COARSE = TerrestrialConfig(angular_step_deg=0.5, range_noise=SIGMA)
CHEAP = SceneSampleConfig(
    kinds=(("room", 0.5, 4.0, 4.0), ("kerb", 0.5, 6.0, 6.0)), drone_fraction=0.5,
    stations=(1, 1), angular_step_deg=(1.0, 1.0), tiles_per_scan=2, point_counts=(POINTS,),
    point_count_weights=(1.0,))
ON_SERVING_GRID = SceneSampleConfig(origin_jitter=0.0)
"""Tiles on serving's own grid, so a crop can be checked against ``plan_tiles``'s tiles."""
BOX_LO, BOX_HI = np.array([2.0, 2.0, -0.05]), np.array([3.0, 3.0, 1.0])
SLAB_BOTTOM = -0.1
"""The flat yard's slab is thin, so tiles reach below it: there the deep ground must hold."""
GAP = 0.01
"""Queries nearer than this (m) to a surface are not held to a sign."""


def flat_yard(size: float = 12.0) -> scenes.Scene:
    """Flat ground at z = 0 (its slab down to ``SLAB_BOTTOM``) with one box standing on it."""
    cells = int(size / scenes.GROUND_SPACING)
    ground = scenes.Heightfield((-size / 2, -size / 2), size / cells,
                                np.zeros((cells + 1, cells + 1)))
    slab = scenes.ground_slab(ground, SLAB_BOTTOM)
    box = trimesh.creation.box(bounds=np.stack([BOX_LO, BOX_HI]))
    union = trimesh.boolean.union([slab, box], engine="manifold")
    corners = union.vertices[union.faces]
    hidden = ((np.abs(np.abs(corners[:, :, :2]) - size / 2) < 1e-6).all(axis=1).any(axis=1)
              | (np.abs(corners[:, :, 2] - SLAB_BOTTOM) < 1e-6).all(axis=1))
    truth = trimesh.Trimesh(union.vertices, union.faces[~hidden], process=False)
    half = size / 2 - 1
    return scenes.Scene(kind="yard", seed=0, size=size, solids={"ground": slab, "box_0": box},
                        solid=union, truth=truth, ground=ground,
                        walkable=(-half, -half, half, half), indoor=False)


def triangle_distance(points: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Distance [N] from each point [N, 3] to the nearest of ``triangles`` [F, 3, 3], by brute
    force (the closest point on a triangle by its Voronoi regions; an independent check of
    Open3D's distances)."""
    a, b, c = (triangles[None, :, i] for i in range(3))
    p = points[:, None]
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp, cp = p - b, p - c
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denominator = va + vb + vc
        v, w = vb / denominator, vc / denominator
        closest = a + ab * v[..., None] + ac * w[..., None]                    # inside the face
        t_ab = np.clip(d1 / (d1 - d3), 0, 1)
        t_ac = np.clip(d2 / (d2 - d6), 0, 1)
        t_bc = np.clip((d4 - d3) / ((d4 - d3) + (d5 - d6)), 0, 1)
    edges = [(vc <= 0) & (d1 >= 0) & (d3 <= 0), (vb <= 0) & (d2 >= 0) & (d6 <= 0),
             (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)]
    on_edge = [a + ab * t_ab[..., None], a + ac * t_ac[..., None],
               b + (c - b) * t_bc[..., None]]
    for mask, point in zip(edges, on_edge):
        closest = np.where(mask[..., None], point, closest)
    for mask, point in (((d1 <= 0) & (d2 <= 0), a), ((d3 >= 0) & (d4 <= d3), b),
                        ((d6 >= 0) & (d5 <= d6), c)):
        closest = np.where(mask[..., None], np.broadcast_to(point, closest.shape), closest)
    return np.linalg.norm(closest - p, axis=-1).min(axis=1)


def input_queries(sample: dict) -> np.ndarray:
    return sample["queries"].astype(np.float64) / sample["scale"] + sample["centre"]


@pytest.fixture(scope="module")
def yard() -> scenes.Scene:
    return flat_yard()


@pytest.fixture(scope="module")
def yard_scan(yard):
    return terrestrial_scan(yard, np.array([[0.0, -1.0, 1.7]]), np.random.default_rng(0), COARSE)


@pytest.fixture(scope="module")
def yard_samples(yard, yard_scan):
    plan, _ = tile_plan(yard_scan.points)
    counts = scene_samples.span_counts(plan, yard_scan.points)
    tiles = sorted(plan.tiles, key=lambda t: -counts[t])[:6]
    return scan_samples(yard, yard_scan, SIGMA, POINTS, np.random.default_rng(1),
                        ON_SERVING_GRID, tiles)


@pytest.fixture(scope="module")
def room_crops():
    room = scene_samples.training_scene("room", 3, 4.0)
    scan = terrestrial_scan(room, 1, np.random.default_rng(2),
                            TerrestrialConfig(angular_step_deg=1.0, range_noise=SIGMA))
    plan, _ = tile_plan(scan.points)
    samples = scan_samples(room, scan, SIGMA, POINTS, np.random.default_rng(3),
                           ON_SERVING_GRID, list(plan.tiles))
    return room, samples


# --- the cut -----------------------------------------------------------------------------------

def test_crop_points_are_the_tile_cloud_inference_encodes(yard_scan, yard_samples):
    plan, options = tile_plan(yard_scan.points)
    direct = plan_tiles(yard_scan.points, options)
    assert direct.tiles == plan.tiles and direct.core_side == plan.core_side
    tiled = TiledEncoding(plan=plan, local_points=local_frame(yard_scan.points, plan.origin),
                          model_version="test",
                          options=options)
    for sample in yard_samples:
        tile = tuple(int(i) for i in sample["tile"])
        cloud = tiled.tile_cloud(tile)
        assert int(sample["tile_points"]) == len(cloud)
        rows = {row.tobytes() for row in cloud}
        assert all(row.tobytes() in rows for row in sample["points"])
        if len(cloud) <= POINTS:   # kept whole, topped up with repeats
            assert {row.tobytes() for row in sample["points"]} == rows
        else:                      # a subset without repeats
            assert len(np.unique(sample["points"], axis=0)) == POINTS
        norm = plan.normalisation(tile)
        np.testing.assert_allclose(sample["centre"], norm.centre, rtol=1e-6)
        assert sample["scale"] == pytest.approx(norm.scale)
    assert any(s["tile_points"] > POINTS for s in yard_samples)


def test_a_scan_that_fits_one_cube_is_tiled_by_the_same_plan(yard_scan):
    points = yard_scan.points[np.random.default_rng(4).choice(len(yard_scan.points), 20_000,
                                                              replace=False)]
    assert plan_tiles(points, DEFAULT_TILES) is None
    plan, options = tile_plan(points)
    assert options == DEFAULT_TILES.replace(tile_above_points=len(points) - 1)
    direct = plan_tiles(points, options)
    assert plan.tiles == direct.tiles and plan.core_side == direct.core_side


def test_span_counts_are_the_spans_points(yard_scan):
    plan, _ = tile_plan(yard_scan.points)
    counts = scene_samples.span_counts(plan, yard_scan.points)
    for tile in plan.tiles:
        assert counts[tile] == int(plan.span_points(yard_scan.points, tile).sum())


# --- the ground truth --------------------------------------------------------------------------

def test_below_a_flat_ground_is_inside_and_above_it_outside(yard_samples):
    below = above = 0
    for sample in yard_samples:
        q = input_queries(sample)
        in_box = np.all((q > BOX_LO - GAP) & (q < BOX_HI + GAP), axis=1)
        under = q[:, 2] < -GAP
        over = (q[:, 2] > GAP) & ~in_box
        assert np.all(sample["sdf"][under] < 0) and np.all(sample["sdf"][over] > 0)
        below, above = below + under.sum(), above + over.sum()
        far = np.linalg.norm(np.maximum(np.maximum(BOX_LO[:2] - q[:, :2],
                                                   q[:, :2] - BOX_HI[:2]), 0), axis=1)
        flat = far > np.abs(q[:, 2]) + GAP   # nearest surface: the ground
        np.testing.assert_allclose(sample["sdf"][flat] / sample["scale"], q[flat, 2],
                                   atol=1e-4)
    assert below > 1000 and above > 1000
    assert sum((input_queries(s)[:, 2] < SLAB_BOTTOM - GAP).sum() for s in yard_samples) > 100


def test_sdf_magnitude_is_the_distance_to_the_union(yard, yard_samples):
    solid = scene_samples.training_solid(yard, 4.0 / yard_samples[0]["scale"])
    assert solid.is_watertight
    triangles = solid.vertices[solid.faces]
    for sample in yard_samples:
        q = input_queries(sample)
        rows = np.random.default_rng(5).choice(len(q), 60, replace=False)
        near = np.all((triangles.max(axis=1)[None] > q[rows, None] - 2.0)
                      & (triangles.min(axis=1)[None] < q[rows, None] + 2.0), axis=2).any(axis=0)
        distance = triangle_distance(q[rows], triangles[near])
        np.testing.assert_allclose(np.abs(sample["sdf"][rows]) / sample["scale"], distance,
                                   atol=1e-4)


def test_room_interior_is_outside_and_its_walls_inside(room_crops):
    room, samples = room_crops
    interior_lo, interior_hi = room.truth.bounds
    outer_lo, outer_hi = room.solids["shell"].bounds
    furniture = [mesh for name, mesh in room.solids.items() if name != "shell"]
    free = wall = 0
    for sample in samples:
        q = input_queries(sample)
        clear = np.min([signed_distance(mesh, q) for mesh in furniture], axis=0) > GAP
        inside_room = np.all((q > interior_lo + GAP) & (q < interior_hi - GAP), axis=1) & clear
        in_wall = (np.all((q > outer_lo + GAP) & (q < outer_hi - GAP), axis=1)
                   & ~np.all((q > interior_lo - GAP) & (q < interior_hi + GAP), axis=1))
        beyond = ~np.all((q > outer_lo - GAP) & (q < outer_hi + GAP), axis=1)
        assert np.all(sample["sdf"][inside_room] > 0)
        assert np.all(sample["sdf"][in_wall] < 0)
        assert np.all(sample["sdf"][beyond] > 0)
        free, wall = free + inside_room.sum(), wall + in_wall.sum()
    assert free > 1000 and wall > 100


def test_a_jittered_grid_holds_every_point_and_moves_the_crops(yard, yard_scan):
    """Training moves the tile grid back by a random share of a core: every point still lies in
    a planned core, and the crops' frames leave serving's grid (with no jitter they are on it)."""
    points = yard_scan.points
    plan, _ = tile_plan(points)
    shares = np.array([0.25, 0.5, 0.75])
    shifted = scene_samples.shifted_plan(plan, points, shares)
    np.testing.assert_allclose(plan.origin - shifted.origin, shares * plan.core_side)
    owners = np.floor((points - shifted.origin) / shifted.core_side).astype(int)
    assert {tuple(int(i) for i in row) for row in owners} == set(shifted.tiles)

    def off_grid(config):
        samples = scan_samples(yard, yard_scan, SIGMA, POINTS, np.random.default_rng(4), config)
        assert samples
        phase = ((np.stack([s["centre"] for s in samples]) - plan.origin) / plan.core_side) % 1
        return np.abs(phase - 0.5).max()

    assert off_grid(ON_SERVING_GRID) < 1e-3   # tile centres half a core past the grid lines
    assert off_grid(SceneSampleConfig()) > 0.01


def test_queries_follow_the_object_samples_mix(yard_samples):
    cfg = SceneSampleConfig()
    for sample in yard_samples:
        kinds = np.bincount(sample["query_kind"], minlength=3)
        assert kinds.tolist() == [int(cfg.num_queries * cfg.surface_fraction),
                                  int(cfg.num_queries * cfg.near_points_fraction),
                                  cfg.num_queries - int(cfg.num_queries * cfg.surface_fraction)
                                  - int(cfg.num_queries * cfg.near_points_fraction)]
        surface = np.abs(sample["sdf"][sample["query_kind"] == 0])
        assert surface.max() <= cfg.surface_offset + 1e-4
        assert np.abs(sample["queries"][sample["query_kind"] == 2]).max() <= 1.0


# --- seeds and shards --------------------------------------------------------------------------

def test_benchmark_seeds_are_refused():
    with pytest.raises(ValueError, match="benchmark"):
        scene_samples.training_scene("room", scenes.BENCHMARK_SEED_START, 4.0)
    with pytest.raises(ValueError, match="benchmark"):
        scene_samples.training_scene("yard", scenes.benchmark_seed(7), 12.0)


def test_cli_shards_load_into_batches_and_are_deterministic(tmp_path):
    out = tmp_path / "scenes"
    scene_samples.main(["--out", str(out), "--shards", "2", "--per-shard", "3", "--seed", "5",
                        "--workers", "1"], cfg=CHEAP)
    config = json.loads((out / "train-config.json").read_text())
    assert config["seed"] == 5 and config["scene_sample_config"]["tiles_per_scan"] == 2
    data = ShardSet(out)
    assert len(data) == 6 and sorted(data.groups) == [(0, POINTS)]
    batch = data.sample_batch(np.random.default_rng(0), 4)
    assert data.scene_folders == {0} and batch.scene  # object batches are distilled, crops not
    q = CHEAP.num_queries
    assert batch.points.shape == (4, POINTS, 3) and batch.queries.shape == (4, q, 3)
    assert batch.sdf.shape == (4, q) and batch.query_kind.shape == (4, q)
    assert len(batch.knn_index) == len(SCALES)
    assert all(i.shape == (4, q, K) and w.shape == (4, q, K)
               for i, w in zip(batch.knn_index, batch.knn_weight))
    # upright: every crop keeps its z (its up) under augmentation, while x and y still move
    upright = ShardSet(out, upright_scenes=True)
    stored = {tuple(np.round(z, 5)) for z in np.sort(
        np.concatenate([g["points"][..., 2] for g in upright.groups.values()]), axis=1)}
    moved_xy = False
    for seed in range(6):
        batch = upright.sample_batch(np.random.default_rng(seed), 4)
        assert all(tuple(np.round(np.sort(z.numpy()), 5)) in stored for z in batch.points[..., 2])
        moved_xy |= not ShardSet(out).sample_batch(np.random.default_rng(seed), 4,
                                                   augment=False).points.equal(batch.points)
    assert moved_xy
    with np.load(out / "train-00000.npz") as shard:
        assert (shard["scene_seed"] < scenes.BENCHMARK_SEED_START).all()
        again = scene_samples.write_shard(tmp_path, "train", 5, 0, 3, CHEAP)
        with np.load(again) as copy:
            for key in shard.files:
                np.testing.assert_array_equal(shard[key], copy[key])


def test_scene_validation_scores_signs_per_kind_and_inside():
    """``validate_scenes`` judges the unambiguous queries: a field that is right everywhere
    scores 1, one that calls everything outside scores the outside share and 0 inside."""
    import torch

    from training import scene_validation
    from training.model import SurfR
    from training.scene_validation import SceneCrop, validate_scenes

    rng = np.random.default_rng(0)
    points = rng.uniform(-0.9, 0.9, (2048, 3)).astype(np.float32)
    points[:, 2] = 0.0  # a flat ground through the origin of the tile
    queries = rng.uniform(-0.9, 0.9, (400, 3)).astype(np.float32)
    crop = SceneCrop("yard", points, queries, queries[:, 2].astype(np.float32))

    class Field:
        def __init__(self, model, points):
            pass

        def __call__(self, q):
            return answer(q)

    original = scene_validation.TorchSDF
    scene_validation.TorchSDF = Field
    try:
        answer = lambda q: q[:, 2]  # noqa: E731 (the truth)
        right = validate_scenes(SurfR(), [crop])
        answer = lambda q: np.abs(q[:, 2]) + 0.1  # noqa: E731 (a thin sheet: all outside)
        sheet = validate_scenes(SurfR(), [crop])
    finally:
        scene_validation.TorchSDF = original
    assert right["val_scene_sign"] == right["val_scene_sign_yard"] == 1.0
    assert right["val_scene_sign_inside"] == 1.0
    judged = np.abs(queries[:, 2]) >= scene_validation.MIN_DISTANCE
    outside_share = float((queries[judged, 2] > 0).mean())
    assert sheet["val_scene_sign"] == pytest.approx(outside_share)
    assert sheet["val_scene_sign_inside"] == 0.0
    assert torch.is_grad_enabled()  # validation leaves autograd as it found it
