"""The PyTorch eager runner of `usv-edge bench model`, which finds it through the entry point
``usv_edge.bench_backends`` (pyproject.toml) so that edge_runtime never imports torch by name.

It times the same computation as the exported graph (``DeployableGraph``: input conversion,
network, decoding, argmax) rebuilt from the ONNX file's own config. The weights are a fresh
initialisation: speed does not depend on their values, and an ONNX file does not carry a
checkpoint to load them from.
"""

from __future__ import annotations

import os

# Idle OpenMP threads sleep instead of spinning, as the bench's onnxruntime sessions do: on a shared
# 2-core machine spinning workers made nano's eager inference 7 s instead of 0.2 s. Takes effect
# only if torch is first imported here (as in `usv-edge bench model`); the environment may override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from edge_runtime.inference import RawOutputs
from edge_runtime.model_metadata import ModelMetadata

LABEL = "pytorch-eager"


class TorchEagerRunner:
    """``run(image_bgr, revp) -> RawOutputs`` in PyTorch eager mode on the CPU."""

    label = LABEL

    def __init__(self, metadata: ModelMetadata, threads: int) -> None:
        from training.engine.checkpoint import build_model_from_config
        from training.engine.config import ExperimentConfig
        from training.export.export import DeployableGraph

        config = metadata.source.get("config")
        if not isinstance(config, dict):
            raise ValueError(f"the model's metadata has no training config to rebuild {metadata.model_name} from")
        torch.set_num_threads(threads)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(0)
            network = build_model_from_config(ExperimentConfig.from_dict(config, source="metadata source.config"))
        self.graph = DeployableGraph(network).eval()

    @torch.inference_mode()
    def run(self, image_bgr: np.ndarray, revp: np.ndarray) -> RawOutputs:
        boxes, obj, cls, seg_map, *_ = self.graph(torch.from_numpy(image_bgr)[None], torch.from_numpy(revp)[None])
        return RawOutputs(boxes[0].numpy(), obj[0].numpy(), cls[0].numpy(), seg_map[0].numpy())


def create_runner(metadata: ModelMetadata, *, threads: int) -> TorchEagerRunner:
    """The entry point's target: a runner for the architecture ``metadata`` describes."""
    return TorchEagerRunner(metadata, threads)
