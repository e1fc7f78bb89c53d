"""The accuracy gate: a candidate model (INT8) may replace its reference (FP32) only if it loses at
most a set number of points of mAP50-95 and of drivable mIoU on a held-out split.

A metric the split cannot measure (no labelled objects, no labelled water: NaN) fails the gate
rather than passing it: a gate that measured nothing must not let a model through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # torch loads in run_gate: the CLI starts fast
    from training.export.onnx_eval import OnnxEvaluation

DEFAULT_MAX_MAP_DROP = 1.0  # points (0.01) of mAP50-95
DEFAULT_MAX_DRIVABLE_DROP = 0.5  # points of drivable mIoU
METRIC_LABELS = {
    "map50_95": "mAP50-95",
    "map50": "mAP50",
    "ar50_95": "AR50-95",
    "object_miou": "object mIoU",
    "drivable_miou": "drivable mIoU",
}


@dataclass(frozen=True)
class GateThresholds:
    """Largest allowed drop, in points (1 point = 0.01 of a metric in [0, 1])."""

    max_map_drop: float = DEFAULT_MAX_MAP_DROP
    max_drivable_drop: float = DEFAULT_MAX_DRIVABLE_DROP

    def __post_init__(self) -> None:
        for name in ("max_map_drop", "max_drivable_drop"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a finite number of points >= 0, got {value!r}")

    def limits(self) -> dict[str, float]:
        """Gated metric -> allowed drop in points."""
        return {"map50_95": self.max_map_drop, "drivable_miou": self.max_drivable_drop}


def judge(reference: dict[str, float], candidate: dict[str, float], thresholds: GateThresholds) -> list[str]:
    """One line per gated metric that fails; empty when the candidate passes."""
    failures = []
    for metric, limit in thresholds.limits().items():
        before, after = reference[metric], candidate[metric]
        label = METRIC_LABELS[metric]
        if not (math.isfinite(before) and math.isfinite(after)):
            failures.append(f"{label} could not be measured (reference {before}, candidate {after}): the split "
                            f"needs labelled objects and water; gate on a split that has them")
        elif (before - after) * 100 > limit:
            failures.append(f"{label} dropped {100 * (before - after):.2f} points "
                            f"({100 * before:.2f} -> {100 * after:.2f}), more than the {limit:g} allowed")
    return failures


@dataclass
class GateResult:
    reference: "OnnxEvaluation"
    candidate: "OnnxEvaluation"
    thresholds: GateThresholds
    split: str
    failures: list[str] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return not self.failures

    def table(self) -> str:
        """The side-by-side table the quantize command prints (points; change = candidate - reference)."""
        ref, cand = self.reference, self.candidate
        limits = self.thresholds.limits()
        names = (f"{ref.precision} ref", f"{cand.precision} cand")
        lines = [
            f"accuracy gate on split {self.split!r}: {ref.frames} frames, {ref.objects} objects",
            f"  reference {ref.model}",
            f"  candidate {cand.model}",
            f"{'metric':<22}{names[0]:>10}{names[1]:>11}{'change':>9}{'limit':>8}  verdict",
        ]
        before, after = ref.headline(), cand.headline()
        for metric, label in METRIC_LABELS.items():
            b, a = 100 * before[metric], 100 * after[metric]
            change = a - b if math.isfinite(a) and math.isfinite(b) else math.nan
            if metric in limits:
                limit = f"-{limits[metric]:g}"
                verdict = "ok" if math.isfinite(change) and -change <= limits[metric] else "FAIL"
            else:
                limit, verdict = "", "(not gated)"
            lines.append(f"{label:<22}{_points(b):>10}{_points(a):>11}{_signed(change):>9}{limit:>8}  {verdict}")
        lines.append(f"{'inference ms (median)':<22}{ref.median_inference_ms:>10.1f}{cand.median_inference_ms:>11.1f}"
                     f"{'':>17}  (not gated)")
        lines.append("PASSED" if self.passed else "FAILED: " + "; ".join(self.failures))
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-safe: what the INT8 file's metadata records about its gate."""
        return {
            "split": self.split,
            "frames": self.reference.frames,
            "objects": self.reference.objects,
            "passed": self.passed,
            "failures": list(self.failures),
            "thresholds_points": self.thresholds.limits(),
            "reference": _finite(self.reference.headline()),
            "candidate": _finite(self.candidate.headline()),
        }


def _points(value: float) -> str:
    return f"{value:.2f}" if math.isfinite(value) else "-"


def _signed(value: float) -> str:
    return f"{value:+.2f}" if math.isfinite(value) else "-"


def _finite(values: dict[str, float]) -> dict[str, float | None]:
    return {k: (float(v) if math.isfinite(v) else None) for k, v in values.items()}


def run_gate(
    reference: Path,
    candidate: Path,
    data: Path,
    *,
    split: str = "val",
    thresholds: GateThresholds = GateThresholds(),
    threads: int = 2,
    progress: bool = True,
) -> GateResult:
    """Evaluate both models on ``data``'s ``split`` (one pass) and judge the candidate."""
    from edge_runtime.inference import OnnxModel
    from training.export.onnx_eval import evaluate_onnx, evaluation_dataset

    models = [OnnxModel(reference, intra_op_threads=threads), OnnxModel(candidate, intra_op_threads=threads)]
    dataset = evaluation_dataset(models[0].metadata, data, split)
    ref, cand = evaluate_onnx(models, dataset, progress=progress)
    return GateResult(ref, cand, thresholds, split, judge(ref.headline(), cand.headline(), thresholds))
