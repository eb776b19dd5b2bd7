"""Meshing with exact signed distances in place of the network: the grid, the voxels
near the points, sign propagation against Points2Surf's own filter, marching cubes, regions."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh
from conftest import chamfer_distance, sample_cloud, sphere_mesh, torus_mesh
from scipy import ndimage
from scipy.spatial import cKDTree
from skimage import measure

from surfr.mesh.grid import Grid, at_positions, border_mask, check_resolution, cloud_grid, cloud_levels, coarse_offset, grid_neighbours, lattice_grid, region_grid, region_lattice_resolution
from surfr.mesh.band import VoxelSet, near_voxel_index, near_voxels
from surfr.mesh.codes import QUANTISED_SHARES, as_model_units, is_below, one_voxel_code, quantise
from surfr.mesh.signs import fill_by_nearest_front, sign_grid
from surfr.mesh.refine import CubicFromCoarse, FinestValues, coarse_to_fine_grid, finest_values_kind, unevaluated_ends_of_sign_changes, upsample
from surfr.mesh.extract import covering_level, crossed_cubes, marching_cubes, point_coverage
from surfr.mesh.surface_level import surface_level, surface_level_sample
from surfr.options import DEFAULT_MESH, MeshOptions
from surfr.pipeline import mesh_field
from surfr.errors import InputError
from surfr.core.features import MODEL_EXTENT, Normalisation
from surfr.model.lattice import CachedEvaluator, ValueLattice
from surfr.timing import StageTimer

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


def analytic_mesh(unit_sdf, points: np.ndarray, resolution: int,
                  options: MeshOptions = DEFAULT_MESH):
    norm, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    levels = cloud_levels(model_points, resolution, options)
    vertices, faces = mesh_field(levels, model_points, at_positions(evaluate), 0.0, True,
                                 StageTimer(), options)
    return trimesh.Trimesh(norm.to_input(vertices), faces, process=False), levels[0], norm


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


def band(grid: Grid, model_points: np.ndarray, evaluate):
    known = near_voxels(grid, model_points)
    known_sign = np.zeros(grid.shape, dtype=np.int8)
    known_sign[known] = np.where(evaluate(grid.positions(np.flatnonzero(known))) < 0, -1, 1)
    return known, known_sign


@pytest.mark.parametrize("resolution", [32, 64, 128, 512])
def test_cloud_grid_has_resolution_voxels_along_largest_side_plus_padding(resolution):
    rng = np.random.default_rng(0)
    raw = rng.uniform(-1, 1, (500, 3)) * [0.9, 0.4, 0.2] + 5.0
    points = Normalisation.fit(raw).to_model(raw)
    grid = cloud_grid(points, resolution, options=DEFAULT_MESH)
    assert grid.voxel == pytest.approx(np.ptp(points, axis=0).max() / resolution, rel=1e-6)
    assert grid.voxel == MODEL_EXTENT / resolution
    # On the lattice through the model frame's origin: every sample at an integer × voxel.
    np.testing.assert_allclose(grid.origin / grid.voxel, np.rint(grid.origin / grid.voxel),
                               atol=1e-9)
    assert grid.shape[0] == resolution + 1 + 2 * DEFAULT_MESH.padding
    lo = grid.origin
    hi = grid.origin + (np.array(grid.shape) - 1) * grid.voxel
    assert np.all(lo <= points.min(0) - (DEFAULT_MESH.padding - 0.01) * grid.voxel)
    assert np.all(hi >= points.max(0) + (DEFAULT_MESH.padding - 0.01) * grid.voxel)
    known = near_voxels(grid, points)
    assert not known[[0, -1]].any() and not known[:, [0, -1]].any() and not known[..., [0, -1]].any()


@pytest.mark.parametrize("resolution", [31, 513, 0, -64, 64.0, True, "128", None])
def test_resolution_outside_32_to_512_or_not_an_integer_is_refused(resolution):
    with pytest.raises(InputError, match="resolution"):
        check_resolution(resolution)


@pytest.mark.parametrize("resolution", [32, 512, np.int64(100)])
def test_resolution_limits_are_inclusive(resolution):
    assert check_resolution(resolution) == int(resolution)


def test_near_voxels_are_each_points_voxel_dilated_by_a_3_box():
    grid = Grid(origin=np.zeros(3), voxel=0.1, shape=(10, 10, 10))
    inside = np.array([[0.5, 0.5, 0.5]])
    known = near_voxels(grid, inside + 0.04)  # nearest voxel (5, 5, 5)
    assert known.sum() == 27 and known[4:7, 4:7, 4:7].all()
    corner = near_voxels(grid, np.array([[0.0, 0.0, 0.0]]))
    assert corner.sum() == 8 and corner[:2, :2, :2].all()
    just_outside = near_voxels(grid, np.array([[-0.1, 0.5, 0.5]]))  # voxel -1: rim only
    assert just_outside.sum() == 9 and just_outside[0, 4:7, 4:7].all()
    assert not near_voxels(grid, np.array([[-0.2, 0.5, 0.5]])).any()


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_signs_equal_points2surf_box_filter(make_mesh, unit_sdf, genus):
    """On a sparse cloud (gaps in the band), with exact distances: wherever Points2Surf's filter
    assigns a sign we give the same one, and we get at most as many signs wrong as it does
    (counting the voxels it never assigns as wrong)."""
    points = sample_cloud(make_mesh(), 4000, seed=5)
    _, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    grid = cloud_grid(model_points, 48, options=DEFAULT_MESH)
    known, known_sign = band(grid, model_points, evaluate)
    reference = points2surf_signs(known, known_sign)
    values, _ = sign_grid(grid, model_points, at_positions(evaluate), True,
                                  StageTimer(), options=DEFAULT_MESH)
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
    outside and turn all of it outside). Lines of sight enter the interior through the hole too;
    ``DEFAULT_MESH.max_far_cut`` keeps them from cutting it open (without it this fails)."""
    mesh = sphere_mesh()
    points = sample_cloud(mesh, 6000, seed=6)
    points = points[points[:, 2] < 0.4]
    norm, model_points, evaluate = model_frame_sdf(sphere_sdf, points)
    grid = cloud_grid(model_points, 48, options=DEFAULT_MESH)
    values, _ = sign_grid(grid, model_points, at_positions(evaluate), True,
                                  StageTimer(), options=DEFAULT_MESH)
    radius = np.linalg.norm(norm.to_input(grid.positions(np.arange(grid.size))), axis=1)
    inside = values.reshape(-1) < 0
    margin = 1.5 * grid.voxel / norm.scale
    assert inside[np.argmin(radius)]
    assert not inside[radius > RADIUS + margin].any()
    assert inside[radius < RADIUS - margin].mean() > 0.95


