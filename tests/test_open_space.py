"""Open space before extraction: decoded solid hanging where the scan shows nothing (a web from a
ball out into empty space) is carved away; the solid the points bound stays, also where a gap
in the scan lets open space in; balls are exact Euclidean dilations."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from surfr.mesh.codes import is_below, quantise
from surfr.mesh.grid import Grid
from surfr.mesh.open_space import ball_dilation, carve_open_space
from surfr.options import DEFAULT_MESH

N = 64
VOXEL = 1.0 / N
CENTRE = np.array([32.0, 32.0, 32.0])
RADIUS = 16.0


def grid() -> Grid:
    return Grid(np.zeros(3), VOXEL, (N, N, N))


def voxel_coordinates() -> np.ndarray:
    index = np.arange(N, dtype=np.float64)
    return np.stack(np.meshgrid(index, index, index, indexing="ij"), -1)


def ball_sdf() -> np.ndarray:
    """The ball's SDF in voxels on the voxel centres."""
    return np.linalg.norm(voxel_coordinates() - CENTRE, axis=-1) - RADIUS


def sphere_points(count: int = 6000, without_cap: bool = False) -> np.ndarray:
    """Model-frame points on the ball's surface (about a voxel apart), optionally without the
    cap above z = 32 + 11 (a hole in the scan ~22 voxels across)."""
    rng = np.random.default_rng(0)
    direction = rng.normal(size=(count, 3))
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    points = CENTRE + RADIUS * direction
    if without_cap:
        points = points[points[:, 2] < CENTRE[2] + 11]
    return points * VOXEL


def codes(sdf_voxels: np.ndarray) -> np.ndarray:
    return quantise(sdf_voxels * VOXEL, VOXEL, DEFAULT_MESH.quantised_range)


def inside(values: np.ndarray) -> np.ndarray:
    return is_below(values, 0.0, VOXEL, DEFAULT_MESH.quantised_range)


def test_a_web_into_empty_space_is_carved_and_the_ball_kept():
    sdf = ball_sdf()
    xyz = voxel_coordinates()
    # a web 3 voxels thick from the ball's side out to x = 60, where no point is
    web = ((np.abs(xyz[..., 2] - 32) < 1.5) & (np.abs(xyz[..., 1] - 32) < 8)
           & (xyz[..., 0] > 40) & (xyz[..., 0] < 60))
    sdf_with_web = np.where(web, np.minimum(sdf, -0.5), sdf)
    values = codes(sdf_with_web)
    carved = carve_open_space(grid(), values, sphere_points(), DEFAULT_MESH)
    ball = inside(codes(sdf))
    after = inside(carved)
    web_outside_the_ball = web & (sdf > 2)  # the web beyond two voxels from the surface
    assert inside(values)[web_outside_the_ball].all()
    assert not after[web_outside_the_ball].any()
    # the ball loses nothing deeper than a voxel below its surface
    assert after[ball & (sdf < -1)].all()


def test_a_gap_in_the_scan_does_not_hollow_the_solid():
    """The cap's points are missing: open space reaches the ball's inside through the gap, but
    the piece it would cut is the ball's whole interior (deep, touching solid all round)."""
    values = codes(ball_sdf())
    carved = carve_open_space(grid(), values, sphere_points(without_cap=True), DEFAULT_MESH)
    np.testing.assert_array_equal(inside(carved), inside(values))


def test_carving_is_off_at_zero_spacings():
    values = codes(ball_sdf())
    options = DEFAULT_MESH.replace(open_space_spacings=0.0)
    assert carve_open_space(grid(), values, sphere_points(), options) is values


def test_ball_dilation_is_the_euclidean_distance_threshold():
    rng = np.random.default_rng(1)
    seeds = rng.integers(-3, 27, size=(40, 3))
    for radius in (0.0, 1.0, 2.5, 3.7):
        grown = ball_dilation(seeds, radius, (24, 24, 24))
        marked = np.zeros((30, 30, 30), dtype=bool)
        inner = seeds[np.all((seeds >= -3) & (seeds < 27), axis=1)] + 3
        marked[tuple(inner.T)] = True
        expected = ndimage.distance_transform_edt(~marked)[3:27, 3:27, 3:27] <= radius
        np.testing.assert_array_equal(grown, expected)
