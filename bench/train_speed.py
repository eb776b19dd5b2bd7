"""Training-step speed: the first model's step against today's, in one run.

    python -m bench.train_speed --steps 6 [--compile] [--processes 2] [--no-bf16]

Every step trains the same network (same initial weights) on the same synthetic batch (B clouds
of P points on random spheres, Q queries, in-cell kNN from ``surfr.core.features``); the variants
alternate so that load on the machine hits them alike. *reference*: ``training/model.py`` as of
commit ``REFERENCE_COMMIT`` (read with git), eager, Adam: the step the first model was trained
with. *current*: today's ``training.model``, eager, fused Adam: ``training.train``'s step.
*compiled* (``--compile``): the current step under ``torch.compile``. *current ×N processes*
(``--processes N``): the current step data-parallel as ``training.train --processes N`` runs
it (``training.parallel``: N single-threaded processes on B/N clouds each, gradients averaged),
timed after the others in the same run; with ``--compile`` also compiled in each process;
where the machine has jemalloc, once more with it preloaded (``training.allocator``: what
``training.train`` runs). Every other variant uses glibc's malloc with the settings the first
model trained with (``training.allocator.GLIBC_MALLOC_SETTINGS``; without them the reference
step ran 1.5–1.7× slower on a 2-core AVX2 machine).
All in bf16 autocast, or all in float32 with ``--no-bf16`` (what ``training.train --no-bf16``
trains in on CPUs without native bf16).
Warm-up steps (and compilation) are not timed. Prints a table, writes
``bench/results/train_speed.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import numpy as np
import torch

from bench.testsets import RESULTS
from surfr.core.features import InCellKNN
from training import allocator, parallel
from training.model import SurfR, surfr_loss


def synthetic_batch(b: int, p: int, q: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    directions = rng.normal(size=(b, p, 3))
    radius = rng.uniform(0.4, 0.9, (b, 1, 1))
    points = (radius * directions / np.linalg.norm(directions, axis=2, keepdims=True))
    points = points.astype(np.float32)
    queries = (points[:, :q] + rng.normal(0, 0.02, (b, q, 3))).astype(np.float32)
    sdf = (np.linalg.norm(queries, axis=2) - radius[:, :, 0]).astype(np.float32)
    index, weight = [[] for _ in range(3)], [[] for _ in range(3)]
    for i in range(b):
        for s, n in enumerate(InCellKNN(points[i]).query(queries[i])):
            index[s].append(n.index)
            weight[s].append(n.weight)
    return (torch.from_numpy(points), torch.from_numpy(queries),
            [torch.from_numpy(np.stack(x)) for x in index],
            [torch.from_numpy(np.stack(x)) for x in weight], torch.from_numpy(sdf))


REFERENCE_COMMIT = "c3f0e37"
"""The last commit whose ``training/model.py`` trained the first model (44k samples)."""


def reference_model_class(commit: str = REFERENCE_COMMIT) -> type:
    """``SurfR`` as ``training/model.py`` defined it at ``commit`` (git show)."""
    source = subprocess.run(["git", "show", f"{commit}:training/model.py"], check=True,
                            capture_output=True, text=True,
                            cwd=Path(__file__).resolve().parents[1]).stdout
    module = types.ModuleType("reference_model")
    module.__dict__["__name__"] = "reference_model"
    sys.modules["reference_model"] = module  # dataclasses look their module up here
    exec(compile(source, f"{commit}:training/model.py", "exec"), module.__dict__)
    return module.SurfR


def make_step(model_class: type, fused: bool, compiled: bool, seed: int = 0,
              data_parallel: bool = False, bf16: bool = True):
    torch.manual_seed(seed)
    model = model_class()  # same seed, same construction order: the same initial weights
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, fused=fused)
    forward = torch.compile(model) if compiled else model

    def step(points, queries, index, weight, sdf) -> float:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            _, sign_logit, magnitude = forward(points, queries, index, weight)
        loss, _ = surfr_loss(model, sign_logit.float(), magnitude.float(), sdf)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if data_parallel:
            parallel.average_gradients(model)
        optimizer.step()
        return float(loss.detach())
    return step


def _data_parallel_steps(rank: int, processes: int, args: argparse.Namespace,
                         rendezvous: Path, out: Path, compiled: bool) -> None:
    """One process of the data-parallel timing: its share of the batch, one thread; rank 0
    writes the step times."""
    allocator.tune_glibc_malloc()
    parallel.start(rank, processes, rendezvous)
    torch.set_num_threads(1)
    batch = synthetic_batch(args.batch // processes, args.points, args.queries, seed=rank)
    step = make_step(SurfR, fused=True, compiled=compiled, data_parallel=True, bf16=args.bf16)
    step(*batch)
    step(*batch)
    times = []
    for _ in range(args.steps):
        start = time.perf_counter()
        step(*batch)
        times.append(time.perf_counter() - start)
    if rank == 0:
        out.write_text(json.dumps(times))
    parallel.stop()


def time_data_parallel(args: argparse.Namespace, compiled: bool = False,
                       jemalloc: bool = False) -> list[float]:
    """Step times of the current step (compiled or eager) in ``args.processes`` data-parallel
    processes, with glibc's malloc or (``jemalloc``) as ``training.train`` starts them."""
    saved = dict(os.environ)
    if jemalloc:
        os.environ.update(allocator.child_environment())
    try:
        with tempfile.TemporaryDirectory() as folder:
            out = Path(folder) / "times.json"
            torch.multiprocessing.spawn(_data_parallel_steps, nprocs=args.processes,
                                        args=(args.processes, args, Path(folder) / "rendezvous",
                                              out, compiled))
            return json.loads(out.read_text())
    finally:
        os.environ.clear()
        os.environ.update(saved)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=6, help="timed steps of each")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--points", type=int, default=6000)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--processes", type=int, default=0,
                        help="also time the current step data-parallel in this many processes")
    parser.add_argument("--no-bf16", dest="bf16", action="store_false",
                        help="every variant in float32 instead of bf16 autocast")
    parser.add_argument("--out", type=Path, default=RESULTS / "train_speed.json")
    args = parser.parse_args(argv)
    allocator.tune_glibc_malloc()
    torch.set_num_threads(args.threads)
    batch = synthetic_batch(args.batch, args.points, args.queries)
    steps = {"reference": make_step(reference_model_class(), fused=False, compiled=False,
                                    bf16=args.bf16),
             "current": make_step(SurfR, fused=True, compiled=False, bf16=args.bf16)}
    if args.compile:
        steps["compiled"] = make_step(SurfR, fused=True, compiled=True, bf16=args.bf16)
    compile_s = {}
    for name, step in steps.items():  # warm-up (compilation) not timed
        start = time.perf_counter()
        step(*batch)
        step(*batch)
        compile_s[name] = time.perf_counter() - start
    times: dict[str, list[float]] = {name: [] for name in steps}
    for _ in range(args.steps):
        for name, step in steps.items():
            start = time.perf_counter()
            step(*batch)
            times[name].append(time.perf_counter() - start)
    if args.processes > 1:
        name = f"current x{args.processes} processes"
        times[name] = time_data_parallel(args)
        compile_s[name] = None  # in the children, not timed
        if allocator.find_jemalloc() is not None:
            name = f"current x{args.processes} processes, jemalloc"
            times[name] = time_data_parallel(args, jemalloc=True)
            compile_s[name] = None
        if args.compile:
            name = f"compiled x{args.processes} processes"
            times[name] = time_data_parallel(args, compiled=True)
            compile_s[name] = None
    result = {"batch": args.batch, "points": args.points, "queries": args.queries,
              "threads": args.threads, "precision": "bf16" if args.bf16 else "fp32",
              "cpu": torch.backends.cpu.get_cpu_capability(),
              "allocator": {"glibc_mallopt": {str(k): v for k, v in
                                              allocator.GLIBC_MALLOC_SETTINGS.items()},
                            "jemalloc": allocator.find_jemalloc(),
                            "jemalloc_conf": allocator.JEMALLOC_CONF},
              "warmup_s": compile_s, "steps": {}}
    print(f"{'step':<34} {'median s':>9} {'samples/s':>10} {'warm-up s':>10}")
    for name, values in times.items():
        median = statistics.median(values)
        result["steps"][name] = {"median_s": median, "samples_per_s": args.batch / median,
                                 "times_s": values}
        warmup = "-" if compile_s[name] is None else f"{compile_s[name]:.1f}"
        print(f"{name:<34} {median:9.3f} {args.batch / median:10.1f} {warmup:>10}")
    reference = statistics.median(times["reference"])
    result["speedup"] = {name: reference / statistics.median(values)
                         for name, values in times.items() if name != "reference"}
    for name, ratio in result["speedup"].items():
        print(f"speed-up of {name} over reference (same run): {ratio:.2f}x")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
