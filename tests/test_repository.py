"""What a newcomer meets in a fresh clone: the README's commands are the real ones, and what they
write at the top of the clone stays out of git (the bundled models stay in)."""

from __future__ import annotations

import argparse
import shutil
import subprocess
from pathlib import Path

import pytest

from training import cli as train_cli

REPO = Path(__file__).resolve().parents[1]
README = (REPO / "README.md").read_text(encoding="utf-8")


def test_readme_lists_every_usv_train_command_and_no_uninstallable_package() -> None:
    commands = next(a for a in train_cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    missing = [name for name in commands.choices if f"usv-train {name} " not in README]
    assert not missing, f"README.md's command list lacks usv-train {', '.join(missing)}"
    assert "pip install usv-edge" not in README  # no package index has it: install from the clone or a wheel
    assert "make wheel" in README and "\nwheel:" in (REPO / "Makefile").read_text(encoding="utf-8")


@pytest.mark.skipif(shutil.which("git") is None or not (REPO / ".git").exists(), reason="not a git checkout")
def test_what_the_readme_writes_is_ignored_but_the_bundled_models_are_not() -> None:
    def ignored(path: str) -> bool:
        return subprocess.run(["git", "-C", str(REPO), "check-ignore", "-q", path], timeout=30).returncode == 0

    for written in ("data/synth/image/00001.jpg", "model.onnx", "model.int8.onnx", "runs/small/best.pt"):
        assert ignored(written), written
    bundled = sorted((REPO / "edge_runtime" / "models").glob("*.onnx"))
    assert bundled and not any(ignored(str(path.relative_to(REPO))) for path in bundled)