def test_without_any_assigned_voxel_everything_is_outside():
    sign = fill_by_nearest_front(np.zeros((12, 12, 12), dtype=np.int8), factor=DEFAULT_MESH.far_field_factor)
    assert (sign == 1).all()


def test_far_field_takes_the_sign_of_the_nearest_front():
    sign = np.zeros((40, 10, 10), dtype=np.int8)
    sign[5] = -1
    sign[30] = 1
    filled = fill_by_nearest_front(sign, factor=DEFAULT_MESH.far_field_factor)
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
    grid = Grid(origin=np.zeros(3), voxel=0.1, shape=(5, 5, 5))
    vertices, faces = marching_cubes(grid, np.ones(grid.shape, np.float32), level=0.0, options=DEFAULT_MESH)
    assert vertices.shape == (0, 3) and faces.shape == (0, 3) and faces.dtype == np.int64


def test_region_grid_stays_inside_the_region():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.9, 0.9, (2000, 3))
    lo, hi = np.array([-0.5, -0.2, 0.0]), np.array([0.3, 0.4, 0.2])
    grid = region_grid(points, lo, hi, 40, options=DEFAULT_MESH)
    # Snapped to the cloud's lattice for 40: 40 · 2^k voxels over the model extent, the member
    # nearest to 40 voxels along the region's largest side (0.8), here 80.
    assert region_lattice_resolution(0.8, 40) == 80
    assert grid.voxel == pytest.approx(MODEL_EXTENT / 80)
    assert 0.8 / 40 / np.sqrt(2) <= grid.voxel <= 0.8 / 40 * np.sqrt(2)
    top = grid.origin + (np.array(grid.shape) - 1) * grid.voxel
    assert np.all(grid.origin >= lo - 1e-9) and np.all(top <= hi + 1e-9)


def test_region_is_clipped_to_the_cloud():
    rng = np.random.default_rng(1)
    points = rng.uniform(-0.9, 0.9, (2000, 3))
    grid = region_grid(points, np.array([0.0, 0.0, 0.0]), np.array([50.0, 50.0, 50.0]), 40, options=DEFAULT_MESH)
    top = grid.origin + (np.array(grid.shape) - 1) * grid.voxel
    assert np.all(top <= 0.9 + DEFAULT_MESH.region_margin * 1.8 + 1e-6)
    clipped = 0.9 + DEFAULT_MESH.region_margin * np.ptp(points, axis=0).max()
    assert grid.voxel == pytest.approx(
        MODEL_EXTENT / region_lattice_resolution(clipped, 40))


