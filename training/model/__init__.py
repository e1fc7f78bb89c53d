"""ASY-VRNet in PyTorch (docs/model.md). `build_model`, `AsyVrnetOutput` and `AsyVrnet` load torch
on first use, so importing this package (the CLI does) stays fast."""

from __future__ import annotations

from typing import Any

from training.model.config import ABLATIONS, MODEL_NAMES, ModelConfig

__all__ = ["ABLATIONS", "MODEL_NAMES", "AsyVrnet", "AsyVrnetOutput", "ModelConfig", "build_model"]
_LAZY = ("AsyVrnet", "AsyVrnetOutput", "build_model")


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        from training.model import asy_vrnet

        return getattr(asy_vrnet, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
