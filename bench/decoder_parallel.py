"""The decoder graph run two ways on the same queries: one run on all threads, or single-threaded
runs side by side (what ``surfr.model.engine.Engine`` does), at a few batch sizes.

    python -m bench.decoder_parallel [--queries 16384] [--repeats 3] [--threads 2]

Queries are near the first famous no-noise cloud, encoded by the shipped engine; the kNN is done
once beforehand, so only the decoder graph is timed. Prints queries per second (best and median
of the repeats) per precision, mode and batch size, and writes them to ``--out`` as JSON.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import onnxruntime as ort

from bench.testsets import DEFAULT_DATA, cloud_path, load_cloud, shape_names
from surfr.core import contract
from surfr.model.artifacts import PRECISION_GRAPHS, load_artifacts
from surfr.model.engine import Engine
from surfr.model.sessions import cloud_feed, session_options
from surfr.core.features import InCellKNN


def session(graph: bytes, threads: int) -> ort.InferenceSession:
    return ort.InferenceSession(graph, session_options(threads), providers=["CPUExecutionProvider"])


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA)
    parser.add_argument("--queries", type=int, default=16384)
    parser.add_argument("--batches", default="1024,4096")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path,
                        default=Path(__file__).parent / "results" / "decoder_parallel.json")
    args = parser.parse_args(argv)
    engine = Engine(threads=args.threads)
    shape = shape_names(args.data, "famous", 1)[0]
    encoding = engine.encode(load_cloud(cloud_path(args.data, "famous", "no-noise", shape)))
    rng = np.random.default_rng(0)
    queries = (encoding.points[rng.integers(0, len(encoding.points), args.queries)]
               + rng.normal(0, 0.01, (args.queries, 3))).astype(np.float32)
    neighbours = InCellKNN(encoding.points, k=engine.k, scales=engine.scales).query(queries)
    shared = cloud_feed(encoding, engine.scales)

    def feeds(batch: int) -> list[dict[str, np.ndarray]]:
        out = []
        for begin in range(0, args.queries, batch):
            feed = dict(shared, **{contract.QUERIES: queries[begin:begin + batch]})
            for i, s in enumerate(engine.scales):
                feed[contract.knn_index(s)] = neighbours[i].index[begin:begin + batch]
                feed[contract.knn_weight(s)] = neighbours[i].weight[begin:begin + batch]
            out.append(feed)
        return out

    pool = ThreadPoolExecutor(args.threads)
    decoders = {p: graphs["decoder"] for p, graphs in PRECISION_GRAPHS.items()}
    _, graphs = load_artifacts(None, tuple(decoders.values()))
    rows = []
    for precision, graph_name in decoders.items():
        one_run = session(graphs[graph_name], args.threads)
        per_worker = session(graphs[graph_name], 1)
        modes = {f"one run, {args.threads} threads":
                 lambda batch_feeds: [one_run.run([contract.SDF], f) for f in batch_feeds],
                 f"{args.threads} runs side by side, 1 thread each":
                 lambda batch_feeds: list(pool.map(
                     lambda f: per_worker.run([contract.SDF], f), batch_feeds))}
        for batch in (int(b) for b in args.batches.split(",")):
            batch_feeds = feeds(batch)
            seconds = {mode: [] for mode in modes}
            for _ in range(args.repeats):
                for mode, run in modes.items():
                    start = time.perf_counter()
                    run(batch_feeds)
                    seconds[mode].append(time.perf_counter() - start)
            for mode, times in seconds.items():
                rows.append({"precision": precision, "mode": mode, "batch": batch,
                             "best_qps": args.queries / min(times),
                             "median_qps": args.queries / float(np.median(times))})
    print(f"{'prec':5s} {'mode':36s} {'batch':>6s} {'best q/s':>9s} {'median q/s':>11s}")
    for row in rows:
        print(f"{row['precision']:5s} {row['mode']:36s} {row['batch']:6d} "
              f"{row['best_qps']:9.0f} {row['median_qps']:11.0f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"queries": args.queries, "threads": args.threads,
                                    "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
