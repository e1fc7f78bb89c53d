"""The vessel side never pulls in torch or the training package."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

import edge_runtime


def test_edge_runtime_never_imports_torch_or_training() -> None:
    modules = [m.name for m in pkgutil.walk_packages(edge_runtime.__path__, "edge_runtime.")]
    assert len(modules) > 5
    code = (
        "import importlib, sys\n"
        f"for name in {modules!r}: importlib.import_module(name)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'training'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
