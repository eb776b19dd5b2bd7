"""Train SurfR on precomputed shards, within a wall-clock budget, resumable.

    python -m training.train --data data/train-mix,data/train-csg --out runs/v2 --minutes 150 \
        --init-from model_artifacts/training/checkpoint.pt

The learning rate warms up over ``warmup_steps`` and then follows a cosine from ``lr`` to
``min_lr`` over the training-time budget (time, not epochs, is what a CPU session has). A run
resumes from ``out/checkpoint.pt`` when it exists: the network is rebuilt from the checkpoint's
own config (as nanoGPT does), whatever the command line says. ``--init-from`` warm-starts the
weights of a new run from another checkpoint (its network config is forced too), with a fresh
optimizer and schedule; its samples seen carry over into the total. Every ``val_every_s``
seconds ``training.validation`` runs (sign accuracy at fixed offsets, mesh CD at 64, handles
on shapes of known genus), the latest state goes to ``checkpoint.pt``, the best one
(``training.validation.is_better``) to ``best.pt``, and
the curves are redrawn. With ``ema_decay`` > 0 an exponential moving average of the weights
(``torch.optim.swa_utils.AveragedModel``, buffers averaged too) is what validation scores and what
a checkpoint's ``model`` holds; the raw weights the optimizer steps go to ``train_weights`` for
the resume.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import os
import queue
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from training import allocator, parallel
from training.curves import plot_curves
from training.dataset import Batch, ShardSet
from training.distil import Teacher
from training.model import LossWeights, SurfR, SurfRConfig, surfr_loss, unscanned_query_weight
from training.samples import DEFAULT_VAL_MESHES
from training.scene_mesh_validation import build_scene_checks, scene_figures
from training.tile_context import (freeze_shared, has_tile_context, keep_shared_norms_frozen,
                                   set_tile_context)
from training.validation import build_validation, is_better, validate

log = logging.getLogger("surfr.train")


@dataclass
class TrainConfig:
    data: str = "data/train-mix"      # comma-separated shard folders
    data_weights: str = ""            # comma-separated draw weight per folder (empty: all 1)
    val_meshes: str = str(DEFAULT_VAL_MESHES)
    out: str = "runs/v2"
    init_from: str = ""               # checkpoint to warm-start the weights from
    minutes: float = 150.0            # training-time budget of the schedule (across resumes)
    batch_size: int = 16
    lr: float = 5e-4
    min_lr: float = 2e-5
    warmup_steps: int = 100
    bf16: bool = True                 # autocast matmuls to bfloat16 (AMX on this CPU)
    compile: bool = False             # torch.compile (inductor); dynamic shapes gave NaN losses (docs/design.md)
    augment: bool = True              # random cube symmetries (training.dataset)
    threads: int = 2
    processes: int = 2                # data-parallel processes (training.parallel), threads split
    seed: int = 0
    val_every_s: float = 600.0
    refresh_every_s: float = 120.0    # pick up shards that generation wrote meanwhile
    ema_decay: float = 0.0            # per-step weight EMA, validated and shipped (0: off)
    distil_from: str = ""             # checkpoint whose answers object batches keep (training.distil)
    distil_weight: float = 1.0
    scene_validation: bool = True     # scene crops and a scene mesh (training.scene_mesh_validation)
    freeze_norm: bool = False         # BatchNorm keeps the checkpoint's statistics (freeze_batch_norm)
    tile_only: bool = False           # train the tile context alone on scene crops (training.tile_context)
    upright_scenes: bool = False      # scene crops keep +z up: 8 of the 48 symmetries (training.dataset)
    model: SurfRConfig = field(default_factory=SurfRConfig)
    loss: LossWeights = field(default_factory=LossWeights)


def learning_rate(cfg: TrainConfig, elapsed_s: float, steps: int) -> float:
    warmup = min(1.0, (steps + 1) / max(1, cfg.warmup_steps))
    progress = min(1.0, elapsed_s / (cfg.minutes * 60.0))
    return warmup * (cfg.min_lr + 0.5 * (cfg.lr - cfg.min_lr) * (1.0 + math.cos(math.pi * progress)))


def save_checkpoint(path: Path, model: SurfR, optimizer, state: dict, cfg: TrainConfig,
                    ema: AveragedModel | None = None) -> None:
    """``model`` holds the weights to use (the EMA when there is one), ``train_weights`` the
    optimizer's own when they differ."""
    tmp = path.with_suffix(".tmp")
    contents = {"model": (ema.module if ema is not None else model).state_dict(),
                "optimizer": optimizer.state_dict(), "state": state,
                "train_config": asdict(cfg), "model_config": model.cfg.to_dict()}
    if ema is not None:
        contents["train_weights"] = model.state_dict()
    torch.save(contents, tmp)
    tmp.rename(path)


