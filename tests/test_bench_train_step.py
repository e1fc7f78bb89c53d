"""benchmarks/bench_train_step.py: real training steps per precision on data it synthesises."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_train_step.py"


def run_bench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=300)


def test_each_precision_takes_a_real_step_on_the_same_weights_and_batch() -> None:
    result = run_bench("--config", "cpu-small", "--frames", "4", "--warmup", "0", "--runs", "1",
                       "--precisions", "fp32,bf16")
    assert result.returncode == 0, result.stderr
    report = json.loads(result.stdout)
    rows = {row["precision"]: row for row in report["precisions"]}
    assert list(rows) == ["fp32", "bf16"]
    assert abs(rows["bf16"]["ratio_to_first"] - rows["bf16"]["median_s"] / rows["fp32"]["median_s"]) < 0.01
    assert all(row["median_s"] > 0 for row in rows.values())
    # the first step's loss is the loss of the initial weights: bf16 autocast must see the same
    # model and batch as fp32, so the two agree to bf16's rounding, not just both be finite
    fp32_loss, bf16_loss = rows["fp32"]["last_total_loss"], rows["bf16"]["last_total_loss"]
    assert fp32_loss > 0 and abs(bf16_loss - fp32_loss) < 0.05 * fp32_loss
    assert report["batch"] == 4 and report["input_size_wh"] == [128, 128]


def test_an_unknown_precision_is_refused_with_the_choices() -> None:
    result = run_bench("--precisions", "fp32,int8")
    assert result.returncode == 2
    assert "choose from auto, fp32, fp16, bf16" in result.stderr
