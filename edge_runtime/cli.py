"""`usv-edge`: what runs on the vessel. Each command lives beside the code it drives."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from edge_runtime import bench as bench_command
from edge_runtime import run as run_command
from edge_runtime import watch as watch_command
from edge_runtime.dashboards import command as foxglove_command
from edge_runtime.recording import commands as recording_commands
from edge_runtime.cli_support import build_parser as build_command_parser
from edge_runtime.cli_support import run_parsed

COMMANDS = (run_command, watch_command, foxglove_command, recording_commands, bench_command)


def build_parser():
    return build_command_parser(
        "usv-edge",
        "USV perception runtime: camera + 4D radar fused by ASY-VRNet, published over zenoh and MAVLink.",
        COMMANDS,
    )


def main(argv: Sequence[str] | None = None) -> int:
    return run_parsed(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
