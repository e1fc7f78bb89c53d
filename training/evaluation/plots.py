"""Images of an evaluation: PR curves, confusion matrices and prediction overlays.

Figures are drawn with matplotlib's object API (``Figure``, no pyplot) so nothing depends on a
display or on global plotting state; overlays are drawn with OpenCV on the model's input image.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
from matplotlib.figure import Figure

from edge_runtime.postprocess import PREDICT_CONF_THRESHOLD, Detections
from edge_runtime.waterscenes.schema import SEMANTIC_CLASSES, WATER_CLASS, Boxes
from training.evaluation.detection_confusion import CONFUSION_CONF_THRESHOLD, CONFUSION_IOU_THRESHOLD
from training.evaluation.evaluator import EvalReport, FrameOverlay

# BGR colours per detection class (pier, buoy, sailor, ship, boat, vessel, kayak, ...)
CLASS_COLOURS: tuple[tuple[int, int, int], ...] = (
    (0, 165, 255), (0, 0, 255), (255, 0, 255), (0, 255, 0), (255, 255, 0), (255, 0, 0), (0, 255, 255),
)
WATER_TINT_BGR = (255, 128, 0)
WATER_TINT_ALPHA = 0.35
GROUND_TRUTH_BGR = (255, 255, 255)
DISPLAY_LONG_SIDE = 640


def class_colour(index: int) -> tuple[int, int, int]:
    return CLASS_COLOURS[index % len(CLASS_COLOURS)]


def draw_overlay(
    image_rgb: np.ndarray,
    detections: Detections,
    segmentation: np.ndarray,
    class_names: Sequence[str],
    *,
    ground_truth: Boxes | None = None,
    score_threshold: float = PREDICT_CONF_THRESHOLD,
    water_index: int = SEMANTIC_CLASSES.index(WATER_CLASS),
    display_long_side: int = DISPLAY_LONG_SIDE,
) -> np.ndarray:
    """A BGR image: the predicted water tinted, labelled boxes thin white, detections with
    score >= ``score_threshold`` in their class colour with "class score". Small inputs are
    enlarged by a whole factor (pixel-exact) until the long side reaches ``display_long_side``,
    so labels stay legible on a 320x320 input."""
    factor = max(1, display_long_side // max(image_rgb.shape[:2]))
    canvas = cv2.cvtColor(np.ascontiguousarray(image_rgb, np.uint8), cv2.COLOR_RGB2BGR)
    canvas = cv2.resize(canvas, None, fx=factor, fy=factor, interpolation=cv2.INTER_NEAREST)
    water = np.kron(np.asarray(segmentation) == water_index, np.ones((factor, factor), bool))
    tint = np.empty_like(canvas)
    tint[:] = WATER_TINT_BGR
    canvas[water] = cv2.addWeighted(canvas, 1 - WATER_TINT_ALPHA, tint, WATER_TINT_ALPHA, 0)[water]
    text_scale = max(0.4, min(canvas.shape[:2]) / 1000)
    if ground_truth is not None:
        for box in np.round(ground_truth.xyxy * factor).astype(int):
            cv2.rectangle(canvas, (box[0], box[1]), (box[2], box[3]), GROUND_TRUTH_BGR, 1)
    for box, score, cls in zip(np.round(detections.xyxy * factor).astype(int), detections.scores, detections.classes):
        if score < score_threshold:
            continue
        colour = class_colour(int(cls))
        cv2.rectangle(canvas, (box[0], box[1]), (box[2], box[3]), colour, 2)
        label = f"{class_names[int(cls)]} {score:.2f}"
        (width, height), baseline = cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, text_scale, 1)
        top = max(box[1], height + baseline)
        cv2.rectangle(canvas, (box[0], top - height - baseline), (box[0] + width, top), colour, -1)
        cv2.putText(canvas, label, (box[0], top - baseline), cv2.FONT_HERSHEY_SIMPLEX, text_scale, (0, 0, 0), 1,
                    cv2.LINE_AA)
    return canvas


def write_image(path: Path, image_bgr: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image_bgr):
        raise OSError(f"{path}: OpenCV could not write the image (is the folder writable?)")
    return path


def plot_pr_curves(report: EvalReport, path: Path) -> Path:
    """Per-class precision-recall at IoU 0.5, straight from COCOeval's precision array."""
    recall = report.coco.recall_thresholds
    precision = report.coco.precision_iou50  # (R, K), -1 where a class has no objects
    figure = Figure(figsize=(7, 5), dpi=100)
    axes = figure.subplots()
    plotted = []
    for k, name in enumerate(report.class_names):
        if (precision[:, k] > -1).any():
            axes.plot(recall, precision[:, k], linewidth=1, label=f"{name} AP50 {report.coco.ap50_per_class[k]:.3f}")
            plotted.append(k)
    if plotted:
        mean = precision[:, plotted].mean(axis=1)
        axes.plot(recall, mean, color="black", linewidth=3, label=f"all classes mAP50 {report.coco.map50:.3f}")
        axes.legend(loc="lower left", fontsize=8)
    else:
        axes.text(0.5, 0.5, "no labelled objects", ha="center", va="center")
    axes.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="recall", ylabel="precision",
             title=f"Precision-recall at IoU 0.5 ({report.frames} frames)")
    axes.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path)
    return path


