"""Fixtures shared across test modules."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weights asy-vrnet-nano exported at 64x64 (seed 0), once per session: the dynamo export
    takes most of a minute, and the export, quantisation, inference and benchmark tests all read it."""
    from training import cli as train_cli

    path = tmp_path_factory.mktemp("export") / "asy-vrnet-nano-64x64-seed0.onnx"
    assert train_cli.main(["export", "--untrained", "asy-vrnet-nano", "--size", "64x64", "--seed", "0",
                           "--out", str(path)]) == 0
    return path
