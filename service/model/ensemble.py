"""A test-time ensemble: the mean SDF of the cloud and of rotated copies of it, each encoded on
its own (the network is not rotation-equivariant, so its errors partly average out)."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from surfr.core.features import Normalisation
from surfr.errors import InputError
from surfr.model.lattice import CachedEvaluator, MeanEvaluator, ValueLattice
from surfr.timing import StageTimer

if TYPE_CHECKING:
    from surfr.model.encoding import Encoding
    from surfr.model.engine import Engine

MAX_ENSEMBLE = 8
ENSEMBLE_SEED = 20261214
ENSEMBLE_ROTATIONS = Rotation.random(MAX_ENSEMBLE - 1, random_state=ENSEMBLE_SEED).as_matrix()
"""The rotations of an ensemble's members after the cloud itself, fixed (seeded) so a mesh stays
a pure function of its parameters; an ensemble of N takes the first N − 1, so ensembles share
members (and their cached values)."""


def check_ensemble(ensemble: object) -> None:
    """InputError unless ``ensemble`` is an integer member count from 1 to MAX_ENSEMBLE."""
    if isinstance(ensemble, bool) or not isinstance(ensemble, (int, np.integer)) or not (
            1 <= ensemble <= MAX_ENSEMBLE):
        raise InputError(f"ensemble must be an integer from 1 to {MAX_ENSEMBLE}, "
                         f"got {ensemble!r}")


def member_values_id(values_id: str, member: int) -> str:
    """The name of member ``member``'s values beside the single model's (``values_id``)."""
    if member == 0:
        return values_id
    return f"{values_id}, ensemble rotation {member} of seed {ENSEMBLE_SEED}"


def ensemble_field(engine: Engine, encoding: Encoding, members: int,
                   lattice: ValueLattice | None, timer: StageTimer) -> MeanEvaluator:
    """The mean SDF (in ``encoding``'s model units) of the cloud and of ``members - 1`` copies
    of it turned by ``ENSEMBLE_ROTATIONS`` about its centroid. A copy is encoded only when its
    member has a voxel to decode, so an ensemble answered from ``lattice`` encodes nothing."""
    cloud = encoding.normalisation.to_input(encoding.points)
    centre = cloud.mean(axis=0)
    evaluators = [engine.field(encoding, 1, lattice, timer)]  # member 0: the cloud itself
    factors = [1.0]
    for member, rotation in enumerate(ENSEMBLE_ROTATIONS[:members - 1], start=1):
        rotated = (cloud - centre) @ rotation.T
        normalisation = Normalisation.fit(rotated)
        evaluators.append(CachedEvaluator(lattice, member_values_id(engine.values_id, member),
                                          _member_decode(engine, encoding, rotated, rotation,
                                                         centre, timer)))
        factors.append(encoding.normalisation.scale / normalisation.scale)
    return MeanEvaluator(evaluators, factors)


def _member_decode(engine: Engine, encoding: Encoding, rotated: np.ndarray,
                   rotation: np.ndarray, centre: np.ndarray, timer: StageTimer):
    """A function of ``encoding``'s model-frame queries [Q, 3] → the SDF of the rotated copy
    ``rotated`` of its cloud (that copy's model units), which it encodes at its first call."""
    member: list = []

    def decode(queries: np.ndarray) -> np.ndarray:
        if not member:
            copy = engine.encode(rotated)
            timer.add("encode", copy.timings.get("encode", 0.0))
            member.append((copy, engine.lazy_knn(copy, timer)))
        copy, knn = member[0]
        moved = (encoding.normalisation.to_input(queries) - centre) @ rotation.T
        return engine.model_sdf(copy, copy.normalisation.to_model(moved), timer, knn)
    return decode
