"""Stray points left out before encoding (``surfr.prepare.outliers``): far points and floating clumps go,
every point of a genuine scan stays (noisy, sparse, thin, in several parts, repeated)."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from conftest import holed_box_mesh, sample_cloud, sphere_mesh, unit_frame
from surfr.prepare import outliers
from surfr.options import DEFAULT_PREPARE
from surfr.model.encoding import Encoding
from surfr.errors import InputError


def strays(count: int, seed: int, distance: float = 2.0) -> np.ndarray:
    """``count`` points about ``distance`` largest sides from a unit-frame shape's centre."""
    direction = np.random.default_rng(seed).normal(size=(count, 3))
    return distance * direction / np.linalg.norm(direction, axis=1, keepdims=True)


def clump(count: int, seed: int) -> np.ndarray:
    """A tight floating clump (a speck of dust, a reflection) 0.8 off the shape's corner."""
    return 0.8 + 0.01 * np.random.default_rng(seed).normal(size=(count, 3))


def thin_plate() -> trimesh.Trimesh:
    return unit_frame(trimesh.creation.box(extents=(1.0, 0.4, 0.01)))


def two_spheres() -> trimesh.Trimesh:
    """Two separate parts, 1.2 apart: a scan of two objects is no outlier of either."""
    a, b = sphere_mesh(), sphere_mesh()
    a.apply_translation([-0.6, 0, 0])
    b.apply_scale(0.5)
    b.apply_translation([0.6, 0, 0])
    return trimesh.util.concatenate([a, b])


@pytest.mark.parametrize("name, cloud", [
    ("sphere", sample_cloud(sphere_mesh(), 6000, seed=1)),
    ("noisy sphere", sample_cloud(sphere_mesh(), 6000, noise=0.01, seed=2)),
    ("very noisy sphere", sample_cloud(sphere_mesh(), 6000, noise=0.05, seed=3)),
    ("sparse holed box", sample_cloud(holed_box_mesh(), 800, seed=4)),
    ("thin plate", sample_cloud(thin_plate(), 2500, seed=5)),
    ("two parts", sample_cloud(two_spheres(), 6000, seed=6)),
    ("dense sphere", sample_cloud(sphere_mesh(), 60000, noise=0.005, seed=7)),
])
def test_a_genuine_scan_loses_no_point(name, cloud):
    assert not outliers.find_outliers(cloud).any(), name


@pytest.mark.parametrize("size", [6000, 60000])  # the whole cloud as its sample, and a sample
def test_far_points_and_a_floating_clump_are_found_and_nothing_else(size):
    cloud = sample_cloud(sphere_mesh(), size, noise=0.005, seed=8)
    strayed = np.vstack([cloud, strays(5, seed=9), clump(30, seed=10)])
    found = outliers.find_outliers(strayed, workers=2)
    assert not found[:size].any()
    assert found[size:].all()


def test_repeated_points_keep_their_spacing():
    """A cloud whose every point came twice (merged scans) is the same cloud, not a denser one
    whose points all look far apart."""
    cloud = sample_cloud(sphere_mesh(), 4000, seed=11)
    doubled = np.vstack([cloud, cloud, strays(3, seed=12)])
    found = outliers.find_outliers(doubled)
    assert not found[:8000].any() and found[8000:].all()
    assert not outliers.find_outliers(np.repeat(cloud[:5], 10, axis=0)).any()


@pytest.mark.parametrize("cube_table", [outliers.MAX_CUBE_TABLE, 0])
def test_within_agrees_with_a_plain_distance_check(monkeypatch, cube_table):
    """With the cube table and without it (a body spread over too many cubes)."""
    monkeypatch.setattr(outliers, "MAX_CUBE_TABLE", cube_table)
    rng = np.random.default_rng(13)
    near = rng.uniform(-1, 1, (500, 3))
    points = np.vstack([rng.uniform(-1.5, 1.5, (3000, 3)), [[1e9, 0, 0], [-1e12, 5, 5]]])
    reach = 0.08
    distance = np.linalg.norm(points[:, None, :] - near[None], axis=2).min(axis=1)
    np.testing.assert_array_equal(outliers.within(points, near, reach), distance <= reach)


def test_the_rule_can_be_switched_off():
    cloud = np.vstack([sample_cloud(sphere_mesh(), 3000, seed=14), strays(5, seed=15)])
    off = DEFAULT_PREPARE.replace(remove_outliers=False)
    assert outliers.find_outliers(cloud, DEFAULT_PREPARE).sum() == 5
    assert not outliers.find_outliers(cloud, off).any()
    assert off.identity() != DEFAULT_PREPARE.identity()


def test_the_encoding_is_fitted_to_the_body_and_counts_the_strays(engine):
    cloud = sample_cloud(sphere_mesh(), 5000, seed=16)
    encoding = engine.encode(np.vstack([cloud, strays(5, seed=17, distance=20.0)]))
    assert encoding.outliers == 5 and len(encoding.points) == len(cloud)
    bounds = encoding.normalisation.to_input(encoding.points)
    np.testing.assert_allclose(bounds.min(axis=0), cloud.min(axis=0), atol=1e-4)
    np.testing.assert_allclose(bounds.max(axis=0), cloud.max(axis=0), atol=1e-4)
    assert Encoding.from_bytes(encoding.to_bytes()).outliers == 5
    mesh = engine.mesh(encoding, 64)
    radius = np.linalg.norm(mesh.vertices, axis=1)
    assert np.abs(radius - 0.5).max() < 0.03  # the sphere, at full resolution, nothing else


def test_a_cloud_of_scattered_points_is_refused_with_a_reason(engine):
    """Eleven points close together and nine scattered far apart: the body is too small to
    encode, and the message says why instead of meshing eleven points."""
    rng = np.random.default_rng(18)
    cloud = np.vstack([rng.normal(size=(11, 3)) * 1e-3, rng.uniform(-1, 1, (9, 3)) * 1e3])
    assert outliers.find_outliers(cloud).sum() == 9
    with pytest.raises(InputError, match="only 11 of 20 points lie together"):
        engine.encode(cloud)
