"""The SurfR network (paper §3, §4.2), readable in one file.

Shapes use B (clouds in a batch), P (points per cloud), Q (queries per cloud), K (neighbours) and
s (a scale). All coordinates are in the model frame of ``surfr.core.features``. Cell coordinates come
from ``surfr.core.features`` too, so serving assembles exactly the features the network was trained on.

The forward pass is split in two halves that the ONNX export wraps one to one:
``SurfR.encode`` (once per cloud: per-point and per-cell features at each scale) and
``SurfR.decode`` (per query: lazy feature sampling, cross-scale attention, SDF head).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from surfr.core.contract import K, SCALES, SIGN_TEMPERATURE
from surfr.core.features import MODEL_EXTENT, cell_index, cell_local, flat_cell_id


@dataclass
class SurfRConfig:
    scales: tuple[int, ...] = SCALES
    k: int = K
    point_dim: int = 64            # F1: per-point feature size
    cell_dim: int = 128            # F2: per-cell feature size
    feature_transform: bool = False # per-cell PointNet feature T-Net after the local encoder
    ffn_dim: int = 512             # cross-scale attention feed-forward width
    head_dims: tuple[int, ...] = (512, 256, 128, 64)  # 4 hidden layers + output = 5 layers
    tile_rank: int = 0             # rank of the tile context's deltas (training.tile_context; 0: none)

    @property
    def query_dim(self) -> int:
        """198 = T_s(q) (3) + cell feature + InterpNN feature + mean relative position (3)."""
        return 3 + self.cell_dim + self.point_dim + 3

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict) -> "SurfRConfig":
        """The config of ``to_dict`` (as a checkpoint or JSON stores it: tuples as lists)."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})


GEMM_ALIGN = 8
"""MKL's float32 GEMM on AVX2 runs at ~55 GFLOP/s a core when the output's row length is not a
multiple of 8 floats, ~85 when it is (the 198- and 594-wide outputs of the attention and the
head; docs/design.md, *Training*)."""


