"""Export a training checkpoint to the two ONNX graphs and the model card.

    python -m export --checkpoint runs/shipped/checkpoint.pt --out model_artifacts
"""
from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import logging
from pathlib import Path

import numpy as np
import onnx
import torch

from export.quantize import INT8_FILE, INT8_GRAPH, quantize_decoder
from export.wrappers import (DecoderGraph, EncoderGraph, decoder_input_names,
                             encoder_output_names, fold_batchnorm)
from service.features import MODEL_EXTENT, InCellKNN
from training.model import SurfR, SurfRConfig

OPSET = 18
log = logging.getLogger("surfr.export")


def load_checkpoint(path: Path) -> tuple[SurfR, dict]:
    """The trained model (eval mode) and the checkpoint's metadata."""
    ckpt = torch.load(path, weights_only=False, map_location="cpu")
    cfg = dict(ckpt["model_config"])
    cfg["scales"], cfg["head_dims"] = tuple(cfg["scales"]), tuple(cfg["head_dims"])
    model = SurfR(SurfRConfig(**cfg))
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


def example_inputs(model: SurfR, num_points: int = 2000, num_queries: int = 500, seed: int = 0):
    """Random model-frame cloud and queries with their in-cell kNN, as numpy and torch."""
    rng = np.random.default_rng(seed)
    points = rng.uniform(-0.9, 0.9, (num_points, 3)).astype(np.float32)
    queries = rng.uniform(-1.0, 1.0, (num_queries, 3)).astype(np.float32)
    neighbours = InCellKNN(points, k=model.cfg.k, scales=model.cfg.scales).query(queries)
    return points, queries, neighbours


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def export_graphs(model: SurfR, out: Path) -> dict[str, Path]:
    folded = fold_batchnorm(model)
    scales = model.cfg.scales
    points, queries, neighbours = example_inputs(model)
    p_t, q_t = torch.from_numpy(points), torch.from_numpy(queries)
    encoder, decoder = EncoderGraph(folded), DecoderGraph(folded)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"encoder": out / "encoder.onnx", "decoder": out / "decoder.onnx"}
    features = encoder(p_t)
    knn = [t for n in neighbours for t in (torch.from_numpy(n.index), torch.from_numpy(n.weight))]
    point_axes = {name: {0: "P"} for name in encoder_output_names(scales) if "point" in name}
    torch.onnx.export(encoder, (p_t,), paths["encoder"], input_names=["points"],
                      output_names=encoder_output_names(scales), opset_version=OPSET,
                      dynamic_axes={"points": {0: "P"}, **point_axes}, dynamo=False)
    names = decoder_input_names(scales)
    axes = {"queries": {0: "Q"}, "points": {0: "P"}, **point_axes,
            **{n: {0: "Q"} for n in names if n.startswith("knn_")},
            "sdf": {0: "Q"}, "sign_logit": {0: "Q"}}
    torch.onnx.export(decoder, (q_t, p_t, *features, *knn), paths["decoder"], input_names=names,
                      output_names=["sdf", "sign_logit"], opset_version=OPSET,
                      dynamic_axes=axes, dynamo=False)
    for path in paths.values():
        onnx.checker.check_model(onnx.load(path))
    return paths


def last_validation(log_path: Path | None) -> dict | None:
    """The last validation row of the training log beside the checkpoint (val-abc scans,
    near-surface queries; |sdf error| in model-frame units)."""
    if log_path is None or not Path(log_path).exists():
        return None
    rows = [json.loads(line) for line in Path(log_path).read_text().splitlines()]
    rows = [r for r in rows if "val_sign_accuracy" in r]
    return {"set": "val-abc scans, near-surface queries", **rows[-1]} if rows else None


def write_model_card(out: Path, model: SurfR, ckpt: dict, paths: dict[str, Path],
                     extra: dict | None = None) -> Path:
    """model.json: what the graphs are, how they were trained, and their sha256 hashes."""
    state = ckpt.get("state", {})
    card = {
        "name": "surfr",
        "version": f"{datetime.date.today():%Y.%m.%d}-{state.get('samples_seen', 0)}",
        "architecture": model.cfg.to_dict(),
        "parameters": sum(p.numel() for p in model.parameters()),
        "k": model.cfg.k,
        "normalisation": {"centre": "bounding-box centre", "largest_side": MODEL_EXTENT},
        "sdf_sign": "negative inside",
        "opset": OPSET,
        "training": {"samples_seen": state.get("samples_seen"),
                     "minutes": round(state.get("elapsed_s", 0.0) / 60, 1),
                     "config": ckpt.get("train_config")},
        "graphs": {name: {"file": path.name, "sha256": sha256(path)}
                   for name, path in paths.items()},
    }
    card["validation"] = last_validation(ckpt.get("log_path"))
    card.update(extra or {})
    path = out / "model.json"
    path.write_text(json.dumps(card, indent=1))
    return path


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
    paths = export_graphs(model, args.out)
    paths[INT8_GRAPH] = quantize_decoder(paths["decoder"], args.out / INT8_FILE)
    extra = json.loads(args.validation.read_text()) if args.validation else None
    card = write_model_card(args.out, model, ckpt, paths, extra)
    log.info("wrote %s, %s and %s", paths["encoder"], paths["decoder"], card)


if __name__ == "__main__":
    main()
