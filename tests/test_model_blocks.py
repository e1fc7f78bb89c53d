"""Each ASY-VRNet block against a naive, loop-based reference of the paper's equations."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from training.model.backbone import position_channels
from training.model.blocks import (
    ChannelShuffle,
    ShuffleAttention,
    channel_shuffle_order,
)
from training.model.coc import (
    ContextClusterStage,
    TokenGroupNorm,
    adaptive_pool_matrix,
    aggregate_points,
    dispatch,
    from_tokens,
    hard_assign,
    region_centre_matrix,
    to_tokens,
)
from training.model.deform import modulated_deform_conv2d
from training.model.fusion import IRC, RIM

DOUBLE = torch.float64


def generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def randomise(module: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Non-trivial parameters and BN statistics, so no term of an equation can hide behind an init."""
    rng = generator(seed)
    with torch.no_grad():
        for parameter in module.parameters():
            parameter.copy_(torch.randn(parameter.shape, generator=rng, dtype=parameter.dtype) * 0.5)
        for name, buffer in module.named_buffers():
            if name.endswith("running_mean"):
                buffer.copy_(torch.randn(buffer.shape, generator=rng, dtype=buffer.dtype) * 0.1)
            elif name.endswith("running_var"):
                buffer.copy_(torch.rand(buffer.shape, generator=rng, dtype=buffer.dtype) + 0.5)
    return module.eval()


# --- region pooling and clustering (paper eqs. 1-3) ---------------------------------------------


@pytest.mark.parametrize("in_size,out_size", [(10, 2), (5, 2), (9, 2), (7, 3), (8, 2), (1, 2), (40, 2)])
def test_pool_matrix_matches_adaptive_avg_pool(in_size: int, out_size: int) -> None:
    x = torch.randn(3, 4, in_size, generator=generator(0), dtype=DOUBLE)
    matrix = adaptive_pool_matrix(in_size, out_size, dtype=DOUBLE, device=torch.device("cpu"))
    expected = F.adaptive_avg_pool1d(x, out_size)
    torch.testing.assert_close(x @ matrix.T, expected)


@pytest.mark.parametrize("height,width", [(5, 5), (9, 13), (10, 10), (12, 20)])
def test_region_centres_match_adaptive_avg_pool2d(height: int, width: int) -> None:
    x = torch.randn(2, 3, height, width, generator=generator(1), dtype=DOUBLE)
    matrix = region_centre_matrix(height, width, 2, dtype=DOUBLE, device=torch.device("cpu"))
    centres = (matrix @ x.flatten(2).transpose(1, 2)).transpose(1, 2).reshape(2, 3, 2, 2)
    torch.testing.assert_close(centres, F.adaptive_avg_pool2d(x, 2))


def test_hard_assign_keeps_only_the_best_centre() -> None:
    similarity = torch.rand(4, 30, 5, generator=generator(2))
    assigned = hard_assign(similarity)
    nonzero = (assigned != 0).sum(dim=-1)
    assert torch.equal(nonzero, torch.ones_like(nonzero))
    torch.testing.assert_close(assigned.amax(dim=-1), similarity.amax(dim=-1))