def _aligned(n: int) -> int:
    return -(-n // GEMM_ALIGN) * GEMM_ALIGN


class _AlignedLinearFunction(torch.autograd.Function):
    """x [M, I] @ W[O, I]ᵀ + b with every GEMM's output rows padded to a multiple of
    ``GEMM_ALIGN`` (zero rows or columns of W, sliced off after): the same sums, faster."""

    @staticmethod
    @torch.amp.custom_fwd(device_type="cpu")
    def forward(ctx, x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
        out_features, in_features = weight.shape
        ctx.leading_shape = x.shape[:-1]
        x = x.reshape(-1, in_features)
        ctx.save_for_backward(x, weight)
        padded = _aligned(out_features) - out_features
        if padded == 0:
            out = F.linear(x, weight, bias)
        else:
            out = F.linear(x, F.pad(weight, (0, 0, 0, padded)), F.pad(bias, (0, padded)))[
                :, :out_features]
        if len(ctx.leading_shape) == 1:
            return out  # not a view: the ReLU after it may work in place
        return out.view(*ctx.leading_shape, out_features)

    @staticmethod
    @torch.amp.custom_bwd(device_type="cpu")
    def backward(ctx, grad: torch.Tensor):
        x, weight = ctx.saved_tensors
        out_features, in_features = weight.shape
        grad = grad.reshape(-1, out_features)
        grad_x = grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            padded = _aligned(in_features) - in_features
            grad_x = torch.mm(grad, F.pad(weight, (0, padded)).to(grad.dtype))[
                :, :in_features].view(*ctx.leading_shape, in_features)
        if ctx.needs_input_grad[1]:
            x = x.to(grad.dtype)
            # the orientation whose output rows are aligned; neither: the longer rows
            rows_of_o = out_features % GEMM_ALIGN == 0 or (
                in_features % GEMM_ALIGN != 0 and out_features > in_features)
            if rows_of_o:
                grad_weight = torch.mm(x.t(), grad).t()  # [I, O], rows of length O
            else:
                grad_weight = torch.mm(grad.t(), x)      # [O, I], rows of length I
            grad_weight = grad_weight.to(weight.dtype)
        if ctx.needs_input_grad[2]:
            grad_bias = grad.sum(0).to(weight.dtype)
        return grad_x, grad_weight, grad_bias


class AlignedLinear(nn.Linear):
    """``nn.Linear`` (same parameters, same checkpoints) whose GEMMs run on aligned rows;
    exported and traced graphs get ``nn.Linear``'s own (the engine has its own kernels)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.bias is None or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
            return super().forward(x)
        return _AlignedLinearFunction.apply(x, self.weight, self.bias)


def mlp(dims: list[int], final_activation: bool = True) -> nn.Sequential:
    """Linear layers with BatchNorm+ReLU after each hidden layer (and the last, if asked)."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(AlignedLinear(a, b))
        if i < len(dims) - 2 or final_activation:
            layers += [nn.BatchNorm1d(b), nn.ReLU(inplace=True)]  # BN's backward keeps its input
    return nn.Sequential(*layers)


class _CellMax(torch.autograd.Function):
    """scatter_reduce amax with a backward that sends the gradient to the maxima through one
    gather and a mask, instead of autograd's tie counting (three scatters). Ties only happen
    at 0, where the ReLU before the max passes no gradient anyway."""

    @staticmethod
    def forward(ctx, features: torch.Tensor, cell: torch.Tensor, num_cells: int) -> torch.Tensor:
        out = features.new_zeros(num_cells, features.shape[1])
        out = out.scatter_reduce(0, cell[:, None].expand_as(features), features, "amax",
                                 include_self=True)
        ctx.save_for_backward(features, cell, out)
        return out

    @staticmethod
    def backward(ctx, grad_out: torch.Tensor):
        features, cell, out = ctx.saved_tensors
        is_max = features == out.index_select(0, cell)
        return torch.where(is_max, grad_out.index_select(0, cell), 0.0), None, None


def cell_max(features: torch.Tensor, cell: torch.Tensor, num_cells: int) -> torch.Tensor:
    """Channel-wise max of non-negative ``features`` [N, C] per cell id [N]; empty cells give 0.

    ``include_self`` on zeros is exact after a ReLU. Training only: the encoder graph leaves the
    max to the engine (``surfr.model.encoding``).
    """
    return _CellMax.apply(features, cell, num_cells)


class FeatureTransform(nn.Module):
    """PointNet's feature T-Net, per cell: pool the cell's point features, predict a C×C matrix
    (identity + learned residual, initialised at identity) and apply it to each point's feature."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim
        self.point_mlp = mlp([dim, 128])
        self.cell_mlp = mlp([128, 128])
        self.out = nn.Linear(128, dim * dim)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, features: torch.Tensor, cell: torch.Tensor, num_cells: int) -> torch.Tensor:
        pooled = cell_max(self.point_mlp(features), cell, num_cells)
        matrix = self.out(self.cell_mlp(pooled)).view(num_cells, self.dim, self.dim)
        residual = torch.bmm(features[:, None, :], matrix[cell]).squeeze(1)
        return features + residual


class ScaleEncoder(nn.Module):
    """e^l_s then e^c_s at one scale: per-point features [N, F1] and per-cell features [cells, F2]."""

    def __init__(self, cfg: SurfRConfig):
        super().__init__()
        self.local = mlp([3, cfg.point_dim, cfg.point_dim])
        self.transform = FeatureTransform(cfg.point_dim) if cfg.feature_transform else None
        self.cell = mlp([cfg.point_dim, cfg.cell_dim, cfg.cell_dim, cfg.cell_dim])

    def forward(self, local_coords: torch.Tensor, cell: torch.Tensor, num_cells: int):
        point_features = self.local(local_coords)
        if self.transform is not None:
            point_features = self.transform(point_features, cell, num_cells)
        cell_features = cell_max(self.cell(point_features), cell, num_cells)
        return point_features, cell_features


class CrossScaleAttention(nn.Module):
    """One post-norm transformer encoder layer with one head over the S scale tokens of a query.

    Hand-written (same algebra as ``nn.TransformerEncoderLayer``, no dropout). The decoder graph
    has its own exact rewrite of this layer (``export.wrappers``: per-cell projections, fused
    value·output projection), so this form is chosen for training speed: batched matmuls.
    """

    def __init__(self, dim: int, ffn_dim: int):
        super().__init__()
        self.qkv = AlignedLinear(dim, 3 * dim)
        self.proj = AlignedLinear(dim, dim)
        self.norm1 = nn.LayerNorm(dim)
        self.ffn = nn.Sequential(AlignedLinear(dim, ffn_dim), nn.ReLU(),
                                 AlignedLinear(ffn_dim, dim))
        self.norm2 = nn.LayerNorm(dim)
        self.scale = 1.0 / math.sqrt(dim)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [N, S, D] → [N, S, D]."""
        q, k, v = self.qkv(tokens).chunk(3, dim=-1)
        scores = torch.matmul(q, k.transpose(1, 2)) * self.scale                  # [N, S, S]
        mixed = torch.matmul(torch.softmax(scores, dim=-1), v)                    # [N, S, D]
        x = self.norm1(tokens + self.proj(mixed))
        return self.norm2(x + self.ffn(x))


class SurfR(nn.Module):
    def __init__(self, cfg: SurfRConfig | None = None):
        super().__init__()
        self.cfg = cfg or SurfRConfig()
        self.encoders = nn.ModuleList(ScaleEncoder(self.cfg) for _ in self.cfg.scales)
        self.attention = CrossScaleAttention(self.cfg.query_dim, self.cfg.ffn_dim)
        dims = [len(self.cfg.scales) * self.cfg.query_dim, *self.cfg.head_dims, 2]
        self.head = mlp(dims, final_activation=False)
        if self.cfg.tile_rank:
            from training.tile_context import add_tile_context
            add_tile_context(self, self.cfg.tile_rank)

    def encode(self, points: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """points [B, P, 3] → per scale (point features [B, P, F1], cell features [B, s³, F2])."""
        b, p, _ = points.shape
        flat = points.reshape(b * p, 3)
        batch = torch.arange(b, device=points.device).repeat_interleave(p)
        out = []
        for s, encoder in zip(self.cfg.scales, self.encoders):
            cell = cell_index(flat, s)
            cell_id = flat_cell_id(cell, s).long() + batch * s ** 3
            point_features, cell_features = encoder(cell_local(flat, s, cell), cell_id, b * s ** 3)
            out.append((point_features.view(b, p, -1), cell_features.view(b, s ** 3, -1)))
        return out

    def decode(self, queries: torch.Tensor, points: torch.Tensor,
               encoding: list[tuple[torch.Tensor, torch.Tensor]],
               knn_index: list[torch.Tensor], knn_weight: list[torch.Tensor]):
        """Signed distance and sign logit of queries [B, Q, 3] → ([B, Q], [B, Q]).

        ``knn_index[i]``/``knn_weight[i]`` [B, Q, K] are the in-cell neighbours at scale i from
        ``surfr.core.features.InCellKNN`` (indices into each cloud's own points).
        """
        b, q, _ = queries.shape
        p = points.shape[1]
        flat_q = queries.reshape(b * q, 3)
        flat_p = points.reshape(b * p, 3)
        batch = torch.arange(b, device=queries.device).repeat_interleave(q)
        tokens = []
        for s, (point_features, cell_features), index, weight in zip(
                self.cfg.scales, encoding, knn_index, knn_weight):
            cell = cell_index(flat_q, s)
            cell_id = flat_cell_id(cell, s).long() + batch * s ** 3
            # index_select, not [] indexing: its backward is index_add_, far cheaper on CPU
            cell_feature = cell_features.reshape(b * s ** 3, -1).index_select(0, cell_id)
            neighbour = (index + (torch.arange(b, device=index.device) * p)[:, None, None])
            neighbour = neighbour.reshape(b * q * index.shape[-1])
            w = weight.reshape(b * q, 1, -1)
            nn_feature = torch.bmm(w, point_features.reshape(b * p, -1).index_select(
                0, neighbour).view(b * q, -1, point_features.shape[-1])).squeeze(1)
            offsets = flat_p.index_select(0, neighbour).view(b * q, -1, 3) - flat_q[:, None, :]
            nn_offset = s * torch.bmm(w, offsets).squeeze(1)
            tokens.append(torch.cat([cell_local(flat_q, s, cell), cell_feature, nn_feature,
                                     nn_offset], dim=1))
        fused = self.attention(torch.stack(tokens, dim=1))
        out = self.head(fused.reshape(b * q, -1))
        sign_logit, magnitude = out[:, 0], out[:, 1].abs()
        sdf = torch.where(sign_logit >= 0, magnitude, -magnitude)
        return sdf.view(b, q), sign_logit.view(b, q), magnitude.view(b, q)

    def forward(self, points, queries, knn_index, knn_weight):
        return self.decode(queries, points, self.encode(points), knn_index, knn_weight)


def load_checkpoint(path: str | Path) -> tuple[SurfR, dict]:
    """The trained network of a checkpoint (eval mode), built from the checkpoint's own config,
    and the checkpoint's contents (``state`` holds ``samples_seen``)."""
    ckpt = torch.load(path, weights_only=False, map_location="cpu")
    model = SurfR(SurfRConfig.from_dict(ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    return model.eval(), ckpt


@dataclass
class LossWeights:
    magnitude: float = 5.0
    sign: float = 2.0
    regulariser: float = 1e-6
    expected: float = 0.0   # L1 on the expected SDF m·tanh(l/2) (not the paper's; 0: off)
    unscanned: float = 1.0  # per-query weight over unscanned surface (unscanned_query_weight)


SCANNED_RADIUS = 0.025
"""Unit frame (largest side 1): a query is over scanned surface when a point of the cloud lies
within this of it; the validation scans space their points 0.01–0.02 apart (training.fit_gap)."""
NEAR_SURFACE = 0.03
"""Unit frame: the |SDF| under which a query counts as near the surface."""


def unscanned_query_weight(points: torch.Tensor, queries: torch.Tensor,
                           nearest_index: torch.Tensor, sdf_true: torch.Tensor,
                           weight: float) -> torch.Tensor:
    """Loss weights [B, Q]: ``weight`` for the queries near the true surface with no point of
    the cloud within ``SCANNED_RADIUS`` (surface that no view reached, a bore's wall or a fold's
    far side, where the trained network's sign errors gather: training.fit_gap), 1 elsewhere.

    Model frame in: ``points`` [B, P, 3], ``queries`` [B, Q, 3], ``sdf_true`` [B, Q];
    ``nearest_index`` [B, Q] each query's nearest point (the first neighbour at scale 1, whose
    one cell holds the whole cloud)."""
    nearest = torch.gather(points, 1, nearest_index.long()[..., None].expand(-1, -1, 3))
    gap = (queries - nearest).norm(dim=-1) / MODEL_EXTENT
    unscanned = (gap > SCANNED_RADIUS) & (sdf_true.abs() / MODEL_EXTENT < NEAR_SURFACE)
    return torch.where(unscanned, torch.full_like(gap, weight), torch.ones_like(gap))


def surfr_loss(model: SurfR, sign_logit: torch.Tensor, magnitude: torch.Tensor,
               sdf_true: torch.Tensor, query_weight: torch.Tensor | None = None,
               weights: LossWeights = LossWeights()) -> tuple[torch.Tensor, dict[str, float]]:
    """Paper §3.6: λ_mag·|tanh(m) − tanh|d|| + λ_sgn·BCE(l, d > 0) + λ_reg·L1(head weights),
    plus λ_exp·|tanh(m·tanh(l/2)) − tanh(d)| when ``weights.expected`` > 0.

    The last term is ours: the paper's magnitude alone learns the typical |d| where the
    surface's place is uncertain, so it stays ~0.4 of a 128-voxel where the sign flips and the
    SDF jumps there; an L1 on the expected SDF (the field ``surfr.core.contract.served_sdf``
    meshes, without its floor) asks for a signed field that crosses 0 continuously.
    Per-query terms are averaged (optionally weighted by ``query_weight``). Sign convention:
    negative inside, so the logit predicts "outside".
    """
    mag = (torch.tanh(magnitude) - torch.tanh(sdf_true.abs())).abs()
    sgn = F.binary_cross_entropy_with_logits(sign_logit, (sdf_true > 0).float(), reduction="none")
    expected_sdf = magnitude * torch.tanh(sign_logit / SIGN_TEMPERATURE)
    exp = (torch.tanh(expected_sdf) - torch.tanh(sdf_true)).abs()
    if query_weight is None:
        query_weight = torch.ones_like(mag)
    norm = query_weight.sum()
    mag, sgn, exp = ((term * query_weight).sum() / norm for term in (mag, sgn, exp))
    reg = sum(m.weight.abs().sum() for m in model.head if isinstance(m, nn.Linear))
    total = weights.magnitude * mag + weights.sign * sgn + weights.regulariser * reg
    if weights.expected > 0:
        total = total + weights.expected * exp
    return total, {"loss": total.item(), "magnitude": mag.item(), "sign": sgn.item(),
                   "expected": exp.item()}
