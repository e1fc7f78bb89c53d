"""`usv-train`: everything that makes the model (data checks, synthetic data, model, training).

Each command lives beside the code it drives and registers itself here; torch is imported only
by the commands that need it, so `usv-train dataset check` starts fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from edge_runtime.synth import cli as synth_cli
from edge_runtime.waterscenes import check as dataset_check
from training.model import cli as model_cli

COMMANDS = (dataset_check, synth_cli, model_cli)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usv-train",
        description="Make the ASY-VRNet model: check a WaterScenes dataset, generate synthetic data, "
        "inspect the model.",
        epilog="Run `usv-train COMMAND --help` for the options of a command.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
