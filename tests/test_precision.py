"""[perception] precision = "auto": INT8 only on a kind of CPU where it is faster, from /proc/cpuinfo."""

from __future__ import annotations

import shutil
from pathlib import Path

import onnx
import pytest

from edge_runtime.config import BUNDLED_MODEL, load_config
from edge_runtime.interfaces.health import HealthRecord
from edge_runtime.precision import choose_precision, cpu_flags, cpu_kind, model_pair

BUNDLED_INT8 = BUNDLED_MODEL.with_name(BUNDLED_MODEL.stem + ".int8.onnx")
X86_FLAGS = frozenset("fpu sse2 avx avx2 fma".split())

CPUINFO_X86 = """processor\t: 0
vendor_id\t: GenuineIntel
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512_vnni amx_tile
processor\t: 1
flags\t\t: fpu sse2 avx avx2 fma avx512f avx512_vnni amx_tile
"""
CPUINFO_ARM = """processor\t: 0
BogoMIPS\t: 108.00
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp
CPU implementer\t: 0x41
"""


def test_cpu_flags_read_x86_flags_and_arm_features(tmp_path: Path) -> None:
    (tmp_path / "x86").write_text(CPUINFO_X86)
    (tmp_path / "arm").write_text(CPUINFO_ARM)
    assert {"avx2", "avx512_vnni", "amx_tile"} <= cpu_flags(tmp_path / "x86")
    assert {"asimd", "asimddp"} <= cpu_flags(tmp_path / "arm") and "BogoMIPS" not in cpu_flags(tmp_path / "arm")
    assert cpu_flags(tmp_path / "missing") == frozenset()


@pytest.mark.parametrize(("flags", "machine", "kind"), [
    (X86_FLAGS, "x86_64", "x86"),
    (X86_FLAGS | {"avx512_vnni"}, "x86_64", "x86-vnni"),
    (X86_FLAGS | {"avx_vnni"}, "AMD64", "x86-vnni"),
    (frozenset({"fp", "asimd", "asimddp"}), "aarch64", "arm64-dotprod"),
    (frozenset({"fp", "asimd"}), "aarch64", "arm64"),
    (frozenset({"asimddp"}), "riscv64", "other"),
])
def test_cpu_kind_from_flags(flags: frozenset[str], machine: str, kind: str) -> None:
    assert cpu_kind(flags, machine) == kind


@pytest.mark.parametrize("flags", [X86_FLAGS, X86_FLAGS | {"avx512_vnni"}])
def test_auto_loads_fp32_on_every_x86_and_says_why(flags: frozenset[str]) -> None:
    choice = choose_precision("auto", BUNDLED_MODEL, flags, "x86_64")
    assert (choice.precision, choice.path) == ("fp32", BUNDLED_MODEL)
    assert "slower than FP32" in choice.reason
    # also when the configured file is the INT8 one: its FP32 partner is loaded
    assert choose_precision("auto", BUNDLED_INT8, flags, "x86_64").path == BUNDLED_MODEL


def test_auto_on_arm_dotprod_wants_an_int8_file_quantised_for_arm(tmp_path: Path) -> None:
    dotprod = frozenset({"asimd", "asimddp"})
    choice = choose_precision("auto", BUNDLED_MODEL, dotprod, "aarch64")  # the bundled INT8 is for x86
    assert choice.precision == "fp32" and "is for x86" in choice.reason
    fp32, int8 = model_pair(tmp_path / "m.onnx")
    shutil.copy(BUNDLED_MODEL, fp32)
    proto = onnx.load(str(BUNDLED_INT8))
    entry = next(p for p in proto.metadata_props if p.key == "usv_edge.quantization")
    entry.value = entry.value.replace('"target": "x86"', '"target": "arm64"')
    onnx.save(proto, str(int8))
    choice = choose_precision("auto", fp32, dotprod, "aarch64")
    assert (choice.precision, choice.path, choice.cpu) == ("int8", int8, "arm64-dotprod")
    assert choose_precision("auto", fp32, frozenset({"asimd"}), "aarch64").precision == "fp32"


def test_explicit_precision_and_a_missing_partner(tmp_path: Path) -> None:
    assert choose_precision("int8", BUNDLED_MODEL, X86_FLAGS, "x86_64").path == BUNDLED_INT8
    assert choose_precision("fp32", BUNDLED_INT8, X86_FLAGS, "x86_64").path == BUNDLED_MODEL
    alone = tmp_path / "alone.onnx"
    shutil.copy(BUNDLED_MODEL, alone)
    choice = choose_precision("int8", alone, X86_FLAGS, "x86_64")
    assert (choice.precision, choice.path) == ("fp32", alone) and "no alone.int8.onnx beside it" in choice.reason
    with pytest.raises(ValueError, match="choose one of auto, fp32, int8"):
        choose_precision("bf16", alone, X86_FLAGS, "x86_64")


def test_config_defaults_to_auto_and_checks_the_value(tmp_path: Path) -> None:
    assert load_config().perception.precision == "auto"
    bad = tmp_path / "bad.toml"
    bad.write_text('[perception]\nprecision = "int4"\n')
    with pytest.raises(ValueError, match="precision"):
        load_config(bad)


def test_info_and_status_say_which_file_and_why() -> None:
    from edge_runtime.outputs.publisher import build_status, runtime_info

    config = load_config()
    chosen = choose_precision("auto", BUNDLED_MODEL).describe()
    info = runtime_info(config)
    assert info.model["chosen"] == chosen and info.model["precision"] == chosen["precision"]
    record = HealthRecord("perception", "ok", "", 1, extra={"model": chosen}, age_s=0.1)
    status = build_status(0, "v", {"perception": record}, [], None, None)
    assert status.model == chosen
    assert build_status(0, "v", {"perception": None}, [], None, None).model == {}
