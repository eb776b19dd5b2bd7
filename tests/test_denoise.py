"""Dense clouds moved onto their local planes before encoding (``surfr.prepare.denoise``)."""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from conftest import sample_cloud, sphere_mesh
from surfr.prepare import denoise
from surfr.options import DEFAULT_PREPARE
from surfr.core.features import Normalisation

RADIUS = 0.5   # the unit-frame sphere's


def model_frame(points: np.ndarray) -> np.ndarray:
    return Normalisation.fit(points).to_model(points)


def radial_error(model_points: np.ndarray, normalisation: Normalisation) -> np.ndarray:
    """Signed distance (unit frame) of model-frame points to the sphere."""
    return np.linalg.norm(normalisation.to_input(model_points), axis=1) - RADIUS


def test_a_dense_noisy_cloud_moves_onto_its_surface_without_shrinking():
    points = sample_cloud(sphere_mesh(), 80000, noise=0.01, seed=4)
    normalisation = Normalisation.fit(points)
    cloud = normalisation.to_model(points)
    assert denoise.projection_share(cloud, cKDTree(cloud)) == 1.0
    moved = denoise.project_dense_cloud(cloud)
    before, after = radial_error(cloud, normalisation), radial_error(moved, normalisation)
    assert np.sqrt(np.mean(after ** 2)) < 0.6 * np.sqrt(np.mean(before ** 2))
    assert abs(np.mean(after)) < 0.002 * RADIUS
    assert moved.dtype == np.float32 and moved.shape == cloud.shape


def test_a_sparse_cloud_is_left_as_it_came():
    cloud = model_frame(sample_cloud(sphere_mesh(), 6000, noise=0.01, seed=5))
    assert denoise.projection_share(cloud, cKDTree(cloud)) == 0.0
    np.testing.assert_array_equal(denoise.project_dense_cloud(cloud), cloud)


def test_a_dense_clean_cloud_is_left_as_it_came():
    cloud = model_frame(sample_cloud(sphere_mesh(), 80000, seed=11))
    assert denoise.projection_share(cloud, cKDTree(cloud)) == 0.0
    np.testing.assert_array_equal(denoise.project_dense_cloud(cloud), cloud)


def test_the_share_grows_with_the_density_between_the_two_spacings():
    shares = []
    for count in (6000, 42000, 50000, 80000):
        cloud = model_frame(sample_cloud(sphere_mesh(), count, noise=0.01, seed=6))
        shares.append(denoise.projection_share(cloud, cKDTree(cloud)))
    assert shares[0] == 0.0 and shares[-1] == 1.0
    assert shares == sorted(shares) and 0.0 < max(shares[1:3]) and min(shares[1:3]) < 1.0


def test_clouds_beyond_the_measured_sizes_are_left_as_they_came():
    cloud = model_frame(sample_cloud(sphere_mesh(), 80000, noise=0.01, seed=10))
    smaller = DEFAULT_PREPARE.replace(projection_max_points=50000)
    assert denoise.projection_share(cloud, cKDTree(cloud), DEFAULT_PREPARE) > 0.0
    assert denoise.projection_share(cloud, cKDTree(cloud), smaller) == 0.0
    np.testing.assert_array_equal(denoise.project_dense_cloud(cloud, smaller), cloud)


def test_the_switch_turns_it_off_and_is_named():
    cloud = model_frame(sample_cloud(sphere_mesh(), 80000, noise=0.01, seed=7))
    off = DEFAULT_PREPARE.replace(project_dense_clouds=False)
    np.testing.assert_array_equal(denoise.project_dense_cloud(cloud, off), cloud)
    assert off.identity() != DEFAULT_PREPARE.identity()


def test_upload_order_does_not_change_the_moved_points():
    cloud = model_frame(sample_cloud(sphere_mesh(), 60000, noise=0.01, seed=8))
    order = np.random.default_rng(0).permutation(len(cloud))
    a = denoise.project_dense_cloud(cloud)[order]
    b = denoise.project_dense_cloud(cloud[order])
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_the_engine_encodes_the_moved_points_and_names_the_rule(engine):
    cloud = sample_cloud(sphere_mesh(), 80000, noise=0.01, seed=9)
    encoding = engine.encode(cloud)
    error = np.abs(radial_error(encoding.points, encoding.normalisation))
    raw = np.abs(np.linalg.norm(cloud, axis=1) - RADIUS)
    assert error.mean() < 0.5 * raw.mean()
    assert DEFAULT_PREPARE.digest() in engine.graphs_id
