"""One small module per ONNX graph around the trained SurfR, with a plain tensor interface.

As segment-anything does for its image encoder and mask decoder: no control flow, no batch
dimension, the inputs and outputs of DESIGN.md §4, BatchNorm folded into the preceding Linear.
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
from torch.nn.utils.fusion import fuse_linear_bn_eval

from training.model import SurfR


def fold_batchnorm(model: SurfR) -> SurfR:
    """An eval-mode copy of ``model`` with every Linear→BatchNorm1d pair fused into one Linear."""
    model = copy.deepcopy(model).eval()
    for parent in list(model.modules()):
        for name, child in list(parent.named_children()):
            if not isinstance(child, nn.Sequential):
                continue
            layers = list(child)
            fused: list[nn.Module] = []
            for layer in layers:
                if isinstance(layer, nn.BatchNorm1d) and fused and isinstance(fused[-1], nn.Linear):
                    fused[-1] = fuse_linear_bn_eval(fused[-1], layer)
                else:
                    fused.append(layer)
            setattr(parent, name, nn.Sequential(*fused))
    return model


def encoder_output_names(scales: tuple[int, ...]) -> list[str]:
    return [name for s in scales for name in (f"point_features_{s}", f"cell_features_{s}")]


def decoder_input_names(scales: tuple[int, ...]) -> list[str]:
    return ["queries", "points", *encoder_output_names(scales),
            *[name for s in scales for name in (f"knn_index_{s}", f"knn_weight_{s}")]]


class EncoderGraph(nn.Module):
    """points [P, 3] → per scale: point_features_s [P, 64], cell_features_s [s³, 128]."""

    def __init__(self, model: SurfR):
        super().__init__()
        self.model = model

    def forward(self, points: torch.Tensor):
        return tuple(t[0] for pair in self.model.encode(points[None]) for t in pair)


class DecoderGraph(nn.Module):
    """queries [Q, 3], points [P, 3], the encoder's outputs, per scale knn_index_s [Q, K] and
    knn_weight_s [Q, K] → sdf [Q], sign_logit [Q] (model frame)."""

    def __init__(self, model: SurfR):
        super().__init__()
        self.model = model
        self.num_scales = len(model.cfg.scales)

    def forward(self, queries: torch.Tensor, points: torch.Tensor, *rest: torch.Tensor):
        n = self.num_scales
        features, knn = rest[:2 * n], rest[2 * n:]
        encoding = [(features[2 * i][None], features[2 * i + 1][None]) for i in range(n)]
        sdf, sign_logit, _ = self.model.decode(queries[None], points[None], encoding,
                                               [knn[2 * i][None] for i in range(n)],
                                               [knn[2 * i + 1][None] for i in range(n)])
        return sdf[0], sign_logit[0]