def test_region_outside_the_cloud_or_without_points_is_refused():
    points = np.random.default_rng(2).uniform(-0.9, 0.9, (500, 3))
    points = points[np.linalg.norm(points, axis=1) > 0.3]
    with pytest.raises(InputError, match="outside"):
        region_grid(points, np.array([2.0, 2.0, 2.0]), np.array([3.0, 3.0, 3.0]), 32, options=DEFAULT_MESH)
    with pytest.raises(InputError, match="none of the cloud's points"):
        region_grid(points, np.full(3, -0.1), np.full(3, 0.1), 32, options=DEFAULT_MESH)


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_coarse_to_fine_gives_the_band_signs_with_fewer_queries(make_mesh, unit_sdf, genus):
    """With exact distances, coarse to fine (two levels below 96) gives the signs of the full
    band and its propagation, with at most as many wrong (the band's sign propagation guesses
    where two fronts meet), asks for about half the voxels or fewer, and evaluates both ends of
    every edge marching cubes puts a vertex on within the band."""
    points = sample_cloud(make_mesh(), 8000, seed=8)
    _, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    levels = cloud_levels(model_points, 96, options=DEFAULT_MESH)
    grid = levels[0]
    band_values, band_evaluated = sign_grid(grid, model_points,
                                                    at_positions(evaluate), True,
                                                    StageTimer(), options=DEFAULT_MESH)
    values, evaluated = coarse_to_fine_grid(levels, model_points,
                                                    at_positions(evaluate), True,
                                                    StageTimer(), options=DEFAULT_MESH)
    truth = (evaluate(grid.positions(np.arange(grid.size))) < 0).reshape(grid.shape)
    assert np.mean((values < 0) == (band_values < 0)) > 0.9995
    assert np.sum((values < 0) != truth) <= np.sum((band_values < 0) != truth)
    assert evaluated.sum() < 0.55 * band_evaluated.sum()
    guessed = unevaluated_ends_of_sign_changes(values, evaluated.dense())
    assert not (guessed & near_voxels(grid, model_points, DEFAULT_MESH.fine_reach)).any()