def test_aggregate_and_dispatch_match_the_equations() -> None:
    """Eq. 1 on values v = W x + b: f_m = (v_c + sum_{i in m} s_i v_i) / (1 + sum_{i in m} s_i), with
    v_c the values' centre; eq. 2: point i gets s_i f_m(i) from every head, summed."""
    rng = generator(3)
    regions, points, heads, centres, dim, value_dim = 2, 11, 2, 3, 4, 5
    similarity = hard_assign(torch.rand(regions, points, heads, centres, generator=rng, dtype=DOUBLE))
    x = torch.randn(regions, points, dim, generator=rng, dtype=DOUBLE)
    pool = torch.rand(centres, points, generator=rng, dtype=DOUBLE)
    pool /= pool.sum(dim=1, keepdim=True)  # rows of a pooling matrix sum to one
    weight = torch.randn(heads, value_dim, dim, generator=rng, dtype=DOUBLE)
    bias = torch.randn(heads, value_dim, generator=rng, dtype=DOUBLE)
    pooled = aggregate_points(similarity, x, pool @ x)
    aggregated = torch.einsum("rhmc,hvc->rhmv", pooled, weight) + bias.view(1, heads, 1, value_dim)
    dispatched = dispatch(similarity, aggregated)
    for r in range(regions):
        for h in range(heads):
            values = x[r] @ weight[h].T + bias[h]  # (points, value_dim)
            owner = [int(similarity[r, i, h].argmax()) for i in range(points)]
            for m in range(centres):
                total = pool[m] @ values
                norm = 1.0
                for i in (i for i in range(points) if owner[i] == m):
                    total = total + similarity[r, i, h, m] * values[i]
                    norm += float(similarity[r, i, h, m])
                torch.testing.assert_close(aggregated[r, h, m], total / norm)
        for i in range(points):
            expected = sum(
                similarity[r, i, h].max() * aggregated[r, h, int(similarity[r, i, h].argmax())] for h in range(heads)
            )
            torch.testing.assert_close(dispatched[r, i], expected)


def test_tokens_round_trip_and_region_order() -> None:
    x = torch.randn(2, 3, 8, 12, generator=generator(4))
    tokens = to_tokens(x, fold=2)
    assert torch.equal(from_tokens(tokens, 2, 8, 12), x)
    # region (1, 0) (bottom-left) starts at token 2 * 4 * 6; its first point is pixel (4, 0)
    assert torch.equal(tokens[:, 2 * 4 * 6], x[:, :, 4, 0])


def test_token_group_norm_equals_group_norm_with_one_group() -> None:
    x = torch.randn(2, 5, 6, 4, generator=generator(5))
    reference = randomise(torch.nn.GroupNorm(1, 5), 6)
    norm = TokenGroupNorm(5)
    norm.load_state_dict(reference.state_dict())
    expected = reference(x)
    # as the blocks use it: normalised tokens, the affine folded into the next linear map (here identity)
    tokens = F.linear(norm.normalize(to_tokens(x, 1)), *norm.fold_into(torch.eye(5), torch.zeros(5)))
    torch.testing.assert_close(from_tokens(tokens, 1, 6, 4), expected, atol=1e-5, rtol=1e-5)


def naive_context_cluster(
    x: torch.Tensor, cluster: torch.nn.Module, heads: int, fold: int, proposals: int
) -> torch.Tensor:
    """CoC token mixer point by point: per head and region, centres by pooling, cosine similarity,
    sigmoid(alpha s + beta), argmax assignment, eq. 1 aggregation, eq. 2 dispatch, projection."""
    batch, _, height, width = x.shape
    weight = cluster.features_and_values.weight
    bias = cluster.features_and_values.bias
    inner = weight.shape[0] // 2
    head_dim = inner // heads
    features = torch.einsum("oc,bchw->bohw", weight, x) + bias.view(1, -1, 1, 1)
    similarity_features, values = features[:, :inner], features[:, inner:]
    region_h, region_w = height // fold, width // fold
    out = torch.zeros(batch, inner, height, width, dtype=x.dtype)
    alpha, beta = float(cluster.alpha), float(cluster.beta)
    for b in range(batch):
        for head in range(heads):
            channels = slice(head * head_dim, (head + 1) * head_dim)
            for fy in range(fold):
                for fx in range(fold):
                    rows = slice(fy * region_h, (fy + 1) * region_h)
                    cols = slice(fx * region_w, (fx + 1) * region_w)
                    f_region = similarity_features[b, channels, rows, cols]
                    v_region = values[b, channels, rows, cols]
                    centres = F.adaptive_avg_pool2d(f_region, proposals).flatten(1)  # (d, M)
                    centre_values = F.adaptive_avg_pool2d(v_region, proposals).flatten(1)
                    totals = centre_values.clone()
                    norms = [1.0] * centres.shape[1]
                    assignment = {}
                    for y in range(region_h):
                        for x_ in range(region_w):
                            point = f_region[:, y, x_]
                            sims = [
                                1
                                / (
                                    1
                                    + math.exp(
                                        -(beta + alpha * float(F.cosine_similarity(point, centres[:, m], dim=0)))
                                    )
                                )
                                for m in range(centres.shape[1])
                            ]
                            best = max(range(len(sims)), key=sims.__getitem__)
                            assignment[y, x_] = (best, sims[best])
                            totals[:, best] += sims[best] * v_region[:, y, x_]
                            norms[best] += sims[best]
                    for (y, x_), (best, sim) in assignment.items():
                        out[b, channels, fy * region_h + y, fx * region_w + x_] = sim * totals[:, best] / norms[best]
    projected = torch.einsum("oc,bchw->bohw", cluster.project.weight, out)
    return projected + cluster.project.bias.view(1, -1, 1, 1)


