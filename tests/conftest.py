"""Fixtures shared across test modules."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers import untrained_model


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weights asy-vrnet-nano exported at 64x64 (seed 0), once per session: the dynamo export
    takes most of a minute, and the export, quantisation, inference and benchmark tests all read it."""
    from training import cli as train_cli

    path = tmp_path_factory.mktemp("export") / "asy-vrnet-nano-64x64-seed0.onnx"
    assert train_cli.main(["export", "--untrained", "asy-vrnet-nano", "--size", "64x64", "--seed", "0",
                           "--out", str(path)]) == 0
    return path


@pytest.fixture(scope="session")
def model_path(pytestconfig: pytest.Config, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The random-weights nano of `untrained_model`, cached across sessions by pytest's cache."""
    cache = pytestconfig.cache  # None with -p no:cacheprovider: then once per session
    folder = Path(cache.mkdir("usv-edge-test-model")) if cache is not None else tmp_path_factory.getbasetemp()
    return untrained_model(folder)
