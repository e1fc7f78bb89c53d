"""Contextual Clustering (CoC, Ma et al. 2023) as used by VRCoC and VRCoC-FPN.

A feature map is a set of points. Each region of the map proposes `proposals x proposals` centres
(average pooling); every point joins its most similar centre (cosine similarity, sigmoid-scaled);
a cluster's points are aggregated into one feature (paper eq. 1) and dispatched back to its points
(eq. 2), independently per head (eq. 3). Aggregation and dispatch are matmuls (`s^T @ points`,
`s @ cluster outputs`): the same maths as the paper's sums, and fast.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from training.model.config import MlpActivation


def adaptive_pool_matrix(in_size: int, out_size: int, *, dtype: torch.dtype, device: torch.device) -> Tensor:
    """(out_size, in_size) rows averaging adaptive_avg_pool1d's windows [floor(i n / m), ceil((i + 1) n / m)).

    As a matrix the pooling is valid for every size (10x10 regions with 2x2 proposals included, where
    window counts do not divide) and exports as MatMul, unlike uneven AdaptiveAvgPool.
    """
    window = torch.arange(out_size, device=device).unsqueeze(1)
    starts = window * in_size // out_size
    ends = ((window + 1) * in_size + out_size - 1) // out_size
    positions = torch.arange(in_size, device=device).unsqueeze(0)
    inside = ((positions >= starts) & (positions < ends)).to(dtype)
    return inside / inside.sum(dim=1, keepdim=True)


def region_centre_matrix(
    height: int, width: int, proposals: int, *, dtype: torch.dtype, device: torch.device
) -> Tensor:
    """(proposals^2, height * width): centre m of a region = this row m @ the region's points (row-major)."""
    rows = adaptive_pool_matrix(height, proposals, dtype=dtype, device=device)
    cols = adaptive_pool_matrix(width, proposals, dtype=dtype, device=device)
    return (rows[:, None, :, None] * cols[None, :, None, :]).reshape(proposals * proposals, height * width)


def hard_assign(similarity: Tensor) -> Tensor:
    """Keep each point's similarity to its most similar centre only (over the last axis), zero
    elsewhere (argmax compared with the centre indices: exactly one centre per point even on ties,
    and an ONNX graph without a map-sized constant, which a scatter into ``zeros_like`` folds into
    the file)."""
    best = similarity.argmax(dim=-1, keepdim=True)
    centres = torch.arange(similarity.shape[-1], device=similarity.device)
    return similarity * (best == centres).to(similarity.dtype)


def aggregate_points(similarity: Tensor, points: Tensor, centres: Tensor) -> Tensor:
    """Paper eq. 1 before the value projection: (c_m + sum_i s_i x_i) / (1 + sum_i s_i) per cluster.

    The values are affine in the points (v = W x + b) and eq. 1's weights sum to one, so projecting
    this gives eq. 1 on the values. similarity (R, N, H, M) with s zero outside the cluster, points
    (R, N, C), centres (R, M, C) pooled from the points; returns (R, H, M, C).
    """
    regions, per_region, heads, proposals = similarity.shape
    weights = similarity.reshape(regions, per_region, heads * proposals)
    gathered = (weights.transpose(1, 2) @ points).view(regions, heads, proposals, -1)
    mass = weights.sum(dim=1).view(regions, heads, proposals, 1)
    return (gathered + centres.unsqueeze(1)) / (mass + 1.0)


def dispatch(similarity: Tensor, cluster_outputs: Tensor) -> Tensor:
    """Paper eq. 2: point i receives s_i times its cluster's output, summed over the heads (the
    heads' concatenation followed by a linear layer is this sum). similarity (R, N, H, M),
    cluster_outputs (R, H, M, O); returns (R, N, O)."""
    regions, per_region, heads, proposals = similarity.shape
    weights = similarity.reshape(regions, per_region, heads * proposals)
    return weights @ cluster_outputs.reshape(regions, heads * proposals, -1)