def weight_average(model: SurfR, decay: float, checkpoint: dict | None) -> AveragedModel | None:
    """The EMA of ``model``'s weights and buffers (None when ``decay`` is 0), continued from a
    resumed checkpoint's ``model`` weights when it has separate ``train_weights``."""
    if decay <= 0:
        return None
    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)
    if checkpoint is not None and "train_weights" in checkpoint:
        ema.module.load_state_dict(checkpoint["model"])
        ema.n_averaged.fill_(1)  # continue averaging instead of copying on the next update
    return ema


class Prefetcher:
    """Assembles batches in a thread so the step never waits for numpy indexing.

    ``batch_size`` samples per batch (a process's share of the global batch); ``count_rng``
    (shared by the data-parallel processes) picks each batch's point count."""

    def __init__(self, data: ShardSet, rng: np.random.Generator, batch_size: int,
                 augment: bool, count_rng: np.random.Generator | None = None):
        self.data, self.rng, self.count_rng = data, rng, count_rng
        self.batch_size, self.augment = batch_size, augment
        self.queue: queue.Queue[Batch] = queue.Queue(maxsize=3)
        self.lock = threading.Lock()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        while True:
            with self.lock:
                batch = self.data.sample_batch(self.rng, self.batch_size, self.augment,
                                               self.count_rng)
            self.queue.put(batch)

    def next(self) -> Batch:
        return self.queue.get()

    def refresh(self) -> int:
        with self.lock:
            return self.data.refresh()


def build_model(cfg: TrainConfig, ckpt_path: Path):
    """Model, optimizer, state and the checkpoint it came from (None for a new run): resumed,
    warm-started or new."""
    state = {"samples_seen": 0, "steps": 0, "elapsed_s": 0.0, "best": None}
    checkpoint = None
    if ckpt_path.exists():
        checkpoint = torch.load(ckpt_path, weights_only=False)
        state = checkpoint["state"]
        log.info("resuming at %d samples seen, %.1f min trained", state["samples_seen"],
                 state["elapsed_s"] / 60)
    elif cfg.init_from:
        source = torch.load(cfg.init_from, weights_only=False)
        checkpoint = {"model": source["model"], "model_config": source["model_config"]}
        state["samples_seen"] = state["init_samples"] = source["state"]["samples_seen"]
        log.info("warm start from %s (%d samples seen)", cfg.init_from, state["samples_seen"])
    if checkpoint is not None:
        cfg.model = SurfRConfig.from_dict(checkpoint["model_config"])
    model = SurfR(cfg.model)
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr, fused=True)
    if checkpoint is not None:
        model.load_state_dict(checkpoint.get("train_weights", checkpoint["model"]))
        if "optimizer" in checkpoint:
            optimizer.load_state_dict(checkpoint["optimizer"])
    return model, optimizer, state, checkpoint


