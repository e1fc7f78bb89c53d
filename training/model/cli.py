"""`usv-train model ...`: inspect ASY-VRNet. torch is imported by the handler only."""

from __future__ import annotations

import argparse
import json
import sys

from edge_runtime.cli_support import parse_hw
from training.model.config import ABLATIONS, MODEL_NAMES

SIZE_MULTIPLE = 32


def parse_size(text: str) -> tuple[int, int]:
    """'HxW' -> (H, W), both multiples of 32 (the model's coarsest stride)."""
    width, height = parse_hw(text)
    if height % SIZE_MULTIPLE or width % SIZE_MULTIPLE:
        raise argparse.ArgumentTypeError(
            f"size {text!r}: both sides must be multiples of {SIZE_MULTIPLE} (e.g. 320x320, 384x640); "
            f"letterbox the input to such a size"
        )
    return height, width


def register(subparsers: argparse._SubParsersAction) -> None:
    model = subparsers.add_parser(
        "model",
        help="inspect the ASY-VRNet model (size, FLOPs)",
        description="Inspect ASY-VRNet: the sizes "
        f"{', '.join(MODEL_NAMES)} (width 0.25 to 1.0) and the paper's ablations.",
        epilog="Run `usv-train model summary --help` for the options.",
    )
    commands = model.add_subparsers(dest="model_command", metavar="SUBCOMMAND", required=True)
    summary = commands.add_parser(
        "summary",
        help="parameters and FLOPs per part",
        description=(
            "Count parameters and FLOPs of each part of ASY-VRNet:\n"
            "  backbone  VRCoC image and radar branches (stems, radar attention, point reducers, CoC blocks)\n"
            "  fusion    the five AFF pairs (RIM + IRC)\n"
            "  neck      VRCoC-FPN (ASPP, segmentation and detection paths)\n"
            "  heads     YOLOX detection head and segmentation head\n"
            "FLOPs are 2 x multiply-accumulates of convs, linears and matmuls (torch's FlopCounterMode) for\n"
            "one forward pass of batch 1. The paper's nano model at 320x320: 4.12 M parameters, 3.26 GFLOPs."
        ),
        epilog=(
            "examples:\n"
            "  usv-train model summary\n"
            "  usv-train model summary --name asy-vrnet-s --size 384x640 --json\n"
            "  usv-train model summary --ablation no-rim --ablation conv-fpn\n"
            "ablations (build_model switches):\n"
            + "\n".join(
                f"  {name:<20}{', '.join(f'{key}={value}' for key, value in switches.items())}"
                for name, switches in ABLATIONS.items()
            )
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    summary.add_argument(
        "--name", choices=MODEL_NAMES, default="asy-vrnet-nano", help="model size (default: %(default)s)"
    )
    summary.add_argument(
        "--size",
        type=parse_size,
        default=(320, 320),
        metavar="HxW",
        help="input height x width, multiples of 32 (default: 320x320)",
    )
    summary.add_argument("--num-classes", type=int, default=7, help="detection classes (default: %(default)s)")
    summary.add_argument("--num-seg-classes", type=int, default=9, help="segmentation classes (default: %(default)s)")
    summary.add_argument(
        "--ablation",
        action="append",
        choices=sorted(ABLATIONS),
        default=[],
        help="switch off a part as in the paper's ablation tables; repeat to combine",
    )
    summary.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    summary.set_defaults(handler=run)

    blocks = commands.add_parser(
        "blocks",
        help="how much each clustering block of a checkpoint changes its input",
        description=(
            "Run a checkpoint on frames of a dataset split and print, for every Contextual Clustering\n"
            "block, its residual share ||block(x) - x|| / ||x|| and its mean layer scales |ls|.\n"
            "Layer scales start at the model's layer_scale (1e-5 as released). A share far below 1 %\n"
            "means the block passes its input on almost unchanged: it costs compute and adds little.\n"
            "The bundled demo run's blocks sit at a median 0.085 % (docs/results.md, 'Layer scale')."
        ),
        epilog=(
            "examples:\n"
            "  usv-train model blocks --weights runs/synthetic-demo/best.pt --data data/synth2k\n"
            "  usv-train model blocks --weights runs/a/best.pt --weights runs/b/best.pt --data data/synth2k \\\n"
            "      --plot blocks.png\n"
            "  usv-train model blocks --weights best.pt --data data/synth2k --split train --frames 16 --json"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    blocks.add_argument(
        "--weights", required=True, action="append", metavar="CKPT",
        help="a checkpoint (EMA weights when it has them); repeat to compare runs side by side",
    )
    blocks.add_argument("--data", required=True, metavar="ROOT", help="a WaterScenes dataset root")
    blocks.add_argument("--split", default="val", help="the split whose frames are used (default: %(default)s)")
    blocks.add_argument(
        "--frames", type=int, default=8, metavar="N", help="frames, evenly spaced over the split (default: %(default)s)"
    )
    blocks.add_argument("--plot", metavar="FILE.png", help="also draw the shares, one bar colour per checkpoint")
    blocks.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    blocks.set_defaults(handler=run_blocks)


def run(args: argparse.Namespace) -> int:
    from training.model.asy_vrnet import build_model
    from training.model.summary import summarize

    switches: dict[str, object] = {}
    for ablation in args.ablation:
        switches.update(ABLATIONS[ablation])
    try:
        model = build_model(args.name, args.num_classes, args.num_seg_classes, **switches)
    except (TypeError, ValueError) as error:
        print(f"usv-train model summary: {error}", file=sys.stderr)
        return 2
    height, width = args.size
    result = summarize(model, height, width)
    if args.json:
        payload = result.to_dict()
        payload["ablations"] = list(args.ablation)
        print(json.dumps(payload, indent=2))
        return 0
    label = args.name + (f" ({', '.join(args.ablation)})" if args.ablation else "")
    print(f"{label} at {height}x{width}")
    print(f"{'part':<10} {'params (M)':>11} {'GFLOPs':>8}")
    for part, cost in result.parts.items():
        print(f"{part:<10} {cost.parameters / 1e6:>11.3f} {cost.flops / 1e9:>8.3f}")
    print(f"{'total':<10} {result.parameters / 1e6:>11.3f} {result.flops / 1e9:>8.3f}")
    return 0


def run_blocks(args: argparse.Namespace) -> int:
    import numpy as np

    from training.data import WaterScenesDataset, collate, normalize_images
    from training.engine.checkpoint import CheckpointError, load_for_inference
    from training.model.activity import plot_shares, residual_shares

    if args.frames < 1:
        print(f"usv-train model blocks: --frames {args.frames}: give at least 1", file=sys.stderr)
        return 2
    runs, starts = {}, {}
    for weights in args.weights:
        try:
            model, info = load_for_inference(weights)
            frames = WaterScenesDataset(args.data, args.split, info.input_size, info.radar_frames, info.revp)
        except (CheckpointError, OSError, ValueError) as error:
            print(f"usv-train model blocks: {error}", file=sys.stderr)
            return 2
        picks = np.unique(np.linspace(0, len(frames) - 1, min(args.frames, len(frames))).round().astype(int))
        batch = collate([frames[int(index)] for index in picks])
        runs[weights] = residual_shares(model, normalize_images(batch.images), batch.radar)
        starts[weights] = model.config.layer_scale
    if len({tuple(block.name for block in blocks) for blocks in runs.values()}) > 1:
        print("usv-train model blocks: the checkpoints have different blocks; compare models of one size",
              file=sys.stderr)
        return 2
    if args.plot:
        print(f"wrote {plot_shares(runs, args.plot)}", file=sys.stderr)
    if args.json:
        print(json.dumps({"split": args.split, "frames": len(picks), "runs": [
            {"weights": weights, "initial_layer_scale": starts[weights], "blocks": [
                {"name": block.name, "share": block.share, "layer_scales": list(block.layer_scales)}
                for block in blocks
            ]} for weights, blocks in runs.items()
        ]}, indent=2))
        return 0
    print(f"{len(picks)} {args.split} frame(s); share = ||block(x) - x|| / ||x||, |ls| = mean layer scale")
    for number, weights in enumerate(runs, 1):
        print(f"  run {number}: {weights} (layer scales started at {starts[weights]:g})")
    names = [block.name for block in next(iter(runs.values()))]
    width = max(len(name) for name in names)
    columns = "".join(f" {f'share {n}':>9} {f'|ls| {n}':>9}" for n in range(1, len(runs) + 1))
    print(f"{'block':<{width}}{columns}")
    for row, name in enumerate(names):
        cells = "".join(
            f" {blocks[row].share:>9.2e} {np.mean(blocks[row].layer_scales):>9.2e}" for blocks in runs.values()
        )
        print(f"{name:<{width}}{cells}")
    for number, blocks in enumerate(runs.values(), 1):
        shares = np.array([block.share for block in blocks])
        print(f"run {number}: median share {np.median(shares):.2e}; {int((shares < 0.01).sum())} of "
              f"{len(shares)} blocks change their input by less than 1 %")
    return 0
