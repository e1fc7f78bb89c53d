"""ASY-VRNet nano at 320x320 exports with the dynamo exporter and onnxruntime's CPU provider
reproduces PyTorch (one export: it is the slow test of the model)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch

from training.model import build_model

OUTPUT_NAMES = ["detection_s8", "detection_s16", "detection_s32", "segmentation"]


def test_onnx_round_trip_matches_pytorch(tmp_path: Path) -> None:
    model = build_model("asy-vrnet-nano", seed=0).eval()
    rng = torch.Generator().manual_seed(1)
    image = torch.randn(1, 3, 320, 320, generator=rng)
    radar = torch.where(
        torch.rand(1, 1, 320, 320, generator=rng) < 0.02,
        torch.randn(1, 4, 320, 320, generator=rng),
        torch.zeros(1, 4, 320, 320),
    )
    path = tmp_path / "asy-vrnet-nano.onnx"
    torch.onnx.export(
        model,
        (image, radar),
        str(path),
        dynamo=True,
        external_data=False,
        input_names=["image", "radar"],
        output_names=OUTPUT_NAMES,
    )
    graph = onnx.load(str(path)).graph
    operators = {node.op_type for node in graph.node}
    assert "DeformConv" in operators and "GridSample" not in operators  # the radar attention's one fast op
    assert not list(tmp_path.glob("*.data")), "weights must be inside the .onnx file"

    options = ort.SessionOptions()
    options.intra_op_num_threads = 2
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == ["image", "radar"]
    outputs = session.run(OUTPUT_NAMES, {"image": image.numpy(), "radar": radar.numpy()})
    with torch.no_grad():
        expected = model(image, radar)
    for name, got, want in zip(OUTPUT_NAMES, outputs, (*expected.detection, expected.segmentation)):
        assert got.shape == tuple(want.shape), name
        assert float(np.abs(got - want.numpy()).max()) <= 1e-4, name
