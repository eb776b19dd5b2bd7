"""Meshing (DESIGN §5) with exact signed distances in place of the network: the grid, the voxels
near the points, sign propagation against Points2Surf's own filter, marching cubes, regions."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import chamfer_distance, sample_cloud, sphere_mesh, torus_mesh
from scipy import ndimage

from service import meshing
from service.errors import InputError
from service.features import Normalisation

RADIUS = 0.5  # conftest's unit-frame sphere
MAJOR, MINOR = 0.35, 0.15  # conftest's torus (around z; already of largest side 1)


def sphere_sdf(x: np.ndarray) -> np.ndarray:
    return np.linalg.norm(x, axis=1) - RADIUS


def torus_sdf(x: np.ndarray) -> np.ndarray:
    return np.hypot(np.hypot(x[:, 0], x[:, 1]) - MAJOR, x[:, 2]) - MINOR


SHAPES = [(sphere_mesh, sphere_sdf, 0), (torus_mesh, torus_sdf, 1)]


def model_frame_sdf(unit_sdf, points: np.ndarray):
    """The cloud's normalisation, its model-frame points, and the exact SDF in the model frame
    (what a perfect decoder would return)."""
    norm = Normalisation.fit(points)

    def evaluate(queries):
        return (unit_sdf(norm.to_input(queries)) * norm.scale).astype(np.float32)

    return norm, norm.to_model(points), evaluate


def analytic_mesh(unit_sdf, points: np.ndarray, resolution: int):
    norm, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    grid = meshing.cloud_grid(model_points, resolution)
    vertices, faces, _ = meshing.mesh_near_points(grid, model_points, evaluate, True, {})
    return trimesh.Trimesh(norm.to_input(vertices), faces, process=False), grid, norm


def points2surf_signs(known: np.ndarray, known_sign: np.ndarray) -> np.ndarray:
    """Points2Surf's propagation, verbatim in spirit: repeat the 5³ box filter, assign the sign
    where |sum| ≥ 13, until nothing changes; the border is outside. 0: never assigned."""
    sign = np.where(known, known_sign, 0).astype(np.float32)
    border = np.ones(known.shape, dtype=bool)
    border[1:-1, 1:-1, 1:-1] = False
    sign[border & ~known] = 1.0
    while True:
        total = ndimage.uniform_filter(sign, size=5, mode="constant") * 125
        new = (sign == 0) & (np.abs(total) >= 13 - 1e-3)
        if not new.any():
            return sign.astype(np.int8)
        sign[new] = np.sign(total[new])


def band(grid: meshing.Grid, model_points: np.ndarray, evaluate):
    known = meshing.near_voxels(grid, model_points)
    known_sign = np.zeros(grid.shape, dtype=np.int8)
    known_sign[known] = np.where(evaluate(grid.positions(np.flatnonzero(known))) < 0, -1, 1)
    return known, known_sign


@pytest.mark.parametrize("resolution", [32, 64, 128, 512])
def test_cloud_grid_has_resolution_voxels_along_largest_side_plus_padding(resolution):
    rng = np.random.default_rng(0)
    points = (rng.uniform(-1, 1, (500, 3)) * [0.9, 0.4, 0.2]).astype(np.float32)
    grid = meshing.cloud_grid(points, resolution)
    assert grid.voxel == pytest.approx(np.ptp(points, axis=0).max() / resolution, rel=1e-6)
    assert grid.shape[0] == resolution + 1 + 2 * meshing.PADDING
    lo = grid.origin
    hi = grid.origin + (np.array(grid.shape) - 1) * grid.voxel
    assert np.all(lo <= points.min(0) - (meshing.PADDING - 0.01) * grid.voxel)
    assert np.all(hi >= points.max(0) + (meshing.PADDING - 0.01) * grid.voxel)
    known = meshing.near_voxels(grid, points)
    assert not known[[0, -1]].any() and not known[:, [0, -1]].any() and not known[..., [0, -1]].any()


@pytest.mark.parametrize("resolution", [31, 513, 0, -64, 64.0, True, "128", None])
def test_resolution_outside_32_to_512_or_not_an_integer_is_refused(resolution):
    with pytest.raises(InputError, match="resolution"):
        meshing.check_resolution(resolution)


@pytest.mark.parametrize("resolution", [32, 512, np.int64(100)])
def test_resolution_limits_are_inclusive(resolution):
    assert meshing.check_resolution(resolution) == int(resolution)


def test_near_voxels_are_each_points_voxel_dilated_by_a_3_box():
    grid = meshing.Grid(origin=np.zeros(3), voxel=0.1, shape=(10, 10, 10))
    inside = np.array([[0.5, 0.5, 0.5]])
    known = meshing.near_voxels(grid, inside + 0.04)  # nearest voxel (5, 5, 5)
    assert known.sum() == 27 and known[4:7, 4:7, 4:7].all()
    corner = meshing.near_voxels(grid, np.array([[0.0, 0.0, 0.0]]))
    assert corner.sum() == 8 and corner[:2, :2, :2].all()
    just_outside = meshing.near_voxels(grid, np.array([[-0.1, 0.5, 0.5]]))  # voxel -1: rim only
    assert just_outside.sum() == 9 and just_outside[0, 4:7, 4:7].all()
    assert not meshing.near_voxels(grid, np.array([[-0.2, 0.5, 0.5]])).any()


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_signs_equal_points2surf_box_filter(make_mesh, unit_sdf, genus):
    """On a sparse cloud (gaps in the band), with exact distances: wherever Points2Surf's filter
    assigns a sign we give the same one, and we get at most as many signs wrong as it does
    (counting the voxels it never assigns as wrong)."""
    points = sample_cloud(make_mesh(), 4000, seed=5)
    _, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    grid = meshing.cloud_grid(model_points, 48)
    known, known_sign = band(grid, model_points, evaluate)
    reference = points2surf_signs(known, known_sign)
    values, _ = meshing.sign_grid(grid, model_points, evaluate, True, {})
    ours = np.where(values < 0, -1, 1)
    truth = np.where(evaluate(grid.positions(np.arange(grid.size))) < 0, -1, 1).reshape(grid.shape)
    assigned = reference != 0
    assert assigned.mean() > 0.99
    assert np.mean(ours[assigned] == reference[assigned]) > 0.9999
    assert np.sum(ours != truth) <= np.sum(reference != truth)
    assert np.mean(ours == truth) > 0.9999


def test_signs_survive_a_hole_in_the_band():
    """A scan that never saw the sphere's top leaves a hole of 0.6 of its diameter in the band.
    The interior must stay inside but for a dent under the hole, where the inside and outside
    fronts meet (connected components of the unknown region would join the interior to the
    outside and turn all of it outside)."""
    mesh = sphere_mesh()
    points = sample_cloud(mesh, 6000, seed=6)
    points = points[points[:, 2] < 0.4]
    norm, model_points, evaluate = model_frame_sdf(sphere_sdf, points)
    grid = meshing.cloud_grid(model_points, 48)
    values, _ = meshing.sign_grid(grid, model_points, evaluate, True, {})
    radius = np.linalg.norm(norm.to_input(grid.positions(np.arange(grid.size))), axis=1)
    inside = values.reshape(-1) < 0
    margin = 1.5 * grid.voxel / norm.scale
    assert inside[np.argmin(radius)]
    assert not inside[radius > RADIUS + margin].any()
    assert inside[radius < RADIUS - margin].mean() > 0.95


def test_without_any_assigned_voxel_everything_is_outside():
    sign = meshing.fill_by_nearest_front(np.zeros((12, 12, 12), dtype=np.int8))
    assert (sign == 1).all()


def test_far_field_takes_the_sign_of_the_nearest_front():
    sign = np.zeros((40, 10, 10), dtype=np.int8)
    sign[5] = -1
    sign[30] = 1
    filled = meshing.fill_by_nearest_front(sign)
    assert (filled[:16] == -1).all() and (filled[20:] == 1).all()


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_exact_sdf_meshes_watertight_outward_and_close(make_mesh, unit_sdf, genus):
    mesh = make_mesh()
    points = sample_cloud(mesh, 8000, seed=7)
    result, grid, norm = analytic_mesh(unit_sdf, points, 64)
    assert result.is_watertight
    assert result.euler_number == 2 - 2 * genus
    assert result.volume > 0  # outward normals
    assert result.volume == pytest.approx(mesh.volume, rel=0.02)
    voxel = grid.voxel / norm.scale
    floor = chamfer_distance(mesh, mesh, seed=1)  # what finite sampling alone measures
    # Marching cubes on exact distances is off by a small fraction of a voxel.
    assert chamfer_distance(result, mesh) < floor + 0.25 * voxel


def test_marching_cubes_without_a_sign_change_is_empty():
    grid = meshing.Grid(origin=np.zeros(3), voxel=0.1, shape=(5, 5, 5))
    vertices, faces = meshing.marching_cubes(grid, np.ones(grid.shape, np.float32))
    assert vertices.shape == (0, 3) and faces.shape == (0, 3) and faces.dtype == np.int64


def test_region_grid_stays_inside_the_region():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.9, 0.9, (2000, 3))
    lo, hi = np.array([-0.5, -0.2, 0.0]), np.array([0.3, 0.4, 0.2])
    grid = meshing.region_grid(points, lo, hi, 40)
    assert grid.voxel == pytest.approx(0.8 / 40)
    top = grid.origin + (np.array(grid.shape) - 1) * grid.voxel
    assert np.all(grid.origin >= lo - 1e-9) and np.all(top <= hi + 1e-9)


def test_region_is_clipped_to_the_cloud():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.9, 0.9, (2000, 3))
    grid = meshing.region_grid(points, np.array([0.0, 0.0, 0.0]), np.array([50.0, 50.0, 50.0]), 40)
    top = grid.origin + (np.array(grid.shape) - 1) * grid.voxel
    assert np.all(top <= 0.9 + meshing.REGION_MARGIN * 1.8 + 1e-6)
    assert grid.voxel == pytest.approx((0.9 + meshing.REGION_MARGIN * 1.8) / 40, rel=1e-3)


def test_region_outside_the_cloud_or_without_points_is_refused():
    points = np.random.default_rng(2).uniform(-0.9, 0.9, (500, 3))
    points = points[np.linalg.norm(points, axis=1) > 0.3]
    with pytest.raises(InputError, match="outside"):
        meshing.region_grid(points, np.array([2.0, 2.0, 2.0]), np.array([3.0, 3.0, 3.0]), 32)
    with pytest.raises(InputError, match="none of the cloud's points"):
        meshing.region_grid(points, np.full(3, -0.1), np.full(3, 0.1), 32)


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_coarse_to_fine_gives_the_band_signs_with_fewer_queries(make_mesh, unit_sdf, genus):
    """With exact distances, coarse to fine (two levels below 96) gives the signs of the full
    band and its propagation, with at most as many wrong (the band's sign propagation guesses
    where two fronts meet), asks for about half the voxels or fewer, and evaluates both ends of
    every edge marching cubes puts a vertex on within the band."""
    points = sample_cloud(make_mesh(), 8000, seed=8)
    _, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    grid = meshing.cloud_grid(model_points, 96)
    band_values, band_evaluated = meshing.sign_grid(grid, model_points, evaluate, True, {})
    values, evaluated = meshing.coarse_to_fine_grid(grid, model_points, evaluate, True, {})
    truth = (evaluate(grid.positions(np.arange(grid.size))) < 0).reshape(grid.shape)
    assert np.mean((values < 0) == (band_values < 0)) > 0.9995
    assert np.sum((values < 0) != truth) <= np.sum((band_values < 0) != truth)
    assert evaluated.sum() < 0.55 * band_evaluated.sum()
    guessed = meshing.unevaluated_ends_of_sign_changes(values, evaluated)
    assert not (guessed & meshing.near_voxels(grid, model_points, meshing.FINE_REACH)).any()


def test_upsample_interpolates_linear_fields_exactly():
    coarse = meshing.Grid(origin=np.array([0.1, -0.2, 0.3]), voxel=0.2, shape=(5, 4, 6))
    fine = meshing.Grid(origin=coarse.origin, voxel=0.1, shape=(9, 7, 11))
    assert meshing.coarser_grid(fine).shape == coarse.shape

    def plane(grid):
        return (grid.positions(np.arange(grid.size)) @ [1.0, -2.0, 0.5]).reshape(grid.shape)

    np.testing.assert_allclose(meshing.upsample(plane(coarse), fine.shape), plane(fine),
                               atol=1e-5)


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_exact_sdf_meshes_coarse_to_fine_watertight_and_close(make_mesh, unit_sdf, genus):
    """At 128 meshing runs coarse to fine (from 35 samples through 68): the mesh is as good as
    the band's, closed, of the right genus and within a fraction of a voxel of the surface."""
    mesh = make_mesh()
    points = sample_cloud(mesh, 8000, seed=7)
    result, grid, norm = analytic_mesh(unit_sdf, points, 128)
    assert max(grid.shape) >= meshing.COARSE_TO_FINE_SAMPLES
    assert result.is_watertight
    assert result.euler_number == 2 - 2 * genus
    assert result.volume == pytest.approx(mesh.volume, rel=0.01)
    floor = chamfer_distance(mesh, mesh, seed=1)
    assert chamfer_distance(result, mesh) < floor + 0.25 * grid.voxel / norm.scale
