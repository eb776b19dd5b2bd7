"""Topology in validation: handles counted against each shape's known genus, and a checkpoint
that gets more genera wrong is never the best one, whatever its CD."""
from __future__ import annotations

import numpy as np
import trimesh

from training.topology_validation import (EMPTY_MESH_ERRORS, handle_errors, topology_clouds,
                                          topology_figures)
from training.validation import is_better


def test_handles_are_counted_against_the_genus():
    torus = trimesh.creation.torus(major_radius=0.3, minor_radius=0.1)
    sphere = trimesh.creation.icosphere(subdivisions=3)
    assert handle_errors(torus.vertices, torus.faces, 1) == 0
    assert handle_errors(torus.vertices, torus.faces, 0) == 1
    assert handle_errors(sphere.vertices, sphere.faces, 2) == 2
    assert handle_errors(np.zeros((0, 3)), np.zeros((0, 3), int), 0) == EMPTY_MESH_ERRORS


def test_topology_figures_sum_over_the_known_shapes():
    genera = [genus for _, genus, _ in topology_clouds()]
    assert sorted(set(genera)) == [0, 1, 2] and len(genera) == 11
    sphere = trimesh.creation.icosphere(subdivisions=3)
    figures = topology_figures(lambda points: (sphere.vertices, sphere.faces))
    assert figures["val_topology_errors"] == sum(genera)
    assert figures["val_topology_exact"] == genera.count(0) / len(genera)
    empty = topology_figures(lambda points: (np.zeros((0, 3)), np.zeros((0, 3), int)))
    assert empty["val_topology_errors"] == EMPTY_MESH_ERRORS * len(genera)


def test_a_lower_cd_with_more_handles_wrong_is_not_better():
    best = {"val_mesh_failures": 0, "val_mesh_cd": 1.60, "val_topology_errors": 1}
    assert not is_better({"val_mesh_failures": 0, "val_mesh_cd": 1.50,
                          "val_topology_errors": 2}, best)
    assert is_better({"val_mesh_failures": 0, "val_mesh_cd": 1.59, "val_topology_errors": 1},
                     best)
    assert not is_better({"val_mesh_failures": 0, "val_mesh_cd": 1.61,
                          "val_topology_errors": 0}, best)
    assert is_better({"val_mesh_failures": 0, "val_mesh_cd": 1.50}, {"val_mesh_failures": 1,
                                                                     "val_mesh_cd": 1.2})
