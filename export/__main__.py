"""Export a training checkpoint to the three ONNX graphs, their int8 copies and the model card.

    python -m export --checkpoint runs/shipped/checkpoint.pt --out model_artifacts

A network with a tile context (``training.tile_context``) exports each context as its own
graphs: the object graphs from the shared weights, the ``tile_`` graphs from the merged ones.

Graph names and tensor names come from ``surfr.core.contract``; the card (``export.card``) records
the architecture, whose scales and K the engine reads.
"""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np
import onnx
import torch

from export.card import write_model_card
from export.quantize import quantize_graphs
from export.wrappers import CellGraph, DecoderGraph, EncoderGraph, fold_batchnorm
from surfr.core import contract
from surfr.model.artifacts import network_graph
from surfr.core.features import cell_ids
from surfr.core.features import InCellKNN
from training.model import SurfR, load_checkpoint
from training.tile_context import context_network, has_tile_context

OPSET = 18
GRAPH_FILES = {"encoder": "encoder.onnx", "cells": "cells.onnx", "decoder": "decoder.onnx"}
log = logging.getLogger("surfr.export")


def example_inputs(model: SurfR, num_points: int = 2000, num_queries: int = 500, seed: int = 0):
    """Random model-frame cloud and queries with their in-cell kNN, as numpy."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.9, 0.9, (num_points, 3)).astype(np.float32)
    queries = rng.uniform(-1.0, 1.0, (num_queries, 3)).astype(np.float32)
    neighbours = InCellKNN(points, k=model.cfg.k, scales=model.cfg.scales).query(queries)
    return points, queries, neighbours


def compact_cells(model: SurfR, points: torch.Tensor, cell_point_features: list[torch.Tensor]):
    """Per scale (cell_rows [s³] int64, occupied cell features [C, F2]): the per-cell max the
    engine takes outside the graphs (``surfr.model.encoding.CellMaxima``), in torch for the export's
    example inputs and the parity tests."""
    out = []
    for s, features in zip(model.cfg.scales, cell_point_features):
        ids = torch.from_numpy(cell_ids(points.numpy(), s))
        maxima = features.new_zeros(s ** 3, features.shape[1]).scatter_reduce(
            0, ids[:, None].expand_as(features), features, "amax", include_self=True)
        occupied = torch.zeros(s ** 3, dtype=torch.bool)
        occupied[ids] = True
        rows = torch.zeros(s ** 3, dtype=torch.int64)
        rows[occupied] = torch.arange(1, int(occupied.sum()) + 1)
        out.append((rows, maxima[occupied]))
    return out


def decoder_feed(model: SurfR, folded: SurfR, points: np.ndarray, queries: np.ndarray,
                 neighbours) -> tuple[torch.Tensor, ...]:
    """The decoder graph's inputs, in ``contract.decoder_inputs`` order, for a cloud and queries
    (the encoder and cells graphs' torch modules run on the way)."""
    p_t, q_t = torch.from_numpy(points), torch.from_numpy(queries)
    with torch.no_grad():
        encoded = EncoderGraph(folded)(p_t)
        compact = compact_cells(model, p_t, list(encoded[1::2]))
        projections = CellGraph(folded)(*[cells for _, cells in compact])
    per_scale = []
    for i in range(len(model.cfg.scales)):
        rows, cells = compact[i]
        zero_cell = cells.new_zeros(1, cells.shape[1])
        zero_projection = projections[i].new_zeros(1, projections[i].shape[1])
        per_scale += [encoded[2 * i], rows, torch.cat([zero_cell, cells]),
                      torch.cat([zero_projection, projections[i]])]
    knn = [t for n in neighbours for t in (torch.from_numpy(n.index), torch.from_numpy(n.weight))]
    return (q_t, p_t, *per_scale, *knn)


def export_graphs(model: SurfR, out: Path, network: str = "object") -> dict[str, Path]:
    """Write the encoder, cells and decoder graphs of ``model`` (no tile context) to ``out`` as
    ``network``'s; their paths by card name."""
    folded = fold_batchnorm(model)
    scales = model.cfg.scales
    points, queries, neighbours = example_inputs(model)
    feed = decoder_feed(model, folded, points, queries, neighbours)
    out.mkdir(parents=True, exist_ok=True)
    paths = {role: out / network_graph(name, network) for role, name in GRAPH_FILES.items()}
    per_point = {name: {0: "P"} for name in contract.encoder_outputs(scales)}
    torch.onnx.export(EncoderGraph(folded), (torch.from_numpy(points),), paths["encoder"],
                      input_names=contract.encoder_inputs(scales),
                      output_names=contract.encoder_outputs(scales), opset_version=OPSET,
                      dynamic_axes={contract.POINTS: {0: "P"}, **per_point}, dynamo=False)
    cell_inputs = tuple(feed[2 + 4 * i + 2][1:] for i in range(len(scales)))
    cell_axes = {name: {0: f"C_{s}"} for s in scales
                 for name in (contract.cell_features(s), contract.cell_projections(s))}
    torch.onnx.export(CellGraph(folded), cell_inputs, paths["cells"],
                      input_names=contract.cells_inputs(scales),
                      output_names=contract.cells_outputs(scales), opset_version=OPSET,
                      dynamic_axes=cell_axes, dynamo=False)
    names = contract.decoder_inputs(scales)
    axes = {contract.QUERIES: {0: "Q"}, contract.POINTS: {0: "P"},
            **{contract.point_features(s): {0: "P"} for s in scales},
            **{name: {0: f"C_{s}"} for s in scales
               for name in (contract.cell_features(s), contract.cell_projections(s))},
            **{name: {0: "Q"} for s in scales
               for name in (contract.knn_index(s), contract.knn_weight(s))},
            contract.SDF: {0: "Q"}, contract.SIGN_LOGIT: {0: "Q"}}
    torch.onnx.export(DecoderGraph(folded), feed, paths["decoder"], input_names=names,
                      output_names=list(contract.DECODER_OUTPUTS), opset_version=OPSET,
                      dynamic_axes=axes, dynamo=False)
    for path in paths.values():
        onnx.checker.check_model(onnx.load(path))
    return {network_graph(role, network): path for role, path in paths.items()}


def network_contexts(model: SurfR) -> dict[str, SurfR]:
    """The plain networks to export: the object one, and the tile one where ``model`` has a
    tile context."""
    if not has_tile_context(model):
        return {"object": model}
    return {"object": context_network(model, tile=False), "tile": context_network(model, tile=True)}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, required=True)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "model_artifacts")
    parser.add_argument("--validation", type=Path, default=None,
                        help="a JSON of validation/benchmark figures to put on the model card")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    model, ckpt = load_checkpoint(args.checkpoint)
    ckpt["log_path"] = args.checkpoint.parent / "train_log.jsonl"
    paths = {}
    for network, plain in network_contexts(model).items():
        paths.update(export_graphs(plain, args.out, network))
    paths.update(quantize_graphs(args.out, paths))
    extra = json.loads(args.validation.read_text()) if args.validation else None
    card = write_model_card(args.out, model.cfg.to_dict(),
                            sum(p.numel() for p in model.parameters()), ckpt, paths, OPSET, extra)
    log.info("wrote %s and %s", ", ".join(str(p) for p in paths.values()), card)


if __name__ == "__main__":
    main()