@pytest.mark.parametrize("height,width,fold", [(8, 8, 2), (6, 10, 1), (10, 10, 2)])
def test_context_cluster_block_matches_naive_reference(height: int, width: int, fold: int) -> None:
    """Whole token mixer incl. head split, regions (uneven 5x5 regions with 2x2 centres) and projection."""
    dim, heads, head_dim, proposals = 6, 2, 4, 2
    stage = randomise(ContextClusterStage(dim, 1, heads, head_dim, fold, proposals, 2, 1.0).double(), 7)
    block = stage.blocks[0]
    x = torch.randn(2, dim, height, width, generator=generator(8), dtype=DOUBLE)
    with torch.no_grad():
        normed = F.group_norm(x, 1, block.norm1.weight, block.norm1.bias, block.norm1.eps)
        mixed = x + block.scale1.view(1, -1, 1, 1) * naive_context_cluster(
            normed, block.cluster, heads, fold, proposals
        )
        normed = F.group_norm(mixed, 1, block.norm2.weight, block.norm2.bias, block.norm2.eps)
        hidden = F.gelu(
            torch.einsum("oc,bchw->bohw", block.mlp[0].weight, normed) + block.mlp[0].bias.view(1, -1, 1, 1)
        )
        mlp = torch.einsum("oc,bchw->bohw", block.mlp[2].weight, hidden) + block.mlp[2].bias.view(1, -1, 1, 1)
        expected = mixed + block.scale2.view(1, -1, 1, 1) * mlp
        torch.testing.assert_close(stage(x), expected)


def test_context_cluster_stage_rejects_maps_that_do_not_split_into_regions() -> None:
    stage = ContextClusterStage(4, 1, 1, 4, 4, 2, 2, 1e-5)
    with pytest.raises(ValueError, match="multiples of 32"):
        stage(torch.zeros(1, 4, 10, 8))


# --- channel shuffle, shuffle attention, IRC, RIM ----------------------------------------------


