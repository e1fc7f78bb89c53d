"""Opening the autopilot link through pymavlink (MAVLink 2, ardupilotmega dialect).

URLs are pymavlink's: ``udpout:HOST:PORT`` (send to a GCS/router/SITL), ``udpin:HOST:PORT`` (listen;
replies go to whoever sent last), ``tcp:HOST:PORT`` (dial), or a serial device ``DEVICE,BAUD``
(``/dev/ttyUSB0,921600``; without ``,BAUD`` 115200). They are checked up front so a typo is a clear
message naming ``mavlink.url`` rather than a traceback from deep inside pymavlink.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # must precede the pymavlink import: MAVLink 2 framing and signing

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")  # OBSTACLE_DISTANCE_3D lives here
mavlink = mavutil.mavlink

DEFAULT_BAUD = 115200
STREAM_KINDS = ("tcp", "serial")  # links that break and must be reopened (UDP sockets never "break")
_HOST_PORT = re.compile(r"(?P<host>[^:\s]+):(?P<port>\d{1,5})")


@dataclass(frozen=True)
class LinkUrl:
    kind: str  # "udpout" | "udpin" | "tcp" | "serial"
    device: str  # what pymavlink opens (the URL without ",BAUD" for serial)
    baud: int = DEFAULT_BAUD


def parse_link_url(url: str) -> LinkUrl:
    """Check a ``[mavlink] url``; ValueError naming the field and the accepted forms."""
    forms = ('accepted: "udpout:HOST:PORT", "udpin:HOST:PORT", "tcp:HOST:PORT" or a serial '
             '"DEVICE,BAUD" such as "/dev/ttyUSB0,921600"')
    text = url.strip()
    scheme, _, rest = text.partition(":")
    if scheme in ("udpout", "udpin", "tcp"):
        match = _HOST_PORT.fullmatch(rest)
        if match is None or not 1 <= int(match["port"]) <= 65535:
            raise ValueError(f"mavlink.url = {url!r}: {scheme} needs HOST:PORT with a port 1-65535; {forms}")
        return LinkUrl(scheme, text)
    if text.startswith("/dev/") or re.fullmatch(r"COM\d+(,\d+)?", text):
        device, _, baud = text.partition(",")
        if baud and not (baud.isdigit() and int(baud) > 0):
            raise ValueError(f"mavlink.url = {url!r}: the baud rate after ',' must be a positive integer; {forms}")
        return LinkUrl("serial", device, int(baud) if baud else DEFAULT_BAUD)
    raise ValueError(f"mavlink.url = {url!r}: not a link this bridge opens; {forms}")


def open_link(url: LinkUrl, source_system: int, source_component: int, signing_key: bytes | None):
    """A pymavlink connection (``mavfile``), signing outgoing messages and refusing unsigned ones
    when a key is given. Raises OSError (or pyserial's SerialException) when it cannot open."""
    connection = mavutil.mavlink_connection(
        url.device, baud=url.baud, source_system=source_system, source_component=source_component,
        autoreconnect=url.kind == "tcp", retries=0, reconnect_delay=0, robust_parsing=True,
    )
    if signing_key is not None:
        connection.setup_signing(signing_key, sign_outgoing=True, allow_unsigned_callback=None)
    return connection


def link_fileno(connection) -> int | None:
    """The descriptor to wait on for incoming bytes (None if the link has none right now)."""
    port = getattr(connection, "port", None)
    try:
        return port.fileno() if port is not None else None
    except (OSError, ValueError, AttributeError):
        return None
