"""How much arithmetic the decoder graph does per query, and how much the machine can do.

The decoder's FLOPs are counted from ``decoder.onnx`` itself: every MatMul and Gemm node (the
attention's projections and its two small batched products, the feed-forward and the SDF head) is
run once on ``queries`` random queries with its output exposed, and contributes
2 · (output elements) · (inner dimension). Dividing by the number of queries gives FLOPs per query;
the gathers, sums and normalisations around them are a few percent at most and not counted, so
the share of peak reported is a slight underestimate.

The peak is what numpy's float32 matmul (the BLAS this machine's wheels ship) reaches on square
matrices in the same run, with the same cores and the same neighbours (the training job) as the
decoder: the best of a few repeats.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
import numpy as np
import onnx
import onnxruntime as ort

COUNTED_OPS: tuple[str, ...] = ("MatMul", "Gemm", "MatMulInteger")
"""The products counted (MatMulInteger: the int8 decoder's, one multiply-add per int8 pair)."""


@dataclass(frozen=True)
class DecoderFlops:
    per_query: float                     # FLOPs per query, all counted nodes
    nodes: list[dict]                    # per node: name, op, flops per query


def _random_feed(model: onnx.ModelProto, queries: int, points: int, cells: int,
                 rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Inputs of the right shapes and dtypes: Q, P and C_s dims take ``queries``/``points``/
    ``cells``; integer inputs index what they index (neighbour indices the points, cell rows
    the compact cell arrays). Values do not change any shape."""
    def size(dim) -> int:
        if dim.dim_value:
            return dim.dim_value
        return {"Q": queries, "P": points}.get(dim.dim_param, cells)

    feed = {}
    for graph_input in model.graph.input:
        tensor = graph_input.type.tensor_type
        shape = [size(d) for d in tensor.shape.dim]
        if tensor.elem_type == onnx.TensorProto.INT64:
            bound = cells if graph_input.name.startswith("cell_rows") else points
            feed[graph_input.name] = rng.integers(0, bound, size=shape, dtype=np.int64)
        else:
            feed[graph_input.name] = rng.uniform(-0.9, 0.9, size=shape).astype(np.float32)
    return feed


def decoder_flops(decoder: bytes, queries: int = 256, points: int = 1024,
                  cells: int = 64) -> DecoderFlops:
    """FLOPs per query of the MatMul/Gemm nodes of the ``decoder`` graph's bytes (see the module
    docstring)."""
    model = onnx.load_from_string(decoder)
    counted = [node for node in model.graph.node if node.op_type in COUNTED_OPS]
    exposed = sorted({node.input[0] for node in counted} | {node.output[0] for node in counted})
    existing = {output.name for output in model.graph.output}
    model.graph.output.extend(onnx.ValueInfoProto(name=name) for name in exposed
                              if name not in existing)
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
    session = ort.InferenceSession(model.SerializeToString(), options,
                                   providers=["CPUExecutionProvider"])
    feed = _random_feed(model, queries, points, cells, np.random.default_rng(0))
    values = dict(zip(exposed, session.run(exposed, feed)))
    nodes = []
    for node in counted:
        a, out = values[node.input[0]], values[node.output[0]]
        trans_a = any(attr.name == "transA" and attr.i for attr in node.attribute)
        inner = a.shape[0] if trans_a else a.shape[-1]
        nodes.append({"name": node.name, "op": node.op_type,
                      "flops_per_query": 2.0 * out.size * inner / queries})
    return DecoderFlops(per_query=sum(n["flops_per_query"] for n in nodes), nodes=nodes)


def matmul_peak_gflops(size: int = 2048, repeats: int = 8) -> float:
    """Best float32 GFLOP/s of numpy's ``size``² matmul over ``repeats`` runs (after one warm-up)."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((size, size), dtype=np.float32)
    b = rng.standard_normal((size, size), dtype=np.float32)
    a @ b
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2.0 * size ** 3 / best / 1e9
