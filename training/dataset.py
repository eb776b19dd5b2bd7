"""Reads the precomputed shards of ``training.samples`` into memory and serves torch batches."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ARRAYS = ("points", "queries", "sdf", "query_kind", "knn_index", "knn_weight")


@dataclass
class Batch:
    points: torch.Tensor            # [B, P, 3] model frame
    queries: torch.Tensor           # [B, Q, 3]
    sdf: torch.Tensor               # [B, Q] ground truth, negative inside
    query_kind: torch.Tensor        # [B, Q] training.samples.QUERY_*
    knn_index: list[torch.Tensor]   # per scale [B, Q, K] int64
    knn_weight: list[torch.Tensor]  # per scale [B, Q, K]


class ShardSet:
    """All samples of the shards in a folder, held as numpy arrays."""

    def __init__(self, folder: Path, split: str):
        self.folder, self.split = Path(folder), split
        self.paths: list[Path] = []
        self.arrays: dict[str, np.ndarray] = {}
        self.refresh()

    def refresh(self) -> int:
        """Load shards written since the last call (generation may still be running)."""
        new = [p for p in sorted(self.folder.glob(f"{self.split}-?????.npz")) if p not in self.paths]
        for path in new:
            with np.load(path) as shard:
                for key in ARRAYS:
                    parts = [self.arrays[key], shard[key]] if key in self.arrays else [shard[key]]
                    self.arrays[key] = np.concatenate(parts)
            self.paths.append(path)
        if not self.paths:
            raise FileNotFoundError(f"no {self.split} shards in {self.folder}: run "
                                    f"`python -m training.samples --split {self.split} --out {self.folder}`")
        return len(new)

    def __len__(self) -> int:
        return len(self.arrays["points"])

    def batch(self, index: np.ndarray) -> Batch:
        a = {key: torch.from_numpy(self.arrays[key][index]) for key in ARRAYS}
        knn_index = a["knn_index"].long()
        return Batch(points=a["points"], queries=a["queries"], sdf=a["sdf"],
                     query_kind=a["query_kind"],
                     knn_index=[knn_index[:, s] for s in range(knn_index.shape[1])],
                     knn_weight=[a["knn_weight"][:, s] for s in range(knn_index.shape[1])])
