"""FP32 or INT8 by the CPU found: ``[perception] precision = "auto"`` loads the INT8 file only on a
kind of CPU where INT8 runs faster than FP32, the FP32 file elsewhere, and says which and why.

What decides it (docs/models.md, "INT8 on a CPU that has VNNI" and the model card): on x86 with
AVX2 and no VNNI the bundled INT8 file ran 4-8 % slower than FP32; on a Xeon with AVX512-VNNI /
AMX it was 4.5 % slower (12 % for S8S8 quantised for VNNI): the QDQ pairs around the few integer
GEMMs cost more than VNNI saves in a graph that memory-bound ops dominate. So every x86 CPU runs
FP32. ARM cores with the dot-product instructions (``asimddp``) are where integer GEMMs are
expected to pay (not yet measured on a vessel board): INT8 there, if the INT8 file was quantised
for arm64 (S8S8); a file quantised for x86 (U8S8, reduce_range) is not what those kernels want.

The INT8 file lives beside the FP32 one: ``NAME.onnx`` and ``NAME.int8.onnx`` (as bundled).
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path

from edge_runtime.model_metadata import MetadataError, ModelMetadata

PRECISIONS = ("auto", "fp32", "int8")
CPUINFO = Path("/proc/cpuinfo")
INT8_SUFFIX = ".int8"

# CPU kind -> the quantisation target of an INT8 file that runs faster than FP32 there.
INT8_FASTER_ON = {"arm64-dotprod": "arm64"}
WHY_FP32 = {
    "x86": "x86 without VNNI: INT8 measured 4-8 % slower than FP32 (AVX2 EPYC, 2 cores)",
    "x86-vnni": "x86 with VNNI: INT8 measured 4.5-12 % slower than FP32 on such a CPU (QDQ overhead exceeds the gain)",
    "arm64": "ARM without dot-product instructions: no fast integer GEMM",
    "other": "no INT8 speed measured on this kind of CPU",
}


def cpu_flags(cpuinfo: Path = CPUINFO) -> frozenset[str]:
    """The CPU's feature flags: x86 ``flags`` or ARM ``Features`` lines of /proc/cpuinfo (empty
    where there is no such file)."""
    try:
        text = cpuinfo.read_text(encoding="utf-8", errors="replace")
    except OSError:
        return frozenset()
    flags: set[str] = set()
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            flags.update(value.split())
    return frozenset(flags)


def cpu_kind(flags: frozenset[str], machine: str) -> str:
    """x86-vnni, x86, arm64-dotprod, arm64 or other: the classes INT8 speed differs between."""
    machine = machine.lower()
    if machine in ("x86_64", "amd64", "i686", "i386"):
        return "x86-vnni" if flags & {"avx512_vnni", "avx_vnni"} else "x86"
    if machine in ("aarch64", "arm64") or machine.startswith("armv8"):
        return "arm64-dotprod" if flags & {"asimddp", "dotprod"} else "arm64"
    return "other"


def model_pair(path: Path) -> tuple[Path, Path]:
    """(FP32 file, INT8 file) for a configured model of either precision: NAME.onnx, NAME.int8.onnx."""
    stem = path.name.removesuffix(".onnx")
    base = stem.removesuffix(INT8_SUFFIX)
    return path.with_name(base + ".onnx"), path.with_name(base + INT8_SUFFIX + ".onnx")


@dataclass(frozen=True)
class PrecisionChoice:
    """The model file perception loads, and why (reported in status and info)."""

    precision: str  # fp32 | int8
    path: Path
    requested: str  # auto | fp32 | int8
    cpu: str  # cpu_kind
    reason: str

    def describe(self) -> dict[str, str]:
        return {"precision": self.precision, "file": self.path.name, "requested": self.requested, "cpu": self.cpu,
                "reason": self.reason}


def quantization_target(path: Path) -> str | None:
    """The INT8 file's ``quantization.target`` (x86, x86-vnni, arm64); None when unreadable."""
    try:
        quantization = ModelMetadata.from_file(path).quantization
    except MetadataError:
        return None
    return (quantization or {}).get("target")


def choose_precision(requested: str, configured: Path, flags: frozenset[str] | None = None,
                     machine: str | None = None) -> PrecisionChoice:
    """Which file of ``configured``'s pair to load for ``requested`` on this CPU (or the one given).

    "fp32" / "int8" load that file of the pair; "auto" wants INT8 only where ``INT8_FASTER_ON``
    says it is faster and the INT8 file was quantised for that CPU, else FP32. A wanted file that
    is not there leaves the configured one (a model exported alone), and the reason says so."""
    if requested not in PRECISIONS:
        raise ValueError(f"precision {requested!r}: choose one of {', '.join(PRECISIONS)}")
    kind = cpu_kind(cpu_flags() if flags is None else flags, platform.machine() if machine is None else machine)
    fp32, int8 = model_pair(configured)
    if requested != "auto":
        wanted, reason = requested, f"precision = {requested!r} in the configuration"
    elif (target := INT8_FASTER_ON.get(kind)) is None:
        wanted, reason = "fp32", WHY_FP32[kind]
    elif not int8.is_file():
        wanted, reason = "int8", f"INT8 is faster on {kind}"
    elif (found := quantization_target(int8)) != target:
        wanted, reason = "fp32", f"INT8 is faster on {kind} when quantised for {target}, but {int8.name} is for {found}"
    else:
        wanted, reason = "int8", f"{kind}: integer dot-product GEMMs make INT8 faster than FP32"
    path = int8 if wanted == "int8" else fp32
    if path.is_file():
        return PrecisionChoice(wanted, path, requested, kind, reason)
    own = "int8" if configured == int8 else "fp32"
    return PrecisionChoice(own, configured, requested, kind, f"{reason}; no {path.name} beside it, so {own.upper()}")
