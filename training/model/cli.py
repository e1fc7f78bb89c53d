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
