"""The model contract, defined once (torch-free): scales, K and the three graphs' tensor names.

Training (``training/``), the export (``export/``) and the engine (``surfr.model.engine``) all
import these; the engine reads the scales and K of the graphs it loads from their model card
(no fallback values) and checks the graphs' inputs and outputs against these names.

The graphs (the split keeps the network's algebra exact):

- ``encoder``: ``points`` [P, 3] → per scale s ``point_features_s`` [P, 64] and
  ``cell_point_features_s`` [P, 128], each point's input to its cell's channel-wise max (the
  engine takes that max per occupied cell, in chunks of points; see ``surfr.model.encoding``).
- ``cells``: per scale ``cell_features_s`` [C_s, 128] (occupied cells) →
  ``cell_projections_s`` [C_s, 594]: the cell feature's share of the decoder's token
  projections (q, k and the fused value·output projection), once per occupied cell.
- ``decoder``: ``queries`` [Q, 3], ``points`` [P, 3] and per scale ``point_features_s``,
  ``cell_rows_s`` [s³] int64 (row of each cell in the compact arrays, 0: empty, whose rows are
  zero), ``cell_features_s`` [1 + C_s, 128], ``cell_projections_s`` [1 + C_s, 594],
  ``knn_index_s`` / ``knn_weight_s`` [Q, K] → ``sdf`` [Q], ``sign_logit`` [Q].
"""
from __future__ import annotations

import numpy as np

SCALES: tuple[int, ...] = (1, 4, 16)
"""Grid scales s: the unit cube [-1, 1]^3 is split into s^3 cells at each (paper §4.2)."""

K: int = 8
"""Neighbours per query in the InterpNN feature (the paper gives no value)."""

POINTS = "points"
QUERIES = "queries"
SDF = "sdf"
SIGN_LOGIT = "sign_logit"
DECODER_OUTPUTS: tuple[str, ...] = (SDF, SIGN_LOGIT)

SIGN_TEMPERATURE = 2.0
MIN_SIGN_WEIGHT = 0.25
"""``served_sdf``'s logit scale (tanh(logit / 2) = 2·P(outside) − 1, the expected sign) and the
least weight it gives a magnitude (below 0.25 the synthetic torus and holed box of
``tests/test_engine.py`` gain a handle)."""

FIELD_ID = f"sdf x max(|tanh(logit/{SIGN_TEMPERATURE:g})|, {MIN_SIGN_WEIGHT:g})"
"""Names the field the service reads from the decoder's two outputs: decoded values are cached,
and meshes tagged, under it."""


def served_sdf(sdf: np.ndarray, sign_logit: np.ndarray) -> np.ndarray:
    """The field the service meshes and answers (float32, the decoder's units): the decoder's
    SDF weighted by the certainty of its sign, sdf·max(|tanh(sign_logit / 2)|, 0.25).

    The head's magnitude does not reach 0 where its sign flips (about 0.4 of a 128-voxel on a
    noisy sphere: under uncertainty the L1 loss's best magnitude there is the typical distance
    to a surface whose place is uncertain), so the SDF jumps there; weighting it by the expected
    sign makes it nearly continuous across the flip (same sign everywhere, the same value
    where the sign is certain), which meshing's coarse-to-fine interpolation follows better.
    The floor keeps the interpolation decisive where the sign is uncertain.
    """
    sdf = np.asarray(sdf, dtype=np.float32)
    weight = np.abs(np.tanh(np.asarray(sign_logit, dtype=np.float32)
                            / np.float32(SIGN_TEMPERATURE)))
    return (sdf * np.maximum(weight, np.float32(MIN_SIGN_WEIGHT))).astype(np.float32)


def point_features(s: int) -> str:
    return f"point_features_{s}"


def cell_point_features(s: int) -> str:
    return f"cell_point_features_{s}"


def cell_features(s: int) -> str:
    return f"cell_features_{s}"


def cell_projections(s: int) -> str:
    return f"cell_projections_{s}"


def cell_rows(s: int) -> str:
    return f"cell_rows_{s}"


def knn_index(s: int) -> str:
    return f"knn_index_{s}"


def knn_weight(s: int) -> str:
    return f"knn_weight_{s}"


def encoder_inputs(scales: tuple[int, ...]) -> list[str]:
    return [POINTS]


def encoder_outputs(scales: tuple[int, ...]) -> list[str]:
    return [name for s in scales for name in (point_features(s), cell_point_features(s))]


def cells_inputs(scales: tuple[int, ...]) -> list[str]:
    return [cell_features(s) for s in scales]


def cells_outputs(scales: tuple[int, ...]) -> list[str]:
    return [cell_projections(s) for s in scales]


def decoder_inputs(scales: tuple[int, ...]) -> list[str]:
    return [QUERIES, POINTS,
            *[name for s in scales for name in (point_features(s), cell_rows(s),
                                                 cell_features(s), cell_projections(s))],
            *[name for s in scales for name in (knn_index(s), knn_weight(s))]]


GRAPH_INPUTS = {"encoder": encoder_inputs, "cells": cells_inputs, "decoder": decoder_inputs}
GRAPH_OUTPUTS = {"encoder": encoder_outputs, "cells": cells_outputs,
                 "decoder": lambda scales: list(DECODER_OUTPUTS)}
"""Each graph's input and output names for the model's scales (the int8 decoder's are the
decoder's)."""
