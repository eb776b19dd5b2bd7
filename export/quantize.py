"""int8 copies of the encoder and decoder graphs for the CPU: int8 weights, activations
quantised per run.

    python -m export.quantize [--artifacts model_artifacts]

Writes ``encoder.int8.onnx`` and ``decoder.int8.onnx`` beside the float32 graphs and records them
on the model card as the ``encoder_int8`` and ``decoder_int8`` graphs (file and sha256), which
``Engine(precision="int8")`` loads. ``python -m export`` makes them too, with the other graphs.
onnxruntime's ``quantize_dynamic`` quantises MatMul but not Gemm, so every Gemm is
first rewritten as MatMul + Add; the layers of ``INT8_GRAPHS``' ``keep_float`` (chosen by
``bench.int8_layers``) and layers of fewer than ``FLOAT_MIN_OUTPUTS`` outputs stay float32.
"""
from __future__ import annotations

import argparse
import json
import logging
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import onnx
from onnx import helper, numpy_helper
from onnxruntime.quantization import QuantType, quantize_dynamic

from export.card import record_graph
from surfr.model.artifacts import CARD_FILE, NETWORKS, PRECISION_GRAPHS, network_graph

log = logging.getLogger("surfr.export.quantize")


FLOAT_MIN_OUTPUTS = 8
"""Layers with fewer output features than this stay float32 (the head's 64 → 2 output layer)."""

DECODER_FLOAT_LAYERS: tuple[str, ...] = ("/rest/Gemm/MatMul", "/rest_1/Gemm/MatMul",
                                         "/rest_2/Gemm/MatMul", "/head/head.6/Gemm/MatMul")
"""Decoder MatMuls that stay float32 by measurement: the three token projections (their inputs
mix cell-local coordinates with features, which one per-tensor uint8 range cannot hold) and the
head's 128 → 64 layer; about a tenth of the decoder's FLOPs."""

ENCODER_FLOAT_LAYERS: tuple[str, ...] = tuple(
    f"/local/local.{layer}{suffix}/Gemm/MatMul" for suffix in ("", "_1", "_2") for layer in (0, 2))
"""Encoder MatMuls that stay float32 by measurement: the per-point MLPs of the three scales
(coordinates in, the decoder's InterpNN features out); the cell MLPs, 85 % of the encoder's
FLOPs, are int8."""


@dataclass(frozen=True)
class Int8Graph:
    """Where a float32 graph's int8 copy goes: its file, its card name, its float32 layers."""
    file: str
    card_name: str
    keep_float: tuple[str, ...]


INT8_GRAPHS: dict[str, Int8Graph] = {
    network_graph(name, network): Int8Graph(f"{network_graph(name, network)}.int8.onnx",
                                            network_graph(PRECISION_GRAPHS["int8"][name], network),
                                            keep_float)
    for name, keep_float in (("encoder", ENCODER_FLOAT_LAYERS), ("decoder", DECODER_FLOAT_LAYERS))
    for network in NETWORKS
}
"""The float32 graph's card name → its int8 copy (card names: ``PRECISION_GRAPHS``, with the
tile network's prefix)."""


def gemm_to_matmul_add(model: onnx.ModelProto) -> onnx.ModelProto:
    """``model`` with each Gemm of a constant weight (``Y = alpha·A·B' + beta·C``, A not
    transposed) replaced by MatMul with the weight stored pre-transposed and scaled, and Add."""
    graph = model.graph
    initializers = {tensor.name: tensor for tensor in graph.initializer}
    nodes = []
    for node in graph.node:
        attributes = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        if node.op_type != "Gemm" or node.input[1] not in initializers or attributes.get("transA"):
            nodes.append(node)
            continue
        weight = numpy_helper.to_array(initializers[node.input[1]])
        if attributes.get("transB"):
            weight = weight.T
        weight = np.ascontiguousarray(weight * attributes.get("alpha", 1.0), dtype=np.float32)
        weight_name = f"{node.name or node.output[0]}/matmul_weight"
        graph.initializer.append(numpy_helper.from_array(weight, weight_name))
        product = f"{node.output[0]}/matmul"
        nodes.append(helper.make_node("MatMul", [node.input[0], weight_name], [product],
                                      name=f"{node.name}/MatMul"))
        if len(node.input) > 2 and node.input[2]:
            bias = numpy_helper.to_array(initializers[node.input[2]]) * attributes.get("beta", 1.0)
            bias_name = f"{node.name or node.output[0]}/add_bias"
            graph.initializer.append(numpy_helper.from_array(bias.astype(np.float32), bias_name))
            nodes.append(helper.make_node("Add", [product, bias_name], [node.output[0]],
                                          name=f"{node.name}/Add"))
        else:
            nodes.append(helper.make_node("Identity", [product], [node.output[0]]))
    del graph.node[:]
    graph.node.extend(nodes)
    used = {name for node in graph.node for name in node.input}
    kept = [tensor for tensor in graph.initializer if tensor.name in used]
    del graph.initializer[:]
    graph.initializer.extend(kept)
    return model


def small_matmuls(model: onnx.ModelProto) -> list[str]:
    """Names of the MatMul nodes whose constant weight has fewer than FLOAT_MIN_OUTPUTS columns."""
    initializers = {tensor.name: tensor for tensor in model.graph.initializer}
    return [node.name for node in model.graph.node
            if node.op_type == "MatMul" and node.input[1] in initializers
            and initializers[node.input[1]].dims[-1] < FLOAT_MIN_OUTPUTS]


def quantize_graph(source: Path, out: Path, keep_float: Sequence[str]) -> Path:
    """Write the int8 copy of the float32 graph ``source`` to ``out`` and return ``out``; the
    MatMul nodes named in ``keep_float`` (names after ``gemm_to_matmul_add``) stay float32.
    ValueError if one of them is not in the graph (an export that renamed its modules)."""
    model = gemm_to_matmul_add(onnx.load(source))
    missing = set(keep_float) - {node.name for node in model.graph.node}
    if missing:
        raise ValueError(f"layers to keep float32 not in {source.name}: {sorted(missing)}")
    with tempfile.TemporaryDirectory() as folder:
        rewritten = Path(folder) / "matmul.onnx"
        onnx.save(model, rewritten)
        quantize_dynamic(rewritten, out, weight_type=QuantType.QInt8, per_channel=True,
                         op_types_to_quantize=["MatMul"],
                         nodes_to_exclude=small_matmuls(model) + list(keep_float),
                         extra_options={"MatMulConstBOnly": True})
    onnx.checker.check_model(onnx.load(out))
    return out


def quantize_graphs(folder: Path, graphs: dict[str, Path]) -> dict[str, Path]:
    """The int8 copies (card name → path, written to ``folder``) of the float32 ``graphs``
    (card name → path) that ``INT8_GRAPHS`` names."""
    return {spec.card_name: quantize_graph(graphs[name], folder / spec.file, spec.keep_float)
            for name, spec in INT8_GRAPHS.items() if name in graphs}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--artifacts", type=Path,
                        default=Path(__file__).resolve().parents[1] / "model_artifacts")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    card_path = args.artifacts / CARD_FILE
    card = json.loads(card_path.read_text())
    sources = {name: args.artifacts / card["graphs"][name]["file"] for name in INT8_GRAPHS
               if name in card["graphs"]}
    for card_name, path in quantize_graphs(args.artifacts, sources).items():
        record_graph(card_path, card_name, path)
        log.info("wrote %s and its sha256 to %s", path, card_path)


if __name__ == "__main__":
    main()