def plot_confusion(matrix: np.ndarray, labels: Sequence[str], path: Path, *, title: str, xlabel: str, ylabel: str,
                   normalise_axis: int) -> Path:
    """Colours normalised along ``normalise_axis`` (so rare classes stay readable), raw counts written."""
    matrix = np.asarray(matrix, np.float64)
    totals = matrix.sum(axis=normalise_axis, keepdims=True)
    fractions = np.divide(matrix, totals, out=np.zeros_like(matrix), where=totals > 0)
    size = 2.5 + 0.6 * len(labels)
    figure = Figure(figsize=(size + 1, size), dpi=100)
    axes = figure.subplots()
    image = axes.imshow(fractions, cmap="Blues", vmin=0, vmax=1)
    figure.colorbar(image, ax=axes, fraction=0.046, pad=0.04)
    ticks = np.arange(len(labels))
    axes.set_xticks(ticks, labels, rotation=45, ha="right")
    axes.set_yticks(ticks, labels)
    for row in range(matrix.shape[0]):
        for col in range(matrix.shape[1]):
            if matrix[row, col]:
                colour = "white" if fractions[row, col] > 0.5 else "black"
                axes.text(col, row, f"{int(matrix[row, col])}", ha="center", va="center", fontsize=7, color=colour)
    axes.set(title=title, xlabel=xlabel, ylabel=ylabel)
    figure.tight_layout()
    figure.savefig(path)
    return path


def overlay_path(out_dir: Path, frame_id: str) -> Path:
    return out_dir / f"{frame_id}.png"


def write_overlay(out_dir: Path, overlay: FrameOverlay, class_names: Sequence[str],
                  score_threshold: float = PREDICT_CONF_THRESHOLD) -> Path:
    image = draw_overlay(
        overlay.image_rgb, overlay.detections, overlay.segmentation, class_names,
        ground_truth=overlay.ground_truth, score_threshold=score_threshold,
    )
    return write_image(overlay_path(out_dir, overlay.frame_id), image)


def write_plots(report: EvalReport, out_dir: str | Path) -> list[Path]:
    """pr_curves.png, detection_confusion.png, segmentation_confusion.png and overlays/*.png."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = [
        plot_pr_curves(report, out_dir / "pr_curves.png"),
        plot_confusion(
            report.detection_confusion, [*report.class_names, "background"], out_dir / "detection_confusion.png",
            title=f"Detections (conf {CONFUSION_CONF_THRESHOLD}, IoU {CONFUSION_IOU_THRESHOLD}), colour = share of each true class",
            xlabel="true", ylabel="predicted", normalise_axis=0,
        ),
        plot_confusion(
            report.segmentation_confusion, report.segmentation_classes, out_dir / "segmentation_confusion.png",
            title="Segmentation pixels, colour = share of each true class",
            xlabel="predicted", ylabel="true", normalise_axis=1,
        ),
    ]
    written += [write_overlay(out_dir / "overlays", overlay, report.class_names) for overlay in report.overlays]
    return written
