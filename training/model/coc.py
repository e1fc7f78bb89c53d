"""Contextual Clustering (CoC, Ma et al. 2023) as used by VRCoC and VRCoC-FPN.

A feature map is a set of points. Each region of the map proposes `proposals x proposals` centres
(average pooling); every point joins its most similar centre (cosine similarity, sigmoid-scaled);
a cluster's points are aggregated into one feature (paper eq. 1) and dispatched back to its points
(eq. 2), independently per head (eq. 3). Aggregation and dispatch are matmuls (`sim @ value`,
`sim^T @ out`): the same maths as the paper's sums, and fast.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn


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


def cluster_similarity(points: Tensor, centres: Tensor, alpha: Tensor, beta: Tensor) -> Tensor:
    """sigma(alpha * cos(point_i, centre_m) + beta), shape (B, N, M) for points (B, N, D), centres (B, M, D).

    Points-major so that the assignment's argmax runs over the contiguous last axis (an argmax over
    a strided axis of size 4 took a fifth of the forward time).
    """
    eps = 1e-12  # F.normalize's: x / max(|x|, eps)
    lengths = points.norm(dim=-1, keepdim=True).clamp_min(eps) * centres.norm(dim=-1).clamp_min(eps).unsqueeze(1)
    cosine = (points @ centres.transpose(1, 2)) / lengths  # normalising the (N, M) products, not the (N, D) points
    return torch.sigmoid(torch.addcmul(beta, alpha, cosine))


def hard_assign(similarity: Tensor) -> Tensor:
    """Keep each point's similarity to its most similar centre only, zero elsewhere (argmax
    compared with the centre indices: exactly one centre per point even on ties, and an ONNX graph
    without a map-sized constant, which a scatter into ``zeros_like`` folds into the file)."""
    best = similarity.argmax(dim=-1, keepdim=True)
    centres = torch.arange(similarity.shape[-1], device=similarity.device)
    return similarity * (best == centres).to(similarity.dtype)


def aggregate(similarity: Tensor, values: Tensor, centre_values: Tensor) -> Tensor:
    """Paper eq. 1: f = (v_c + sum_i s_i v_i) / (1 + sum_i s_i) per cluster, with s the assigned
    similarity (zero outside the cluster). similarity (B, N, M), values (B, N, D), centre_values
    (B, M, D); returns (B, M, D)."""
    weights = similarity.transpose(1, 2)
    return (weights @ values + centre_values) / (weights.sum(dim=-1, keepdim=True) + 1.0)


def dispatch(similarity: Tensor, aggregated: Tensor) -> Tensor:
    """Paper eq. 2 (inner part): point i receives s_i * f of its cluster. Returns (B, N, D)."""
    return similarity @ aggregated


def to_tokens(x: Tensor, fold: int) -> Tensor:
    """(B, C, H, W) -> (B, T, C): points listed region by region (fold x fold regions, row-major),
    row-major inside a region, so each region's points are one contiguous run of T / fold^2."""
    batch, channels, height, width = x.shape
    x = x.view(batch, channels, fold, height // fold, fold, width // fold)
    return x.permute(0, 2, 4, 3, 5, 1).reshape(batch, height * width, channels)


def from_tokens(tokens: Tensor, fold: int, height: int, width: int) -> Tensor:
    """Inverse of `to_tokens`."""
    batch, _, channels = tokens.shape
    x = tokens.view(batch, fold, fold, height // fold, width // fold, channels)
    return x.permute(0, 5, 1, 3, 2, 4).reshape(batch, channels, height, width)


class TokenGroupNorm(nn.Module):
    """GroupNorm with one group (CoC's norm) on tokens (B, T, C): statistics over all points and
    channels of one sample, affine per channel. Per sample, so batch-independent."""

    def __init__(self, dim: int, eps: float = 1e-5) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))
        self.bias = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Tensor) -> Tensor:
        return torch.addcmul(self.bias, F.layer_norm(x, x.shape[-2:], eps=self.eps), self.weight)


class ContextCluster(nn.Module):
    """The clustering token mixer: paper eqs. 1-3 on tokens (B, T, C), T = regions x N points, with
    `centre_pool` (M, N) giving a region's M centres from its N points; `project` is the FF of
    eq. 2 (back to `dim`)."""

    def __init__(self, dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        # One matmul gives the similarity features (first half) and the values (second half).
        self.features_and_values = nn.Linear(dim, 2 * heads * head_dim)
        self.project = nn.Linear(heads * head_dim, dim)
        self.alpha = nn.Parameter(torch.ones(1))
        self.beta = nn.Parameter(torch.zeros(1))

    def forward(self, x: Tensor, centre_pool: Tensor) -> Tensor:
        batch, tokens, channels = x.shape
        points_per_region = centre_pool.shape[1]
        groups = self.heads * batch * (tokens // points_per_region)
        # Eq. 3: each head clusters its own slice of channels; (head, sample, region) triples form the
        # batch. One GEMM per (features | values, head) writes straight into that layout: a Linear
        # followed by a permute copied every projected point once more (13 % of the forward).
        weight = self.features_and_values.weight.view(2 * self.heads, self.head_dim, channels)
        bias = self.features_and_values.bias.view(2 * self.heads, 1, self.head_dim)
        points = x.reshape(1, batch * tokens, channels).expand(2 * self.heads, -1, -1)
        split = torch.baddbmm(bias, points, weight.transpose(1, 2).contiguous())
        split = split.view(2, groups, points_per_region, self.head_dim)
        centres = centre_pool @ split  # centres of the similarity features and of the values
        similarity = hard_assign(cluster_similarity(split[0], centres[0], self.alpha, self.beta))
        out = dispatch(similarity, aggregate(similarity, split[1], centres[1]))
        out = out.view(self.heads, batch * tokens, self.head_dim).transpose(0, 1)
        return self.project(out.reshape(batch, tokens, self.heads * self.head_dim))


class ContextClusterBlock(nn.Module):
    """x + ls * CoC(GN(x)), then x + ls * MLP(GN(x)), on tokens: one block of a VRCoC stage or FPN level."""

    def __init__(self, dim: int, heads: int, head_dim: int, mlp_ratio: int, layer_scale: float) -> None:
        super().__init__()
        self.norm1 = TokenGroupNorm(dim)
        self.cluster = ContextCluster(dim, heads, head_dim)
        self.norm2 = TokenGroupNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, dim * mlp_ratio), nn.GELU(), nn.Linear(dim * mlp_ratio, dim))
        self.scale1 = nn.Parameter(torch.full((dim,), layer_scale))
        self.scale2 = nn.Parameter(torch.full((dim,), layer_scale))

    def forward(self, x: Tensor, centre_pool: Tensor) -> Tensor:
        x = torch.addcmul(x, self.scale1, self.cluster(self.norm1(x), centre_pool))
        return torch.addcmul(x, self.scale2, self.mlp(self.norm2(x)))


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
    ) -> None:
        super().__init__()
        self.fold, self.proposals = fold, proposals
        self.blocks = nn.ModuleList(
            ContextClusterBlock(dim, heads, head_dim, mlp_ratio, layer_scale) for _ in range(depth)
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
