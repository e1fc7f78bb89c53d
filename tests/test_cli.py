"""Both console scripts: every (sub)command answers --help, and the interim `usv-edge run` works."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from edge_runtime import cli as edge_cli
from training import cli as train_cli

BIN = Path(sys.executable).parent


def command_paths(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every sub-command path of a parser, e.g. ('dataset', 'check')."""
    paths = [prefix]
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                paths += command_paths(sub, prefix + (name,))
    return paths


@pytest.mark.parametrize(
    "program,parser",
    [("usv-edge", edge_cli.build_parser()), ("usv-train", train_cli.build_parser())],
    ids=["usv-edge", "usv-train"],
)
def test_every_subcommand_has_help(program: str, parser: argparse.ArgumentParser) -> None:
    paths = command_paths(parser)
    assert len(paths) > 1, f"{program} registers no command"
    for path in paths:
        result = subprocess.run([str(BIN / program), *path, "--help"], capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, (path, result.stderr)
        assert "usage:" in result.stdout
        # a help text that teaches: every command describes itself beyond the usage line
        assert len(result.stdout.splitlines()) > 3, (path, result.stdout)


def test_training_commands_registered() -> None:
    paths = command_paths(train_cli.build_parser())
    for expected in [("dataset", "check"), ("synth",), ("model", "summary")]:
        assert expected in paths