@pytest.mark.parametrize("channels,groups", [(6, 2), (16, 4), (12, 3)])
def test_channel_shuffle_is_shufflenet_shuffle_when_divisible(channels: int, groups: int) -> None:
    x = torch.randn(2, channels, 3, 3, generator=generator(9))
    expected = x.view(2, groups, channels // groups, 3, 3).transpose(1, 2).reshape(2, channels, 3, 3)
    assert torch.equal(ChannelShuffle(channels, groups)(x), expected)


@pytest.mark.parametrize("channels", [3, 7, 9])
def test_channel_shuffle_of_uneven_halves_is_a_permutation_that_interleaves(channels: int) -> None:
    order = channel_shuffle_order(channels, 2)
    assert sorted(order) == list(range(channels))
    half = math.ceil(channels / 2)
    assert order[:2] == [0, half]  # first of each half, side by side


def naive_shuffle_attention(x: torch.Tensor, attention: ShuffleAttention) -> torch.Tensor:
    """Eqs. 4-5 channel by channel: channel part sigma(W_c GP(x) + b_c) x, spatial part
    sigma(W_s GN(x) + b_s) x with GN over each channel's own map, then a 2-group channel shuffle."""
    batch, channels, height, width = x.shape
    per_group = channels // attention.groups
    out = torch.empty_like(x)
    for b in range(batch):
        for g in range(attention.groups):
            for j in range(per_group):
                c = g * per_group + j
                plane = x[b, c]
                if j < attention.channel_part:
                    gate = torch.sigmoid(
                        attention.channel_weight[0, j, 0, 0] * plane.mean() + attention.channel_bias[0, j, 0, 0]
                    )
                else:
                    k = j - attention.channel_part
                    normed = (plane - plane.mean()) / torch.sqrt(plane.var(unbiased=False) + attention.group_norm.eps)
                    gate = torch.sigmoid(
                        attention.spatial_weight[0, k, 0, 0] * normed + attention.spatial_bias[0, k, 0, 0]
                    )
                out[b, c] = plane * gate
    return out[:, channel_shuffle_order(channels, 2)]


@pytest.mark.parametrize("channels,groups", [(16, 4), (3, 4), (12, 8)])
def test_shuffle_attention_matches_naive_reference(channels: int, groups: int) -> None:
    attention = randomise(ShuffleAttention(channels, groups).double(), 10)
    x = torch.randn(2, channels, 5, 4, generator=generator(11), dtype=DOUBLE)
    with torch.no_grad():
        torch.testing.assert_close(attention(x), naive_shuffle_attention(x, attention))


def test_irc_matches_equations_and_keeps_the_long_residual() -> None:
    """Eq. 7: f^R' = W_f S([SA(f^I), f^R]) + b_f + f^R; with W_f = 0 and b_f = 0 only f^R remains."""
    irc = randomise(IRC(8, 8, 4).double(), 12)
    image = torch.randn(2, 8, 4, 5, generator=generator(13), dtype=DOUBLE)
    radar = torch.randn(2, 8, 4, 5, generator=generator(14), dtype=DOUBLE)
    conv, bn = irc.feed_forward[0], irc.feed_forward[1]
    with torch.no_grad():
        joint = torch.cat([naive_shuffle_attention(image, irc.attention), radar], dim=1)[
            :, channel_shuffle_order(16, 2)
        ]
        linear = torch.einsum("oc,bchw->bohw", conv.weight.view(8, 16), joint)
        scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
        affine = linear * scale.view(1, -1, 1, 1) + (bn.bias - bn.running_mean * scale).view(1, -1, 1, 1)
        torch.testing.assert_close(irc(image, radar), affine + radar)
        conv.weight.zero_()
        bn.bias.zero_()
        bn.running_mean.zero_()
        torch.testing.assert_close(irc(image, radar), radar)


def test_irc_accepts_unequal_input_channels() -> None:
    irc = IRC(3, 4, 4).eval()
    out = irc(torch.randn(1, 3, 8, 8), torch.randn(1, 4, 8, 8))
    assert out.shape == (1, 4, 8, 8)


def test_rim_matches_equation_per_sample() -> None:
    """Eq. 9: n = Norm(W_r f^R + b_r) with a per-sample min-max; f^I' = (1 + n) f^I + gamma n."""
    rim = randomise(RIM(4, 6).double(), 15)
    image = torch.randn(3, 4, 5, 5, generator=generator(16), dtype=DOUBLE)
    radar = torch.randn(3, 6, 5, 5, generator=generator(17), dtype=DOUBLE)
    with torch.no_grad():
        projected = rim.project(radar)
        out = rim(image, radar)
        for b in range(3):
            low, high = float(projected[b].min()), float(projected[b].max())
            assert high > low
            normed = (projected[b] - low) / (high - low + 1e-6)
            expected = (1 + normed) * image[b] + rim.gamma * normed
            torch.testing.assert_close(out[b], expected)
        # per sample: the first sample alone gives the same output as inside the batch
        torch.testing.assert_close(rim(image[:1], radar[:1]), out[:1])


# --- deformable convolution ----------------------------------------------------------------------


def bilinear(plane: torch.Tensor, y: float, x: float) -> torch.Tensor:
    """Bilinear read of one (H, W) plane with zeros outside, corner by corner."""
    height, width = plane.shape
    y0, x0 = math.floor(y), math.floor(x)
    total = plane.new_zeros(())
    for yy, wy in ((y0, 1 - (y - y0)), (y0 + 1, y - y0)):
        for xx, wx in ((x0, 1 - (x - x0)), (x0 + 1, x - x0)):
            if 0 <= yy < height and 0 <= xx < width:
                total = total + wy * wx * plane[yy, xx]
    return total


def naive_modulated_deform_conv(x, offset, mask, weight, bias, dilation):  # type: ignore[no-untyped-def]
    batch, channels, height, width = x.shape
    out_channels, _, kernel, _ = weight.shape
    pad = dilation * (kernel - 1) // 2
    out = torch.zeros(batch, out_channels, height, width, dtype=x.dtype)
    for b in range(batch):
        for y in range(height):
            for x_ in range(width):
                for t in range(kernel * kernel):
                    ky, kx = divmod(t, kernel)
                    sy = y + ky * dilation - pad + float(offset[b, 2 * t, y, x_])
                    sx = x_ + kx * dilation - pad + float(offset[b, 2 * t + 1, y, x_])
                    for c in range(channels):
                        value = bilinear(x[b, c], sy, sx) * mask[b, t, y, x_]
                        out[b, :, y, x_] += weight[:, c, ky, kx] * value
        out[b] += bias.view(-1, 1, 1)
    return out


@pytest.mark.parametrize("dilation", [1, 2])
def test_deform_conv_matches_loop_bilinear_reference(dilation: int) -> None:
    rng = generator(18)
    x = torch.randn(2, 2, 5, 6, generator=rng, dtype=DOUBLE)
    offset = torch.randn(2, 18, 5, 6, generator=rng, dtype=DOUBLE) * 1.5  # some taps land outside the map
    mask = torch.rand(2, 9, 5, 6, generator=rng, dtype=DOUBLE)
    weight = torch.randn(3, 2, 3, 3, generator=rng, dtype=DOUBLE)
    bias = torch.randn(3, generator=rng, dtype=DOUBLE)
    out = modulated_deform_conv2d(x, offset, mask, weight, bias, dilation)
    torch.testing.assert_close(out, naive_modulated_deform_conv(x, offset, mask, weight, bias, dilation))


def test_deform_conv_without_offsets_is_a_plain_convolution() -> None:
    rng = generator(19)
    x = torch.randn(1, 3, 7, 9, generator=rng)
    weight = torch.randn(4, 3, 3, 3, generator=rng)
    bias = torch.randn(4, generator=rng)
    out = modulated_deform_conv2d(x, torch.zeros(1, 18, 7, 9), torch.ones(1, 9, 7, 9), weight, bias)
    torch.testing.assert_close(out, F.conv2d(x, weight, bias, padding=1), atol=1e-5, rtol=1e-5)


# --- position channels -------------------------------------------------------------------------


def test_position_channels_follow_the_paper_and_the_input_shape() -> None:
    grid = position_channels(torch.zeros(2, 3, 4, 8))
    assert grid.shape == (2, 2, 4, 8)
    assert float(grid[0, 0, 0, 0]) == -0.5 and float(grid[0, 1, 0, 0]) == -0.5
    assert float(grid[1, 0, 3, 7]) == pytest.approx(7 / 8 - 0.5)  # column i / w - 0.5
    assert float(grid[1, 1, 3, 7]) == pytest.approx(3 / 4 - 0.5)  # row j / h - 0.5
