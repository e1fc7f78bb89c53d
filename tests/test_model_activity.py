"""Residual shares of the clustering blocks (training/model/activity.py, `usv-train model blocks`)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

from training import cli as train_cli
from training.data.normalize import normalize_images
from training.engine.checkpoint import Checkpoint, save_checkpoint
from training.engine.config import ExperimentConfig
from training.model import build_model
from training.model.activity import residual_shares
from training.model.coc import ContextClusterBlock

BIN = Path(sys.executable).parent / "usv-train"


def frames(batch: int = 2, size: int = 64) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(0)
    images = torch.randint(0, 256, (batch, 3, size, size), generator=generator, dtype=torch.uint8)
    return normalize_images(images), torch.rand(batch, 4, size, size, generator=generator)


def test_share_follows_the_layer_scale_a_block_starts_with() -> None:
    images, radar = frames()
    dormant = residual_shares(build_model("asy-vrnet-nano", seed=0), images, radar)
    awake = residual_shares(build_model("asy-vrnet-nano", seed=0, layer_scale=0.3), images, radar)
    count = sum(isinstance(m, ContextClusterBlock) for m in build_model("asy-vrnet-nano", seed=0).modules())
    assert len(dormant) == len(awake) == count == 30  # 12 per backbone branch, 6 in the neck
    assert [block.name for block in dormant] == [block.name for block in awake]
    assert np.allclose([block.layer_scales for block in dormant], 1e-5)
    assert np.allclose([block.layer_scales for block in awake], 0.3)
    # ls = 1e-5: every block is an identity to 1e-3; ls = 0.3: every block moves its input by > 1 %.
    assert max(block.share for block in dormant) < 1e-3
    assert min(block.share for block in awake) > 1e-2


def save_untrained(path: Path, layer_scale: float) -> Path:
    config = ExperimentConfig().replace("model", switches={"layer_scale": layer_scale})
    config = config.replace("data", input_size=[64, 64])
    network = build_model("asy-vrnet-nano", seed=1, layer_scale=layer_scale)
    save_checkpoint(path, Checkpoint.of_weights(network.state_dict(), config, epoch=1, step=10))
    return path


def test_cli_compares_checkpoints_on_frames_of_a_split(tmp_path: Path) -> None:
    data = tmp_path / "synth"
    assert train_cli.main(["synth", "--out", str(data), "--frames", "6", "--seed", "0", "--size", "128x72"]) == 0
    dormant = save_untrained(tmp_path / "dormant.pt", 1e-5)
    awake = save_untrained(tmp_path / "awake.pt", 0.3)
    plot = tmp_path / "blocks.png"
    result = subprocess.run(
        [str(BIN), "model", "blocks", "--weights", str(dormant), "--weights", str(awake), "--data", str(data),
         "--split", "train", "--frames", "3", "--plot", str(plot), "--json"],
        capture_output=True, text=True, timeout=300,
    )
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    assert report["frames"] == 3
    first, second = report["runs"]
    assert first["weights"] == str(dormant) and second["weights"] == str(awake)
    assert np.isclose(first["initial_layer_scale"], 1e-5) and second["initial_layer_scale"] == 0.3
    assert len(first["blocks"]) == len(second["blocks"]) == 30
    assert max(block["share"] for block in first["blocks"]) < 1e-3
    assert min(block["share"] for block in second["blocks"]) > 1e-2
    image = cv2.imread(str(plot))
    assert image is not None and image.shape[0] > 300  # one row per block

    table = subprocess.run(
        [str(BIN), "model", "blocks", "--weights", str(awake), "--data", str(data), "--split", "train",
         "--frames", "2"],
        capture_output=True, text=True, timeout=300,
    )
    assert table.returncode == 0, table.stderr
    assert "0 of 30 blocks change their input by less than 1 %" in table.stdout

    missing = subprocess.run(
        [str(BIN), "model", "blocks", "--weights", str(tmp_path / "nope.pt"), "--data", str(data)],
        capture_output=True, text=True, timeout=300,
    )
    assert missing.returncode == 2 and "nope.pt" in missing.stderr
