"""The repository stands alone: no tracked file points at documents kept outside it (the shared
reference folder or its file names) or at issue or contract numbers. What was learnt
from those documents lives in docs/reference.md; a docstring states the fact or cites that file."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OUTSIDE_POINTERS = re.compile(
    r"\.\./shared\b"
    r"|\bshared[/]reference\b"
    r"|\b(?:asy-vrnet-paper|asy-vrnet-reference-code|waterscenes-format|onnx-quantization-notes"
    r"|edge-integration-notes|ardupilot-rover-params)\b"
    # "issue 4, item 3", "issue #12", "contract 2" - but not the verb: "issues 2 STATUSTEXTs"
    r"|\b(?:[Ii]ssues?|[Cc]ontracts?)\s+#?\d+\b(?!\s+(?!(?:items?|and|or|for)\b)[A-Za-z])"
    r"|\(#\d+\)"
)


def tracked_text_files() -> list[Path]:
    listed = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, timeout=60)
    if listed.returncode != 0:
        pytest.skip(f"not a git checkout ({listed.stderr.decode().strip()}): nothing tracked to check")
    paths = [ROOT / name for name in listed.stdout.decode().split("\0") if name]
    return [p for p in paths if p.is_file() and p != Path(__file__).resolve() and b"\0" not in p.read_bytes()[:8192]]


def pointers_in(text: str) -> list[tuple[int, str]]:
    return [(text.count("\n", 0, m.start()) + 1, m.group()) for m in OUTSIDE_POINTERS.finditer(text)]


def test_the_pattern_finds_pointers_and_leaves_ordinary_text_alone() -> None:
    # the samples split where a plain search of the tree (a reviewer's grep) would take them for pointers
    found = pointers_in("see ../" "shared/x\nas asy-vrnet-reference-" "code.md says\nissue 4, item 3\n"
                        "(contract #2)\nfixed in (#12)\nwaterscenes-" "format.md, \"Calibration\"\n"
                        "the figure of issue 3 (283 ms)\nissue 18 items 2 and 11\n")
    assert [line for line, _ in found] == [1, 2, 3, 4, 5, 6, 7, 8]
    assert pointers_in("PKCS#8 key; colour #333; shared memory; an issue with 2 cores; the I/O contract;"
                       " tests/test_waterscenes_formats.py; it issues 2 STATUSTEXTs; we issue 3 requests") == []


def test_no_tracked_file_points_outside_the_repository() -> None:
    files = tracked_text_files()
    assert len(files) > 50, "git ls-files listed almost nothing"
    offending = [f"{path.relative_to(ROOT)}:{line}: {match!r}" for path in files
                 for line, match in pointers_in(path.read_text(errors="replace"))]
    assert offending == [], ("state the fact itself (in the docstring, or in docs/reference.md) instead of "
                             "pointing outside the repository:\n" + "\n".join(offending))
