"""Scoring the model (COCO box metrics, segmentation mIoU, adverse conditions) and drawing what it
sees. `evaluate` and `EvalReport` load torch and pycocotools on first use, so the CLI, which
imports this package, stays fast."""

from __future__ import annotations

from typing import Any

__all__ = ["EvalReport", "evaluate", "predict_batch", "write_plots"]
_LAZY = {"EvalReport": "evaluator", "evaluate": "evaluator", "predict_batch": "evaluator", "write_plots": "plots"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from importlib import import_module

        return getattr(import_module(f"training.evaluation.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
