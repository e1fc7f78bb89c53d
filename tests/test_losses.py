"""Decoding of the head, IoU, the YOLOX loss, focal + Dice and the multi-task weightings."""

from __future__ import annotations

import math

import numpy as np
import onnxruntime as ort
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from edge_runtime.postprocess import postprocess
from training.decode import decode_outputs
from training.losses import (
    MGDA,
    TASKS,
    GradNorm,
    ManualWeighting,
    UncertaintyWeighting,
    YoloxLoss,
    box_giou,
    box_iou,
    build_weighting,
    dice_loss,
    focal_loss,
    pairwise_giou,
    pairwise_iou,
    segmentation_loss,
)
from training.losses.detection import l1_targets
from training.losses.multitask import min_norm_weights
from training.losses.simota import simota_assign

NUM_CLASSES = 3


def random_levels(height: int, width: int, seed: int = 0, scale: float = 1.0) -> list[torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    shapes = [(1, 5 + NUM_CLASSES, height // s, width // s) for s in (8, 16, 32)]
    return [torch.randn(shape, generator=generator) * scale for shape in shapes]


# --- decode -------------------------------------------------------------------------------------


def test_decode_matches_a_hand_computed_anchor_on_a_non_square_input() -> None:
    levels = random_levels(64, 96)
    # Stride 16 level (4 x 6 cells): row 1, column 2.
    levels[1][0, :5, 1, 2] = torch.tensor([0.5, 0.25, math.log(2.0), 0.0, 1.5])
    levels[1][0, 5:, 1, 2] = torch.tensor([-1.0, 2.0, 3.0])
    decoded = decode_outputs(levels)
    anchor = 8 * 12 + 1 * 6 + 2  # all of stride 8 first, then row-major
    assert decoded.boxes_xyxy.shape == (1, 8 * 12 + 4 * 6 + 2 * 3, 4)
    # cx = (0.5 + 2) * 16 = 40, cy = (0.25 + 1) * 16 = 20, w = 2 * 16, h = 1 * 16.
    torch.testing.assert_close(decoded.boxes_xyxy[0, anchor], torch.tensor([24.0, 12.0, 56.0, 28.0]))
    torch.testing.assert_close(decoded.anchor_centres[anchor], torch.tensor([40.0, 24.0]))
    assert decoded.anchor_strides[anchor] == 16
    assert decoded.obj_logits[0, anchor] == 1.5
    torch.testing.assert_close(decoded.cls_logits[0, anchor], torch.tensor([-1.0, 2.0, 3.0]))
    torch.testing.assert_close(decoded.raw_regression[0, anchor], levels[1][0, :4, 1, 2])
    assert decoded.anchor_strides.tolist() == [8.0] * 96 + [16.0] * 24 + [32.0] * 6


def test_decode_rejects_inconsistent_levels() -> None:
    levels = random_levels(64, 64)
    with pytest.raises(ValueError, match="3 detection levels but 2 strides"):
        decode_outputs(levels, strides=(8, 16))
    levels[2] = levels[2][:, :6]
    with pytest.raises(ValueError, match="channels"):
        decode_outputs(levels)


def test_decoded_outputs_through_numpy_postprocess() -> None:
    levels = random_levels(64, 64, scale=0.1)
    for level in levels:
        level[:, 4] = -10.0  # no objects anywhere ...
    levels[0][0, :8, 3, 5] = torch.tensor([0.5, 0.5, math.log(3.0), math.log(2.0), 6.0, -6.0, -6.0, 6.0])
    decoded = decode_outputs(levels)
    detections = postprocess(
        decoded.boxes_xyxy[0].numpy(),
        decoded.obj_logits[0].sigmoid().numpy(),
        decoded.cls_logits[0].sigmoid().numpy(),
        conf_threshold=0.3,
    )
    # ... but one at cell (row 3, col 5) of stride 8: centre (44, 28), 24 x 16 pixels, class 2.
    np.testing.assert_allclose(detections.xyxy, [[32.0, 20.0, 56.0, 36.0]], atol=1e-5)
    assert detections.classes.tolist() == [2]


def test_decode_exports_to_onnx_for_any_input_size(tmp_path) -> None:
    class Head(nn.Module):
        def forward(self, p3: torch.Tensor, p4: torch.Tensor, p5: torch.Tensor) -> tuple[torch.Tensor, ...]:
            decoded = decode_outputs([p3, p4, p5])
            return decoded.boxes_xyxy, decoded.obj_logits.sigmoid(), decoded.cls_logits.sigmoid()

    dims = [{2: torch.export.Dim(f"h{i}"), 3: torch.export.Dim(f"w{i}")} for i in range(3)]
    program = torch.onnx.export(Head().eval(), tuple(random_levels(64, 96)), dynamo=True, dynamic_shapes=dims)
    program.save(str(tmp_path / "decode.onnx"))
    session = ort.InferenceSession(str(tmp_path / "decode.onnx"), providers=["CPUExecutionProvider"])
    for height, width in [(64, 96), (320, 256)]:
        levels = random_levels(height, width, seed=height)
        outputs = session.run(None, {i.name: x.numpy() for i, x in zip(session.get_inputs(), levels)})
        for got, expected in zip(outputs, Head()(*levels)):
            np.testing.assert_allclose(got, expected.numpy(), rtol=1e-5, atol=1e-4)


# --- IoU ----------------------------------------------------------------------------------------


def test_iou_and_giou_hand_values() -> None:
    a = torch.tensor([[0.0, 0.0, 2.0, 2.0]])
    b = torch.tensor([[1.0, 1.0, 3.0, 3.0], [4.0, 0.0, 6.0, 2.0], [0.0, 0.0, 2.0, 2.0]])
    # overlap 1 / union 7; disjoint: enclosing 12, union 8; identical.
    torch.testing.assert_close(pairwise_iou(a, b), torch.tensor([[1 / 7, 0.0, 1.0]]))
    torch.testing.assert_close(pairwise_giou(a, b), torch.tensor([[1 / 7 - 2 / 9, -4 / 12, 1.0]]))
    torch.testing.assert_close(box_iou(a.expand(3, 4), b), pairwise_iou(a, b)[0])
    torch.testing.assert_close(box_giou(a.expand(3, 4), b), pairwise_giou(a, b)[0])


def test_iou_of_empty_boxes_is_zero_not_nan() -> None:
    empty = torch.tensor([[5.0, 5.0, 5.0, 5.0]])
    assert pairwise_iou(empty, empty).item() == 0.0
    assert torch.isfinite(pairwise_giou(empty, empty)).all()


# --- YOLOX loss ---------------------------------------------------------------------------------


@pytest.mark.parametrize("box_loss", ["iou", "giou"])
def test_yolox_loss_falls_and_the_fitted_head_detects_the_target(box_loss: str) -> None:
    levels = [level.requires_grad_() for level in random_levels(64, 64, scale=0.1)]
    loss = YoloxLoss(NUM_CLASSES, box_loss=box_loss, use_l1=True)
    gt_boxes, gt_classes = [torch.tensor([[10.0, 12.0, 42.0, 50.0]])], [torch.tensor([1])]
    optimiser = torch.optim.SGD(levels, lr=0.1, momentum=0.9)
    history = []
    for _ in range(60):
        terms = loss(levels, gt_boxes, gt_classes)
        total = sum(terms.subtasks().values())
        history.append([t.item() for t in (total.detach(), terms.box.detach(), terms.l1.detach())])
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
    first, last = history[0], np.mean(history[-5:], axis=0)
    assert last[0] < 0.2 * first[0] and last[1] < first[1] and last[2] < first[2]
    decoded = decode_outputs([level.detach() for level in levels])
    detections = postprocess(
        decoded.boxes_xyxy[0].numpy(),
        decoded.obj_logits[0].sigmoid().numpy(),
        decoded.cls_logits[0].sigmoid().numpy(),
        conf_threshold=0.3,
    )
    assert detections.classes.tolist() == [1]
    assert pairwise_iou(torch.from_numpy(detections.xyxy), gt_boxes[0]).item() > 0.8


def test_yolox_loss_terms_follow_their_definitions_on_the_simota_assignment() -> None:
    levels = random_levels(64, 64, seed=4, scale=0.5)
    gt_boxes = torch.tensor([[8.0, 8.0, 40.0, 30.0], [30.0, 20.0, 60.0, 62.0]])
    gt_classes = torch.tensor([2, 0])
    terms = YoloxLoss(NUM_CLASSES)(levels, [gt_boxes], [gt_classes])
    decoded = decode_outputs(levels)
    assignment = simota_assign(
        decoded.boxes_xyxy[0], decoded.obj_logits[0], decoded.cls_logits[0],
        decoded.anchor_centres, decoded.anchor_strides, gt_boxes, gt_classes,
    )
    fg, num_fg = assignment.fg_mask, int(assignment.fg_mask.sum())
    assert terms.num_fg == num_fg > 0
    iou = box_iou(decoded.boxes_xyxy[0, fg], gt_boxes[assignment.matched_gt])
    torch.testing.assert_close(terms.box, (1 - iou**2).sum() / num_fg)
    obj = F.binary_cross_entropy_with_logits(decoded.obj_logits[0], fg.float(), reduction="sum") / num_fg
    torch.testing.assert_close(terms.obj, obj)
    cls_target = F.one_hot(gt_classes[assignment.matched_gt], NUM_CLASSES) * iou[:, None]
    cls = F.binary_cross_entropy_with_logits(decoded.cls_logits[0, fg], cls_target, reduction="sum") / num_fg
    torch.testing.assert_close(terms.cls, cls)


def test_yolox_loss_of_a_half_precision_head_is_computed_in_float32() -> None:
    levels = [level.bfloat16() for level in random_levels(64, 64, seed=2)]
    gt = ([torch.tensor([[8.0, 8.0, 40.0, 30.0]])], [torch.tensor([1])])
    reference = YoloxLoss(NUM_CLASSES)([level.float() for level in levels], *gt)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        half = YoloxLoss(NUM_CLASSES)(levels, *gt)
    for got, expected in zip(half[:4], reference[:4]):
        assert got.dtype == torch.float32
        torch.testing.assert_close(got, expected)


def test_l1_targets_decode_back_to_the_gt_box() -> None:
    decoded = decode_outputs(random_levels(64, 64))
    anchors = torch.tensor([3, 70, 82])
    gt = torch.tensor([[1.0, 2.0, 20.0, 30.0], [30.0, 20.0, 60.0, 40.0], [0.0, 0.0, 64.0, 64.0]])
    targets = l1_targets(gt, decoded.anchor_centres[anchors], decoded.anchor_strides[anchors])
    levels = [torch.zeros(1, 5 + NUM_CLASSES, 64 // s, 64 // s) for s in (8, 16, 32)]
    flat = torch.cat([level.flatten(2) for level in levels], dim=2)
    flat[0, :4, anchors] = targets.T
    sizes = [level[0, 0].numel() for level in levels]
    rebuilt = [part.reshape_as(level) for part, level in zip(flat.split(sizes, dim=2), levels)]
    torch.testing.assert_close(decode_outputs(rebuilt).boxes_xyxy[0, anchors], gt, atol=1e-4, rtol=0)


def test_yolox_loss_on_an_image_without_gt_only_suppresses_objectness() -> None:
    levels = [level.requires_grad_() for level in random_levels(64, 64)]
    terms = YoloxLoss(NUM_CLASSES, use_l1=True)(levels, [torch.zeros(0, 4)], [torch.zeros(0, dtype=torch.long)])
    assert terms.num_fg == 0
    assert terms.box.item() == terms.cls.item() == terms.l1.item() == 0.0
    assert terms.obj.item() > 0
    sum(terms.subtasks().values()).backward()
    assert all(torch.isfinite(level.grad).all() for level in levels)


def test_yolox_loss_rejects_bad_targets_by_image_and_box() -> None:
    levels = random_levels(64, 64)
    loss = YoloxLoss(NUM_CLASSES)
    with pytest.raises(ValueError, match="image 0, gt box 1"):
        loss(levels, [torch.tensor([[0.0, 0.0, 10.0, 10.0], [5.0, 5.0, 5.0, 9.0]])], [torch.tensor([0, 1])])
    with pytest.raises(ValueError, match="image 0, gt box 0.*class 3"):
        loss(levels, [torch.tensor([[0.0, 0.0, 10.0, 10.0]])], [torch.tensor([3])])
    with pytest.raises(ValueError, match="built for 7"):
        YoloxLoss(7)(levels, [torch.zeros(0, 4)], [torch.zeros(0)])
    with pytest.raises(ValueError, match="gt for 2 / 2 images, the batch has 1"):
        loss(levels, [torch.zeros(0, 4)] * 2, [torch.zeros(0)] * 2)


# --- segmentation -------------------------------------------------------------------------------


def test_focal_and_dice_hand_values() -> None:
    logits = torch.tensor([2.0, 0.0, -1.0]).reshape(1, 3, 1, 1)
    p = torch.softmax(torch.tensor([2.0, 0.0, -1.0]), 0)[0]
    expected = 0.5 * (1 - p) ** 2 * -torch.log(p)
    torch.testing.assert_close(focal_loss(logits, torch.zeros(1, 1, 1, dtype=torch.long)), expected)
    # Two pixels, two classes, probabilities [0.8, 0.2] (label 0) and [0.3, 0.7] (label 1).
    logits = torch.log(torch.tensor([[0.8, 0.3], [0.2, 0.7]])).reshape(1, 2, 1, 2)
    dice = 1 - (2.6 / 3.1 + 2.4 / 2.9) / 2
    torch.testing.assert_close(dice_loss(logits, torch.tensor([[[0, 1]]])), torch.tensor(dice))


def test_ignored_pixels_contribute_nothing() -> None:
    generator = torch.Generator().manual_seed(0)
    logits = torch.randn(2, 9, 6, 7, generator=generator, requires_grad=True)
    target = torch.randint(0, 9, (2, 6, 7), generator=generator)
    ignored = torch.rand(2, 6, 7, generator=generator) < 0.4
    target[ignored] = 255
    loss = segmentation_loss(logits, target)
    loss.backward()
    assert (logits.grad.permute(0, 2, 3, 1)[ignored] == 0).all()
    assert (logits.grad.permute(0, 2, 3, 1)[~ignored] != 0).any()
    # The same loss from only the labelled pixels, laid out as one row.
    valid_logits = logits.detach().permute(0, 2, 3, 1)[~ignored].T.reshape(1, 9, 1, -1)
    torch.testing.assert_close(loss, segmentation_loss(valid_logits, target[~ignored].reshape(1, 1, -1)))


def test_all_ignored_batch_gives_zero_not_nan() -> None:
    logits = torch.randn(1, 9, 4, 4, requires_grad=True)
    target = torch.full((1, 4, 4), 255)
    loss = segmentation_loss(logits, target)
    loss.backward()
    assert loss.item() == 0.0
    assert (logits.grad == 0).all()


def test_segmentation_rejects_unknown_labels_and_shapes() -> None:
    target = torch.zeros(1, 4, 4, dtype=torch.long)
    target[0, 1, 2] = 12
    with pytest.raises(ValueError, match="labels such as 12, outside \\[0, 9\\)"):
        segmentation_loss(torch.zeros(1, 9, 4, 4), target)
    with pytest.raises(ValueError, match="same resolution"):
        segmentation_loss(torch.zeros(1, 9, 4, 4), torch.zeros(1, 8, 8, dtype=torch.long))


# --- multi-task weighting -----------------------------------------------------------------------


def test_uncertainty_weighting_gradient_matches_the_analytic_formula() -> None:
    weighting = UncertaintyWeighting()
    with torch.no_grad():
        weighting.log_var.copy_(torch.tensor([0.3, -0.5, 1.2, 0.0]))
    values = torch.tensor([2.0, 0.5, 1.5, 0.8], requires_grad=True)
    total = weighting(dict(zip(weighting.task_names, values)))
    total.backward()
    s = weighting.log_var.detach()
    torch.testing.assert_close(total.detach(), (torch.exp(-s) * values.detach() + 0.5 * s).sum())
    torch.testing.assert_close(weighting.log_var.grad, -torch.exp(-s) * values.detach() + 0.5)
    torch.testing.assert_close(values.grad, torch.exp(-s))


def test_uncertainty_weights_learn_toward_log_two_l() -> None:
    weighting = UncertaintyWeighting()
    losses = {name: torch.tensor(value) for name, value in zip(TASKS, [3.0, 0.2, 1.0, 0.05])}
    optimiser = torch.optim.SGD(weighting.parameters(), lr=1.0)
    for _ in range(300):
        optimiser.zero_grad()
        weighting(losses).backward()
        optimiser.step()
    learned = weighting.log_variances()
    for name, value in losses.items():
        assert learned[name] == pytest.approx(math.log(2 * value.item()), abs=1e-3)
    assert weighting.weights()["seg"] > weighting.weights()["box"]


def test_manual_weighting_and_key_checks() -> None:
    weighting = ManualWeighting({"box": 1.0, "obj": 2.0, "cls": 2.0, "seg": 5.0})
    losses = {name: torch.tensor(value) for name, value in zip(TASKS, [1.0, 0.5, 0.25, 0.1])}
    assert weighting(losses).item() == pytest.approx(1.0 + 1.0 + 0.5 + 0.5)
    with pytest.raises(ValueError, match="expected exactly"):
        weighting({"box": torch.tensor(1.0)})


class SharedTrunkModel(nn.Module):
    """One shared layer and three heads: tasks a, b, c; tests pick two or three of them."""

    def __init__(self) -> None:
        super().__init__()
        self.shared = nn.Linear(4, 8)
        self.heads = nn.ModuleDict({name: nn.Linear(8, 1) for name in "abc"})
        generator = torch.Generator().manual_seed(0)  # not the global generator nn.Linear used
        with torch.no_grad():
            for parameter in self.parameters():
                parameter.copy_(torch.randn(parameter.shape, generator=generator) * 0.5)

    def losses(
        self, x: torch.Tensor, targets: dict[str, torch.Tensor], scales: dict[str, float]
    ) -> dict[str, torch.Tensor]:
        features = torch.relu(self.shared(x))
        return {
            name: scale * ((self.heads[name](features) - targets[name]) ** 2).mean()
            for name, scale in scales.items()
        }


def task_data() -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    generator = torch.Generator().manual_seed(1)
    x = torch.randn(32, 4, generator=generator)
    return x, {"a": x[:, :1] * 2 - x[:, 1:2], "b": torch.sin(x[:, 2:3]), "c": x[:, 3:4] ** 2}


def shared_gradient_norm(loss: torch.Tensor, parameters: list[torch.Tensor]) -> torch.Tensor:
    grads = torch.autograd.grad(loss, parameters, retain_graph=True)
    return torch.sqrt(sum((g**2).sum() for g in grads))


def test_gradnorm_first_step_gradients() -> None:
    model, (x, targets) = SharedTrunkModel(), task_data()
    weighting = GradNorm(("a", "b", "c"), alpha=1.5)
    shared = list(model.shared.parameters())
    losses = model.losses(x, targets, {"a": 10.0, "b": 1.0, "c": 0.5})
    norms = torch.stack([shared_gradient_norm(losses[n], shared) for n in "abc"])
    assert (norms > norms.mean()).sum() == 1  # unequal signs: a target not held constant would show
    expected_shared = torch.autograd.grad(sum(losses.values()), shared, retain_graph=True)
    weighting(losses, shared).backward()
    # At the first step r_i = 1, so the target is the mean norm; d|G_i - t| / dw_i = sign * |g_i|.
    torch.testing.assert_close(weighting.task_weights.grad, torch.sign(norms - norms.mean()) * norms)
    for got, expected in zip(shared, expected_shared):
        torch.testing.assert_close(got.grad, expected)


def test_gradnorm_lowers_the_weight_of_the_task_with_larger_gradients() -> None:
    model, (x, targets) = SharedTrunkModel(), task_data()
    weighting = build_weighting("gradnorm", task_names=("a", "b"), alpha=1.5)
    shared = list(model.shared.parameters())
    scales = {"a": 10.0, "b": 1.0}
    optimiser = torch.optim.SGD([*model.parameters(), *weighting.parameters()], lr=0.02)
    for _ in range(30):
        optimiser.zero_grad()
        weighting(model.losses(x, targets, scales), shared).backward()
        optimiser.step()
    weighting(model.losses(x, targets, scales), shared)  # renormalises
    weights = weighting.weights()
    assert weights["a"] < 0.7 < 1.3 < weights["b"]
    assert weights["a"] + weights["b"] == pytest.approx(2.0)


def closed_form_two_task(g1: torch.Tensor, g2: torch.Tensor) -> float:
    return float(((g2 - g1) @ g2 / ((g1 - g2) @ (g1 - g2))).clamp(0, 1))


@pytest.mark.parametrize(
    "g1, g2", [([2.0, 0.0], [-1.0, 0.0]), ([1.0, 0.2], [-0.5, 1.0]), ([1.0, 1.0], [3.0, 3.5])]
)
def test_min_norm_weights_match_the_two_task_closed_form(g1: list[float], g2: list[float]) -> None:
    gradients = torch.tensor([g1, g2])
    alpha = min_norm_weights(gradients @ gradients.T)
    assert alpha[0].item() == pytest.approx(closed_form_two_task(*gradients), abs=1e-5)
    assert alpha.sum().item() == pytest.approx(1.0)


def test_min_norm_weights_beat_a_simplex_grid_for_three_tasks() -> None:
    gradients = torch.tensor([[1.0, 0.0, 0.5], [-0.6, 1.0, 0.0], [0.1, -0.8, -0.4]])
    alpha = min_norm_weights(gradients @ gradients.T)
    assert (alpha >= 0).all() and alpha.sum().item() == pytest.approx(1.0)
    steps = torch.linspace(0, 1, 101)
    grid = torch.cartesian_prod(steps, steps)
    grid = grid[grid.sum(1) <= 1]
    grid = torch.cat([grid, 1 - grid.sum(1, keepdim=True)], 1)
    best_on_grid = ((grid @ gradients) ** 2).sum(1).min()
    assert ((alpha @ gradients) ** 2).sum() <= best_on_grid + 1e-6


def test_mgda_weights_give_a_common_descent_direction() -> None:
    model, (x, targets) = SharedTrunkModel(), task_data()
    weighting = MGDA(("a", "b"))
    shared = list(model.shared.parameters())
    losses = model.losses(x, targets, {"a": 1.0, "b": 1.0})
    task_grads = [
        torch.cat([g.reshape(-1) for g in torch.autograd.grad(losses[name], shared, retain_graph=True)])
        for name in "ab"
    ]
    weighting(losses, shared).backward()
    weights = torch.tensor([weighting.weights()[n] for n in "ab"])
    assert (weights >= 0).all() and weights.sum().item() == pytest.approx(1.0)
    direction = torch.cat([p.grad.reshape(-1) for p in shared])
    torch.testing.assert_close(direction, weights[0] * task_grads[0] + weights[1] * task_grads[1])
    # The min-norm point d satisfies g_i . d >= |d|^2 for every task: no task gets worse.
    for gradient in task_grads:
        assert gradient @ direction >= direction @ direction - 1e-5


def test_gradient_methods_need_shared_parameters_and_names_are_checked() -> None:
    losses = {name: torch.tensor(1.0, requires_grad=True) for name in TASKS}
    for name in ("gradnorm", "mgda"):
        with pytest.raises(ValueError, match="needs shared_parameters"):
            build_weighting(name)(losses, None)
    with pytest.raises(ValueError, match="choose one of uncertainty, manual, gradnorm, mgda"):
        build_weighting("dwa")
    assert isinstance(build_weighting("uncertainty"), UncertaintyWeighting)
