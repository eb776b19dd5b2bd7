"""The option objects are the identity of what they make: changing any one field changes the
ETag of a mesh, the key of the levels kept for the cloud's next mesh, or the name of the
encodings in the caches — so no setting can be left out of a key."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from surfr.api.mesh_endpoints import mesh_etag
from surfr.mesh.grid import lattice_grid
from surfr.mesh.level_store import BuiltLevels
from surfr.model.engine import graphs_id
from surfr.model.lattice import ValueLattice
from surfr.options import (DEFAULT_CLEANUP, DEFAULT_MESH, DEFAULT_PREPARE, DEFAULT_TILES,
                           MEDIAN_FILTERS, SURFACES, CleanupOptions, MeshOptions,
                           PrepareOptions)


def changed(value):
    """Another valid value of a field's type."""
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):  # shares stay below 1
        return value * 0.5 + 0.01
    if isinstance(value, tuple):  # the first entry changed: a length the field accepts
        return (changed(value[0]), *value[1:])
    for names in (SURFACES, MEDIAN_FILTERS):
        if value in names:
            return names[(names.index(value) + 1) % len(names)]
    raise TypeError(value)


def each_change(options):
    for field in dataclasses.fields(options):
        yield field.name, options.replace(**{field.name: changed(getattr(options, field.name))})


class FakeEngine:
    values_id = "model/int8/prepare, field, batch"


def etag(meshing: MeshOptions = DEFAULT_MESH, cleanup: CleanupOptions = DEFAULT_CLEANUP) -> str:
    return mesh_etag(FakeEngine(), "0" * 64, 128, "glb", None, 1, meshing, cleanup)


def level_key(meshing: MeshOptions) -> tuple:
    grid = lattice_grid(512, 4, np.zeros(3), np.full(3, 10))
    return BuiltLevels(ValueLattice(), ("field", 0.001, meshing.identity()))._key(grid)


@pytest.mark.parametrize("name, options", list(each_change(DEFAULT_MESH)))
def test_every_meshing_field_changes_the_etag_and_the_level_key(name, options):
    assert etag(meshing=options) != etag()
    assert level_key(options) != level_key(DEFAULT_MESH)


@pytest.mark.parametrize("name, options", list(each_change(DEFAULT_CLEANUP)))
def test_every_cleanup_field_changes_the_etag(name, options):
    assert etag(cleanup=options) != etag()


@pytest.mark.parametrize("name, options", list(each_change(DEFAULT_PREPARE)))
def test_every_preparation_field_changes_the_encodings_name(name, options):
    """Encodings, their values and their meshes' ETags are named by ``graphs_id``."""
    assert graphs_id("v1", "int8", options) != graphs_id("v1", "int8", DEFAULT_PREPARE)


@pytest.mark.parametrize("name, options", list(each_change(DEFAULT_TILES)))
def test_every_tiling_field_changes_the_encodings_name(name, options):
    assert (graphs_id("v1", "int8", DEFAULT_PREPARE, options)
            != graphs_id("v1", "int8", DEFAULT_PREPARE, DEFAULT_TILES))


def test_the_identity_is_stable_and_the_objects_frozen():
    assert MeshOptions().identity() == DEFAULT_MESH.identity()
    assert PrepareOptions().digest() == DEFAULT_PREPARE.digest()
    assert etag() == etag(meshing=MeshOptions(), cleanup=CleanupOptions())
    with pytest.raises(dataclasses.FrozenInstanceError):
        DEFAULT_MESH.padding = 4


def test_the_engine_names_its_preparation(engine):
    assert engine.graphs_id == graphs_id(engine.model_version, engine.precision, engine.prepare,
                                         engine.tiles)
    assert DEFAULT_PREPARE.digest() in engine.values_id


def test_meshing_options_reach_the_mesh(engine, sphere):
    """A field changes the mesh it is passed to (not only its name): the raw mesh of the zero
    level differs from the raw mesh of the surface level, and neither changes the defaults'."""
    encoding = engine.encode(sphere.points)
    raw = CleanupOptions.none()
    default = engine.mesh(encoding, 48, cleanup=raw)
    zero = engine.mesh(encoding, 48, meshing=DEFAULT_MESH.replace(mesh_surface_level=False),
                       cleanup=raw)
    again = engine.mesh(encoding, 48, cleanup=raw)
    assert default.surface_level != 0.0 and zero.surface_level == 0.0
    assert not np.array_equal(zero.vertices, default.vertices)
    np.testing.assert_array_equal(again.vertices, default.vertices)