def to_tokens(x: Tensor, fold: int) -> Tensor:
    """(B, C, H, W) -> (B, T, C): points listed region by region (fold x fold regions, row-major),
    row-major inside a region, so each region's points are one contiguous run of T / fold^2."""
    batch, channels, height, width = x.shape
    # A 2-D transpose to channels-last, then whole region rows (W / fold points x C) move: in
    # onnxruntime 2.5 times faster than one 6-D permute that moves single values.
    x = x.view(batch, channels, height * width).transpose(1, 2)
    x = x.reshape(batch, fold, height // fold, fold, width // fold * channels).transpose(2, 3)
    return x.reshape(batch, height * width, channels)


def from_tokens(tokens: Tensor, fold: int, height: int, width: int) -> Tensor:
    """Inverse of `to_tokens`."""
    batch, _, channels = tokens.shape
    x = tokens.reshape(batch, fold, fold, height // fold, width // fold * channels).transpose(2, 3)
    x = x.reshape(batch, height * width, channels).transpose(1, 2)
    # contiguous: a channels-last view would run the eager convolutions after it channels-last, slower
    return x.contiguous().view(batch, channels, height, width)


class TokenGroupNorm(nn.Module):
    """GroupNorm with one group (CoC's norm) on tokens (B, T, C): statistics over all points and
    channels of one sample, affine per channel. Per sample, so batch-independent.

    The affine is never applied to the map: `normalize` gives the normalised tokens and `fold_into`
    moves (gamma, beta) into the linear map that follows. That saves a multiply and an add over the
    map and, unlike layer_norm's own affine (a weight of the map's shape), puts no map-sized
    constant into an ONNX file.
    """

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))

    def normalize(self, x: Tensor) -> Tensor:
        return F.layer_norm(x, x.shape[-2:], eps=self.eps)

    def fold_into(self, weight: Tensor, bias: Tensor) -> tuple[Tensor, Tensor]:
        """(W', b') with W' xhat + b' = W (gamma xhat + beta) + b for a linear map (W, b) after the norm."""
        return weight * self.weight, torch.addmv(bias, weight, self.bias)


