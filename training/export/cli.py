"""`usv-train export`, `usv-train quantize` and `usv-train gate`: the deployable model (docs/models.md).
torch, onnx and onnxruntime's quantisation tools are imported by the handlers only."""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from pathlib import Path

from edge_runtime.cli_support import parse_hw
from training.model.config import ONNX_DEFORM_OPS

EXIT_FAILED_CHECK = 1  # the model was made but fails verification or the accuracy gate
EXIT_USAGE = 2  # bad arguments, unreadable checkpoint, model or data


def positive_int(text: str) -> int:
    if not text.isdigit() or int(text) < 1:
        raise argparse.ArgumentTypeError(f"{text!r} is not a positive whole number")
    return int(text)


def model_option(text: str) -> tuple[str, object]:
    """KEY=VALUE with a TOML value (a bare word is a string), as ``--set`` takes them."""
    from training.engine.config import ConfigError, parse_assignment

    try:
        _, key, value = parse_assignment(f"model.{text}")
    except ConfigError:
        raise argparse.ArgumentTypeError(f"{text!r}: write KEY=VALUE, e.g. radar_attention_stride=4") from None
    return key, value


def points(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        value = -1.0
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of points >= 0 (1 point = 0.01 of the metric)")
    return value


def add_gate_arguments(parser: argparse.ArgumentParser) -> None:
    from training.export.gate import DEFAULT_MAX_DRIVABLE_DROP, DEFAULT_MAX_MAP_DROP

    parser.add_argument("--max-map-drop", type=points, default=DEFAULT_MAX_MAP_DROP, metavar="POINTS",
                        help=f"largest allowed loss of mAP50-95, in points (default {DEFAULT_MAX_MAP_DROP:g})")
    parser.add_argument("--max-drivable-drop", type=points, default=DEFAULT_MAX_DRIVABLE_DROP, metavar="POINTS",
                        help=f"largest allowed loss of drivable mIoU, in points (default {DEFAULT_MAX_DRIVABLE_DROP:g})")
    parser.add_argument("--threads", type=positive_int, default=2, metavar="N",
                        help="onnxruntime intra-op threads while evaluating (default 2)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars on stderr")


def register(subparsers: argparse._SubParsersAction) -> None:
    register_export(subparsers)
    register_quantize(subparsers)
    register_gate(subparsers)


def register_export(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "export",
        help="export a checkpoint to ONNX (normalisation, decoding and metadata in the graph), verified",
        description="""\
Export a checkpoint's weights (EMA when it has them) to one self-contained
ONNX file for the runtime, and check it against PyTorch.

The graph takes what the runtime already has and returns what it acts on:
  inputs   image  uint8   (1, H, W, 3)  letterboxed camera image, BGR (OpenCV)
           radar  float32 (1, 4, H, W)  REVP map (edge_runtime.preprocess.revp)
  outputs  boxes (1, A, 4) xyxy input pixels, obj (1, A), cls (1, A, nc)
           probabilities (before NMS), seg_map uint8 (1, H, W) class per
           pixel; and obj_logits, cls_logits, seg_logits
Normalisation (BGR -> RGB, /255, ImageNet mean/std), box decoding, sigmoids
and the segmentation argmax happen inside the graph.

Metadata (ONNX metadata_props, usv_edge.* keys, JSON values): model name and
version, class names, the drivable class, input size, letterbox padding, radar
frames, REVP constants, the checkpoint's validation metrics and its origin
(checkpoint file and sha256, config, seeds, git commit). The runtime reads
everything it needs from there.

Each phase is named on stderr as it starts (tracing takes a minute or
several on a CPU and shows no progress; verifying shows a bar).

Verification: onnxruntime and PyTorch run the same frames (--verify-frames
of --data's --split, else synthetic frames), preprocessed by the runtime's own
code; the maximum differences are printed. The file reaches --out only if
boxes agree to 0.01 px, scores to 1e-4 and >= 99.9 % of segmentation pixels;
otherwise it is left at NAME.unverified.onnx and the command exits 1.""",
        epilog="""\
exit status: 0 exported and verified, 1 the export does not match PyTorch,
2 unusable arguments, checkpoint or data.

examples:
  usv-train export --weights runs/nano/best.pt --out model.onnx
  usv-train export --weights best.pt --out model-384x640.onnx --size 384x640 --data /data/WaterScenes
  usv-train export --untrained asy-vrnet-nano --out nano-untrained.onnx    # for timing only""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--weights", type=Path, metavar="CKPT", help="checkpoint written by `usv-train train`")
    source.add_argument("--untrained", metavar="NAME",
                        help="a randomly initialised model of this size (asy-vrnet-nano ...): for speed "
                             "measurements before a checkpoint exists; its detections mean nothing")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.onnx", help="where to write the model")
    parser.add_argument("--size", type=parse_hw, default=None, metavar="HxW",
                        help="input height x width, multiples of 32 (default: the checkpoint's training size; "
                             "320x320 with --untrained)")
    parser.add_argument("--data", type=Path, default=None, metavar="ROOT",
                        help="WaterScenes root whose frames verify the export (default: synthetic frames)")
    parser.add_argument("--split", default="val", metavar="SPLIT", help="split of --data to verify on (default val)")
    parser.add_argument("--verify-frames", type=positive_int, default=3, metavar="N",
                        help="frames to compare onnxruntime with PyTorch on (default 3)")
    parser.add_argument("--model-version", default=None, metavar="TEXT",
                        help="version string in the metadata (default: epochE-stepS of the checkpoint)")
    parser.add_argument("--data-seed", type=int, default=None, metavar="S",
                        help="seed of the synthetic training data (usv-train synth --seed), recorded in the metadata")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="initialisation seed with --untrained (default 0)")
    parser.add_argument("--option", action="append", default=[], type=model_option, metavar="KEY=VALUE",
                        help="with --untrained, a model option (a ModelConfig field), e.g. radar_attention_stride=4 "
                             "or mlp_activation=quick-gelu; repeat for several")
    parser.add_argument("--deform-op", choices=ONNX_DEFORM_OPS, default=ONNX_DEFORM_OPS[0],
                        help="how the radar attention's deformable conv is written: DeformConv, one fast op that "
                             "needs onnxruntime >= 1.25 (default), or GridSample, plain ops for older onnxruntime "
                             "builds and TensorRT")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    parser.add_argument("--no-progress", action="store_true",
                        help="no phase lines or progress bar on stderr (the result on stdout stays the same)")
    parser.set_defaults(handler=run_export)


def register_quantize(subparsers: argparse._SubParsersAction) -> None:
    from training.export.quantize import (
        DEFAULT_CALIBRATION_FRAMES,
        DEFAULT_FP32_STRIDE,
        MIN_CALIBRATION_FRAMES,
        TARGETS,
    )

    targets = "\n".join(f"  {name:<9} {target.why}" for name, target in TARGETS.items())
    parser = subparsers.add_parser(
        "quantize",
        help="static INT8 (QDQ) copy of an exported model, calibrated, behind an accuracy gate",
        description=f"""\
Quantise an FP32 export to static INT8 in QDQ form, calibrated on frames of
--calib's --calib-split (at least {MIN_CALIBRATION_FRAMES}, drawn with --seed), then gate it: FP32 and
INT8 are scored on --val's --val-split with the metrics of `usv-train eval`
(pycocotools mAP, mIoU) after the runtime's own post-processing, a table is
printed, and the INT8 model is accepted only if it loses at most
--max-map-drop points of mAP50-95 and --max-drivable-drop points of drivable
mIoU. An accepted model is written to --out with its gate result in its
metadata; a rejected one is left at NAME.rejected.onnx and the command exits 1.

Types by --target (weights signed, per channel):
{targets}
The graph's tail (last convolutions, box decoding, sigmoids, argmax) stays
FP32, and so do the convolutions at stride --fp32-stride or finer (the
full- and quarter-resolution ones: quantising them cost the demo model 1.2
points of drivable mIoU); --keep-fp32 keeps more (a node name or an op type,
repeatable).""",
        epilog="""\
exit status: 0 quantised and accepted, 1 rejected by the gate, 2 unusable
arguments, model or data.

examples:
  usv-train quantize --model model.onnx --calib /data/WaterScenes --out model.int8.onnx
  usv-train quantize --model model.onnx --calib data/synth --out model.int8.onnx --target arm64 --method percentile""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--model", required=True, type=Path, metavar="FILE.onnx", help="FP32 model from `usv-train export`")
    parser.add_argument("--calib", required=True, type=Path, metavar="ROOT", help="WaterScenes root to calibrate on")
    parser.add_argument("--out", required=True, type=Path, metavar="FILE.onnx", help="where to write the INT8 model")
    parser.add_argument("--target", choices=tuple(TARGETS), default="x86", help="CPU the model will run on (default x86)")
    parser.add_argument("--method", choices=("minmax", "percentile", "entropy"), default="minmax",
                        help="how activation ranges are chosen from the calibration frames (default minmax)")
    parser.add_argument("--calib-split", default="train", metavar="SPLIT", help="split to calibrate on (default train)")
    parser.add_argument("--calib-frames", type=positive_int, default=DEFAULT_CALIBRATION_FRAMES, metavar="N",
                        help=f"calibration frames (default {DEFAULT_CALIBRATION_FRAMES}; all of the split when it has fewer)")
    parser.add_argument("--min-calib-frames", type=positive_int, default=MIN_CALIBRATION_FRAMES, metavar="N",
                        help=f"refuse to calibrate on fewer frames (default {MIN_CALIBRATION_FRAMES}, the documented "
                             "minimum; lower it only for smoke tests)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed drawing the calibration frames (default 0)")
    parser.add_argument("--fp32-stride", type=int, default=DEFAULT_FP32_STRIDE, metavar="S",
                        help=f"keep FP32 every convolution whose output is at stride S or finer (default "
                             f"{DEFAULT_FP32_STRIDE}; 0 quantises them all)")
    parser.add_argument("--keep-fp32", action="append", default=[], metavar="NODE_OR_OP",
                        help="leave this node (or every node of this op type) in FP32; repeatable")
    parser.add_argument("--val", type=Path, default=None, metavar="ROOT", help="root to gate on (default --calib)")
    parser.add_argument("--val-split", default="val", metavar="SPLIT", help="split to gate on (default val)")
    add_gate_arguments(parser)
    parser.set_defaults(handler=run_quantize)


def register_gate(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "gate",
        help="re-run the INT8 accuracy gate on any two exported models",
        description="""\
Score a reference and a candidate ONNX model on one split with the metrics of
`usv-train eval` and print the gate table of `usv-train quantize`: use it to
re-check a quantised model on other data, or after changing --keep-fp32.""",
        epilog="""\
exit status: 0 the candidate passes, 1 it fails, 2 unusable arguments, models or data.

example:
  usv-train gate --reference model.onnx --candidate model.int8.onnx --data /data/WaterScenes --split test""",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--reference", required=True, type=Path, metavar="FILE.onnx", help="the model to compare against")
    parser.add_argument("--candidate", required=True, type=Path, metavar="FILE.onnx", help="the model being judged")
    parser.add_argument("--data", required=True, type=Path, metavar="ROOT", help="WaterScenes root")
    parser.add_argument("--split", default="val", metavar="SPLIT", help="split to score on (default val)")
    add_gate_arguments(parser)
    parser.set_defaults(handler=run_gate_command)


def usage_errors() -> tuple[type[BaseException], ...]:
    """What a user can cause and fix: printed as one line with exit status 2."""
    from edge_runtime.inference import ModelInputError, ModelLoadError
    from edge_runtime.model_metadata import MetadataError
    from edge_runtime.waterscenes.formats import FormatError
    from training.engine.checkpoint import CheckpointError
    from training.engine.config import ConfigError
    from training.export.export import ExportError
    from training.export.quantize import QuantizeError

    return (CheckpointError, ConfigError, ExportError, MetadataError, ModelLoadError, ModelInputError, QuantizeError,
            FormatError, FileNotFoundError, ValueError, OSError)


def fail(command: str, error: BaseException) -> int:
    print(f"usv-train {command}: error: {error}", file=sys.stderr)
    return EXIT_USAGE


def run_export(args: argparse.Namespace) -> int:
    if not args.no_progress:
        what = args.weights if args.weights is not None else f"an untrained {args.untrained}"
        print(f"loading torch and {what}", file=sys.stderr, flush=True)
    from edge_runtime.model_metadata import KEY_PREFIX
    from training.export.export import VerificationError, export_checkpoint, export_untrained, say_on_stderr, silent

    verify_options = {"data": args.data, "split": args.split, "verify_frames": args.verify_frames,
                      "deform_op": args.deform_op, "say": silent if args.no_progress else say_on_stderr,
                      "progress": not args.no_progress}
    try:
        if args.weights is not None:
            result = export_checkpoint(args.weights, args.out, input_size=args.size, model_version=args.model_version,
                                       data_seed=args.data_seed, **verify_options)
        else:
            result = export_untrained(args.untrained, args.out, input_size=args.size or (320, 320), seed=args.seed,
                                      switches=dict(args.option),
                                      **verify_options)
    except VerificationError as error:
        print(f"usv-train export: FAILED: {error}", file=sys.stderr)
        return EXIT_FAILED_CHECK
    except usage_errors() as error:
        return fail("export", error)
    check = result.verification
    if args.json:
        metadata = {key.removeprefix(KEY_PREFIX): json.loads(value) for key, value in result.metadata.to_props().items()}
        print(json.dumps({"out": str(result.path), "metadata": metadata,
                          "verification": {**vars(check), "passed": check.passed}}))
        return 0
    width, height = result.metadata.input_size
    print(f"wrote {result.path} ({result.metadata.model_name} {result.metadata.model_version}, input {height}x{width} "
          f"HxW, {os.path.getsize(result.path) / 1e6:.1f} MB)")
    print(check.summary())
    return 0


def run_quantize(args: argparse.Namespace) -> int:
    from training.export.export import write_metadata
    from training.export.gate import GateThresholds, run_gate
    from training.export.quantize import quantize_model

    staging = args.out.with_name(args.out.stem + ".ungated" + args.out.suffix)  # until the gate has spoken
    rejected = args.out.with_name(args.out.stem + ".rejected" + args.out.suffix)
    val = args.val or args.calib
    try:
        if val.resolve() == args.calib.resolve() and args.val_split == args.calib_split:
            raise ValueError(f"--calib-split and --val-split are both {args.val_split!r}: the gate must score "
                             "frames the calibration has not seen")
        thresholds = GateThresholds(args.max_map_drop, args.max_drivable_drop)
        result = quantize_model(
            args.model, args.calib, staging, target=args.target, method=args.method, split=args.calib_split,
            frames=args.calib_frames, min_frames=args.min_calib_frames, seed=args.seed, keep_fp32=args.keep_fp32,
            fp32_stride=args.fp32_stride,
            progress=not args.no_progress,
        )
        print(f"quantised {args.model} for {args.target} ({args.method}, {result.calibration_frames} calibration "
              f"frames): {result.quantized_convs} of {result.convs} convolutions in INT8, "
              f"{result.fp32_nodes} nodes kept FP32")
        gate = run_gate(args.model, staging, val, split=args.val_split, thresholds=thresholds, threads=args.threads,
                        progress=not args.no_progress)
        record = gate.to_dict()
        write_metadata(staging, dataclasses.replace(
            result.metadata, metrics=record["candidate"], quantization={**result.metadata.quantization, "gate": record},
        ))
    except usage_errors() as error:
        return fail("quantize", error)
    final = args.out if gate.passed else rejected
    os.replace(staging, final)
    print(dataclasses.replace(gate, candidate=dataclasses.replace(gate.candidate, model=final)).table())
    if not gate.passed:
        print(f"usv-train quantize: the INT8 model is rejected; it is kept at {rejected} for inspection "
              f"(try --method percentile, --keep-fp32 on sensitive nodes, or more --calib-frames)", file=sys.stderr)
        return EXIT_FAILED_CHECK
    print(f"wrote {args.out}")
    return 0


def run_gate_command(args: argparse.Namespace) -> int:
    from training.export.gate import GateThresholds, run_gate

    try:
        gate = run_gate(args.reference, args.candidate, args.data, split=args.split,
                        thresholds=GateThresholds(args.max_map_drop, args.max_drivable_drop), threads=args.threads,
                        progress=not args.no_progress)
    except usage_errors() as error:
        return fail("gate", error)
    print(gate.table())
    return 0 if gate.passed else EXIT_FAILED_CHECK
