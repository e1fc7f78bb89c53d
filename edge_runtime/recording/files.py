"""Rotating MCAP files under a size budget, written by ``foxglove-sdk``'s MCAP writer.

A file is closed and the next one begun at ``file_mb`` or after ``file_s``; when all files
together pass ``budget_mb`` the oldest are removed first. Chunks (zstd) end at least every
``flush_s`` and are flushed to the OS, so a process killed mid-write leaves a file whose every
finished chunk reads back (the reader stops at the torn tail): a kill costs at most the last
``flush_s`` seconds. A full disk (less than ``min_free_mb`` free, or a write that fails) or a
folder that cannot be written is a ``problem`` the recorder reports as degraded; it closes what
it has and tries again later, it never crashes.
"""

from __future__ import annotations

import io
import logging
import shutil
import time
from datetime import datetime, timezone
from pathlib import Path

import foxglove
from foxglove.mcap import MCAPWriteOptions

CHUNK_BYTES = 512 * 1024
RETRY_S = 5.0
MB = 1024 * 1024

log = logging.getLogger(__name__)


class CountingFile(io.RawIOBase):
    """The file the MCAP writer writes through: counts bytes and keeps the first OSError (the Rust
    writer turns it into a logged error, so the recorder learns of a full disk here)."""

    def __init__(self, path: Path) -> None:
        super().__init__()
        self.path = path
        self.file = open(path, "xb")
        self.written = 0
        self.error: OSError | None = None

    def _guard(self, call, *args):
        try:
            return call(*args)
        except OSError as error:
            self.error = self.error or error
            raise

    def write(self, data) -> int:
        count = self._guard(self.file.write, data)
        self.written += count
        return count

    def seek(self, offset: int, whence: int = io.SEEK_SET) -> int:
        return self._guard(self.file.seek, offset, whence)

    def tell(self) -> int:
        return self.file.tell()

    def flush(self) -> None:
        if not self.file.closed:
            self._guard(self.file.flush)

    def writable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def close(self) -> None:
        try:
            self.file.close()
        except OSError as error:
            self.error = self.error or error
        super().close()


def recording_files(folder: Path, name: str = "*") -> list[Path]:
    """The files a recorder named ``name`` wrote in ``folder``, oldest first (``<name>-<UTC start>-<n>``)."""
    return sorted(folder.glob(f"{name}-*.mcap"))


class RotatingMcap:
    """The MCAP sink of one ``foxglove.Context``: open, flush, rotate, trim and report."""

    def __init__(self, folder: Path, context: foxglove.Context, name: str, file_mb: float, file_s: float,
                 budget_mb: float, min_free_mb: float, flush_s: float) -> None:
        self.folder = Path(folder)
        self.context = context
        self.name = name
        self.file_bytes = int(min(file_mb, budget_mb) * MB)
        self.file_s = file_s
        self.budget_bytes = int(budget_mb * MB)
        self.min_free_bytes = int(min_free_mb * MB)
        self.flush_s = flush_s
        self.problem = ""  # why nothing is being written ("" while recording)
        self.files_opened = 0
        self.files_removed = 0
        self._file: CountingFile | None = None
        self._writer = None
        self._opened_at = self._flushed_at = self._retry_at = 0.0

    @property
    def current(self) -> Path | None:
        return None if self._file is None else self._file.path

    def recording(self) -> bool:
        """Whether a file is open to log into; opens one (after a failure: every RETRY_S) if not."""
        now = time.monotonic()
        if self._writer is None and now >= self._retry_at:
            self._open(now)
        return self._writer is not None

    def _open(self, now: float) -> None:
        self._retry_at = now + RETRY_S
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
            free = shutil.disk_usage(self.folder).free
            if free < self.min_free_bytes:
                self._fail(f"disk full: {free / MB:.0f} MB free in {self.folder}, below [recorder] min_free_mb = "
                           f"{self.min_free_bytes / MB:g}; not recording until there is room")
                return
            self.trim(self.budget_bytes - self.file_bytes)  # room for the file about to grow
            stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
            path = self.folder / f"{self.name}-{stamp}-{self.files_opened:04d}.mcap"
            self._file = CountingFile(path)
            options = MCAPWriteOptions(chunk_size=CHUNK_BYTES, compression_threads=0)
            self._writer = foxglove.open_mcap(self._file, context=self.context, writer_options=options)
        except (OSError, RuntimeError) as error:
            self._abandon()
            self._fail(f"cannot write in {self.folder}: {error}")
            return
        self.files_opened += 1
        self._opened_at = self._flushed_at = now
        if self.problem:
            log.info("recorder: recording again into %s", self.folder)
        self.problem = ""
        log.info("recorder: writing %s", path)

    def _fail(self, problem: str) -> None:
        if problem != self.problem:
            log.warning("recorder: %s", problem)
        self.problem = problem

    def check(self) -> None:
        """After logging: notice a failed write, end a chunk when due, rotate, keep the budget."""
        if self._writer is None:
            return
        now = time.monotonic()
        if self._file.error is None and now - self._flushed_at >= self.flush_s:
            self._flushed_at = now
            try:
                self._writer.flush()
            except RuntimeError:
                pass  # the file's own error says why
        if self._file.error is not None:
            error = self._file.error
            self._abandon()
            self._fail(f"disk full or failing: writing {self.folder} failed ({error}); the file so far is kept, "
                       f"trying again in {RETRY_S:g} s")
            return
        if self._file.written >= self.file_bytes or now - self._opened_at >= self.file_s:
            self.close()
            self._retry_at = 0.0  # the next file opens at once, making room for itself first

    def trim(self, allowed_bytes: int) -> None:
        """Remove the oldest files until all together take at most ``allowed_bytes``."""
        files = recording_files(self.folder, self.name)  # never another recorder's or anyone's other files
        sizes = {path: path.stat().st_size for path in files if path.exists()}
        total = sum(sizes.values())
        for path in files:
            if total <= allowed_bytes:
                break
            path.unlink(missing_ok=True)
            total -= sizes.get(path, 0)
            self.files_removed += 1
            log.info("recorder: removed %s to stay within [recorder] budget_mb", path.name)

    def _abandon(self) -> None:
        """Drop a writer whose file failed; what reached the disk stays readable."""
        if self._writer is not None:
            try:
                self._writer.close()
            except RuntimeError:
                pass
        if self._file is not None:
            self._file.close()
        self._writer = self._file = None

    def close(self) -> None:
        if self._writer is not None:
            try:
                self._writer.close()
            except RuntimeError as error:
                self._fail(f"closing {self.current}: {error}")
        if self._file is not None:
            self._file.close()
        self._writer = self._file = None
