"""MAVLink 2 signing: the key, read from a file only the service user may read, and the check of
incoming signatures.

A key anyone on the vessel computer can read lets anyone sign commands the autopilot will trust,
so a file open to group or others is refused outright, with the command that fixes it (``usv-edge
run`` then does not start at all). The key is the SHA-256 of a passphrase when it comes from
MAVProxy's ``signing setup``; the file holds it in hex or raw.
"""

from __future__ import annotations

import hashlib
import hmac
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


NEW_STREAM_SLACK = 6_000_000  # 60 s in the 10 us units of a signature timestamp


class SignatureCheck:
    """Incoming MAVLink 2 signatures, checked in the safe order: the signature first, and only a
    packet whose signature verified may advance its stream's timestamp.

    pymavlink's own check stores a stream's (link id, system, component) timestamp before it compares
    the signature, so one forged packet with timestamp 2^48-1 makes every genuine packet of that
    stream afterwards look replayed: signing then silently rejects the real autopilot for good.
    ``install`` puts this check in place of pymavlink's on one connection, so the stream table is
    ours whatever pymavlink does. Counts what it rejects; logs nothing per packet."""

    def __init__(self, key: bytes) -> None:
        self.key = key
        self.streams: dict[tuple[int, int, int], int] = {}  # (link id, system, component) -> last timestamp
        self.verified = 0
        self.bad_signature = 0
        self.replayed = 0  # a verified signature with a timestamp not newer than its stream's

    def install(self, mav) -> None:
        """Make ``mav`` (a pymavlink ``MAVLink``) check with this; its signing state keeps the
        timestamp we send with."""
        mav.check_signature = lambda msgbuf, system, component: self.check(mav.signing, msgbuf, system, component)

    def check(self, signing, msgbuf: bytearray, system: int, component: int) -> bool:
        """True for a packet signed with our key and newer than anything its stream sent before."""
        digest = hashlib.sha256(self.key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.bad_signature += 1
            return False
        timestamp = int.from_bytes(bytes(msgbuf[-12:-6]), "little")
        stream = (msgbuf[-13], system, component)
        last = self.streams.get(stream)
        if (timestamp <= last) if last is not None else (timestamp + NEW_STREAM_SLACK < signing.timestamp):
            self.replayed += 1
            return False
        self.streams[stream] = timestamp
        signing.timestamp = max(signing.timestamp, timestamp)  # we never send with a timestamp behind theirs
        self.verified += 1
        return True
