"""Lines of sight to the grid border (``surfr.mesh.visibility``) and the webs they remove from a
mesh (``seen_empty``), with a stand-in decoder that fills the gap between two parts."""
from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh
from conftest import chamfer_distance, sample_cloud

from surfr.mesh.grid import at_positions, cloud_levels
from surfr.mesh.sight import hidden_cavities, seen_empty
from surfr.options import DEFAULT_MESH
from surfr.pipeline import mesh_field
from surfr.core.features import Normalisation
from surfr.timing import StageTimer
from surfr.mesh.visibility import DIRECTIONS, blocked_ahead, open_directions


def test_there_are_the_26_directions_of_a_box():
    assert len(DIRECTIONS) == 26 and len(set(DIRECTIONS)) == 26
    assert all(max(map(abs, d)) == 1 for d in DIRECTIONS)


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_blocked_ahead_is_a_walk_along_the_direction(direction):
    blocked = np.random.default_rng(sum(i * 3 ** k for k, i in enumerate(direction)) + 13
                                    ).random((7, 9, 8)) < 0.12
    expected = np.zeros_like(blocked)
    for voxel in itertools.product(*map(range, blocked.shape)):
        step = np.array(voxel) + direction
        while np.all(step >= 0) and np.all(step < blocked.shape):
            if blocked[tuple(step)]:
                expected[voxel] = True
                break
            step += direction
    np.testing.assert_array_equal(blocked_ahead(blocked, direction), expected)


def test_inside_a_closed_shell_nothing_is_open_and_outside_it_much_is():
    blocked = np.zeros((20, 20, 20), dtype=bool)
    blocked[5:15, 5:15, 5:15] = True
    blocked[6:14, 6:14, 6:14] = False          # a hollow cube, walls one voxel thick
    count = open_directions(blocked)
    assert count[6:14, 6:14, 6:14].max() == 0
    assert count[2, 10, 10] == 26 - 9            # beside a face: the 9 directions into it blocked
    assert (open_directions(np.zeros((5, 5, 5), dtype=bool)) == 26).all()


LEG_CENTRES = np.array([[-0.25, 0.0, 0.0], [0.25, 0.0, 0.0]])
LEG_HALF = np.array([0.08, 0.08, 0.5])
WEB_CLEARANCE = 0.04


def two_legs() -> trimesh.Trimesh:
    """Two parallel rods 0.16 × 0.16 × 1, 0.34 apart, like legs side by side (largest side 1,
    centred: already in the unit frame)."""
    legs = [trimesh.creation.box(extents=2 * LEG_HALF) for _ in LEG_CENTRES]
    for leg, centre in zip(legs, LEG_CENTRES):
        leg.apply_translation(centre)
    return trimesh.util.concatenate(legs)


def legs_sdf(web: bool):
    """The rods' signed distance (negative inside), and with ``web`` a decoder's mistake: the
    slab between the rods called inside where it is over WEB_CLEARANCE from both (near the
    points the decoder is right; farther out, what it says is a guess)."""
    def box_sdf(x, centre):
        q = np.abs(x - centre) - LEG_HALF
        return np.linalg.norm(np.maximum(q, 0), axis=1) + np.minimum(q.max(axis=1), 0)

    def sdf(x):
        d = np.minimum(box_sdf(x, LEG_CENTRES[0]), box_sdf(x, LEG_CENTRES[1]))
        if web:
            between = np.all(np.abs(x) < [LEG_CENTRES[1, 0], LEG_HALF[1], LEG_HALF[2]], axis=1)
            d = np.where(between & (d > WEB_CLEARANCE), -d, d)
        return d

    return sdf


@pytest.mark.parametrize("resolution", [64, 128])
def test_a_web_between_two_legs_is_seen_through_and_removed(resolution):
    mesh = two_legs()
    points = sample_cloud(mesh, 6000, seed=4)
    norm = Normalisation.fit(points)
    model_points = norm.to_model(points)

    def meshed(web: bool) -> trimesh.Trimesh:
        unit_sdf = legs_sdf(web)
        evaluate = at_positions(
            lambda q: (unit_sdf(norm.to_input(q)) * norm.scale).astype(np.float32))
        levels = cloud_levels(model_points, resolution, options=DEFAULT_MESH)
        vertices, faces = mesh_field(levels, model_points, evaluate, 0.0, True, StageTimer(),
                                     DEFAULT_MESH)
        return trimesh.Trimesh(norm.to_input(vertices), faces, process=False)

    clean, webbed = meshed(False), meshed(True)
    voxel = 1.0 / resolution
    floor = chamfer_distance(mesh, mesh, seed=1)
    assert len(clean.split(only_watertight=False)) == 2
    assert chamfer_distance(clean, mesh) < floor + voxel
    # the web was decoded inside between the legs; lines of sight along the legs and across
    # the gap's open sides turn it outside again
    parts = webbed.split(only_watertight=False)
    assert sum(part.area > 0.01 * webbed.area for part in parts) == 2  # crumbs: PostProcess's
    assert chamfer_distance(webbed, mesh) < floor + voxel
    assert webbed.area < 1.02 * clean.area, (webbed.area, clean.area)


def test_hidden_cavities_are_enclosed_outside_voxels_beyond_both_bands():
    """Outside voxels deep inside a closed shell are filled; those next to the band (noisy
    points enclose such voxels by the true surface) and those a line leaves are not."""
    band = np.zeros((24, 24, 24), dtype=bool)
    band[4:20, 4:20, 4:20] = True
    band[6:18, 6:18, 6:18] = False              # a closed shell two voxels thick
    band[4:6, 11:13, 11:13] = False             # and a hole through one of its walls
    counts = open_directions(band)
    values = np.ones(band.shape, dtype=np.float32)   # the decoder called everything outside
    hidden = hidden_cavities(values, band, counts, band)
    np.testing.assert_array_equal(hidden, (counts == 0) & ~band)
    interior = np.zeros(band.shape, dtype=bool)
    interior[6:18, 6:18, 6:18] = True
    assert hidden[interior].mean() > 0.5
    assert hidden[16, 16, 16]                   # a corner off every line through the hole
    assert not hidden[6:18, 11:13, 11:13].any()  # behind the hole, along its axis: seen
    assert not hidden[~interior].any()
    values[12, 14, 14] = -1.0
    assert not hidden_cavities(values, band, counts, band)[12, 14, 14]  # already inside
