"""Coarse to fine: each finer level takes its signs from the coarser one and asks for values only
at the ends of the edges where the signs change (decoded, or interpolated from the coarser level)."""
from __future__ import annotations

import time

import numpy as np

from surfr.mesh.band import VoxelSet, has_neighbour_of_other_sign, is_member, near_voxel_index
from surfr.mesh.codes import as_model_units, one_voxel_code, quantise
from surfr.mesh.grid import Evaluate, Grid, border_faces, coarse_offset, grid_neighbours, lattice_resolution
from surfr.mesh.level_store import BuiltLevels
from surfr.mesh.signs import sign_grid
from surfr.options import MeshOptions
from surfr.timing import StageTimer


CUBIC_MIDPOINT = np.array([-1.0, 9.0, 9.0, -1.0], dtype=np.float32) / 16
"""Weights of the four coarse samples around a midpoint in cubic (Catmull-Rom) interpolation
along one axis: exact for cubic polynomials, local (no prefilter over the grid) and through
the samples."""


def upsample(values: np.ndarray, offset: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """``values`` of a coarse grid interpolated trilinearly onto the fine grid of ``shape`` whose
    voxel 0 is ``offset`` fine voxels past the coarse voxel 0 (``coarse_offset``): coarse voxel
    i is fine voxel 2·i − offset, the fine voxels between two coarse ones are midpoints."""
    fine = values
    for axis in range(3):
        moved = np.moveaxis(fine, axis, 0)
        grown = np.empty((2 * len(moved) - 1, *moved.shape[1:]), dtype=values.dtype)
        grown[0::2] = moved
        grown[1::2] = (moved[:-1] + moved[1:]) / 2
        fine = np.moveaxis(grown, 0, axis)
    return np.ascontiguousarray(fine[tuple(slice(o, o + n) for o, n in zip(offset, shape))])


def predict_from_coarse(coarse_values: np.ndarray, coarse_evaluated: VoxelSet,
                        offset: np.ndarray, shape: tuple[int, int, int], voxel: np.float32,
                        coarse_voxel: np.float32, quantised_range: float,
                        block: int = 32) -> tuple[np.ndarray, VoxelSet]:
    """The fine level's starting values and evaluated voxels from the coarse level: every fine
    voxel takes the sign of the trilinear interpolation of the coarse values with a magnitude of
    one fine voxel, and the fine voxels on coarse samples the coarse level evaluated keep their
    values (and count as evaluated).

    Computed on blocks of ``block`` fine voxels per side: a block whose coarse samples all have
    one sign takes that sign (an interpolation of values of one sign keeps it) without
    interpolating; only blocks the coarse surface crosses are interpolated (``upsample``). So
    no interpolated full-size grid is ever held, and most of a fine grid costs one fill: the
    fine level's memory is its int8 values (``quantise``; the coarse values, of a voxel
    ``coarse_voxel``, may be either kind) and the packed bits of its evaluated voxels.
    """
    one_voxel = one_voxel_code(quantised_range)
    values = np.empty(shape, dtype=np.int8)
    coarse_inside = coarse_values < 0  # int8 codes keep the sign of the value they stand for
    fine_shape = np.array(shape)
    for first in np.ndindex(*[-(-n // block) for n in shape]):
        lo = np.array(first) * block
        hi = np.minimum(lo + block, fine_shape)
        coarse_lo = (lo + offset) // 2
        coarse_hi = -(-(hi - 1 + offset) // 2) + 1
        coarse_block = tuple(slice(a, b) for a, b in zip(coarse_lo, coarse_hi))
        fine_block = tuple(slice(a, b) for a, b in zip(lo, hi))
        inside = coarse_inside[coarse_block]
        if inside.all() or not inside.any():
            values[fine_block] = -one_voxel if inside.flat[0] else one_voxel
            continue
        predicted = upsample(as_model_units(coarse_values[coarse_block], coarse_voxel,
                                            quantised_range),
                             lo + offset - 2 * coarse_lo, tuple(hi - lo))
        values[fine_block] = np.where(predicted < 0, -one_voxel, one_voxel)
    # coarse voxel c is fine voxel 2·c − offset: the coarse level's evaluated values carry over
    coarse_index = coarse_evaluated.indices()
    fine_ijk = 2 * np.stack(np.unravel_index(coarse_index, coarse_values.shape), axis=1) - offset
    kept = np.all((fine_ijk >= 0) & (fine_ijk < fine_shape), axis=1)
    fine_index = np.ravel_multi_index(tuple(fine_ijk[kept].T), shape)
    values.flat[fine_index] = quantise(
        as_model_units(coarse_values.reshape(-1)[coarse_index[kept]], coarse_voxel,
                       quantised_range), voxel, quantised_range)
    evaluated = VoxelSet(shape)
    evaluated.add(fine_index)
    return values, evaluated


class CubicFromCoarse:
    """float32 SDF (model units) at fine voxels, interpolated from a coarse level's values
    (``as_model_units`` of either kind) as ``upsample`` places them (fine voxel f is coarse
    coordinate (f + offset) / 2): cubic along every axis on which the fine voxel lies between
    two coarse samples (``CUBIC_MIDPOINT``), the coarse sample itself along the others; taps
    beyond the coarse grid take its edge sample.

    Made once per coarse level and called pass by pass: the coarse values are made float32
    once, padded by one edge sample per side (a fine voxel between two samples has both inside,
    so its outer taps are at most one sample out), and every tap is then one flat ``take``."""

    def __init__(self, coarse_values: np.ndarray, coarse_voxel: np.float32, offset: np.ndarray,
                 quantised_range: float):
        coarse = as_model_units(coarse_values, coarse_voxel, quantised_range)
        self.padded = np.pad(coarse.astype(np.float32, copy=False), 1, mode="edge")
        self.strides = np.array([self.padded.shape[1] * self.padded.shape[2],
                                 self.padded.shape[2], 1])
        self.offset = np.asarray(offset)

    def __call__(self, shape: tuple[int, int, int], flat_index: np.ndarray) -> np.ndarray:
        """The SDF at the fine grid's (of ``shape``) voxels ``flat_index``."""
        fine = np.stack(np.unravel_index(flat_index, shape), axis=1) + self.offset
        odd = (fine % 2).astype(bool)
        base = (fine // 2 + 1) @ self.strides  # flat index of the sample, in the padded grid
        pattern = odd @ np.array([4, 2, 1])
        padded = self.padded.reshape(-1)
        sdf = np.empty(len(flat_index), dtype=np.float32)
        for code in np.unique(pattern):
            rows = np.flatnonzero(pattern == code)
            taps, weights = np.zeros(1, dtype=np.int64), np.ones(1, dtype=np.float32)
            for axis in range(3):
                if odd[rows[0], axis]:
                    taps = (taps[:, None] + np.arange(-1, 3) * self.strides[axis]).reshape(-1)
                    weights = (weights[:, None] * CUBIC_MIDPOINT).reshape(-1)
            total = np.zeros(len(rows), dtype=np.float32)
            row_base = base[rows]
            for tap, weight in zip(taps, weights):
                total += weight * padded.take(row_base + tap)
            sdf[rows] = total
        return sdf


class FinestValues:
    """How a level of ``coarse_to_fine_grid`` finer than its last gets its values at the ends of
    sign changes, pass by pass: ``"decoded"`` (``evaluate``), ``"interpolated"`` (cubic from the
    coarser level, ``CubicFromCoarse``; ``MeshOptions.interpolated_from``), or ``"partly"``
    (``partly_interpolated_from``): the first pass's ends lie where the coarser level puts the
    surface, and are interpolated but for those within ``decoded_near_surface`` of it; a later
    pass's voxels lie where decoded values moved the surface off the coarser level's (thin parts,
    sparse scans, which a cubic cannot resolve), and are decoded."""

    KINDS = ("decoded", "interpolated", "partly")

    def __init__(self, kind: str, grid: Grid, evaluate: Evaluate, coarse_values: np.ndarray,
                 coarse_voxel: np.float32, offset: np.ndarray, timer: StageTimer,
                 options: MeshOptions):
        if kind not in self.KINDS:
            raise ValueError(f"finest level values are one of {self.KINDS}, got {kind!r}")
        self.kind, self.grid, self.evaluate, self.timer = kind, grid, evaluate, timer
        # a decoded level holds no coarse values: at 512 they are a 256 level's
        self.coarse_values = None if kind == "decoded" else coarse_values
        self.coarse_voxel, self.offset = coarse_voxel, offset
        self.options = options
        self.cubic: CubicFromCoarse | None = None

    def __call__(self, flat_index: np.ndarray, closure_pass: int) -> np.ndarray:
        """float32 SDF (model units) at the finest grid's voxels ``flat_index`` asked in pass
        ``closure_pass`` (0: the ends of the sign changes the coarser level predicts)."""
        if self.kind == "decoded" or (self.kind == "partly" and closure_pass > 0):
            return self.evaluate(self.grid, flat_index)
        with self.timer.stage("interpolation"):
            if self.cubic is None:
                self.cubic = CubicFromCoarse(self.coarse_values, self.coarse_voxel, self.offset,
                                             self.options.quantised_range)
            sdf = self.cubic(self.grid.shape, flat_index)
        if self.kind == "partly":
            near = np.abs(sdf) < np.float32(self.options.decoded_near_surface * self.grid.voxel)
            if near.any():
                sdf[near] = self.evaluate(self.grid, flat_index[near])
        return sdf


def finest_values_kind(levels: list[Grid], options: MeshOptions) -> str:
    """``FinestValues``' kind for ``levels`` (finest first): by the lattice resolution of the
    level below the finest (``interpolated_from``, ``partly_interpolated_from``)."""
    coarse = lattice_resolution(levels[1]) if len(levels) > 1 else 0
    if coarse >= options.interpolated_from:
        return "interpolated"
    return "partly" if coarse >= options.partly_interpolated_from else "decoded"


def coarse_to_fine_grid(levels: list[Grid], points: np.ndarray, evaluate: Evaluate,
                        border_outside: bool, timer: StageTimer, options: MeshOptions,
                        built: BuiltLevels | None = None) -> tuple[np.ndarray, VoxelSet]:
    """What ``sign_grid`` gives (values for marching cubes, the evaluated voxels, here as a
    ``VoxelSet``), asking the
    decoder only about the fine voxels next to the surface a coarser grid predicts. Values of a
    finer level are int8 (``quantise``); a single level's are ``sign_grid``'s float32.

    ``levels`` are the grid and its coarser levels, finest first (``cloud_levels``,
    ``region_levels``). The coarser level is meshed first, recursively down to the last level,
    where ``sign_grid`` evaluates the band near the points and
    propagates signs. At each finer level the coarse values are interpolated (``upsample``);
    every fine voxel takes the interpolated sign with a magnitude of one fine voxel, coarse
    samples are reused at the even fine voxels, and the decoder is asked about the ends of the
    fine edges where the signs change, repeatedly (``max_closure_passes``) as long as its answers
    make new sign changes next to unevaluated voxels. Marching cubes only places vertices on such
    edges, so that is where exact values matter; every other voxel's sign comes from the coarse
    level, which also closes gaps in the band (no box filter or distance transform at the fine
    level). As in ``sign_grid``, only voxels in the band near the points are evaluated (beyond
    it the decoder has no data), and the border of the whole cloud's grid stays outside.

    How each level's values at those ends are found (decoded, interpolated from the coarser
    level, or partly) depends on the coarser level's lattice resolution (``finest_values_kind``,
    ``FinestValues``), so a level has the same values in a mesh of its own resolution and as a
    coarser level of a finer mesh.

    With ``built``, every level is taken from it where held and kept there when built.

    On the example cloud at 128 it asks about a third of the queries of a full band at the same
    Chamfer distance (docs/results.md, "Coarse to fine").
    """
    grid = levels[0]
    held = built.recall(grid) if built is not None else None
    if held is not None:
        return held
    if len(levels) == 1:
        values, evaluated = sign_grid(grid, points, evaluate, border_outside, timer, options)
        return built_level(built, grid, values, VoxelSet.from_dense(evaluated))
    coarse_values, coarse_evaluated = coarse_to_fine_grid(levels[1:], points, evaluate,
                                                          border_outside, timer, options, built)
    start = time.perf_counter()
    voxel, coarse_voxel = np.float32(grid.voxel), np.float32(levels[1].voxel)
    offset = coarse_offset(grid, levels[1])
    values, evaluated = predict_from_coarse(coarse_values, coarse_evaluated, offset, grid.shape,
                                            voxel, coarse_voxel, options.quantised_range)
    del coarse_evaluated
    fine_values = FinestValues(finest_values_kind(levels, options), grid, evaluate, coarse_values,
                               coarse_voxel, offset, timer, options)
    del coarse_values
    allowed = near_voxel_index(grid, points, reach=options.fine_reach, skip_border=border_outside)
    if border_outside:
        for face in border_faces(grid.shape):
            face_index = np.ravel_multi_index(face, grid.shape)
            face_index = face_index[~evaluated.contains(face_index)]
            values.flat[face_index] = one_voxel_code(options.quantised_range)
    candidates = allowed[~evaluated.contains(allowed)]
    wanted_index = candidates[has_neighbour_of_other_sign(values, candidates)]
    for closure_pass in range(options.max_closure_passes + 1):
        timer.add("sign_propagation", time.perf_counter() - start)
        if not len(wanted_index):
            break
        values.flat[wanted_index] = quantise(fine_values(wanted_index, closure_pass), voxel,
                                             options.quantised_range)
        evaluated.add(wanted_index)
        start = time.perf_counter()
        wanted_index = unevaluated_neighbours_across_sign_changes(values, evaluated, allowed,
                                                                  wanted_index)
    return built_level(built, grid, values, evaluated)


def built_level(built: BuiltLevels | None, grid: Grid, values: np.ndarray,
                evaluated: VoxelSet) -> tuple[np.ndarray, VoxelSet]:
    """``(values, evaluated)``, kept in ``built`` first when there is one."""
    if built is not None:
        built.remember(grid, values, evaluated)
    return values, evaluated


def unevaluated_ends_of_sign_changes(values: np.ndarray, evaluated: np.ndarray) -> np.ndarray:
    """Boolean grid of the unevaluated voxels at an end of a grid edge whose two ends differ in
    sign: the edges marching cubes puts a vertex on, whose place would otherwise be a guess."""
    inside = values < 0
    wanted = np.zeros(values.shape, dtype=bool)
    for axis in range(3):
        low = tuple(slice(0, -1) if a == axis else slice(None) for a in range(3))
        high = tuple(slice(1, None) if a == axis else slice(None) for a in range(3))
        change = inside[low] != inside[high]
        wanted[low] |= change & ~evaluated[low]
        wanted[high] |= change & ~evaluated[high]
    return wanted


def unevaluated_neighbours_across_sign_changes(values: np.ndarray, evaluated: np.ndarray,
                                               allowed: np.ndarray,
                                               index: np.ndarray) -> np.ndarray:
    """Flat indices of the allowed (sorted flat indices), unevaluated grid neighbours
    (6-connected) of the voxels ``index`` whose sign differs from theirs: after evaluating
    ``index``, the only new ends of sign changes ``unevaluated_ends_of_sign_changes`` could
    find, at the cost of ``index``'s size instead of the grid's."""
    flat_values = values.reshape(-1)
    inside = flat_values[index] < 0
    found = []
    for ok, flat in grid_neighbours(index, values.shape):
        flat = flat[(flat_values[flat] < 0) != inside[ok]]
        found.append(flat[~evaluated.contains(flat) & is_member(allowed, flat)])
    return np.unique(np.concatenate(found))
