"""Rotating MCAP files (recording/files.py) with foxglove-sdk's real writer and the mcap reader:
rotation by size and by time, the budget (oldest file removed first), a full disk and a folder that
cannot be written reported as problems instead of crashes, and a file that stays readable when
the writing process is killed mid-write."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import foxglove
import pytest

from edge_runtime.recording.files import RotatingMcap, recording_files
from edge_runtime.recording.reader import Recording

PAYLOAD_BYTES = 32 * 1024


def rotating(folder: Path, **overrides) -> tuple[foxglove.Context, foxglove.Channel, RotatingMcap]:
    context = foxglove.Context()
    channel = foxglove.Channel("/test/blob", message_encoding="json", context=context)
    options = dict(file_mb=100.0, file_s=3600.0, budget_mb=1000.0, min_free_mb=0.0, flush_s=0.2) | overrides
    return context, channel, RotatingMcap(folder, context, "test", **options)


def log_numbered(channel: foxglove.Channel, files: RotatingMcap, count: int, start: int = 0, pause_s: float = 0.0):
    """``count`` messages of incompressible JSON, each carrying its number."""
    for i in range(start, start + count):
        assert files.recording(), files.problem
        channel.log(b'{"n":%d,"pad":"%s"}' % (i, os.urandom(PAYLOAD_BYTES // 2).hex().encode()), log_time=i + 1)
        files.check()
        time.sleep(pause_s)


def numbers(folder: Path) -> list[int]:
    import json

    return [json.loads(m.data)["n"] for m in Recording.at(folder).messages(decode=False)]


def test_files_rotate_at_their_size_and_the_oldest_go_first_to_keep_the_budget(tmp_path: Path) -> None:
    keep = tmp_path / "someone-else.mcap"
    keep.write_bytes(b"not ours: the budget never removes it")
    _, channel, files = rotating(tmp_path, file_mb=0.25, budget_mb=0.8)
    log_numbered(channel, files, 120)  # about 2 MB compressed through files of 0.25 MB
    files.close()
    assert keep.exists()
    keep.unlink()
    kept = recording_files(tmp_path)
    assert files.files_opened >= 5 and files.files_removed == files.files_opened - len(kept)
    assert sum(p.stat().st_size for p in kept) <= 0.8 * 1024 * 1024 + 2 * PAYLOAD_BYTES
    seen = numbers(tmp_path)
    assert seen == list(range(seen[0], 120))  # the newest kept, in order, nothing missing among them
    assert seen[0] > 0  # the oldest were removed


def test_files_rotate_after_their_duration(tmp_path: Path) -> None:
    _, channel, files = rotating(tmp_path, file_s=0.3)
    log_numbered(channel, files, 12, pause_s=0.1)
    files.close()
    assert len(recording_files(tmp_path)) >= 3
    assert numbers(tmp_path) == list(range(12))


def test_too_little_free_space_is_a_problem_not_a_crash(tmp_path: Path) -> None:
    free_mb = shutil.disk_usage(tmp_path).free / 2**20
    _, channel, files = rotating(tmp_path, min_free_mb=free_mb + 10_000)
    assert not files.recording()
    assert files.problem.startswith("disk full: ") and "min_free_mb" in files.problem
    assert recording_files(tmp_path) == []


def test_a_folder_that_cannot_be_written_is_a_problem_not_a_crash(tmp_path: Path) -> None:
    (tmp_path / "a-file").write_text("not a folder")
    _, channel, files = rotating(tmp_path / "a-file" / "recordings")
    assert not files.recording()
    assert files.problem.startswith(f"cannot write in {tmp_path / 'a-file' / 'recordings'}")


@pytest.fixture
def tiny_disk(tmp_path: Path):
    """A real 1 MiB file system (tmpfs), so writes really fail with ENOSPC."""
    mount = tmp_path / "disk"
    mount.mkdir()
    result = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(mount)], capture_output=True,
                            text=True)
    if result.returncode != 0:
        pytest.skip(f"cannot mount a 1 MiB tmpfs to fill (needs root and CAP_SYS_ADMIN): {result.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", str(mount)], check=True)


def test_a_disk_that_fills_up_mid_file_is_a_problem_and_what_was_written_stays_readable(tiny_disk: Path) -> None:
    _, channel, files = rotating(tiny_disk, flush_s=0.05)
    for i in range(100):  # 3.2 MB into 1 MiB
        if not files.recording():
            break
        channel.log(b'{"n":%d,"pad":"%s"}' % (i, os.urandom(PAYLOAD_BYTES // 2).hex().encode()), log_time=i + 1)
        time.sleep(0.01)
        files.check()
    assert files.problem.startswith("disk full or failing: ") and "No space left" in files.problem, files.problem
    assert not files.recording()  # and it keeps saying so, trying again later
    seen = numbers(tiny_disk)
    assert seen == list(range(len(seen))) and len(seen) > 5  # what reached the disk before it filled


KILLED_WRITER = textwrap.dedent("""
    import sys, time, foxglove
    from pathlib import Path
    from edge_runtime.recording.files import RotatingMcap
    context = foxglove.Context()
    channel = foxglove.Channel("/test/tick", message_encoding="json", context=context)
    files = RotatingMcap(Path(sys.argv[1]), context, "killed", 100.0, 3600.0, 1000.0, 0.0, float(sys.argv[2]))
    n = 0
    while True:
        assert files.recording(), files.problem
        channel.log(b'{"n":%d}' % n, log_time=time.time_ns())
        files.check()
        print(n, time.time_ns(), flush=True)
        n += 1
        time.sleep(0.01)
""")


def test_a_file_killed_mid_write_reads_back_up_to_its_last_flushed_chunk(tmp_path: Path) -> None:
    flush_s = 0.5
    writer = subprocess.Popen([sys.executable, "-c", KILLED_WRITER, str(tmp_path), str(flush_s)],
                              stdout=subprocess.PIPE, text=True)
    try:
        lines = []
        deadline = time.monotonic() + 60
        while len(lines) < 175 and time.monotonic() < deadline:  # about 1.75 s of ticks: between two flushes
            lines.append(writer.stdout.readline())
    finally:
        os.kill(writer.pid, signal.SIGKILL)
        writer.wait(10)
        rest = writer.stdout.read()
    logged = [tuple(map(int, line.split())) for line in lines + rest.splitlines() if line.strip()]
    assert len(logged) >= 175
    recording = Recording.at(tmp_path)
    read = [m for m in recording.messages()]
    assert recording.truncated, "a killed writer leaves no summary: the reader must say the file ended early"
    assert [m.decoded["n"] for m in read] == list(range(len(read)))  # every message up to the tear, in order
    assert read, "the chunks flushed before the kill must read back"
    torn = list(recording.truncated)
    assert len(list(recording.messages())) == len(read) and recording.truncated == torn  # a second pass (the mcap
    # driver's loop) reads the same and still counts one torn file, not one more per pass
    lost_s = (logged[-1][1] - read[-1].log_time_ns) / 1e9
    print(f"killed after {len(logged)} messages: {len(read)} read back, the last {lost_s:.2f} s lost "
          f"(flush_s = {flush_s})")
    assert lost_s <= flush_s + 5.0  # bounded by the flush period (plus a busy machine's scheduling)
