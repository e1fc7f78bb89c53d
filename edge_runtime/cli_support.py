"""What both console scripts share: the parser of registered commands and the size arguments."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from types import ModuleType


def build_parser(prog: str, description: str, commands: Sequence[ModuleType]) -> argparse.ArgumentParser:
    """A parser whose sub-commands come from modules that each expose ``register(subparsers)``."""
    from edge_runtime import __version__

    parser = argparse.ArgumentParser(
        prog=prog, description=description,
        epilog=f"Run `{prog} COMMAND --help` for the options of a command.",
    )
    parser.add_argument("--version", action="version", version=f"usv-edge {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for module in commands:
        module.register(subparsers)
    return parser


def run_parsed(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> int:
    """Parse and call the chosen command's handler, whose return value is the exit code."""
    args = parser.parse_args(argv)
    return int(args.handler(args) or 0)


DEFAULT_CONNECT = "tcp/127.0.0.1:7447"  # the embedded default's [zenoh] listen


def add_runtime_endpoint_args(parser: argparse.ArgumentParser) -> None:
    """--connect and --prefix of every command that subscribes to a running runtime over zenoh;
    ``args.connect`` is always a list (the runtime on this computer unless told otherwise)."""
    from edge_runtime.topics import ANY_VESSEL_PREFIX

    parser.add_argument("--connect", action="append", metavar="ENDPOINT",
                        help=f"zenoh endpoint of the runtime (repeatable; default {DEFAULT_CONNECT})")
    parser.add_argument("--prefix", default=ANY_VESSEL_PREFIX,
                        help="key prefix of the runtime's topics (default %(default)s, every vessel: give "
                             "usv/NAME/perception when several vessels share the network)")


def runtime_endpoints(args: argparse.Namespace) -> list[str]:
    return args.connect or [DEFAULT_CONNECT]


def parse_wh(text: str) -> tuple[int, int]:
    """'WxH' (an image size, as cameras state it) -> (width, height)."""
    return _parse_pair(text, "WxH", "640x360")


def parse_hw(text: str) -> tuple[int, int]:
    """'HxW' (a model input size, as the paper states it) -> (width, height)."""
    height, width = _parse_pair(text, "HxW", "384x640")
    return width, height


def _parse_pair(text: str, form: str, example: str) -> tuple[int, int]:
    try:
        first, second = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size {text!r} is not {form}, for example {example}") from None
    if first <= 0 or second <= 0:
        raise argparse.ArgumentTypeError(f"size {text!r} must be positive {form}, for example {example}")
    return first, second
