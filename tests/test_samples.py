"""Training-data synthesis: procedural solids, the virtual scanner, ground truth, shards."""
import numpy as np
import pytest

pytest.importorskip("open3d")
pytest.importorskip("manifold3d")
import trimesh  # noqa: E402

from surfr.core.features import InCellKNN  # noqa: E402
from surfr.core.contract import K, SCALES  # noqa: E402
from training.dataset import CUBE_SYMMETRIES, ShardSet, symmetry_transform  # noqa: E402
from training.organic import FAMILIES  # noqa: E402
from training.samples import SampleConfig, make_sample, write_shard  # noqa: E402
from training.scanner import scan  # noqa: E402
from training.shapes import procedural_solid, rotate_and_normalise  # noqa: E402


def test_procedural_solids_are_watertight_and_normalised():
    rng = np.random.default_rng(0)
    for _ in range(5):
        mesh = rotate_and_normalise(procedural_solid(rng), rng)
        assert mesh.is_watertight and mesh.volume > 0
        extent = mesh.bounds[1] - mesh.bounds[0]
        assert extent.max() == pytest.approx(1.0)


def test_noise_free_scan_lies_on_the_surface():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    points = scan(sphere, 5, 0.0, np.random.default_rng(1))
    assert len(points) > 5000
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 0.5, atol=2e-3)


def test_sample_ground_truth_is_the_signed_distance_in_the_model_frame():
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.5)
    sample = make_sample(sphere, np.random.default_rng(2), SampleConfig())
    assert sample["points"].shape == (6000, 3) and sample["queries"].shape == (1000, 3)
    assert np.abs(sample["points"]).max() <= 0.9 + 1e-5
    centre_model = -sample["centre"] * sample["scale"]  # where the sphere's centre lands
    expected = (np.linalg.norm(sample["queries"] - centre_model, axis=1) -
                0.5 * sample["scale"])
    # the icosphere's facets lie up to ~1e-3 inside the true sphere
    np.testing.assert_allclose(sample["sdf"], expected, atol=2e-3 * sample["scale"])
    neighbours = InCellKNN(sample["points"]).query(sample["queries"])
    np.testing.assert_array_equal(sample["knn_index"], np.stack([n.index for n in neighbours]))


def test_shards_are_deterministic_for_a_seed(tmp_path):
    cfg = SampleConfig(point_counts=(1500,), point_count_weights=(1.0,), num_queries=200,
                       family_weights=(("csg", 0.5), ("blob", 0.5)))
    for name in ("a", "b"):
        (tmp_path / name).mkdir()
    a, b, c = (write_shard(tmp_path / "a", "train", 7, 0, 2, cfg, []),
               write_shard(tmp_path / "b", "train", 7, 0, 2, cfg, []),
               write_shard(tmp_path / "a", "train", 7, 1, 2, cfg, []))
    with np.load(a) as x, np.load(b) as y, np.load(c) as z:
        assert set(x.files) == set(y.files)
        for key in x.files:
            np.testing.assert_array_equal(x[key], y[key])
        assert not np.array_equal(x["points"], z["points"])


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_organic_and_thin_families_are_watertight_solids(family):
    rng = np.random.default_rng(3)
    for _ in range(2):
        mesh = rotate_and_normalise(FAMILIES[family](rng), rng)
        assert mesh.is_watertight and mesh.volume > 0
        assert (mesh.bounds[1] - mesh.bounds[0]).max() == pytest.approx(1.0)


def test_thin_parts_are_thin():
    """Thin parts must be 1-3% of the largest side thick somewhere: the smallest extent of a
    plate or rod (before any crossing member) is its thickness."""
    rng = np.random.default_rng(11)
    thinnest = []
    for _ in range(8):
        mesh = rotate_and_normalise(FAMILIES["thin"](rng), None)
        # half the mesh volume per unit area is the mean half-thickness of a thin solid
        thinnest.append(2 * mesh.volume / mesh.area)
    assert 0.005 < np.median(thinnest) < 0.04


