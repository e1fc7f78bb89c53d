"""`usv-train eval` (the paper's metrics of a checkpoint on a split, plots and overlays) and
`usv-train predict` (overlay images, or an mp4, of the model's detections and water mask)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from edge_runtime.cli_support import parse_hw
from edge_runtime.postprocess import EVAL_CONF_THRESHOLD, MAX_DETECTIONS, NMS_IOU_THRESHOLD, PREDICT_CONF_THRESHOLD

DEVICES = ("auto", "cpu", "cuda")


def probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number in [0, 1]")
    return value


def positive_int(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive whole number")
    return int(text)


def add_model_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by eval and predict: which checkpoint, which data, where to run."""
    parser.add_argument("--weights", required=True, type=Path, metavar="CKPT",
                        help="checkpoint written by `usv-train train` (best.pt or last.pt); its EMA weights are used")
    parser.add_argument("--data", required=True, type=Path, metavar="ROOT", help="WaterScenes dataset root")
    parser.add_argument("--img-size", type=parse_hw, default=None, metavar="HxW",
                        help="input size, height x width, multiples of 32 (default: the checkpoint's training size)")
    parser.add_argument("--batch-size", type=positive_int, default=8, metavar="N", help="frames per batch (default 8)")
    parser.add_argument("--workers", type=int, default=2, metavar="N",
                        help="data loading processes; 0 loads in the main process (default 2)")
    parser.add_argument("--device", choices=DEVICES, default="auto", help="auto: cuda when available (default auto)")
    parser.add_argument("--iou-threshold", type=probability, default=NMS_IOU_THRESHOLD, metavar="IOU",
                        help=f"class-aware NMS IoU (default {NMS_IOU_THRESHOLD}, as the runtime)")
    parser.add_argument("--max-detections", type=positive_int, default=MAX_DETECTIONS, metavar="N",
                        help=f"boxes kept per frame (default {MAX_DETECTIONS}; COCO AR counts the best 100)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def register(subparsers: argparse._SubParsersAction) -> None:
    evaluation = subparsers.add_parser(
        "eval",
        help="score a checkpoint on a split: COCO mAP/AR, mIoU, adverse conditions, plots",
        description="""\
Run a checkpoint over one split of a WaterScenes dataset and report what the
paper reports:

  detection     COCO mAP50-95, mAP50, AR50-95 (AR@100) and AP per class, by
                pycocotools, on boxes in input (letterboxed) pixels, so
                "small" means area < 32^2 at the evaluated size
  segmentation  object mIoU (mean IoU of the 7 object classes; a class absent
                from labels and predictions is left out) and drivable mIoU
                (IoU of water), from the pixel confusion matrix
  adverse       the paper's table: dark (time night or nightfall), dim
                (lighting dim), small objects (COCO small; mIoU on the frames
                holding them), each with frames, objects, mAPs and mIoUs

Detections go through the runtime's own decoding and NMS (score = obj x cls,
conf >= --conf-threshold, class-aware NMS), exactly as on the vessel.

Written to --out: report.json, pr_curves.png (per class, IoU 0.5),
detection_confusion.png (YOLO style: conf 0.25, IoU 0.45, background
row/column), segmentation_confusion.png and overlays/ID.png (input image,
water tinted, boxes with class and score, labels in white).
A metric with nothing to measure (e.g. no dark frames) is shown as "-" and is
null in JSON, never 0.""",
        epilog="""\
exit status: 0 on success, 2 when the checkpoint, dataset or split cannot be used.

examples:
  usv-train eval --weights runs/nano/best.pt --data /data/WaterScenes --split val
  usv-train eval --weights best.pt --data data/synth --split test --json > test.json""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model_arguments(evaluation)
    evaluation.add_argument("--split", default="val", metavar="SPLIT",
                            help="ROOT/SPLIT.txt lists the frames (default val)")
    evaluation.add_argument("--conf-threshold", type=probability, default=EVAL_CONF_THRESHOLD, metavar="CONF",
                            help=f"lowest score kept (default {EVAL_CONF_THRESHOLD}: COCO needs the low-score tail)")
    evaluation.add_argument("--out", type=Path, default=None, metavar="DIR",
                            help="folder for report.json and the images (default runs/eval/CKPT-SPLIT)")
    evaluation.add_argument("--overlays", type=int, default=8, metavar="N",
                            help="overlay images to write, spread over the split (default 8; 0 for none)")
    evaluation.add_argument("--json", action="store_true", help="print one JSON object on stdout instead of tables")
    evaluation.set_defaults(handler=run_eval)

    predict = subparsers.add_parser(
        "predict",
        help="draw the model's detections and water mask on frames (images or an mp4)",
        description="""\
Run a checkpoint on frames of a WaterScenes dataset and write one overlay
image per frame to --out: the model's input image (letterboxed), the predicted
water tinted and every detection with score >= --conf-threshold as a box
labelled with class and score. Frames come from --ids, else from --split,
else all frames of ROOT, in that order (a sequence stays in time order);
--video also writes them as one mp4.""",
        epilog="""\
exit status: 0 on success, 2 when the checkpoint, dataset, split or ids cannot be used.

examples:
  usv-train predict --weights best.pt --data /data/WaterScenes --ids 00001 00002 --out pred/
  usv-train predict --weights best.pt --data data/seq --split test --out pred/ --video pred/test.mp4""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model_arguments(predict)
    frames = predict.add_mutually_exclusive_group()
    frames.add_argument("--split", default=None, metavar="SPLIT", help="the frames of ROOT/SPLIT.txt")
    frames.add_argument("--ids", nargs="+", default=None, metavar="ID", help="these frame ids, in this order")
    predict.add_argument("--out", required=True, type=Path, metavar="DIR", help="folder for the overlay images")
    predict.add_argument("--conf-threshold", type=probability, default=PREDICT_CONF_THRESHOLD, metavar="CONF",
                         help=f"lowest score drawn (default {PREDICT_CONF_THRESHOLD}, the runtime's)")
    predict.add_argument("--video", type=Path, default=None, metavar="FILE.mp4",
                         help="also write the overlays, in frame order, as one mp4")
    predict.add_argument("--fps", type=float, default=10.0, help="frame rate of --video (default 10)")
    predict.set_defaults(handler=run_predict)


class UsageError(Exception):
    """A problem with what the user asked for; printed as one line, exit status 2."""


def fail(command: str, error: BaseException) -> int:
    message = error.args[0] if isinstance(error, KeyError) and error.args else str(error)
    print(f"usv-train {command}: error: {message}", file=sys.stderr)
    return 2


def resolve_device(name: str) -> str:
    import torch

    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device cuda: torch sees no CUDA device here; use --device cpu")
    return name


def select_frames(dataset: Any, ids: list[str]) -> Any:
    """The dataset's frames ``ids``, in that order; an unknown id is a usage error naming it."""
    from torch.utils.data import Subset

    position = {frame_id: index for index, frame_id in enumerate(dataset.frame_ids)}
    unknown = [frame_id for frame_id in ids if frame_id not in position]
    if unknown:
        raise UsageError(
            f"--ids: no frame {', '.join(map(repr, unknown[:5]))}{' ...' if len(unknown) > 5 else ''} in "
            f"{dataset.scenes.root} (ids are image file names without the extension, e.g. "
            f"{dataset.frame_ids[0]!r})"
        )
    return Subset(dataset, [position[frame_id] for frame_id in ids])


def open_model_and_data(args: argparse.Namespace, split: str | None, ids: list[str] | None) -> tuple[Any, Any, Any, str]:
    """(model, checkpoint info, loader, device) for eval and predict; ``split`` None = all frames."""
    from training.data import WaterScenesDataset, build_loader
    from training.engine.checkpoint import load_for_inference

    if args.workers < 0:
        raise UsageError(f"--workers {args.workers}: must be >= 0")
    device = resolve_device(args.device)
    model, info = load_for_inference(args.weights, map_location=device)
    dataset = WaterScenesDataset(
        args.data, split, input_size=args.img_size or info.input_size, radar_frames=info.radar_frames,
        revp=info.revp, augment=None,
    )
    if ids:
        dataset = select_frames(dataset, ids)
    loader = build_loader(dataset, batch_size=args.batch_size, shuffle=False, workers=args.workers, seed=0)
    return model, info, loader, device


def format_metric(value: float | None) -> str:
    return "-" if value is None or not math.isfinite(value) else f"{value:.3f}"


def print_report(summary: dict[str, Any]) -> None:
    """Human-readable tables of report.json's content."""
    width, height = summary["input_size"]
    print(f"{summary['weights']} on {summary['data']} split {summary['split']}: "
          f"{summary['frames']} frames, {summary['objects']} objects, input {height}x{width} (HxW)")
    headline = summary["headline"]
    print("  ".join(f"{name} {format_metric(value)}" for name, value in headline.items()))
    print(f"\n{'class':<10} {'objects':>8} {'AP50-95':>8} {'AP50':>8}")
    for name, row in summary["detection"]["per_class"].items():
        print(f"{name:<10} {row['objects']:>8} {format_metric(row['ap50_95']):>8} {format_metric(row['ap50']):>8}")
    print(f"\n{'adverse':<8} {'frames':>7} {'objects':>8} {'mAP50-95':>9} {'mAP50':>7} {'obj mIoU':>9} {'drv mIoU':>9}")
    for name, row in summary["adverse"].items():
        print(f"{name:<8} {row['frames']:>7} {row['objects']:>8} {format_metric(row['map50_95']):>9} "
              f"{format_metric(row['map50']):>7} {format_metric(row['object_miou']):>9} "
              f"{format_metric(row['drivable_miou']):>9}")
    print("\nsegmentation IoU: " + ", ".join(
        f"{name} {format_metric(iou)}" for name, iou in summary["segmentation"]["iou_per_class"].items()))
    print(f"wrote {summary['out']}: " + ", ".join(summary["files"]))


def run_eval(args: argparse.Namespace) -> int:
    from training.evaluation.evaluator import evaluate
    from training.evaluation.plots import write_plots

    try:
        model, _, loader, device = open_model_and_data(args, args.split, None)
        report = evaluate(
            model, loader, device=device, conf_threshold=args.conf_threshold, iou_threshold=args.iou_threshold,
            max_detections=args.max_detections, progress=not args.no_progress, overlay_frames=max(args.overlays, 0),
        )
        out = args.out or Path("runs") / "eval" / f"{args.weights.stem}-{args.split}"
        written = write_plots(report, out)
        summary = {
            "weights": str(args.weights), "data": str(args.data), "split": args.split, **report.to_dict(),
            "out": str(out), "files": [str(path.relative_to(out)) for path in written] + ["report.json"],
        }
        (out / "report.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    except (UsageError, FileNotFoundError, KeyError, ValueError, OSError) as error:
        return fail("eval", error)
    if args.json:
        print(json.dumps(summary))
    else:
        print_report(summary)
    return 0


def run_predict(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from training.evaluation.evaluator import detection_class_names, predict_batch
    from training.evaluation.plots import draw_overlay, overlay_path, write_image
    from training.evaluation.video import VideoSink

    try:
        model, info, loader, device = open_model_and_data(args, args.split, args.ids)
        class_names = detection_class_names(info.num_classes)
        args.out.mkdir(parents=True, exist_ok=True)
        written = 0
        with VideoSink(args.video, args.fps) as video:
            for batch in tqdm(loader, desc="predict", unit="batch", disable=args.no_progress, file=sys.stderr):
                batch = batch.to(device)
                prediction = predict_batch(
                    model, batch, conf_threshold=args.conf_threshold, iou_threshold=args.iou_threshold,
                    max_detections=args.max_detections,
                )
                for i, detections in enumerate(prediction.detections):
                    image = draw_overlay(
                        batch.images[i].permute(1, 2, 0).cpu().numpy(), detections,
                        prediction.segmentation[i].cpu().numpy(), class_names, score_threshold=args.conf_threshold,
                    )
                    write_image(overlay_path(args.out, batch.frame_ids[i]), image)
                    video.write(image)
                    written += 1
    except (UsageError, FileNotFoundError, KeyError, ValueError, OSError) as error:
        return fail("predict", error)
    print(f"wrote {written} overlay image(s) to {args.out}" + (f" and {args.video}" if args.video else ""))
    return 0
