"""One small module per ONNX graph around the trained SurfR, with a plain tensor interface.

As segment-anything does for its image encoder and mask decoder: no control flow, no batch
dimension, the inputs and outputs of ``surfr.core.contract``, BatchNorm folded into the preceding
Linear. The split moves exact algebra out of the per-query path (docs/design.md, *The export
contract*):

- the per-cell max is not in a graph: the encoder graph is per point, so the engine can run it
  on chunks of points and take the max per occupied cell itself;
- the cell feature's share of the token projections (q, k, v) depends on the cell alone: the
  cells graph computes it once per occupied cell, the decoder gathers it;
- the attention's value and output projections are fused (``proj(Σ a·v) = Σ a·(P·W_v)·t + …``,
  exact since the attention weights sum to 1).
"""
from __future__ import annotations

import copy

import torch
import torch.nn as nn
from torch.nn.utils.fusion import fuse_linear_bn_eval

from surfr.core.features import cell_index, cell_local, flat_cell_id
from training.model import CrossScaleAttention, SurfR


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


def check_exportable(model: SurfR) -> None:
    """ValueError for a configuration the per-point encoder graph cannot express."""
    if model.cfg.feature_transform:
        raise ValueError("feature_transform pools per cell inside the point features, so the "
                         "encoder cannot run per point (chunked); export a model trained "
                         "without it")


class EncoderGraph(nn.Module):
    """points [P, 3] → per scale: point_features_s [P, 64], cell_point_features_s [P, 128] (the
    per-point input of the cell max, ReLU outputs ≥ 0)."""

    def __init__(self, model: SurfR):
        super().__init__()
        check_exportable(model)
        self.model = model

    def forward(self, points: torch.Tensor):
        outputs = []
        for s, encoder in zip(self.model.cfg.scales, self.model.encoders):
            cell = cell_index(points, s)
            point_features = encoder.local(cell_local(points, s, cell))
            outputs += [point_features, encoder.cell(point_features)]
        return tuple(outputs)


class FusedTokenProjection(nn.Module):
    """The attention's q, k and fused value·output projections of a token, split into the part
    from the cell feature (``cell_weight``, no bias: zero for an empty cell) and the rest.

    Token layout (``training.model.SurfR.decode``): [T_s(q) (3), cell feature (cell_dim),
    InterpNN feature (point_dim), mean offset (3)].
    """

    def __init__(self, attention: CrossScaleAttention, cell_dim: int):
        super().__init__()
        dim = attention.proj.in_features
        weight = attention.qkv.weight.detach().double()
        bias = attention.qkv.bias.detach().double()
        proj_weight = attention.proj.weight.detach().double()
        proj_bias = attention.proj.bias.detach().double()
        value_out = proj_weight @ weight[2 * dim:]
        value_out_bias = proj_weight @ bias[2 * dim:] + proj_bias
        fused = torch.cat([weight[:2 * dim], value_out])
        fused_bias = torch.cat([bias[:2 * dim], value_out_bias])
        cell = slice(3, 3 + cell_dim)
        rest = torch.cat([torch.arange(0, 3), torch.arange(3 + cell_dim, dim)])
        self.cell_weight = nn.Parameter(fused[:, cell].float().contiguous(), requires_grad=False)
        self.rest = nn.Linear(len(rest), 3 * dim)
        with torch.no_grad():
            self.rest.weight.copy_(fused[:, rest].float())
            self.rest.bias.copy_(fused_bias.float())
        self.dim = dim


class CellGraph(nn.Module):
    """Per scale cell_features_s [C, 128] → cell_projections_s [C, 594]: the cell share of the
    token projections, once per occupied cell."""

    def __init__(self, model: SurfR):
        super().__init__()
        self.projection = FusedTokenProjection(model.attention, model.cfg.cell_dim)

    def forward(self, *cell_features: torch.Tensor):
        return tuple(features @ self.projection.cell_weight.t() for features in cell_features)


class DecoderGraph(nn.Module):
    """queries [Q, 3], points [P, 3], per scale point_features_s, cell_rows_s, cell_features_s,
    cell_projections_s, then per scale knn_index_s [Q, K], knn_weight_s [Q, K] → sdf [Q],
    sign_logit [Q] (model frame): ``SurfR.decode`` with the cell projections gathered and the
    value and output projections fused."""

    def __init__(self, model: SurfR):
        super().__init__()
        self.model = model
        self.projection = FusedTokenProjection(model.attention, model.cfg.cell_dim)
        self.scale = model.attention.scale

    def forward(self, queries: torch.Tensor, points: torch.Tensor, *rest: torch.Tensor):
        scales = self.model.cfg.scales
        per_scale, knn = rest[:4 * len(scales)], rest[4 * len(scales):]
        tokens, projected = [], []
        for i, s in enumerate(scales):
            point_features, rows, cell_features, cell_projections = per_scale[4 * i:4 * i + 4]
            index, weight = knn[2 * i], knn[2 * i + 1]
            cell = cell_index(queries, s)
            row = rows[flat_cell_id(cell, s).long()]
            neighbour = index.reshape(-1)
            w = weight[:, :, None]
            k = index.shape[1]
            nn_feature = (point_features[neighbour].view(-1, k, point_features.shape[-1])
                          * w).sum(1)
            offsets = points[neighbour].view(-1, k, 3) - queries[:, None, :]
            nn_offset = s * (offsets * w).sum(1)
            local = cell_local(queries, s, cell)
            tokens.append(torch.cat([local, cell_features[row], nn_feature, nn_offset], dim=1))
            projected.append(self.projection.rest(torch.cat([local, nn_feature, nn_offset], dim=1))
                             + cell_projections[row])
        tokens_t, projected_t = torch.stack(tokens, dim=1), torch.stack(projected, dim=1)
        q, k, value_out = projected_t.chunk(3, dim=-1)
        scores = (q[:, :, None, :] * k[:, None, :, :]).sum(-1) * self.scale
        mixed = (torch.softmax(scores, dim=-1)[..., None] * value_out[:, None, :, :]).sum(2)
        attention = self.model.attention
        x = attention.norm1(tokens_t + mixed)
        fused = attention.norm2(x + attention.ffn(x))
        out = self.model.head(fused.flatten(1))
        sign_logit, magnitude = out[:, 0], out[:, 1].abs()
        return torch.where(sign_logit >= 0, magnitude, -magnitude), sign_logit
