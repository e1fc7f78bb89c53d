"""MAVLink 2 signing key: read from a file only the service user may read.

A key anyone on the vessel computer can read lets anyone sign commands the autopilot will trust,
so a file open to group or others is refused outright, with the command that fixes it.
"""

from __future__ import annotations

import re
import stat
from pathlib import Path

KEY_BYTES = 32
FIELD = "mavlink.signing_key_file"


class SigningKeyError(ValueError):
    """A key file that must not be used; the message says why and how to fix it."""


def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte secret: the file holds it raw, or as 64 hex digits (whitespace ignored)."""
    path = Path(path)
    make = f"make one with: head -c 32 /dev/urandom > {path} && chmod 600 {path}"
    try:
        info = path.stat()
    except FileNotFoundError:
        raise SigningKeyError(f"{FIELD} = {str(path)!r}: no such file; {make}") from None
    except OSError as error:
        raise SigningKeyError(f"{FIELD} = {str(path)!r}: cannot stat it: {error}") from None
    if not stat.S_ISREG(info.st_mode):
        raise SigningKeyError(f"{FIELD} = {str(path)!r}: not a regular file")
    if info.st_mode & 0o077:
        raise SigningKeyError(
            f"{FIELD} = {str(path)!r}: refusing a key that group or others may access (mode "
            f"{stat.S_IMODE(info.st_mode):04o}); run: chmod 600 {path} (owned by the service user)"
        )
    try:
        data = path.read_bytes()
    except OSError as error:
        raise SigningKeyError(
            f"{FIELD} = {str(path)!r}: cannot read it ({error}); it must belong to the user the runtime runs as"
        ) from None
    if len(data) == KEY_BYTES:
        return data
    text = re.sub(rb"\s+", b"", data)
    if re.fullmatch(rb"[0-9a-fA-F]{64}", text):
        return bytes.fromhex(text.decode())
    raise SigningKeyError(
        f"{FIELD} = {str(path)!r}: holds {len(data)} bytes; expected {KEY_BYTES} raw bytes or 64 hex digits; {make}"
    )