def freeze_batch_norm(model: nn.Module) -> None:
    """Put every BatchNorm layer in eval mode: it normalises with the checkpoint's running
    statistics and never updates them, while its scale and shift still train. A warm start on
    a new mix of data (scene crops beside objects) would otherwise move the statistics the
    served network uses towards the mix (the network is sensitive to them: the shipped weights
    with a scene run's statistics lose 0.5 CD on famous), and the teacher of ``distil_from``
    (eval mode) would be matched by a student normalised with batch statistics."""
    for module in model.modules():
        if isinstance(module, nn.modules.batchnorm._BatchNorm):
            module.eval()


def train(cfg: TrainConfig) -> None:
    """Train in this process, or in ``cfg.processes`` data-parallel ones (``training.parallel``:
    each takes an equal share of every batch on ``threads // processes`` threads; rank 0
    validates, logs and saves)."""
    if cfg.processes <= 1:
        train_process(0, cfg)
        return
    if cfg.batch_size % cfg.processes:
        raise ValueError(f"batch size {cfg.batch_size} does not split over {cfg.processes} "
                         "processes")
    rendezvous = Path(cfg.out) / ".rendezvous"
    rendezvous.parent.mkdir(parents=True, exist_ok=True)
    rendezvous.unlink(missing_ok=True)
    if allocator.use_jemalloc_in_children():
        log.info("data-parallel ranks start with %s preloaded", os.environ["LD_PRELOAD"])
    torch.multiprocessing.spawn(train_process, args=(cfg,), nprocs=cfg.processes, join=True)


