"""`usv-edge`: what runs on the vessel.

Each command lives beside the code it drives and registers itself here.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from edge_runtime import __version__
from edge_runtime import run as run_command

COMMANDS = (run_command,)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usv-edge",
        description="USV perception runtime: camera + 4D radar fused by ASY-VRNet, published over "
        "zenoh and MAVLink.",
        epilog="Run `usv-edge COMMAND --help` for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"usv-edge {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in COMMANDS:
        module.register(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.handler(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
