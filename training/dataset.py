"""Reads the precomputed shards of ``training.samples`` into memory and serves augmented batches.

Shards have one point count each; a batch is drawn from the samples of one point count. Every
batch is augmented with random *signed axis permutations* (the 48 symmetries of the cube: axis
swaps and flips). They map each scale's cell grid onto itself and keep distances, so the stored
in-cell kNN indices and InterpNN weights stay exact for the transformed points and queries
(``tests/test_samples.py`` checks this against a fresh kNN): stored samples can be reused over
many epochs without becoming duplicates.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from surfr.core.contract import K, SCALES

ARRAYS = ("points", "queries", "sdf", "query_kind", "knn_index", "knn_weight")

CUBE_SYMMETRIES = np.array([np.eye(3)[list(perm)] * np.array(signs)[:, None]
                            for perm in itertools.permutations(range(3))
                            for signs in itertools.product((1.0, -1.0), repeat=3)],
                           dtype=np.float32)
"""The 48 signed permutation matrices [48, 3, 3]; a row vector x maps to x @ M."""
UPRIGHT_SYMMETRIES = CUBE_SYMMETRIES[(CUBE_SYMMETRIES[:, 2] == [0, 0, 1]).all(axis=1)]
"""The 8 that keep +z up (x and y swapped and flipped): a scene's up stays up."""


@dataclass
class Batch:
    points: torch.Tensor            # [B, P, 3] model frame
    queries: torch.Tensor           # [B, Q, 3]
    sdf: torch.Tensor               # [B, Q] ground truth, negative inside
    query_kind: torch.Tensor        # [B, Q] training.samples.QUERY_*
    knn_index: list[torch.Tensor]   # per scale [B, Q, K] int64
    knn_weight: list[torch.Tensor]  # per scale [B, Q, K]
    scene: bool = False             # drawn from a folder of scene crops (training.scene_samples)


def symmetry_transform(points: np.ndarray, symmetry: np.ndarray) -> np.ndarray:
    """``points`` [B, N, 3] mapped by one cube symmetry per cloud (``symmetry`` [B, 3, 3])."""
    return np.einsum("bnj,bjk->bnk", points, symmetry).astype(np.float32)


class ShardSet:
    """All samples of the shards in one or more folders, grouped by folder and point count.

    ``weights`` (one per folder, default 1) scale how often a folder's samples are drawn: a
    batch comes from a group with odds of its weight times its size, so object and scene data
    can be mixed in a chosen share whatever their sample counts."""

    def __init__(self, folders: list[Path] | Path, split: str = "train",
                 weights: list[float] | None = None, upright_scenes: bool = False):
        self.folders = [Path(f) for f in (folders if isinstance(folders, list) else [folders])]
        self.weights = [1.0] * len(self.folders) if weights is None else [float(w) for w in weights]
        if len(self.weights) != len(self.folders) or min(self.weights) <= 0:
            raise ValueError(f"one positive weight per data folder: {len(self.folders)} folders, "
                             f"weights {self.weights}")
        self.split, self.upright_scenes = split, upright_scenes
        self.paths: list[Path] = []
        self.scene_folders: set[int] = set()  # folders whose shards are scene crops
        self.groups: dict[tuple[int, int], dict[str, np.ndarray]] = {}
        self.refresh()

    def refresh(self) -> int:
        """Load shards written since the last call (generation may still be running)."""
        new = [(index, p) for index, folder in enumerate(self.folders)
               for p in sorted(folder.glob(f"{self.split}-?????.npz")) if p not in self.paths]
        parts: dict[tuple[int, int], dict[str, list[np.ndarray]]] = {}
        for index, path in new:
            with np.load(path) as shard:
                check_shard_contract(path, shard)
                if "scene_seed" in shard:
                    self.scene_folders.add(index)
                group = parts.setdefault((index, int(shard["points"].shape[1])), {})
                for key in ARRAYS:
                    group.setdefault(key, []).append(shard[key])
            self.paths.append(path)
        for count, arrays in parts.items():  # one concatenation per group and refresh
            group = self.groups.setdefault(count, {})
            for key, pieces in arrays.items():
                group[key] = np.concatenate(([group[key]] if key in group else []) + pieces)
        if not self.paths:
            raise FileNotFoundError(
                f"no {self.split} shards in {', '.join(map(str, self.folders))}: run "
                f"`python -m training.samples --out {self.folders[0]}`")
        return len(new)

    def __len__(self) -> int:
        return sum(len(g["points"]) for g in self.groups.values())

    def sample_batch(self, rng: np.random.Generator, batch_size: int,
                     augment: bool = True, count_rng: np.random.Generator | None = None) -> Batch:
        """``batch_size`` random samples of one folder and point count (chosen in proportion to
        the group's size times its folder's weight, with ``count_rng`` when given: data-parallel
        processes share it, so their batches have the same point count and their steps take
        alike), each under a random cube symmetry when ``augment``."""
        keys = sorted(self.groups)
        odds = np.array([self.weights[f] * len(self.groups[(f, c)]["points"]) for f, c in keys],
                        dtype=np.float64)
        chooser = rng if count_rng is None else count_rng
        folder, count = keys[int(chooser.choice(len(keys), p=odds / odds.sum()))]
        group = self.groups[(folder, count)]
        index = np.sort(rng.choice(len(group["points"]), batch_size,
                                   replace=len(group["points"]) < batch_size))
        arrays = {key: group[key][index] for key in ARRAYS}
        if augment:
            upright = self.upright_scenes and folder in self.scene_folders
            symmetries = UPRIGHT_SYMMETRIES if upright else CUBE_SYMMETRIES
            symmetry = symmetries[rng.integers(0, len(symmetries), batch_size)]
            arrays["points"] = symmetry_transform(arrays["points"], symmetry)
            arrays["queries"] = symmetry_transform(arrays["queries"], symmetry)
        batch = to_batch(arrays)
        batch.scene = folder in self.scene_folders
        return batch


def check_shard_contract(path: Path, shard) -> None:
    """Refuse a shard made with other scales or K than the network's contract."""
    if "scales" not in shard or "k" not in shard:
        raise ValueError(f"{path} does not record its scales and K: regenerate it")
    scales, k = tuple(int(s) for s in shard["scales"][0]), int(shard["k"][0])
    if scales != tuple(SCALES) or k != K:
        raise ValueError(f"{path} was made with scales {scales} and K {k}, the network uses "
                         f"{tuple(SCALES)} and K {K}: regenerate it")


def to_batch(arrays: dict[str, np.ndarray]) -> Batch:
    """Torch tensors of one batch of shard arrays (``knn_*`` [B, S, Q, K])."""
    a = {key: torch.from_numpy(np.ascontiguousarray(arrays[key])) for key in ARRAYS}
    knn_index = a["knn_index"].long()
    return Batch(points=a["points"], queries=a["queries"], sdf=a["sdf"],
                 query_kind=a["query_kind"],
                 knn_index=[knn_index[:, s] for s in range(knn_index.shape[1])],
                 knn_weight=[a["knn_weight"][:, s] for s in range(knn_index.shape[1])])