@pytest.mark.parametrize("first", [(0, 0, 0), (3, -5, 1)])
def test_upsample_interpolates_linear_fields_exactly(first):
    """Fine voxel 0 on a coarse sample (even lattice index) or between two (odd)."""
    fine = lattice_grid(64, 1, np.array(first), np.array(first) + [8, 6, 10])
    coarse = lattice_grid(64, 2, np.array(first) // 2, -(-(np.array(first) + [8, 6, 10]) // 2))

    def plane(grid):
        return (grid.positions(np.arange(grid.size)) @ [1.0, -2.0, 0.5]).reshape(grid.shape)

    offset = coarse_offset(fine, coarse)
    assert list(offset) == [f % 2 for f in first]
    np.testing.assert_allclose(upsample(plane(coarse), offset, fine.shape), plane(fine),
                               atol=1e-5)


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_exact_sdf_meshes_coarse_to_fine_watertight_and_close(make_mesh, unit_sdf, genus):
    """At 128 meshing runs coarse to fine (from 35 samples through 68): the mesh is as good as
    the band's, closed, of the right genus and within a fraction of a voxel of the surface."""
    mesh = make_mesh()
    points = sample_cloud(mesh, 8000, seed=7)
    result, grid, norm = analytic_mesh(unit_sdf, points, 128)
    assert max(grid.shape) >= DEFAULT_MESH.coarse_to_fine_samples
    assert result.is_watertight
    assert result.euler_number == 2 - 2 * genus
    assert result.volume == pytest.approx(mesh.volume, rel=0.01)
    floor = chamfer_distance(mesh, mesh, seed=1)
    assert chamfer_distance(result, mesh) < floor + 0.25 * grid.voxel / norm.scale


# ------------------------------------------------------------------ the lattice shared by meshes

def on_lattice_of(grid: Grid, other: Grid) -> bool:
    """Whether every sample of ``grid`` is a lattice point of ``other``'s lattice."""
    return (grid.family == other.family and grid.step % other.step == 0
            and bool(np.all((np.asarray(grid.start) - other.start) % other.step == 0)))


def test_coarse_levels_of_2n_are_the_grids_of_n():
    """A level depends on its resolution alone: meshing at 256 evaluates the grids of 128, 64 and
    32 exactly as meshing at 128 does, so their values are reused; every voxel of N is one of
    2N's."""
    points = Normalisation.fit(sample_cloud(torus_mesh(), 3000, seed=3)).to_model(
        sample_cloud(torus_mesh(), 3000, seed=3))
    fine, coarse = cloud_levels(points, 256, options=DEFAULT_MESH), cloud_levels(points, 128, options=DEFAULT_MESH)
    def identity(grid):
        return grid.family, grid.start, grid.step, grid.shape

    assert [identity(g) for g in fine[1:]] == [identity(g) for g in coarse]
    assert [max(g.shape) for g in coarse] == [135, 71, 39]
    # Every sample of N's grid is a lattice point of 2N's (its grid covers a little more).
    assert coarse[0].step == 2 * fine[0].step and on_lattice_of(coarse[0], fine[0])
    # A lattice point has one position (float32) whichever grid names it.
    ijk = np.array([[7, 9, 11], [60, 3, 20]])
    fine_ijk = (np.asarray(coarse[0].start) + ijk * coarse[0].step - fine[0].start) // fine[0].step
    np.testing.assert_array_equal(
        coarse[0].positions(np.ravel_multi_index(ijk.T, coarse[0].shape)),
        fine[0].positions(np.ravel_multi_index(fine_ijk.T, fine[0].shape)))


def test_a_region_snaps_to_the_clouds_lattice():
    raw = sample_cloud(sphere_mesh(), 3000, seed=4)
    points = Normalisation.fit(raw).to_model(raw)
    whole = cloud_grid(points, 128, options=DEFAULT_MESH)
    # Half the cloud's extent at 64: the lattice of 128, the whole cloud's voxels inside it.
    region = region_grid(points, np.full(3, -0.9), np.zeros(3), 64, options=DEFAULT_MESH)
    assert region.voxel == whole.voxel and on_lattice_of(region, whole)
    inside = region_grid(points, np.array([-0.2, -0.2, 0.1]), np.array([0.7, 0.7, 1.0]),
                                 128, options=DEFAULT_MESH)
    finer = cloud_grid(points, 256, options=DEFAULT_MESH)
    assert inside.voxel == finer.voxel and on_lattice_of(inside, finer)


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_cached_values_skip_the_decoder_and_give_the_same_mesh(make_mesh, unit_sdf, genus):
    """The value lattice: the same resolution again decodes nothing, 128 after 64 decodes only
    voxels 64 never evaluated, 256 after 128 nothing (its finest level is interpolated from
    128's values, ``INTERPOLATED_FROM``), and each mesh equals the one made without a cache."""
    points = sample_cloud(make_mesh(), 6000, seed=9)
    _, model_points, evaluate = model_frame_sdf(unit_sdf, points)
    values = ValueLattice()

    def mesh(resolution, cached=True):
        evaluator = CachedEvaluator(values if cached else None, "exact", evaluate)
        result = mesh_field(cloud_levels(model_points, resolution, options=DEFAULT_MESH),
                            model_points, evaluator, 0.0, True, StageTimer(), DEFAULT_MESH)
        evaluator.commit()
        return result, evaluator

    (v64, f64), first = mesh(64)
    assert first.decoded == first.voxels > 0 and len(values) == first.decoded
    (v64b, f64b), again = mesh(64)
    assert again.decoded == 0 and again.voxels == first.voxels
    np.testing.assert_array_equal(v64b, v64)
    np.testing.assert_array_equal(f64b, f64)
    (v128, f128), finer = mesh(128)
    (v128_cold, f128_cold), cold = mesh(128, cached=False)
    assert finer.voxels == cold.voxels
    assert finer.decoded == cold.decoded - first.voxels  # every value of 64 reused
    np.testing.assert_array_equal(v128, v128_cold)
    np.testing.assert_array_equal(f128, f128_cold)
    (v256, f256), finest = mesh(256)
    (v256_cold, f256_cold), cold = mesh(256, cached=False)
    assert finest.voxels == cold.voxels == finer.voxels and finest.decoded == 0
    assert len(f256) > 3 * len(f128)                     # a finer mesh all the same
    np.testing.assert_array_equal(v256, v256_cold)
    np.testing.assert_array_equal(f256, f256_cold)


@pytest.mark.parametrize("offset", [(0, 0, 0), (1, 0, 1), (1, 1, 1)])
def test_finest_level_interpolation_is_exact_for_cubic_fields(offset):
    """Catmull-Rom along each axis through the coarse samples: exact for a field cubic in
    each coordinate wherever the four taps lie inside the coarse grid, and the coarse sample
    itself at fine voxels on one."""
    coarse_shape, fine_shape = (9, 8, 10), (13, 11, 15)
    offset = np.array(offset)

    def field(c):  # c: coarse coordinates [..., 3]
        x, y, z = c[..., 0], c[..., 1], c[..., 2]
        return 0.01 * x ** 3 - 0.02 * x * y * y + 0.003 * z ** 3 * y - 0.1 * z + 0.5

    coarse = field(np.stack(np.indices(coarse_shape), axis=-1).astype(np.float64))
    flat = np.arange(int(np.prod(fine_shape)))
    fine = np.stack(np.unravel_index(flat, fine_shape), axis=1) + offset
    inner = np.all((fine >= 2) & (fine <= 2 * (np.array(coarse_shape) - 1) - 3), axis=1)
    sdf = CubicFromCoarse(coarse.astype(np.float32), np.float32(0.1), offset, quantised_range=DEFAULT_MESH.quantised_range)(
        fine_shape, flat[inner])
    np.testing.assert_allclose(sdf, field(fine[inner] / 2.0), rtol=1e-4, atol=1e-4)
    on_samples = inner & np.all(fine % 2 == 0, axis=1)
    np.testing.assert_array_equal(sdf[on_samples[inner]],
                                  coarse.astype(np.float32)[tuple((fine[on_samples] // 2).T)])


def test_each_level_finds_its_values_by_the_resolution_below_it():
    """Decoded up to 64, partly interpolated at 128 (from 64), interpolated above: decided per
    level, so a level is the same alone and inside a finer mesh."""
    raw = sample_cloud(sphere_mesh(), 2000, seed=2)
    points = Normalisation.fit(raw).to_model(raw)
    kinds = {resolution: finest_values_kind(cloud_levels(points, resolution, options=DEFAULT_MESH), options=DEFAULT_MESH)
             for resolution in (32, 64, 128, 256, 512)}
    assert kinds == {32: "decoded", 64: "decoded", 128: "partly", 256: "interpolated",
                     512: "interpolated"}
    levels_512 = cloud_levels(points, 512, options=DEFAULT_MESH)
    assert [finest_values_kind(levels_512[i:], options=DEFAULT_MESH) for i in range(len(levels_512))] == [
        "interpolated", "interpolated", "partly", "decoded", "decoded"]


def test_a_partly_interpolated_level_decodes_near_the_surface_and_after_the_first_pass():
    """First pass: the cubic value, but the decoder's where the cubic lies within
    DECODED_NEAR_SURFACE of the surface; later passes: the decoder's everywhere."""
    coarse_shape, fine_shape, voxel = (9, 9, 9), (15, 15, 15), np.float32(0.1)
    offset = np.zeros(3, dtype=np.int64)
    # a plane through the grid in coarse units, in model units of a coarse voxel 2 * voxel
    coarse = ((np.indices(coarse_shape)[0] - 3.04) * 2 * voxel).astype(np.float32)
    grid = Grid(origin=np.zeros(3), voxel=float(voxel), shape=fine_shape)
    fine_x = np.indices(fine_shape)[0].reshape(-1)
    flat = np.flatnonzero((fine_x >= 2) & (fine_x <= 13))  # the cubic's taps inside the grid

    asked = []

    def decoder(_grid, index):  # the plane moved by 0.05 voxel, so its answers stand out
        asked.append(len(index))
        return ((fine_x[index] / 2.0 - 3.04) * 2 * voxel + 0.05 * voxel).astype(np.float32)

    cubic = (fine_x[flat] / 2.0 - 3.04) * 2 * voxel
    near = np.abs(cubic) < DEFAULT_MESH.decoded_near_surface * voxel
    assert 0 < near.sum() < len(flat)
    for kind, first, later in (("partly", np.where(near, cubic + 0.05 * voxel, cubic),
                                cubic + 0.05 * voxel),
                               ("interpolated", cubic, cubic),
                               ("decoded", cubic + 0.05 * voxel, cubic + 0.05 * voxel)):
        asked.clear()
        values = FinestValues(kind, grid, decoder, coarse, 2 * voxel, offset,
                                      StageTimer(), options=DEFAULT_MESH)
        np.testing.assert_allclose(values(flat, 0), first, atol=1e-5)
        np.testing.assert_allclose(values(flat, 1), later, atol=1e-5)
        assert sum(asked) == {"partly": near.sum() + len(flat), "interpolated": 0,
                              "decoded": 2 * len(flat)}[kind]
    with pytest.raises(ValueError, match="one of"):
        FinestValues("guessed", grid, decoder, coarse, 2 * voxel, offset, StageTimer(), options=DEFAULT_MESH)


@pytest.mark.parametrize("make_mesh, unit_sdf, genus", SHAPES)
def test_a_partly_interpolated_128_is_the_decoded_mesh_with_fewer_queries(
        monkeypatch, make_mesh, unit_sdf, genus):
    """With exact distances, 128 partly interpolated from 64 asks the decoder at most 70 % of
    what decoding the whole level asks, and gives a mesh of the same topology whose vertices lie
    as near the true surface."""
    points = sample_cloud(make_mesh(), 8000, seed=5)
    partly, grid, norm = analytic_mesh(unit_sdf, points, 128)
    _, model_points, evaluate = model_frame_sdf(unit_sdf, points)

    def queries(options):
        evaluator = CachedEvaluator(None, "exact", evaluate)
        mesh_field(cloud_levels(model_points, 128, options), model_points, evaluator, 0.0, True,
                   StageTimer(), options)
        return evaluator.decoded

    asked_partly = queries(DEFAULT_MESH)
    decoded_in_full = DEFAULT_MESH.replace(partly_interpolated_from=128)  # 128 decoded in full
    decoded, _, _ = analytic_mesh(unit_sdf, points, 128, decoded_in_full)
    asked_decoded = queries(decoded_in_full)
    assert asked_partly < 0.7 * asked_decoded
    assert partly.is_watertight and decoded.is_watertight
    assert partly.euler_number == decoded.euler_number == 2 - 2 * genus
    voxel = grid.voxel / norm.scale
    error_partly = np.abs(unit_sdf(partly.vertices))
    error_decoded = np.abs(unit_sdf(decoded.vertices))
    assert error_partly.mean() < error_decoded.mean() + 0.02 * voxel
    assert np.percentile(error_partly, 99.9) < np.percentile(error_decoded, 99.9) + 0.1 * voxel


def test_voxel_set_holds_what_a_boolean_grid_does():
    mask = np.random.default_rng(3).random((7, 5, 9)) < 0.3
    voxels = VoxelSet.from_dense(mask)
    np.testing.assert_array_equal(voxels.dense(), mask)
    flat = np.array([0, 17, 314, mask.size - 1])
    np.testing.assert_array_equal(voxels.contains(flat), mask.reshape(-1)[flat])
    voxels.add(flat)
    mask.reshape(-1)[flat] = True
    np.testing.assert_array_equal(voxels.dense(), mask)
    assert voxels.sum() == mask.sum()
    np.testing.assert_array_equal(voxels.indices(), np.flatnonzero(mask))
    assert VoxelSet((2, 3, 4)).indices().size == 0


@pytest.mark.parametrize("skip_border", [False, True])
@pytest.mark.parametrize("reach", [1, 2])
def test_near_voxel_index_is_the_band_of_near_voxels(skip_border, reach):
    """The sorted flat indices equal the boolean band, with points outside the grid too."""
    grid = Grid(origin=np.zeros(3), voxel=0.1, shape=(12, 9, 15))
    points = np.random.default_rng(4).uniform(-0.3, 1.6, (300, 3))
    band = near_voxels(grid, points, reach=reach)
    if skip_border:
        band &= ~border_mask(grid.shape)
    index = near_voxel_index(grid, points, reach=reach, skip_border=skip_border)
    np.testing.assert_array_equal(index, np.flatnonzero(band))
    assert 0 < len(index) < grid.size


def test_quantised_values_keep_their_sign_and_are_finest_at_the_surface():
    voxel = 0.02
    sdf = np.array([-1e-9, 0.0, 1e-9, -0.5, 0.5, 0.013, -0.013, 0.039, -0.2, 1.0, -1.9],
                   np.float32) * voxel
    steps = quantise(sdf, voxel, quantised_range=DEFAULT_MESH.quantised_range)
    assert steps.dtype == np.int8 and not (steps == 0).any()
    np.testing.assert_array_equal(steps < 0, sdf < 0)
    error = np.abs(as_model_units(steps, voxel, quantised_range=DEFAULT_MESH.quantised_range) - sdf) / voxel
    near = np.abs(sdf) <= 0.05 * voxel
    assert error[near].max() < 0.004 and error.max() < 1 / 60
    assert quantise(np.array([5 * voxel]), voxel, quantised_range=DEFAULT_MESH.quantised_range)[0] == 127
    assert as_model_units(np.array([one_voxel_code(DEFAULT_MESH.quantised_range)], np.int8), voxel, quantised_range=DEFAULT_MESH.quantised_range)[0] == \
        pytest.approx(voxel, rel=0.01)


def test_blockwise_marching_cubes_is_one_mesh_like_a_single_call():
    """A sphere on a grid of 3 x 2 x 3 blocks: the same vertices and faces as scikit-image on
    the whole grid, closed across the block seams, for float32 and int8 values."""
    n = 2 * DEFAULT_MESH.marching_block + 10
    grid = Grid(origin=np.zeros(3), voxel=1.0, shape=(n, DEFAULT_MESH.marching_block + 20, n))
    ijk = np.stack(np.meshgrid(*[np.arange(k) for k in grid.shape], indexing="ij"), -1)
    centre = np.array(grid.shape) / 2 - 0.3
    sdf = (np.linalg.norm(ijk - centre, axis=-1) - 0.4 * min(grid.shape)).astype(np.float32)
    reference, reference_faces, _, _ = measure.marching_cubes(sdf, 0.0, allow_degenerate=False)
    for values in (sdf, quantise(sdf, grid.voxel, quantised_range=DEFAULT_MESH.quantised_range)):
        vertices, faces = marching_cubes(grid, values, level=0.0, options=DEFAULT_MESH)
        mesh = trimesh.Trimesh(vertices, faces, process=False)
        assert mesh.is_watertight and mesh.volume > 0
        assert len(vertices) == len(reference) and len(faces) == len(reference_faces)
        nearest = cKDTree(reference).query(vertices)[0]
        assert nearest.max() < (1e-4 if values.dtype == np.float32 else 0.05)


def test_meshing_takes_a_level_that_covers_the_points_when_zero_misses_them():
    """A rod whose decoded SDF stays slightly positive along its axis (as the model's did on a
    2500-point rod): the zero level is a small bubble, the one-voxel level the whole rod. A
    sphere keeps level 0."""
    grid = Grid(origin=np.full(3, -0.6), voxel=0.02, shape=(61, 61, 61))
    positions = grid.positions(np.arange(grid.size))
    radial = np.linalg.norm(positions[:, 1:], axis=1)
    rod = (np.abs(radial - 0.005) + 0.004 + 0.01 * (np.abs(positions[:, 0]) > 0.05)
           + 0.3 * (np.abs(positions[:, 0]) > 0.5)).reshape(grid.shape).astype(np.float32)
    rod -= 0.0045 * (np.abs(positions[:, 0]) < 0.02).reshape(grid.shape)   # one small inside spot
    axis = np.linspace(-0.45, 0.45, 400)
    points = np.stack([axis, 0.005 * np.cos(40 * axis), 0.005 * np.sin(40 * axis)], 1)
    assert point_coverage(grid, rod, points, 0.0, options=DEFAULT_MESH) < 0.2
    level = covering_level(grid, rod, points, options=DEFAULT_MESH)
    assert level in DEFAULT_MESH.coverage_levels
    vertices, faces = marching_cubes(grid, rod, level=level * grid.voxel, options=DEFAULT_MESH)
    assert np.ptp(vertices[:, 0]) > 0.85 and np.abs(vertices[:, 1:]).max() < 0.05

    sphere = (np.linalg.norm(positions, axis=1) - 0.4).reshape(grid.shape).astype(np.float32)
    directions = np.random.default_rng(0).normal(size=(500, 3))
    on_sphere = 0.4 * directions / np.linalg.norm(directions, axis=1, keepdims=True)
    assert point_coverage(grid, sphere, on_sphere, 0.0, options=DEFAULT_MESH) == 1.0
    assert covering_level(grid, sphere, on_sphere, options=DEFAULT_MESH) == 0.0


@pytest.mark.parametrize("level_voxels", [0.0, 0.5, 1.0, -0.7, 2.5])
def test_is_below_on_int8_codes_agrees_with_their_model_units(level_voxels):
    voxel = 0.014
    codes = np.arange(-128, 128).astype(np.int8)
    level = np.float32(level_voxels * voxel)
    np.testing.assert_array_equal(is_below(codes, level, voxel, quantised_range=DEFAULT_MESH.quantised_range),
                                  as_model_units(codes, voxel, quantised_range=DEFAULT_MESH.quantised_range) < level)
    floats = as_model_units(codes, voxel, quantised_range=DEFAULT_MESH.quantised_range)
    np.testing.assert_array_equal(is_below(floats, level, voxel, quantised_range=DEFAULT_MESH.quantised_range), floats < level)


def test_grid_neighbours_are_the_six_face_neighbours_inside_the_grid():
    shape = (5, 7, 4)
    index = np.arange(int(np.prod(shape)))
    expected = {v: set() for v in index}
    for v in index:
        ijk = np.array(np.unravel_index(v, shape))
        for axis in range(3):
            for step in (-1, 1):
                n = ijk.copy()
                n[axis] += step
                if 0 <= n[axis] < shape[axis]:
                    expected[v].add(int(np.ravel_multi_index(tuple(n), shape)))
    found = {v: set() for v in index}
    for ok, flat in grid_neighbours(index, shape):
        for v, n in zip(index[ok], flat):
            found[v].add(int(n))
    assert found == expected


def test_int8_codes_map_to_model_units_through_their_steps():
    codes = np.arange(-128, 128, dtype=np.int8).reshape(4, 8, 8)[:, 1:6, ::2]  # a strided view
    units = as_model_units(codes, 0.25, quantised_range=DEFAULT_MESH.quantised_range)
    assert units.dtype == np.float32 and units.shape == codes.shape
    np.testing.assert_array_equal(
        units, QUANTISED_SHARES[codes.astype(np.int16) + 128] * np.float32(
            DEFAULT_MESH.quantised_range * 0.25))


def test_surface_level_takes_back_a_decoder_that_grows_the_shape():
    """A decoder whose surface lies 0.01 outside the points' sphere (it calls them inside, as
    the network does on noisy scans): meshing its zero level gives a sphere of radius
    RADIUS + 0.01; meshing the median of its SDF at the points (``surface_level``) gives RADIUS
    back. An exact decoder's level is 0, and one whose shift is absurd is bounded."""
    points = sample_cloud(sphere_mesh(), 6000, seed=4)
    grown = lambda x: sphere_sdf(x) - 0.01  # noqa: E731
    norm, model_points, evaluate = model_frame_sdf(grown, points)
    sample = surface_level_sample(model_points, options=DEFAULT_MESH)
    assert len(sample) == DEFAULT_MESH.surface_level_points and len(np.unique(sample)) == len(sample)
    shuffle = np.random.default_rng(0).permutation(len(model_points))
    np.testing.assert_array_equal(  # the same points, in the same order, whatever the upload's
        model_points[shuffle][surface_level_sample(model_points[shuffle], options=DEFAULT_MESH)],
        model_points[sample])
    level = surface_level(evaluate(model_points[sample]), options=DEFAULT_MESH)
    assert level == pytest.approx(-0.01 * norm.scale, rel=0.02)
    levels = cloud_levels(model_points, 128, options=DEFAULT_MESH)
    radii = {}
    for name, at in (("zero", 0.0), ("surface", level)):
        vertices, faces = mesh_field(levels, model_points, at_positions(evaluate), at, True,
                                     StageTimer(), DEFAULT_MESH)
        radii[name] = np.linalg.norm(norm.to_input(vertices), axis=1)
    assert abs(np.median(radii["zero"]) - (RADIUS + 0.01)) < 0.002
    assert abs(np.median(radii["surface"]) - RADIUS) < 0.002
    _, _, exact = model_frame_sdf(sphere_sdf, points)
    assert abs(surface_level(exact(model_points[sample]), options=DEFAULT_MESH)) < 1e-3 * norm.scale
    assert surface_level(np.full(10, -1.0), options=DEFAULT_MESH) == -DEFAULT_MESH.max_surface_level
    assert surface_level(np.array([]), options=DEFAULT_MESH) == 0.0
    few = model_points[:5]
    np.testing.assert_array_equal(np.sort(surface_level_sample(few, options=DEFAULT_MESH)), np.arange(5))


def test_points_values_are_cached_per_cloud():
    """The SDF at the level's points is decoded once: a second read (another resolution, a
    region) answers from the lattice, and the lattice's bytes carry it."""
    points = sample_cloud(sphere_mesh(), 3000, seed=5)
    _, model_points, evaluate = model_frame_sdf(sphere_sdf, points)
    values = ValueLattice()
    sample = surface_level_sample(model_points, options=DEFAULT_MESH)
    first = CachedEvaluator(values, "exact", evaluate)
    read = first.at_points(sample, model_points[sample])
    assert first.decoded == len(sample)
    first.commit()
    for lattice in (values, ValueLattice.from_bytes(values.to_bytes())):
        again = CachedEvaluator(lattice, "exact", evaluate)
        np.testing.assert_array_equal(again.at_points(sample, model_points[sample]), read)
        assert again.decoded == 0


def test_marching_cubes_skips_only_cubes_without_a_sign_change():
    """``crossed_cubes`` marks a cube (at its upper corner, as scikit-image reads the mask)
    exactly when its eight corners are not all on one side, so the masked marching cubes gives
    the unmasked triangles."""
    rng = np.random.default_rng(4)
    field = ndimage.gaussian_filter(rng.normal(size=(23, 19, 17)).astype(np.float32), 2.0)
    mask = crossed_cubes(field)
    below = field < 0
    corners = np.stack([below[a:a + 22, b:b + 18, c:c + 16]
                        for a in (0, 1) for b in (0, 1) for c in (0, 1)])
    np.testing.assert_array_equal(mask[1:, 1:, 1:], corners.any(0) & ~corners.all(0))
    assert not mask[0].any() and not mask[:, 0].any() and not mask[:, :, 0].any()
    assert 0 < mask.mean() < 0.5
    plain = measure.marching_cubes(field, 0.0, allow_degenerate=False)
    masked = measure.marching_cubes(field, 0.0, allow_degenerate=False, mask=mask)
    np.testing.assert_array_equal(plain[0], masked[0])
    np.testing.assert_array_equal(plain[1], masked[1])