def train_process(rank: int, cfg: TrainConfig) -> None:
    """One training process: the whole run when ``cfg.processes`` is 1, else rank ``rank``."""
    parallel_run = cfg.processes > 1
    lead = rank == 0
    allocator.tune_glibc_malloc()  # under jemalloc (spawned ranks) this tunes an unused heap
    if parallel_run:
        parallel.die_with_parent()
        logging.basicConfig(level=logging.INFO if lead else logging.WARNING,
                            format="%(asctime)s %(name)s %(message)s")
        parallel.start(rank, cfg.processes, Path(cfg.out) / ".rendezvous")
    torch.set_num_threads(max(1, cfg.threads // cfg.processes))
    torch.manual_seed(cfg.seed)
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpt_path, log_path = out / "checkpoint.pt", out / "train_log.jsonl"
    model, optimizer, state, checkpoint = build_model(cfg, ckpt_path)
    if cfg.freeze_norm:
        freeze_batch_norm(model)
    if cfg.tile_only:
        if not has_tile_context(model):
            raise ValueError("--tile-only trains a tile context: start from a checkpoint with "
                             "one (python -m training.tile_context)")
        log.info("training the tile context alone: %d parameters", freeze_shared(model))
    ema = weight_average(model, cfg.ema_decay, checkpoint) if lead else None
    teacher = Teacher(Path(cfg.distil_from), cfg.distil_weight) if cfg.distil_from else None
    del checkpoint
    if parallel_run:
        parallel.broadcast_parameters(model)
    data = ShardSet([Path(p) for p in cfg.data.split(",")],
                    weights=[float(w) for w in cfg.data_weights.split(",")] if cfg.data_weights else None,
                    upright_scenes=cfg.upright_scenes)
    if cfg.tile_only and len(data.scene_folders) != len(data.folders):
        raise ValueError("--tile-only trains on scene crops alone: every data folder must hold "
                         "scene shards (training.scene_samples)")
    if lead:
        (out / "config.json").write_text(json.dumps(asdict(cfg), indent=1))
        val = build_validation(Path(cfg.val_meshes))
        scene_val = build_scene_checks() if cfg.scene_validation else ()
        log.info("%d training samples (point counts %s), %d validation clouds, %d parameters, "
                 "%d process(es)", len(data), sorted(data.groups), len(val),
                 sum(p.numel() for p in model.parameters()), cfg.processes)
    forward = torch.compile(model, dynamic=True) if cfg.compile else model
    # the scale whose one cell holds the whole cloud: its first neighbour is the nearest point
    global_scale = list(model.cfg.scales).index(1) if 1 in model.cfg.scales else None
    if cfg.loss.unscanned != 1.0 and global_scale is None:
        raise ValueError("--unscanned-weight needs scale 1 among the network's scales")
    share = cfg.batch_size // cfg.processes
    batches = Prefetcher(data, np.random.default_rng([cfg.seed, state["steps"], rank]), share,
                         cfg.augment, np.random.default_rng([cfg.seed, state["steps"], 1 << 20])
                         if parallel_run else None)
    budget_s = cfg.minutes * 60.0
    last_val = last_refresh = time.monotonic()
    running: list[dict[str, float]] = []
    bar = tqdm(total=int(budget_s), initial=int(state["elapsed_s"]), unit="s", desc="training",
               disable=not lead)
    with (log_path.open("a") if lead else open(os.devnull, "w")) as log_file:
        while state["elapsed_s"] < budget_s:
            b = batches.next()
            t0 = time.monotonic()
            lr = learning_rate(cfg, state["elapsed_s"], state["steps"])
            for group in optimizer.param_groups:
                group["lr"] = lr
            set_tile_context(model, b.scene)  # nothing to set without a tile context
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
                _, sign_logit, magnitude = forward(b.points, b.queries, b.knn_index, b.knn_weight)
            query_weight = (unscanned_query_weight(b.points, b.queries,
                                                   b.knn_index[global_scale][..., 0], b.sdf,
                                                   cfg.loss.unscanned)
                            if cfg.loss.unscanned != 1.0 else None)
            loss, parts = surfr_loss(model, sign_logit.float(), magnitude.float(), b.sdf,
                                     query_weight=query_weight, weights=cfg.loss)
            if teacher is not None and not b.scene:
                term, parts["distil"] = teacher.loss(b, sign_logit.float(), magnitude.float(),
                                                     query_weight, cfg.loss)
                loss = loss + term
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if parallel_run:
                parallel.average_gradients(model)
            optimizer.step()
            if ema is not None:
                ema.update_parameters(model)
            dt = time.monotonic() - t0
            validate_now = (state["elapsed_s"] + dt >= budget_s
                            or time.monotonic() - last_val > cfg.val_every_s)
            refresh_now = time.monotonic() - last_refresh > cfg.refresh_every_s
            if parallel_run:  # every process follows rank 0's clock and decisions
                dt, validate_now, refresh_now = parallel.rank_zero_says(dt, validate_now,
                                                                        refresh_now)
            state["elapsed_s"] += dt
            state["steps"] += 1
            state["samples_seen"] += cfg.batch_size
            running.append(parts)
            bar.update(int(state["elapsed_s"]) - bar.n)
            bar.set_postfix(loss=f"{parts['loss']:.3f}", lr=f"{lr:.1e}",
                            samples=state["samples_seen"])
            if state["steps"] % 10 == 0:
                row = {key: float(np.mean([r[key] for r in running if key in r]))
                       for key in set().union(*running)}
                row.update(samples_seen=state["samples_seen"], lr=lr,
                           elapsed_s=round(state["elapsed_s"], 1),
                           samples_per_s=round(cfg.batch_size / dt, 2),
                           points=int(b.points.shape[1]))
                log_file.write(json.dumps(row) + "\n")
                log_file.flush()
                running = []
            if refresh_now:
                last_refresh = time.monotonic()
                if batches.refresh() and lead:
                    log.info("now %d training samples", len(data))
            if validate_now and lead:
                validated = ema.module if ema is not None else model
                set_tile_context(validated, False)  # the objects' figures: the shared context
                figures = validate(validated, val)
                if scene_val:
                    figures.update(scene_figures(validated, scene_val))
                log_file.write(json.dumps({"samples_seen": state["samples_seen"],
                                           "elapsed_s": round(state["elapsed_s"], 1),
                                           **figures}) + "\n")
                log_file.flush()
                log.info("samples %d: sign clean ±0.02 %.3f, mesh CD %.3f (%d failed)",
                         state["samples_seen"], figures["val_sign_clean_0.02"],
                         figures["val_mesh_cd"], figures["val_mesh_failures"])
                if cfg.freeze_norm:  # validation put the model back in training mode
                    freeze_batch_norm(model)
                if cfg.tile_only:
                    keep_shared_norms_frozen(model)
                if is_better(figures, state["best"], cfg.tile_only):
                    state["best"] = {"samples_seen": state["samples_seen"], **figures}
                    save_checkpoint(out / "best.pt", model, optimizer, state, cfg, ema)
                save_checkpoint(ckpt_path, model, optimizer, state, cfg, ema)
                plot_curves(log_path, out / "training_curves.png")
            if validate_now:
                last_val = time.monotonic()
    bar.close()
    if parallel_run:
        parallel.stop()


def main(argv: list[str] | None = None) -> None:
    defaults = TrainConfig()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    for name in ("data", "data_weights", "val_meshes", "out", "init_from", "minutes", "batch_size", "lr",
                 "min_lr", "warmup_steps", "threads", "processes", "seed", "val_every_s",
                 "ema_decay", "distil_from", "distil_weight"):
        value = getattr(defaults, name)
        parser.add_argument("--" + name.replace("_", "-"), type=type(value), default=value)
    parser.add_argument("--no-bf16", action="store_true", help="train in float32")
    parser.add_argument("--compile", action="store_true", help="torch.compile the forward pass")
    parser.add_argument("--no-augment", action="store_true", help="no cube symmetries")
    parser.add_argument("--expected-loss", type=float, default=LossWeights().expected,
                        help="weight of the L1 on the expected SDF (training.model.surfr_loss)")
    parser.add_argument("--unscanned-weight", type=float, default=LossWeights().unscanned,
                        help="loss weight of near-surface queries over unscanned surface "
                             "(training.model.unscanned_query_weight)")
    parser.add_argument("--feature-transform", action="store_true",
                        help="add the per-cell feature T-Net to the local encoders (new runs)")
    parser.add_argument("--no-scene-validation", action="store_true",
                        help="validate on the object shapes alone (no scene crops)")
    parser.add_argument("--tile-only", action="store_true", help="train the tile context "
                        "alone on scene data, the shared weights frozen (training.tile_context)")
    parser.add_argument("--upright-scenes", action="store_true",
                        help="scene crops keep +z up under augmentation (8 symmetries, not 48)")
    parser.add_argument("--freeze-norm", action="store_true",
                        help="BatchNorm keeps the checkpoint's statistics (warm starts on a "
                             "new data mix; training.train.freeze_batch_norm)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    flags = ("no_bf16", "compile", "no_augment", "feature_transform", "expected_loss",
             "unscanned_weight", "no_scene_validation", "freeze_norm", "tile_only",
             "upright_scenes")
    options = {k: v for k, v in vars(args).items() if k not in flags}
    loss = LossWeights(expected=args.expected_loss, unscanned=args.unscanned_weight)
    cfg = TrainConfig(**options, bf16=not args.no_bf16, compile=args.compile,
                      augment=not args.no_augment, loss=loss,
                      scene_validation=not args.no_scene_validation, freeze_norm=args.freeze_norm,
                      tile_only=args.tile_only, upright_scenes=args.upright_scenes,
                      model=SurfRConfig(feature_transform=args.feature_transform))
    if cfg.bf16 and not native_bf16():
        log.warning("this CPU has no AMX or AVX-512 BF16: bf16 autocast is emulated and several "
                    "times slower than float32 here; consider --no-bf16")
    train(cfg)


def native_bf16() -> bool:
    """Whether this CPU multiplies bf16 in hardware (AMX tiles or AVX-512 BF16)."""
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


if __name__ == "__main__":
    main()
