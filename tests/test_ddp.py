"""Multi-process training as torchrun runs it: two CPU processes over gloo, launched as a real
`python -m torch.distributed.run` subprocess, finish and write a checkpoint from rank 0."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import torch

from training.engine.checkpoint import load_checkpoint

BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def test_two_gloo_processes_train_and_checkpoint(tmp_path: Path) -> None:
    data, out = tmp_path / "synth", tmp_path / "run"
    synth = subprocess.run(
        [str(BIN / "usv-train"), "synth", "--out", str(data), "--frames", "8", "--seed", "1", "--size", "128x72"],
        capture_output=True, text=True, timeout=300,
    )
    assert synth.returncode == 0, synth.stderr
    # one thread per process: two processes on two cores
    env = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": os.environ.get("GLOO_SOCKET_IFNAME", "lo")}
    for _ in range(2):  # the free port can be taken by another process before torchrun binds it: retry once
        command = [
            sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc_per_node", "2",
            "--master_addr", "127.0.0.1", "--master_port", str(free_port()),
            "-m", "training.cli", "train", "--config", "cpu-small", "--data", str(data), "--out", str(out),
            "--img-size", "64x64", "--batch", "4", "--max-iters", "2", "--device", "cpu", "--no-progress",
        ]
        result = subprocess.run(command, capture_output=True, text=True, timeout=600, env=env)
        if "address already in use" not in (result.stdout + result.stderr).lower():
            break
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    assert result.stdout.count("stopped by --max-iters after 2 steps") == 1  # rank 0 reports, rank 1 does not

    checkpoint = load_checkpoint(out / "last.pt")
    assert checkpoint.world_size == 2 and checkpoint.step == 2
    assert checkpoint.ema_updates == 2 and not any(name.startswith("module.") for name in checkpoint.model)
    assert all(torch.isfinite(value).all() for value in checkpoint.model.values() if value.is_floating_point())
    (row,) = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert row["step"] == 2 and "val/map50_95" in row  # rank 0 validated while rank 1 waited