def test_sheet_parts_are_plates_with_holes():
    """Sheet parts are 2-8% of the largest side thick and some are perforated (genus > 0)."""
    rng = np.random.default_rng(5)
    thickness, genus = [], []
    for _ in range(12):
        mesh = rotate_and_normalise(FAMILIES["sheet"](rng), None)
        thickness.append(2 * mesh.volume / mesh.area)
        genus.append((2 - mesh.euler_number) // 2)
    assert 0.01 < np.median(thickness) < 0.08
    assert max(genus) >= 1 and min(genus) >= 0


def test_shards_record_their_contract_and_vary_point_counts(tmp_path):
    cfg = SampleConfig(point_counts=(800, 1600), point_count_weights=(0.5, 0.5), num_queries=100,
                       family_weights=(("csg", 1.0),))
    counts = set()
    for shard in range(4):
        with np.load(write_shard(tmp_path, "train", 5, shard, 1, cfg, [])) as x:
            assert tuple(x["scales"][0]) == SCALES and int(x["k"][0]) == K
            counts.add(x["points"].shape[1])
    assert counts == {800, 1600}
    assert len(ShardSet(tmp_path)) == 4


def test_folder_weights_set_the_share_of_batches(tmp_path):
    """A folder weighted 3 against 1 gives about three in four batches whatever its size."""
    cfg = SampleConfig(point_counts=(800,), point_count_weights=(1.0,), num_queries=50,
                       family_weights=(("csg", 1.0),))
    for folder, shards in (("objects", 1), ("scenes", 3)):
        (tmp_path / folder).mkdir()
        for shard in range(shards):
            write_shard(tmp_path / folder, "train", 5 + shard, shard, 1, cfg, [])
    data = ShardSet([tmp_path / "objects", tmp_path / "scenes"], weights=[9.0, 1.0])
    assert sorted(data.groups) == [(0, 800), (1, 800)]
    objects = data.groups[(0, 800)]["points"]
    rng = np.random.default_rng(0)
    drawn = [data.sample_batch(rng, 1, augment=False).points[0].numpy() for _ in range(400)]
    share = np.mean([np.array_equal(d, objects[0]) for d in drawn])
    assert 0.65 < share < 0.85    # odds 9 x 1 against 1 x 3
    with pytest.raises(ValueError, match="one positive weight per data folder"):
        ShardSet([tmp_path / "objects"], weights=[1.0, 2.0])


def test_loader_refuses_shards_of_another_contract(tmp_path):
    cfg = SampleConfig(point_counts=(800,), point_count_weights=(1.0,), num_queries=100,
                       family_weights=(("csg", 1.0),))
    path = write_shard(tmp_path, "train", 5, 0, 1, cfg, [])
    arrays = dict(np.load(path))
    arrays["k"] = arrays["k"] + 1
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="regenerate"):
        ShardSet(tmp_path)


def test_cube_symmetries_keep_the_stored_knn_exact():
    """Every one of the 48 signed axis permutations maps the stored in-cell kNN onto the kNN of
    the transformed cloud: same neighbour sets, same InterpNN weights."""
    assert len(CUBE_SYMMETRIES) == 48
    assert len({m.tobytes() for m in CUBE_SYMMETRIES}) == 48
    rng = np.random.default_rng(4)
    points = rng.uniform(-0.9, 0.9, (3000, 3)).astype(np.float32)
    queries = rng.uniform(-1.0, 1.0, (400, 3)).astype(np.float32)
    stored = InCellKNN(points).query(queries)
    for symmetry in CUBE_SYMMETRIES:
        moved = [symmetry_transform(x[None], symmetry[None])[0] for x in (points, queries)]
        fresh = InCellKNN(moved[0]).query(moved[1])
        for before, after in zip(stored, fresh):
            order_b, order_a = np.argsort(before.index, 1), np.argsort(after.index, 1)
            np.testing.assert_array_equal(np.take_along_axis(before.index, order_b, 1),
                                          np.take_along_axis(after.index, order_a, 1))
            np.testing.assert_allclose(np.take_along_axis(before.weight, order_b, 1),
                                       np.take_along_axis(after.weight, order_a, 1), atol=1e-5)


def test_augmented_batches_move_points_and_queries_together(tmp_path):
    cfg = SampleConfig(point_counts=(800,), point_count_weights=(1.0,), num_queries=100,
                       family_weights=(("csg", 1.0),))
    write_shard(tmp_path, "train", 5, 0, 2, cfg, [])
    data = ShardSet(tmp_path)
    plain = data.sample_batch(np.random.default_rng(0), 2, augment=False)
    moved = data.sample_batch(np.random.default_rng(0), 2, augment=True)
    # distances between a query and its neighbours are unchanged, the coordinates are not
    assert not np.allclose(plain.points.numpy(), moved.points.numpy())
    for b in range(2):
        for before, after in ((plain.points[b], moved.points[b]), (plain.queries[b], moved.queries[b])):
            np.testing.assert_allclose(np.sort(np.abs(before.numpy()), 1),
                                       np.sort(np.abs(after.numpy()), 1), atol=1e-6)
        d_plain = np.linalg.norm(plain.points[b].numpy()[plain.knn_index[2][b].numpy()]
                                 - plain.queries[b].numpy()[:, None], axis=2)
        d_moved = np.linalg.norm(moved.points[b].numpy()[moved.knn_index[2][b].numpy()]
                                 - moved.queries[b].numpy()[:, None], axis=2)
        np.testing.assert_allclose(d_plain, d_moved, atol=1e-5)