class ContextCluster(nn.Module):
    """The clustering token mixer: paper eqs. 1-3 on tokens (B, T, C), T = regions x N points, with
    `centre_pool` (M, N) giving a region's M centres from its N points; `project` is the FF of
    eq. 2 (back to `dim`).

    Computed in point space. Features and values are affine in the points, so centres are pooled
    from the points, cosines are point . (W_h^T centre_h) on C channels, eq. 1 aggregates points and
    the value and output projections act on the few clusters. Only the point norms of the cosine
    need the per-head features: at nano's stride 4 (16 channels, 4 heads of 32) the old
    features-first graph wrote 16 times the block's input per block.
    """

    def __init__(self, dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        # The similarity features (first half) and the values (second half) of every head.
        self.features_and_values = nn.Linear(dim, 2 * heads * head_dim)
        self.project = nn.Linear(heads * head_dim, dim)
        self.alpha = nn.Parameter(torch.ones(1))
        self.beta = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor, centre_pool: Tensor, norm: TokenGroupNorm, scale: Tensor) -> Tensor:
        """Tokens (B, T, C) normalised without affine -> scale * CoC(gamma x + beta), with `norm`'s
        affine (gamma, beta) and the block's layer scale `scale` (C,) folded into the weights.

        Exact: the centres and eq. 1 are weighted means of the points (weights summing to one), so
        the affine passes through them into the features and values projections."""
        batch, tokens, channels = x.shape
        per_region = centre_pool.shape[1]
        heads, head_dim = self.heads, self.head_dim
        regions = batch * (tokens // per_region)
        inner = heads * head_dim
        points = x.reshape(regions, per_region, channels)
        centres = centre_pool @ points  # (R, M, C)
        weight, bias = norm.fold_into(self.features_and_values.weight, self.features_and_values.bias)
        # Slices, not split: one output each, so the exporter folds them into constants.
        weight_f, weight_v = weight[:inner], weight[inner:]
        bias_f, bias_v = bias[:inner], bias[inner:]
        similarity = hard_assign(self.similarity(points, centres, weight_f, bias_f))
        # Eq. 1 on values, eq. 2's FF: cluster (h, m) outputs P_h (W_v,h x_hm + b_v,h), P_h = project's head-h columns.
        head_project = self.project.weight.view(-1, heads, head_dim).permute(1, 2, 0) * scale  # (H, D, O)
        value_to_output = weight_v.view(heads, head_dim, channels).transpose(1, 2) @ head_project  # (H, C, O)
        value_bias = bias_v.view(heads, 1, head_dim) @ head_project  # (H, 1, O)
        cluster_outputs = aggregate_points(similarity, points, centres) @ value_to_output + value_bias
        out = dispatch(similarity, cluster_outputs) + self.project.bias * scale
        return out.view(batch, tokens, -1)

    def similarity(self, points: Tensor, centres: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
        """sigma(alpha * cos(f_i, f_m) + beta) per head for features f = W_h x + b_h (paper, CoC),
        (R, N, H, M) for points (R, N, C) and pooled centres (R, M, C)."""
        regions, per_region, channels = points.shape
        proposals = centres.shape[1]
        heads, head_dim = self.heads, self.head_dim
        head_weight = weight.view(heads, head_dim, channels)
        centre_features = centres.unsqueeze(1) @ head_weight.transpose(1, 2) + bias.view(heads, 1, head_dim)
        eps = 1e-12  # F.normalize's: x / max(|x|, eps)
        # alpha f_i . f_m / |f_m| = x_i . probe_m + offset_m, probe_m = alpha W_h^T f_m / |f_m| (R, H, M, C).
        centre_features = centre_features * (self.alpha / centre_features.norm(dim=-1, keepdim=True).clamp_min(eps))
        probes = (centre_features @ head_weight).reshape(regions, heads * proposals, channels)
        offsets = (centre_features @ bias.view(heads, head_dim, 1)).reshape(regions, 1, heads * proposals)
        dots = torch.baddbmm(offsets, points, probes.transpose(1, 2))  # (R, N, H * M)
        features = F.linear(points.view(regions * per_region, channels), weight, bias)  # 2-D: one Gemm in onnxruntime
        point_norms = features.view(regions, per_region, heads, head_dim).norm(dim=-1)
        # Each head's point norm repeated for its M centres by a 0/1 matmul: onnxruntime broadcasts
        # over an inner axis of size M six times slower.
        spread = torch.eye(heads, dtype=points.dtype, device=points.device).repeat_interleave(proposals, dim=1)
        logits = dots / (point_norms.clamp_min(eps) @ spread) + self.beta
        return torch.sigmoid(logits).view(regions, per_region, heads, proposals)


class QuickGELU(nn.Module):
    """x * sigmoid(1.702 x), GELU's sigmoid approximation: onnxruntime fuses the pattern into one
    QuickGelu node, where exact GELU is one Gelu node of erf."""

    def forward(self, x: Tensor) -> Tensor:
        return x * torch.sigmoid(1.702 * x)


def mlp_activation(kind: MlpActivation) -> nn.Module:
    if kind is MlpActivation.QUICK_GELU:
        return QuickGELU()
    return nn.GELU(approximate="tanh" if kind is MlpActivation.GELU_TANH else "none")


class ContextClusterBlock(nn.Module):
    """x + ls * CoC(GN(x)), then x + ls * MLP(GN(x)), on tokens: one block of a VRCoC stage or FPN level."""

    def __init__(
        self, dim: int, heads: int, head_dim: int, mlp_ratio: int, layer_scale: float,
        activation: MlpActivation = MlpActivation.GELU,
    ) -> None:
        super().__init__()
        self.norm1 = TokenGroupNorm(dim)
        self.cluster = ContextCluster(dim, heads, head_dim)
        self.norm2 = TokenGroupNorm(dim)
        self.mlp = nn.Sequential(
            nn.Linear(dim, dim * mlp_ratio), mlp_activation(activation), nn.Linear(dim * mlp_ratio, dim)
        )
        self.scale1 = nn.Parameter(torch.full((dim,), layer_scale))
        self.scale2 = nn.Parameter(torch.full((dim,), layer_scale))

    def forward(self, x: Tensor, centre_pool: Tensor) -> Tensor:
        # The norms' affines and the layer scales live in the neighbouring linear maps' weights, not
        # on the map: two ops less per branch.
        x = x + self.cluster(self.norm1.normalize(x), centre_pool, self.norm1, self.scale1)
        expand, activation, contract = self.mlp
        # The MLP on a 2-D (B*T, C) view: onnxruntime then runs each Linear as one Gemm, where a 3-D
        # input makes it a Reshape, a Gemm and a Reshape.
        batch, tokens, channels = x.shape
        flat = self.norm2.normalize(x).view(batch * tokens, channels)
        hidden = activation(F.linear(flat, *self.norm2.fold_into(expand.weight, expand.bias)))
        out = F.linear(hidden, contract.weight * self.scale2.unsqueeze(1), contract.bias * self.scale2)
        return x + out.view(batch, tokens, channels)


class ContextClusterStage(nn.Module):
    """CoC blocks sharing one grid of fold x fold regions. The map becomes tokens once for all its
    blocks: every 1x1 layer is then one GEMM over contiguous tokens (oneDNN's NCHW 1x1 conv with
    few channels is many times slower) and no block pays for re-layout."""

    def __init__(
        self,
        dim: int,
        depth: int,
        heads: int,
        head_dim: int,
        fold: int,
        proposals: int,
        mlp_ratio: int,
        layer_scale: float,
        activation: MlpActivation = MlpActivation.GELU,
    ) -> None:
        super().__init__()
        self.fold, self.proposals = fold, proposals
        self.blocks = nn.ModuleList(
            ContextClusterBlock(dim, heads, head_dim, mlp_ratio, layer_scale, activation) for _ in range(depth)
        )

    def forward(self, x: Tensor) -> Tensor:
        _, _, height, width = x.shape
        if height % self.fold or width % self.fold:
            raise ValueError(
                f"a {height}x{width} map cannot be cut into {self.fold}x{self.fold} regions: "
                f"the model input sides must be multiples of 32"
            )
        region_height, region_width = height // self.fold, width // self.fold
        centre_pool = region_centre_matrix(region_height, region_width, self.proposals, dtype=x.dtype, device=x.device)
        tokens = to_tokens(x, self.fold)
        for block in self.blocks:
            tokens = block(tokens, centre_pool)
        return from_tokens(tokens, self.fold, height, width)


class PointReducer(nn.Conv2d):
    """Point Reducer: concatenate the k x k neighbours of evenly spaced anchors and map them to `d`
    channels with a linear layer, which is exactly a strided convolution."""
