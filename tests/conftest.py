"""Fixtures shared across test modules."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from helpers import untrained_model


@pytest.fixture(scope="session")
def exported(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A random-weights asy-vrnet-nano exported at 64x64 (seed 0) by the real console script, once per
    session: the dynamo export takes most of a minute, and the export, quantisation, inference and
    benchmark tests all read it. What the command wrote to stderr is kept beside it (``.stderr``)."""
    path = tmp_path_factory.mktemp("export") / "asy-vrnet-nano-64x64-seed0.onnx"
    result = subprocess.run([str(Path(sys.executable).parent / "usv-train"), "export", "--untrained", "asy-vrnet-nano",
                             "--size", "64x64", "--seed", "0", "--out", str(path)],
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stderr
    path.with_suffix(".stderr").write_text(result.stderr)
    return path


@pytest.fixture(scope="session")
def model_path(pytestconfig: pytest.Config, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The random-weights nano of `untrained_model`, cached across sessions by pytest's cache."""
    cache = getattr(pytestconfig, "cache", None)  # absent with -p no:cacheprovider: then once per session
    folder = Path(cache.mkdir("usv-edge-test-model")) if cache is not None else tmp_path_factory.getbasetemp()
    return untrained_model(folder)
