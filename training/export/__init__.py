"""The deployable model: ONNX export with metadata (export.py), INT8 quantisation (quantize.py) behind an
accuracy gate (gate.py, scored by onnx_eval.py with the evaluation's own metric code), and the PyTorch
runner that `usv-edge bench model` finds through an entry point (torch_backend.py)."""
