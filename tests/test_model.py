"""The whole ASY-VRNet model: shapes at any supported size, size against the paper, batch
independence, gradients, ablation switches, configuration errors."""

from __future__ import annotations

import pytest
import torch

from training.model import (
    ABLATIONS,
    MODEL_NAMES,
    AsyVrnetOutput,
    ModelConfig,
    build_model,
)
from training.model.config import DetectionHeadKind, FusionKind, NeckUnit
from training.model.fusion import AFF, IRC, RIM, ConcatFusion
from training.model.summary import summarize

PAPER_PARAMETERS = 4.12e6


@pytest.fixture(scope="module")
def nano() -> torch.nn.Module:
    return build_model("asy-vrnet-nano", seed=0).eval()


def inputs(batch: int, height: int, width: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    rng = torch.Generator().manual_seed(seed)
    image = torch.randn(batch, 3, height, width, generator=rng)
    radar = torch.zeros(batch, 4, height, width)
    # sparse radar returns, as a REVP map has them
    hits = torch.rand(batch, 1, height, width, generator=rng) < 0.02
    radar = torch.where(hits, torch.randn(batch, 4, height, width, generator=rng), radar)
    return image, radar


def assert_output_shapes(output: AsyVrnetOutput, batch: int, height: int, width: int, nc: int, nseg: int) -> None:
    assert isinstance(output, AsyVrnetOutput)
    assert len(output.detection) == 3
    for level, stride in zip(output.detection, (8, 16, 32)):
        assert level.shape == (batch, 5 + nc, height // stride, width // stride)
    assert output.segmentation.shape == (batch, nseg, height, width)


@pytest.mark.parametrize("height,width", [(384, 640), (256, 320), (288, 352)])
def test_output_shapes_at_any_supported_size(nano: torch.nn.Module, height: int, width: int) -> None:
    """Includes non-square sizes and 288x352, whose 9x11 regions do not pool evenly into 2x2 centres."""
    with torch.no_grad():
        output = nano(*inputs(1, height, width))
    assert_output_shapes(output, 1, height, width, 7, 9)
    assert all(torch.isfinite(t).all() for t in (*output.detection, output.segmentation))


def test_model_exposes_strides_classes_and_config(nano: torch.nn.Module) -> None:
    assert nano.strides == (8, 16, 32)
    assert (nano.num_classes, nano.num_seg_classes) == (7, 9)
    assert isinstance(nano.config, ModelConfig) and nano.config.name == "asy-vrnet-nano"
    assert nano.config.dims == (16, 32, 80, 128)


def test_class_counts_follow_build_arguments() -> None:
    model = build_model("asy-vrnet-nano", num_classes=3, num_seg_classes=2, seed=0).eval()
    with torch.no_grad():
        output = model(*inputs(2, 64, 96))
    assert_output_shapes(output, 2, 64, 96, 3, 2)


def test_segmentation_logits_can_be_negative(nano: torch.nn.Module) -> None:
    """Plain logits: the released code's BN + ReLU made every logit >= 0."""
    with torch.no_grad():
        assert float(nano(*inputs(1, 128, 128)).segmentation.min()) < 0


def test_nano_parameters_match_the_paper(nano: torch.nn.Module) -> None:
    """4.12 M (the paper); its 3.26 GFLOPs are checked through the CLI (test_model_cli.py)."""
    parameters = sum(p.numel() for p in nano.parameters())
    assert abs(parameters - PAPER_PARAMETERS) / PAPER_PARAMETERS <= 0.03, parameters
    summary = summarize(nano, 64, 96)
    assert summary.parameters == parameters
    assert all(part.parameters > 0 and part.flops > 0 for part in summary.parts.values())


def test_seed_gives_the_same_weights_and_leaves_the_global_generator_alone() -> None:
    state = torch.random.get_rng_state()
    first = build_model("asy-vrnet-nano", seed=5).state_dict()
    second = build_model("asy-vrnet-nano", seed=5).state_dict()
    other = build_model("asy-vrnet-nano", seed=6).state_dict()
    assert torch.equal(torch.random.get_rng_state(), state)
    assert all(torch.equal(first[key], second[key]) for key in first)
    assert not all(torch.equal(first[key], other[key]) for key in first)


def test_widths_grow_with_the_name() -> None:
    counts = [sum(p.numel() for p in build_model(name).parameters()) for name in MODEL_NAMES]
    assert counts == sorted(counts) and len(set(counts)) == len(counts)


def test_batch_independence_in_eval(nano: torch.nn.Module) -> None:
    image, radar = inputs(3, 128, 192, seed=1)
    radar[2] = 0  # a frame without radar returns next to frames with them
    with torch.no_grad():
        batched = nano(image, radar)
        for index in range(3):
            alone = nano(image[index : index + 1], radar[index : index + 1])
            for together, single in zip(
                (*batched.detection, batched.segmentation), (*alone.detection, alone.segmentation)
            ):
                assert float((together[index : index + 1] - single).abs().max()) <= 1e-5


def test_gradients_reach_every_parameter() -> None:
    model = build_model("asy-vrnet-nano", seed=1).train()
    image, radar = inputs(2, 128, 160, seed=2)
    output = model(image, radar)
    targets = torch.Generator().manual_seed(3)
    loss = sum(((level - torch.randn(level.shape, generator=targets)) ** 2).mean() for level in output.detection)
    loss = loss + ((output.segmentation - torch.randn(output.segmentation.shape, generator=targets)) ** 2).mean()
    loss.backward()
    missing = [name for name, p in model.named_parameters() if p.grad is None or not bool((p.grad != 0).any())]
    assert not missing, missing


@pytest.mark.parametrize("ablation", sorted(ABLATIONS))
def test_each_ablation_builds_and_runs(ablation: str) -> None:
    model = build_model("asy-vrnet-nano", seed=0, **ABLATIONS[ablation]).eval()
    image, radar = inputs(1, 96, 128)
    with torch.no_grad():
        output = model(image, None if ablation == "camera-only" else radar)
    assert_output_shapes(output, 1, 96, 128, 7, 9)
    modules = list(model.modules())
    rims = sum(isinstance(m, RIM) for m in modules)
    ircs = sum(isinstance(m, IRC) for m in modules)
    expected = {
        "no-rim": (0, 5),
        "no-irc": (5, 0),
        "camera-only": (0, 0),
        "concat-fusion": (0, 0),
    }.get(ablation, (5, 5))
    assert (rims, ircs) == expected


def test_ablations_change_the_architecture_they_name() -> None:
    full = build_model("asy-vrnet-nano")
    assert sum(isinstance(m, AFF) for m in full.modules()) == 5
    assert sum(isinstance(m, ConcatFusion) for m in build_model("asy-vrnet-nano", fusion="concat").modules()) == 5
    camera = build_model("asy-vrnet-nano", camera_only=True)
    assert camera.backbone.radar_branch is None
    no_attention = build_model("asy-vrnet-nano", radar_attention=False)
    assert no_attention.backbone.radar_attention is None and full.backbone.radar_attention is not None
    count = lambda model: sum(p.numel() for p in model.parameters())  # noqa: E731
    assert count(build_model("asy-vrnet-nano", neck_fusion=False)) < count(full)
    assert build_model("asy-vrnet-nano", neck_unit="conv").config.neck_unit is NeckUnit.CONV
    assert build_model("asy-vrnet-nano", detection_head="coupled").config.detection_head is DetectionHeadKind.COUPLED
    assert full.config.fusion is FusionKind.AFF


def test_camera_only_ignores_radar() -> None:
    model = build_model("asy-vrnet-nano", seed=0, camera_only=True).eval()
    image, radar = inputs(1, 64, 64)
    with torch.no_grad():
        torch.testing.assert_close(model(image, radar).segmentation, model(image).segmentation)


def test_radar_changes_the_fused_outputs(nano: torch.nn.Module) -> None:
    image, radar = inputs(1, 128, 128)
    with torch.no_grad():
        with_radar = nano(image, radar)
        without = nano(image, torch.zeros_like(radar))
    assert float((with_radar.detection[0] - without.detection[0]).abs().max()) > 0
    assert float((with_radar.segmentation - without.segmentation).abs().max()) > 0


@pytest.mark.parametrize(
    "image_shape,radar_shape,message",
    [
        ((1, 3, 100, 128), (1, 4, 100, 128), "multiples of 32"),
        ((1, 4, 64, 64), (1, 4, 64, 64), "image: expected shape"),
        ((1, 3, 64, 64), (1, 3, 64, 64), "radar: expected shape"),
        ((1, 3, 64, 64), (2, 4, 64, 64), "radar: expected shape"),
        ((1, 3, 64, 64), None, "pass the REVP map"),
    ],
)
def test_bad_inputs_get_clear_errors(nano: torch.nn.Module, image_shape, radar_shape, message: str) -> None:  # type: ignore[no-untyped-def]
    radar = None if radar_shape is None else torch.zeros(radar_shape)
    with pytest.raises(ValueError, match=message):
        nano(torch.zeros(image_shape), radar)


@pytest.mark.parametrize(
    "kwargs,error,message",
    [
        ({"name": "asy-vrnet-xl"}, ValueError, "asy-vrnet-nano"),
        ({"name": "asy-vrnet-nano", "use_rimm": False}, TypeError, "use_rim"),
        ({"name": "asy-vrnet-nano", "fusion": "sum"}, ValueError, "aff, concat"),
        ({"name": "asy-vrnet-nano", "num_classes": 0}, ValueError, "num_classes"),
        ({"name": "asy-vrnet-nano", "radar_attention_stride": 3}, ValueError, "1, 2, 4, 8"),
        ({"name": "asy-vrnet-nano", "mlp_activation": "relu"}, ValueError, "gelu, gelu-tanh, quick-gelu"),
    ],
)
def test_bad_configuration_is_refused_with_the_valid_choices(kwargs, error, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(error, match=message):
        build_model(**kwargs)


@pytest.mark.parametrize("options", [{"radar_attention_stride": 4}, {"mlp_activation": "quick-gelu"},
                                     {"mlp_activation": "gelu-tanh"}])
def test_speed_options_keep_the_parameters_and_change_the_function(options: dict) -> None:
    """Same parameters as the paper-faithful model (its weights load), different outputs (layer scale
    1, so that the blocks' MLPs are not scaled down to nothing)."""
    nano = build_model("asy-vrnet-nano", seed=0, layer_scale=1.0).eval()
    variant = build_model("asy-vrnet-nano", seed=1, layer_scale=1.0, **options).eval()
    assert nano.config.paper_faithful and not variant.config.paper_faithful
    variant.load_state_dict(nano.state_dict())
    image, radar = inputs(1, 64, 96)
    with torch.no_grad():
        ours, faithful = variant(image, radar), nano(image, radar)
    assert_output_shapes(ours, 1, 64, 96, 7, 9)
    assert not torch.allclose(ours.segmentation, faithful.segmentation)


def test_coarse_radar_attention_keeps_a_lone_return_and_runs_on_the_pooled_map() -> None:
    from training.model.deform import DeformableSpatialAttention

    attention = DeformableSpatialAttention(stride=4).eval()
    radar = torch.zeros(1, 4, 32, 32)
    radar[0, :, 13, 6] = 5.0  # one return: the max of its 4x4 cell keeps it in the summary
    seen: list[torch.Size] = []
    attention.conv.register_forward_hook(lambda module, args, out: seen.append(args[0].shape))
    with torch.no_grad():
        out = attention(radar)
    assert seen == [torch.Size([1, 2, 8, 8])] and out.shape == radar.shape
    assert out[0, 0, 13, 6] != 0 and torch.count_nonzero(out) == 4
