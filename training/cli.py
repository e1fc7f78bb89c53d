"""`usv-train`: everything that makes the model (data checks, synthetic data, model, training).

Each command lives beside the code it drives and registers itself here; torch is imported only
by the commands that need it, so `usv-train dataset check` starts fast.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from edge_runtime.cli_support import build_parser as build_command_parser
from edge_runtime.cli_support import run_parsed
from edge_runtime.synth import cli as synth_cli
from edge_runtime.waterscenes import check as dataset_check
from training.engine import cli as train_cli
from training.evaluation import cli as eval_cli
from training.export import cli as export_cli
from training.model import cli as model_cli

COMMANDS = (dataset_check, synth_cli, model_cli, eval_cli, train_cli, export_cli)


def build_parser():
    return build_command_parser(
        "usv-train",
        "Make the ASY-VRNet model: check a WaterScenes dataset, generate synthetic data, inspect, "
        "train and evaluate the model.",
        COMMANDS,
    )


def main(argv: Sequence[str] | None = None) -> int:
    return run_parsed(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
