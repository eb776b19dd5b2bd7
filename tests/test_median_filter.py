"""The finest lattice's median filter before extraction: voxel-sized pits, bumps, tunnels and
rods go; edges, corners and walls one voxel thick stay (the cross); the 3³ box's median rounds
an edge off; a part the filter would remove whole is meshed as it was."""
from __future__ import annotations

import numpy as np
import pytest

from surfr.mesh.codes import is_below, quantise
from surfr.mesh.extract import extract_surface, median_near_surface
from surfr.mesh.grid import Grid
from surfr.options import DEFAULT_MESH, MeshOptions

N = 40
VOXEL = 1.0 / N


def grid() -> Grid:
    return Grid(np.zeros(3), VOXEL, (N, N, N))


def box_codes(lo: int = 10, hi: int = 30) -> np.ndarray:
    """int8 codes of a box's SDF on the voxel centres (voxel units: inside lo..hi-1)."""
    index = np.arange(N) + 0.5
    x, y, z = np.meshgrid(index, index, index, indexing="ij")
    outside = np.maximum.reduce([lo - x, x - hi, lo - y, y - hi, lo - z, z - hi])
    return quantise(outside * VOXEL, VOXEL, DEFAULT_MESH.quantised_range)


def inside(values: np.ndarray) -> np.ndarray:
    return is_below(values, 0.0, VOXEL, DEFAULT_MESH.quantised_range)


def test_the_cross_median_removes_pits_and_bumps_and_keeps_edges_and_corners():
    clean = box_codes()
    noisy = clean.copy()
    noisy[20, 20, 29] = -noisy[20, 20, 29]  # a pit in the top face
    noisy[15, 22, 30] = -noisy[15, 22, 30]  # a bump on it
    noisy[12, 10, 20] = -noisy[12, 10, 20]  # a pit in a side face
    assert (inside(noisy) != inside(clean)).sum() == 3
    filtered = median_near_surface(grid(), noisy, "cross", DEFAULT_MESH)
    np.testing.assert_array_equal(inside(filtered), inside(clean))  # edges and corners kept
    assert filtered.dtype == np.int8
    rounded = median_near_surface(grid(), clean, "box", DEFAULT_MESH)
    assert not inside(rounded)[10, 10, 20] and not inside(rounded)[29, 29, 29]  # the box's
    assert inside(rounded)[20, 20, 29]  # median cuts edges and corners, not faces
    assert median_near_surface(grid(), noisy, "none", DEFAULT_MESH) is noisy


def test_the_cross_median_closes_a_one_voxel_tunnel_and_keeps_a_one_voxel_wall():
    tunnel = box_codes()
    tunnel[20, 20, :] = np.abs(tunnel[20, 20, :])  # an outside channel through the box
    assert inside(median_near_surface(grid(), tunnel, "cross", DEFAULT_MESH))[20, 20, 10:30].all()
    index = np.arange(N, dtype=float)
    wall = quantise(np.broadcast_to((np.abs(index - 20.0) - 0.45)[:, None, None] * VOXEL,
                                    (N, N, N)), VOXEL, DEFAULT_MESH.quantised_range)
    assert inside(wall).sum() == N * N  # one voxel thick
    np.testing.assert_array_equal(inside(median_near_surface(grid(), wall, "cross",
                                                             DEFAULT_MESH)), inside(wall))


def test_a_part_the_filter_removes_whole_is_meshed_as_it_was():
    rod = np.full((N, N, N), 60, dtype=np.int8)
    rod[20, 20, 5:35] = -60  # a rod one voxel across: the cross's median removes it
    assert not inside(median_near_surface(grid(), rod, "cross", DEFAULT_MESH)).any()
    points = np.stack([np.full(30, 20.0), np.full(30, 20.0), np.arange(5, 35)], 1) * VOXEL
    vertices, faces = extract_surface(grid(), rod, points, True, DEFAULT_MESH)
    assert len(faces) > 0 and np.all(np.abs(vertices[:, :2] - 20.0 * VOXEL) < VOXEL)


def test_median_filter_names_a_footprint():
    with pytest.raises(ValueError, match="median_filter"):
        MeshOptions(median_filter="3")
    assert MeshOptions(median_filter="none").identity() != DEFAULT_MESH.identity()


def test_a_thin_part_the_points_show_survives_the_passes_and_a_bare_one_does_not():
    from surfr.mesh.extract import filtered_lattice

    rods = np.full((N, N, N), 60, dtype=np.int8)
    rods[20, 20, 5:35] = -60   # a rod one voxel across, scanned along its length
    rods[10, 30, 5:35] = -60   # the same with no points near it: a web the decoder made
    rods[30, 10, 5:35] = -60   # and a second, so the mesh is never empty
    points = np.stack([np.full(30, 20.0), np.full(30, 20.0), np.arange(5, 35)], 1) * VOXEL
    kept = inside(filtered_lattice(grid(), rods, points, DEFAULT_MESH))
    assert kept[20, 20, 5:35].all()
    assert not kept[10, 30].any() and not kept[30, 10].any()
