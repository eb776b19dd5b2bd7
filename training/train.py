"""Train SurfR on precomputed shards, within a wall-clock budget, resumable.

    python -m training.train --data data/train --val data/val --out runs/shipped --minutes 100

The learning rate follows a cosine from ``lr`` to ``min_lr`` over the training time budget (time,
not epochs, is what a CPU session has); resuming continues the same schedule. Every
``val_every_s`` seconds it logs validation sign accuracy and mean |sdf error| on the near-surface
queries of the val-abc scans, checkpoints, and redraws the training curves.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from training.dataset import ShardSet
from training.model import LossWeights, SurfR, SurfRConfig, surfr_loss

log = logging.getLogger("surfr.train")


@dataclass
class TrainConfig:
    data: str = "data/train"
    val: str = "data/val"
    out: str = "runs/shipped"
    minutes: float = 100.0          # total training-time budget of the schedule (across resumes)
    batch_size: int = 16
    lr: float = 7.5e-4
    min_lr: float = 2e-5
    bf16: bool = True               # autocast matmuls to bfloat16 (AMX on this CPU)
    threads: int = 2
    seed: int = 0
    val_every_s: float = 300.0
    refresh_every_s: float = 120.0  # pick up shards that generation wrote meanwhile
    model: SurfRConfig = field(default_factory=SurfRConfig)
    loss: LossWeights = field(default_factory=LossWeights)


def learning_rate(cfg: TrainConfig, elapsed_s: float) -> float:
    progress = min(1.0, elapsed_s / (cfg.minutes * 60.0))
    return cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress))


@torch.no_grad()
def validate(model: SurfR, val: ShardSet, batch_size: int) -> dict[str, float]:
    """Sign accuracy and mean |sdf error| (model-frame units) over the validation queries."""
    model.eval()
    correct = total = 0
    abs_error = 0.0
    for start in range(0, len(val), batch_size):
        b = val.batch(np.arange(start, min(len(val), start + batch_size)))
        sdf, _, _ = model(b.points, b.queries, b.knn_index, b.knn_weight)
        correct += int(((sdf > 0) == (b.sdf > 0)).sum())
        abs_error += float((sdf - b.sdf).abs().sum())
        total += b.sdf.numel()
    model.train()
    return {"val_sign_accuracy": correct / total, "val_abs_sdf_error": abs_error / total}


def plot_curves(log_path: Path, png_path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    rows = [json.loads(line) for line in log_path.read_text().splitlines()]
    train = [r for r in rows if "loss" in r]
    val = [r for r in rows if "val_sign_accuracy" in r]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    ax1.plot([r["samples_seen"] for r in train], [r["loss"] for r in train], lw=0.8)
    ax1.set(xlabel="samples seen", ylabel="training loss", yscale="log", title="loss")
    ax2.plot([r["samples_seen"] for r in val], [r["val_sign_accuracy"] for r in val], "o-",
             color="C1", label="sign accuracy")
    ax2.set(xlabel="samples seen", ylabel="sign accuracy (near-surface, val-abc)")
    twin = ax2.twinx()
    twin.plot([r["samples_seen"] for r in val], [r["val_abs_sdf_error"] for r in val], "s--",
              color="C2", label="|sdf error|")
    twin.set(ylabel="mean |sdf error| (model frame)")
    ax2.set_title("validation")
    fig.legend(loc="lower center", ncol=2)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


def save_checkpoint(path: Path, model: SurfR, optimizer, state: dict, cfg: TrainConfig) -> None:
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "optimizer": optimizer.state_dict(),
                "state": state, "train_config": asdict(cfg),
                "model_config": cfg.model.to_dict()}, tmp)
    tmp.rename(path)


def train(cfg: TrainConfig) -> None:
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = out / "checkpoint.pt", out / "train_log.jsonl"
    model = SurfR(cfg.model)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    state = {"samples_seen": 0, "steps": 0, "elapsed_s": 0.0}
    if ckpt_path.exists():
        ckpt = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        state = ckpt["state"]
        log.info("resumed at %d samples seen, %.1f min trained", state["samples_seen"],
                 state["elapsed_s"] / 60)
    (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
    data, val = ShardSet(Path(cfg.data), "train"), ShardSet(Path(cfg.val), "val")
    log.info("%d training samples, %d validation samples, %d parameters", len(data), len(val),
             sum(p.numel() for p in model.parameters()))
    rng = np.random.default_rng([cfg.seed, state["steps"]])
    order = rng.permutation(len(data))
    cursor = 0
    budget_s = cfg.minutes * 60.0
    last_val = last_refresh = time.monotonic()
    running: list[dict[str, float]] = []
    bar = tqdm(total=int(budget_s), initial=int(state["elapsed_s"]), unit="s", desc="training")
    with log_path.open("a") as log_file:
        while state["elapsed_s"] < budget_s:
            if time.monotonic() - last_refresh > cfg.refresh_every_s:
                last_refresh = time.monotonic()
                if data.refresh():
                    log.info("now %d training samples", len(data))
            if cursor + cfg.batch_size > len(order):
                order, cursor = rng.permutation(len(data)), 0
            t0 = time.monotonic()
            lr = learning_rate(cfg, state["elapsed_s"])
            for group in optimizer.param_groups:
                group["lr"] = lr
            b = data.batch(np.sort(order[cursor:cursor + cfg.batch_size]))
            cursor += cfg.batch_size
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                _, sign_logit, magnitude = model(b.points, b.queries, b.knn_index, b.knn_weight)
            loss, parts = surfr_loss(model, sign_logit.float(), magnitude.float(), b.sdf,
                                     weights=cfg.loss)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            dt = time.monotonic() - t0
            state["elapsed_s"] += dt
            state["steps"] += 1
            state["samples_seen"] += cfg.batch_size
            running.append(parts)
            bar.update(int(state["elapsed_s"]) - bar.n)
            bar.set_postfix(loss=f"{parts['loss']:.3f}", lr=f"{lr:.1e}",
                            samples=state["samples_seen"])
            if state["steps"] % 10 == 0:
                row = {key: float(np.mean([r[key] for r in running])) for key in running[0]}
                row.update(samples_seen=state["samples_seen"], lr=lr,
                           elapsed_s=round(state["elapsed_s"], 1),
                           samples_per_s=round(cfg.batch_size / dt, 2))
                log_file.write(json.dumps(row) + "\n")
                log_file.flush()
                running = []
            done = state["elapsed_s"] >= budget_s
            if done or time.monotonic() - last_val > cfg.val_every_s:
                last_val = time.monotonic()
                figures = validate(model, val, cfg.batch_size)
                log_file.write(json.dumps({"samples_seen": state["samples_seen"],
                                           "elapsed_s": round(state["elapsed_s"], 1),
                                           **figures}) + "\n")
                log_file.flush()
                log.info("samples %d: %s", state["samples_seen"], figures)
                save_checkpoint(ckpt_path, model, optimizer, state, cfg)
                plot_curves(log_path, out / "training_curves.png")
    bar.close()


def main(argv: list[str] | None = None) -> None:
    defaults = TrainConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name in ("data", "val", "out", "minutes", "batch_size", "lr", "min_lr", "threads",
                 "seed", "val_every_s"):
        value = getattr(defaults, name)
        parser.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    parser.add_argument("--no-bf16", action="store_true", help="train in float32")
    parser.add_argument("--feature-transform", action="store_true",
                        help="add the per-cell feature T-Net to the local encoders")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    options = {k: v for k, v in vars(args).items() if k not in ("no_bf16", "feature_transform")}
    cfg = TrainConfig(**options, bf16=not args.no_bf16,
                      model=SurfRConfig(feature_transform=args.feature_transform))
    train(cfg)


if __name__ == "__main__":
    main()
