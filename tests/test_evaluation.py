"""Evaluation: the metric code against pycocotools on cases whose answer is known analytically,
mIoU from known confusion matrices, the adverse-condition subsets, the plots, `evaluate()` end
to end (an oracle model with known answers and a random-weights nano model) and the CLI."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from helpers import write_root
from torch import Tensor, nn

from edge_runtime.postprocess import Detections
from edge_runtime.waterscenes.schema import (
    DETECTION_CLASSES,
    SEMANTIC_CLASSES,
    SEMANTIC_IGNORE,
    Boxes,
    Calibration,
    RadarPoints,
    Sample,
)
from training import cli as train_cli
from training.data import WaterScenesDataset, build_loader
from training.engine.checkpoint import Checkpoint, save_checkpoint
from training.engine.config import ExperimentConfig
from training.evaluation.coco import CocoEvaluation
from training.evaluation.conditions import frames_where, frames_with_small_objects, is_dark, is_dim
from training.evaluation.detection_confusion import detection_confusion
from training.evaluation.evaluator import evaluate
from training.evaluation.plots import draw_overlay, write_plots
from training.evaluation.segmentation import batch_confusion, drivable_miou, iou_per_class, object_miou
from training.model import AsyVrnetOutput, build_model

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
INPUT_SIZE = (64, 64)
SOURCE_SIZE = (128, 96)  # letterboxed to 64x64: scale 0.5, 8 rows of padding top and bottom
WATER = SEMANTIC_CLASSES.index("water")
K = len(DETECTION_CLASSES)
SHIP, BOAT, PIER, KAYAK, BUOY = (DETECTION_CLASSES.index(n) for n in ("ship", "boat", "pier", "kayak", "buoy"))


def gt(xyxy: list[list[float]], classes: list[int]) -> Boxes:
    return Boxes(np.array(xyxy, np.float32).reshape(-1, 4), np.array(classes))


def dt(xyxy: list[list[float]], scores: list[float], classes: list[int]) -> Detections:
    return Detections(np.array(xyxy, np.float32).reshape(-1, 4), np.array(scores), np.array(classes))


# --- COCO metrics (pycocotools) on known cases ---------------------------------------------


def test_perfect_predictions_score_one_and_absent_classes_are_nan() -> None:
    truth = [gt([[10, 10, 60, 50], [70, 20, 90, 90]], [SHIP, BOAT]), gt([[5, 5, 200, 100]], [SHIP])]
    found = [dt([[10, 10, 60, 50], [70, 20, 90, 90]], [0.9, 0.8], [SHIP, BOAT]), dt([[5, 5, 200, 100]], [0.7], [SHIP])]
    metrics = CocoEvaluation(truth, found, K).metrics()
    assert metrics.map50_95 == pytest.approx(1.0)
    assert metrics.map50 == pytest.approx(1.0)
    assert metrics.ar50_95 == pytest.approx(1.0)
    assert metrics.ap50_95_per_class[[SHIP, BOAT]] == pytest.approx([1.0, 1.0])
    others = [k for k in range(K) if k not in (SHIP, BOAT)]
    assert np.isnan(metrics.ap50_95_per_class[others]).all()  # no objects: not measured, not 0


def test_one_of_two_objects_found() -> None:
    # precision 1 up to recall 0.5, nothing beyond: 51 of COCO's 101 recall points
    truth = [gt([[10, 10, 50, 50], [60, 60, 100, 100]], [BOAT, BOAT])]
    metrics = CocoEvaluation(truth, [dt([[10, 10, 50, 50]], [0.9], [BOAT])], K).metrics()
    assert metrics.map50_95 == pytest.approx(51 / 101)
    assert metrics.map50 == pytest.approx(51 / 101)
    assert metrics.ar50_95 == pytest.approx(0.5)


def test_box_at_iou_0_62_counts_up_to_threshold_0_6() -> None:
    truth = [gt([[0, 0, 100, 100]], [PIER])]
    found = [dt([[0, 0, 100, 62]], [0.9], [PIER])]  # IoU 6200 / 10000
    metrics = CocoEvaluation(truth, found, K).metrics()
    assert metrics.map50 == pytest.approx(1.0)
    assert metrics.map75 == pytest.approx(0.0)
    assert metrics.map50_95 == pytest.approx(0.3)  # matched at IoU 0.50, 0.55, 0.60 of ten thresholds
    assert metrics.ar50_95 == pytest.approx(0.3)


def test_wrong_class_scores_zero() -> None:
    metrics = CocoEvaluation([gt([[10, 10, 60, 60]], [SHIP])], [dt([[10, 10, 60, 60]], [0.9], [BOAT])], K).metrics()
    assert metrics.map50_95 == 0.0 and metrics.ar50_95 == 0.0
    assert metrics.ap50_95_per_class[SHIP] == 0.0
    assert np.isnan(metrics.ap50_95_per_class[BOAT])  # a class with no objects has no AP


def test_frame_subsets_and_small_objects() -> None:
    truth = [gt([[0, 0, 20, 20]], [BUOY]), gt([[0, 0, 100, 100]], [BUOY])]
    found = [dt([[0, 0, 20, 20]], [0.9], [BUOY]), Detections.empty()]
    evaluation = CocoEvaluation(truth, found, K)
    assert evaluation.metrics([0]).map50_95 == pytest.approx(1.0)
    assert evaluation.metrics([1]).map50_95 == pytest.approx(0.0)
    overall = evaluation.metrics()
    assert overall.map50_95 == pytest.approx(51 / 101)
    assert overall.map50_95_small == pytest.approx(1.0)  # the 20x20 box is COCO small, and found
    assert overall.map50_small == pytest.approx(1.0)
    assert overall.map50_large == pytest.approx(0.0)  # 100x100 >= 96^2: large, and missed
    assert math.isnan(overall.map50_medium)  # no object between 32^2 and 96^2


def test_nothing_to_measure_is_nan_and_bad_classes_are_refused() -> None:
    empty = CocoEvaluation([Boxes.empty()], [dt([[0, 0, 5, 5]], [0.9], [0])], K)
    assert math.isnan(empty.metrics().map50_95) and math.isnan(empty.metrics().ar50_95)
    assert math.isnan(CocoEvaluation([gt([[0, 0, 5, 5]], [0])], [Detections.empty()], K).metrics([]).map50)
    with pytest.raises(ValueError, match="class 9 is outside 0..6"):
        CocoEvaluation([gt([[0, 0, 5, 5]], [9])], [Detections.empty()], K)
    with pytest.raises(ValueError, match="2 frames of ground truth but 1"):
        CocoEvaluation([Boxes.empty(), Boxes.empty()], [Detections.empty()], K)


# --- segmentation ---------------------------------------------------------------------------


def test_iou_from_a_known_confusion_matrix() -> None:
    confusion = np.array([[5, 1, 0], [2, 3, 0], [0, 0, 0]])
    ious = iou_per_class(confusion)
    assert ious[:2] == pytest.approx([5 / 8, 3 / 6])
    assert np.isnan(ious[2])  # in neither labels nor predictions


def test_object_and_drivable_miou_pick_their_classes() -> None:
    confusion = np.zeros((9, 9), np.int64)
    ship, buoy = SEMANTIC_CLASSES.index("ship"), SEMANTIC_CLASSES.index("buoy")
    confusion[WATER, WATER], confusion[WATER, 0] = 90, 10  # water IoU 0.9
    confusion[ship, ship], confusion[ship, buoy] = 6, 4  # ship 6 / 10, buoy 0 / 4
    confusion[0, 0] = 1000  # background is in neither mean
    assert drivable_miou(confusion) == pytest.approx(0.9)
    assert object_miou(confusion) == pytest.approx((0.6 + 0.0) / 2)  # the 5 absent object classes left out
    assert math.isnan(object_miou(np.zeros((9, 9))))


def test_batch_confusion_counts_per_frame_and_ignores_255() -> None:
    labels = torch.tensor([[[0, 1], [255, 2]], [[2, 2], [1, 200]]])
    predictions = torch.tensor([[[0, 2], [1, 2]], [[2, 0], [1, 1]]])
    confusion = batch_confusion(labels, predictions, 3).numpy()
    expected = np.zeros((2, 3, 3), np.int64)
    for frame, truth, predicted in [(0, 0, 0), (0, 1, 2), (0, 2, 2), (1, 2, 2), (1, 2, 0), (1, 1, 1)]:
        expected[frame, truth, predicted] += 1
    np.testing.assert_array_equal(confusion, expected)


# --- conditions and the detection confusion matrix -----------------------------------------


def test_condition_subsets_select_the_right_frames() -> None:
    conditions = [{"time": "night"}, {"time": "daytime", "lighting": "dim"}, {}, {"time": "Nightfall "},
                  {"time": "daytime", "lighting": "normal"}]
    assert frames_where(conditions, is_dark).tolist() == [0, 3]
    assert frames_where(conditions, is_dim).tolist() == [1]
    boxes = [gt([[0, 0, 40, 40]], [0]), gt([[0, 0, 31, 33]], [0]), Boxes.empty(), gt([[0, 0, 10, 10], [0, 0, 50, 50]], [0, 1])]
    assert frames_with_small_objects(boxes).tolist() == [1, 3]  # 31 x 33 = 1023 < 32^2


def test_detection_confusion_counts_matches_misses_and_false_alarms() -> None:
    truth = [gt([[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 50], [60, 60, 70, 70]], [SHIP, BOAT, PIER, PIER])]
    found = [dt(
        [[0, 0, 10, 10], [20, 20, 30, 30], [40, 40, 50, 52], [80, 80, 90, 90], [60, 60, 70, 70], [60, 60, 64, 64]],
        [0.9, 0.8, 0.7, 0.6, 0.2, 0.9],
        [SHIP, SHIP, PIER, KAYAK, PIER, PIER],
    )]
    matrix = detection_confusion(truth, found, K)
    background = K
    assert matrix[SHIP, SHIP] == 1  # right class
    assert matrix[SHIP, BOAT] == 1  # boat detected as ship
    assert matrix[PIER, PIER] == 1  # IoU 100/120 > 0.45
    assert matrix[background, PIER] == 1  # 0.2 < conf 0.25 does not count; IoU 0.16 too low: missed
    assert matrix[KAYAK, background] == 1 and matrix[PIER, background] == 1  # false alarms
    assert matrix.sum() == 6


# --- a tiny dataset, an oracle model and evaluate() end to end ------------------------------

# frame id -> (conditions, boxes in source pixels, classes); input boxes are (x / 2, y / 2 + 8)
FRAMES = {
    "00001": ({"time": "daytime", "lighting": "normal"}, [[8, 16, 88, 76], [96, 20, 116, 40]], [SHIP, KAYAK]),
    "00002": ({"time": "night", "lighting": "normal"}, [[10, 30, 100, 90]], [BOAT]),
    "00003": ({"time": "daytime", "lighting": "dim"}, [[0, 10, 100, 60]], [PIER]),
    "00004": ({}, [], []),
}
DARK_FRAME = 1  # position of 00002 in the split


def frame_sample(frame_id: str) -> Sample:
    conditions, xyxy, classes = FRAMES[frame_id]
    width, height = SOURCE_SIZE
    yy, xx = np.mgrid[0:height, 0:width]
    image = np.stack([xx, yy, np.full_like(xx, 60)], axis=2).astype(np.uint8)
    semantic = np.zeros((height, width), np.uint8)
    semantic[height // 2:] = WATER
    for (x1, y1, x2, y2), cls in zip(xyxy, classes):
        semantic[y1:y2, x1:x2] = SEMANTIC_CLASSES.index(DETECTION_CLASSES[cls])
    return Sample(
        frame_id=frame_id, image=image, radar=RadarPoints.empty(),
        calib=Calibration(np.eye(4), np.hstack([np.eye(3), np.zeros((3, 1))])),
        boxes=gt(xyxy, classes) if xyxy else Boxes.empty(), semantic=semantic, conditions=conditions,
    )


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_root(tmp_path_factory.mktemp("waterscenes"), [(frame_sample(frame_id), "val") for frame_id in FRAMES])


@pytest.fixture(scope="module")
def loader(dataset_root: Path) -> torch.utils.data.DataLoader:
    dataset = WaterScenesDataset(dataset_root, "val", input_size=INPUT_SIZE)
    return build_loader(dataset, batch_size=len(FRAMES), shuffle=False, workers=0, seed=0)


class OracleModel(nn.Module):
    """Outputs that decode to exactly the batch's labelled boxes and masks, except on ``blind``
    frames (nothing detected, all background): a model whose scores are known in advance."""

    strides = (8, 16, 32)
    num_classes = K
    num_seg_classes = len(SEMANTIC_CLASSES)

    def __init__(self, boxes: list[Tensor], classes: list[Tensor], segmentation: Tensor, blind: set[int]) -> None:
        super().__init__()
        self.boxes, self.classes, self.segmentation, self.blind = boxes, classes, segmentation, blind

    def forward(self, image: Tensor, radar: Tensor) -> AsyVrnetOutput:
        batch, _, height, width = image.shape
        levels = [torch.zeros(batch, 5 + K, height // s, width // s) for s in self.strides]
        for level in levels:
            level[:, 4:] = -20.0  # objectness and classes: no
        stride, finest = self.strides[0], levels[0]
        labels = self.segmentation.clone()
        labels[labels == SEMANTIC_IGNORE] = 0
        for frame in range(batch):
            if frame in self.blind:
                labels[frame] = 0
                continue
            for (x1, y1, x2, y2), cls in zip(self.boxes[frame].tolist(), self.classes[frame].tolist()):
                cx, cy = (x1 + x2) / 2 / stride, (y1 + y2) / 2 / stride
                col, row = int(cx), int(cy)
                finest[frame, :4, row, col] = torch.tensor(
                    [cx - col, cy - row, math.log((x2 - x1) / stride), math.log((y2 - y1) / stride)]
                )
                finest[frame, 4, row, col] = 20.0
                finest[frame, 5 + cls, row, col] = 20.0
        segmentation = nn.functional.one_hot(labels, self.num_seg_classes).permute(0, 3, 1, 2).float() * 20.0
        return AsyVrnetOutput(detection=tuple(levels), segmentation=segmentation)


def oracle_report(loader: torch.utils.data.DataLoader, blind: set[int]):
    batch = next(iter(loader))
    model = OracleModel(batch.boxes, batch.classes, batch.segmentation, blind)
    return evaluate(model, loader, progress=False, overlay_frames=2), batch


def test_evaluate_scores_an_oracle_perfectly(loader: torch.utils.data.DataLoader) -> None:
    report, _ = oracle_report(loader, blind=set())
    assert report.headline() == pytest.approx(
        {"map50_95": 1.0, "map50": 1.0, "ar50_95": 1.0, "object_miou": 1.0, "drivable_miou": 1.0}
    )
    assert report.objects_per_class[[SHIP, KAYAK, BOAT, PIER]].tolist() == [1, 1, 1, 1]
    assert np.trace(report.detection_confusion) == 4 and report.detection_confusion.sum() == 4


def test_evaluate_adverse_table_follows_the_frames_conditions(loader: torch.utils.data.DataLoader) -> None:
    report, batch = oracle_report(loader, blind={DARK_FRAME})  # the night frame's boat missed
    assert report.coco.map50_95 == pytest.approx(0.75)  # ship, kayak, pier found; boat not
    assert report.coco.ap50_95_per_class[BOAT] == 0.0
    water = (batch.segmentation == WATER).sum(dim=(1, 2)).numpy()
    assert report.drivable_miou == pytest.approx(1 - water[DARK_FRAME] / water.sum())
    dark, dim, small = report.adverse["dark"], report.adverse["dim"], report.adverse["small"]
    assert (dark.frames, dark.objects, dark.map50_95, dark.drivable_miou) == (1, 1, 0.0, 0.0)
    assert (dim.frames, dim.objects) == (1, 1)
    assert dim.map50_95 == pytest.approx(1.0) and dim.drivable_miou == pytest.approx(1.0)
    # only the kayak (10 x 10 input pixels) is small; its frame's segmentation is perfect
    assert (small.frames, small.objects) == (1, 1)
    assert small.map50_95 == pytest.approx(1.0) and small.object_miou == pytest.approx(1.0)
    assert report.detection_confusion[K, BOAT] == 1  # the missed boat is in the background row
    assert json.loads(json.dumps(report.to_dict(), allow_nan=False))["adverse"]["dark"]["map50_95"] == 0.0


def test_evaluate_random_nano_model_runs_and_stays_in_range(loader: torch.utils.data.DataLoader) -> None:
    torch.manual_seed(0)
    model = build_model("asy-vrnet-nano").train()
    report = evaluate(model, loader, progress=False)
    assert model.training  # handed back in the mode it came in
    assert report.frames == len(FRAMES) and report.input_size == INPUT_SIZE
    for name, value in report.headline().items():
        assert math.isfinite(value) and 0.0 <= value <= 1.0, (name, value)
    labelled = sum(int((loader.dataset[i]["segmentation"] != SEMANTIC_IGNORE).sum()) for i in range(len(FRAMES)))
    assert report.segmentation_confusion.sum() == labelled  # every labelled pixel once, padding never
    json.dumps(report.to_dict(), allow_nan=False)


# --- plots ------------------------------------------------------------------------------------


def is_png(path: Path) -> bool:
    return path.read_bytes()[:8] == PNG_SIGNATURE and cv2.imread(str(path)) is not None


def test_plots_are_valid_pngs(loader: torch.utils.data.DataLoader, tmp_path: Path) -> None:
    report, _ = oracle_report(loader, blind={DARK_FRAME})
    written = write_plots(report, tmp_path)
    names = sorted(str(path.relative_to(tmp_path)) for path in written)
    assert names == ["detection_confusion.png", "overlays/00001.png", "overlays/00003.png",
                     "pr_curves.png", "segmentation_confusion.png"]
    assert all(is_png(path) for path in written)


def test_overlay_tints_water_and_draws_confident_boxes() -> None:
    image = np.full((96, 96, 3), 100, np.uint8)
    segmentation = np.zeros((96, 96), np.int64)
    segmentation[64:] = WATER
    detections = dt([[10, 30, 40, 50], [60, 30, 90, 50]], [0.9, 0.1], [SHIP, BOAT])
    overlay = draw_overlay(image, detections, segmentation, DETECTION_CLASSES, display_long_side=96)
    assert overlay.shape == (96, 96, 3)
    assert (overlay[64:] != 100).any(axis=2).all()  # water tinted
    assert (overlay[56:64] == 100).all()  # dry pixels away from any box untouched
    assert (overlay[50, 12:38] != 100).any(axis=1).all()  # the 0.9 ship's bottom edge is drawn
    assert (overlay[50, 62:88] == 100).all()  # the 0.1 boat is below the drawing threshold
    enlarged = draw_overlay(image, detections, segmentation, DETECTION_CLASSES, display_long_side=640)
    assert enlarged.shape == (576, 576, 3)  # a whole factor (6): pixels stay square and aligned
    assert (enlarged[6 * 64:] != 100).any(axis=2).all() and (enlarged[6 * 56:6 * 64] == 100).all()


# --- the commands -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A checkpoint with the keys training/engine/checkpoint.py requires, holding a random-weights
    nano model at 64x64."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("run") / "best.pt"
    config = ExperimentConfig().replace("data", input_size=INPUT_SIZE)
    save_checkpoint(path, Checkpoint.of_weights(build_model("asy-vrnet-nano").state_dict(), config))
    return path


def test_eval_command_prints_one_json_object_and_writes_its_files(
    checkpoint: Path, dataset_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = train_cli.main(["eval", "--weights", str(checkpoint), "--data", str(dataset_root), "--split", "val",
                             "--json", "--workers", "0", "--no-progress", "--overlays", "1", "--out", str(tmp_path)])
    assert status == 0
    summary = json.loads(capsys.readouterr().out)  # exactly one JSON object, no pycocotools chatter
    assert summary["frames"] == len(FRAMES) and summary["split"] == "val"
    assert set(summary["headline"]) == {"map50_95", "map50", "ar50_95", "object_miou", "drivable_miou"}
    assert set(summary["adverse"]) == {"dark", "dim", "small"}
    assert json.loads((tmp_path / "report.json").read_text()) == summary
    assert all(is_png(tmp_path / name) for name in summary["files"] if name.endswith(".png"))
    assert "overlays/00001.png" in summary["files"]


def test_eval_command_names_a_missing_split(
    checkpoint: Path, dataset_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    status = train_cli.main(["eval", "--weights", str(checkpoint), "--data", str(dataset_root), "--split", "test",
                             "--workers", "0", "--no-progress"])
    assert status == 2
    assert "no split 'test'" in capsys.readouterr().err


def test_predict_command_writes_overlays_and_video(
    checkpoint: Path, dataset_root: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    video = tmp_path / "seq.mp4"
    status = train_cli.main(["predict", "--weights", str(checkpoint), "--data", str(dataset_root), "--ids", "00003",
                             "00001", "--out", str(tmp_path), "--video", str(video), "--workers", "0", "--no-progress"])
    assert status == 0
    assert sorted(path.name for path in tmp_path.glob("*.png")) == ["00001.png", "00003.png"]
    assert all(is_png(path) for path in tmp_path.glob("*.png"))
    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 2
    capture.release()
    status = train_cli.main(["predict", "--weights", str(checkpoint), "--data", str(dataset_root), "--ids", "07",
                             "--out", str(tmp_path), "--workers", "0", "--no-progress"])
    assert status == 2 and "--ids: no frame '07'" in capsys.readouterr().err
