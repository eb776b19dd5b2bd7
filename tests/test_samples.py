"""Training-data synthesis: procedural solids, the virtual scanner, ground truth, shards."""
import numpy as np
import pytest

pytest.importorskip("open3d")
pytest.importorskip("manifold3d")
import trimesh  # noqa: E402

from service.features import InCellKNN  # noqa: E402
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
    cfg = SampleConfig(num_points=1500, num_queries=200)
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
