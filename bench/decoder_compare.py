"""The decoder graph alone, a baseline export against the shipped one, in the same process.

    git show c3f0e37:model_artifacts/decoder.onnx > decoder_two_graphs.onnx
    python -m bench.decoder_compare --baseline decoder_two_graphs.onnx [--runs 15]

The baseline is a decoder of the earlier two-graph contract (commit c3f0e37: dense
``cell_features_s`` inputs, no cell projections); both graphs get the same 4096 queries near the first famous
no-noise cloud, encoded by the shipped engine, and run alternately. Prints the max SDF
difference and the median and best seconds per batch of each.
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import onnxruntime as ort

from bench.testsets import DEFAULT_DATA, cloud_path, load_cloud, shape_names
from surfr.core import contract
from surfr.model.engine import DECODE_BATCH, Engine
from surfr.core.features import InCellKNN


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--baseline", type=Path, required=True)
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--runs", type=int, default=15)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    engine = Engine(threads=args.threads)
    shape = shape_names(args.data, "famous", 1)[0]
    encoding = engine.encode(load_cloud(cloud_path(args.data, "famous", "no-noise", shape)))
    rng = np.random.default_rng(0)
    queries = (encoding.points[rng.integers(0, len(encoding.points), DECODE_BATCH)]
               + rng.normal(0, 0.01, (DECODE_BATCH, 3))).astype(np.float32)
    neighbours = InCellKNN(encoding.points, k=engine.k, scales=engine.scales).query(queries)
    options = ort.SessionOptions()
    options.intra_op_num_threads, options.inter_op_num_threads = args.threads, 1
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    options.log_severity_level = 3
    shipped = engine.model_card["graphs"]["decoder"]["file"]
    sessions = {"baseline": ort.InferenceSession(str(args.baseline), options),
                "shipped": ort.InferenceSession(
                    str(Path(__file__).resolve().parents[1] / "model_artifacts" / shipped),
                    options)}
    common = {contract.QUERIES: queries, contract.POINTS: encoding.points}
    feeds = {"baseline": dict(common), "shipped": dict(common)}
    for i, s in enumerate(engine.scales):
        for feed in feeds.values():
            feed[contract.point_features(s)] = encoding.point_features[i]
            feed[contract.knn_index(s)] = neighbours[i].index
            feed[contract.knn_weight(s)] = neighbours[i].weight
        feeds["baseline"][contract.cell_features(s)] = (
            encoding.cell_features[i][encoding.cell_rows[i]])  # dense [s³, 128]
        feeds["shipped"][contract.cell_rows(s)] = encoding.cell_rows[i]
        feeds["shipped"][contract.cell_features(s)] = encoding.cell_features[i]
        feeds["shipped"][contract.cell_projections(s)] = encoding.cell_projections[i]
    sdf = {name: sessions[name].run([contract.SDF], feeds[name])[0] for name in sessions}
    print(f"max |Δsdf| baseline vs shipped: {np.abs(sdf['baseline'] - sdf['shipped']).max():.2e}")
    seconds: dict[str, list[float]] = {name: [] for name in sessions}
    for _ in range(args.runs):
        for name, session in sessions.items():
            start = time.perf_counter()
            session.run([contract.SDF], feeds[name])
            seconds[name].append(time.perf_counter() - start)
    for name, values in seconds.items():
        print(f"{name}: median {np.median(values):.4f} s, best {np.min(values):.4f} s "
              f"per {DECODE_BATCH} queries")
    print(f"shipped / baseline: median {np.median(seconds['shipped']) / np.median(seconds['baseline']):.2f}"
          f", best {np.min(seconds['shipped']) / np.min(seconds['baseline']):.2f}")


if __name__ == "__main__":
    main()
