"""The levels a whole-cloud mesh built, kept in the cloud's value lattice for its next mesh."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from surfr.mesh.band import VoxelSet
from surfr.mesh.grid import Grid
from surfr.model.lattice import ValueLattice


LEVEL_STORE_VOXELS = 2 ** 22
"""A level of a mesh is kept for the cloud's next mesh (``BuiltLevels``) up to this many voxels:
the 32, 64 and 128 levels (a whole cloud's 128 level has ~2.4M, ~2.7 MB kept) that every finer
mesh builds first, not a 256 level's ~20 MB."""

CARVED = "open space"
"""What a finest level's key adds for its values after the open-space carve."""


@dataclass(frozen=True)
class BuiltLevels:
    """Where ``coarse_to_fine_grid`` keeps the levels it builds for one cloud's next mesh, in
    that cloud's value lattice. A level of the whole cloud (its values and evaluated voxels) is
    a pure function of the decoded values, its grid, the surface level and the meshing options
    (``field``: the evaluator's ``field_id``, the level and ``MeshOptions.identity()``), and the levels of resolutions N and 2N nest (the
    N mesh's grid is the 2N mesh's coarser level), so a re-mesh (another format, other
    post-processing) or a finer mesh starts from the levels held instead of repeating their
    sign propagation, lines of sight and closure passes; marching cubes always runs. Levels
    above ``LEVEL_STORE_VOXELS`` are rebuilt from the values each time."""

    store: ValueLattice
    field: tuple[str, float, str]

    def _key(self, grid: Grid) -> tuple:
        return (*self.field, grid.family, grid.step, grid.start, grid.shape)

    def recall(self, grid: Grid) -> tuple[np.ndarray, VoxelSet] | None:
        if grid.family is None:
            return None
        return self.store.recall_level(self._key(grid))

    def remember(self, grid: Grid, values: np.ndarray, evaluated: VoxelSet) -> None:
        if grid.family is None or grid.size > LEVEL_STORE_VOXELS:
            return
        values.flags.writeable = False  # shared by every later mesh of the cloud
        self.store.remember_level(self._key(grid), (values, evaluated),
                                  values.nbytes + evaluated.bits.nbytes)

    def recall_carved(self, grid: Grid) -> np.ndarray | None:
        """The finest level's values after the open-space carve, as ``remember_carved`` kept
        them (the carve is a pure function of the level, the points and the options)."""
        if grid.family is None:
            return None
        return self.store.recall_level((*self._key(grid), CARVED))

    def remember_carved(self, grid: Grid, values: np.ndarray) -> None:
        if grid.family is None or grid.size > LEVEL_STORE_VOXELS:
            return
        values.flags.writeable = False
        self.store.remember_level((*self._key(grid), CARVED), values, values.nbytes)
