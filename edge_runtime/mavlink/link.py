"""Opening the autopilot link through pymavlink (MAVLink 2, ardupilotmega dialect).

URLs are pymavlink's: ``udpout:HOST:PORT`` (send to a GCS/router/SITL), ``udpin:HOST:PORT`` (listen;
replies go to whoever sent last), ``tcp:HOST:PORT`` (dial), or a serial device ``DEVICE,BAUD``
(``/dev/ttyUSB0,921600``; without ``,BAUD`` 115200). They are checked up front so a typo is a clear
message naming ``mavlink.url`` rather than a traceback from deep inside pymavlink.

``Link`` keeps one open: a link that cannot be opened, or that raises, is reopened with the runtime's
back-off (0.5 s doubling to 5 s, forgotten after 30 s up); a TCP or serial link whose autopilot falls
silent for ``LINK_TIMEOUT_S`` is reopened too (a UDP socket never breaks: silence is only logged).
Sending and receiving never raise, so the bridge never restarts for its link.
"""

from __future__ import annotations

import logging
import os
import re
import select
import time
from collections.abc import Callable
from dataclasses import dataclass

os.environ.setdefault("MAVLINK20", "1")  # must precede the pymavlink import: MAVLink 2 framing and signing

from pymavlink import mavutil  # noqa: E402

mavutil.set_dialect("ardupilotmega")  # OBSTACLE_DISTANCE_3D lives here
mavlink = mavutil.mavlink

from edge_runtime.mavlink.signing import SignatureCheck  # noqa: E402
from edge_runtime.runtime.backoff import Backoff  # noqa: E402
from edge_runtime.runtime.health import HealthReporter  # noqa: E402

DEFAULT_BAUD = 115200
STREAM_KINDS = ("tcp", "serial")  # links that break and must be reopened (UDP sockets never "break")
LINK_TIMEOUT_S = 3.0  # three missed autopilot heartbeats
BACKOFF_S = (0.5, 5.0)  # first and longest delay before reopening a link
RECEIVE_BATCH = 200  # messages taken per loop at most: a flooding peer cannot starve the feed

log = logging.getLogger(__name__)
logging.getLogger(mavlink.__name__).setLevel(logging.WARNING)  # its per-packet "sig mismatch" INFO lines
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


def open_link(url: LinkUrl, source_system: int, source_component: int, signing: SignatureCheck | None):
    """A pymavlink connection (``mavfile``), signing outgoing messages and refusing unsigned ones
    when a key is given (checked by ``signing``). Raises OSError (or pyserial's SerialException)
    when it cannot open."""
    connection = mavutil.mavlink_connection(
        url.device, baud=url.baud, source_system=source_system, source_component=source_component,
        autoreconnect=url.kind == "tcp", retries=0, reconnect_delay=0, robust_parsing=True,
    )
    if signing is not None:
        connection.setup_signing(signing.key, sign_outgoing=True, allow_unsigned_callback=None)
        signing.install(connection.mav)
    return connection


def link_fileno(connection) -> int | None:
    """The descriptor to wait on for incoming bytes (None if the link has none right now)."""
    port = getattr(connection, "port", None)
    try:
        return port.fileno() if port is not None else None
    except (OSError, ValueError, AttributeError):
        return None


class Link:
    """The autopilot link, kept open. ``ensure`` (re)opens it when due; ``send``, ``receive`` and
    ``wait`` are safe to call with the link down."""

    def __init__(self, url: LinkUrl, source_system: int, source_component: int, signing_key: bytes | None,
                 health: HealthReporter) -> None:
        self.url = url
        self.source = (source_system, source_component)
        self.signing = SignatureCheck(signing_key) if signing_key is not None else None
        self.health = health
        self.connection = None
        self._backoff = Backoff(*BACKOFF_S)
        self._reopen_at = 0.0
        self._silence_logged = False

    @property
    def up(self) -> bool:
        return self.connection is not None

    def ensure(self, now: float) -> bool:
        """Open the link if it is down and its back-off has passed; True when it just opened."""
        if self.connection is not None or now < self._reopen_at:
            return False
        try:
            self.connection = open_link(self.url, *self.source, self.signing)
        except Exception as error:  # OSError, SerialException, pymavlink's own: all mean "not now"
            self.failed(f"cannot open {self.url.device}: {error}", now)
            return False
        self._backoff.succeeded(now)
        self._silence_logged = False
        self.health.count("links_opened")
        log.info("MAVLink link open: %s as system %d component %d%s", self.url.device, *self.source,
                 ", signing" if self.signing else "")
        return True

    def failed(self, reason: str, now: float) -> None:
        """Close the link and schedule the reopen."""
        self.close()
        delay = self._backoff.failed(now)
        self._reopen_at = now + delay
        self.health.count("link_errors")
        log.warning("MAVLink link %s: %s; reopening in %.1f s", self.url.device, reason, delay)

    def send(self, send: Callable) -> None:
        """Run ``send(mav)`` on the link; a failure closes the link for reopening, never raises."""
        if self.connection is None:
            return
        try:
            send(self.connection.mav)
        except Exception as error:
            self.failed(f"send failed: {error}", time.monotonic())

    def receive(self, now: float) -> list:
        """The messages waiting (at most ``RECEIVE_BATCH``); a failure closes the link."""
        messages = []
        if self.connection is None:
            return messages
        try:
            while len(messages) < RECEIVE_BATCH:
                message = self.connection.recv_match(blocking=False)
                if message is None:
                    break
                messages.append(message)
        except Exception as error:
            self.failed(f"receive failed: {error}", now)
        return messages

    def autopilot_silent(self, silent_s: float, now: float) -> None:
        """The autopilot, heard before, has been silent ``silent_s``: past ``LINK_TIMEOUT_S`` a TCP
        or serial link is reopened; a UDP one is only logged (once per silence)."""
        if silent_s <= LINK_TIMEOUT_S or self.connection is None:
            if silent_s <= LINK_TIMEOUT_S and self._silence_logged:
                log.info("MAVLink: autopilot heard again")
                self._silence_logged = False
            return
        if self.url.kind in STREAM_KINDS:
            self.failed(f"no HEARTBEAT from the autopilot for {silent_s:.1f} s", now)
        elif not self._silence_logged:
            self._silence_logged = True
            self.health.count("autopilot_lost")
            log.warning("MAVLink: no HEARTBEAT from the autopilot for %.1f s; still sending", silent_s)

    def wait(self, seconds: float) -> None:
        """Sleep up to ``seconds``, waking early when the link has bytes."""
        timeout = max(seconds, 0.0)
        fd = link_fileno(self.connection) if self.connection is not None else None
        if fd is None:
            time.sleep(timeout)
            return
        try:
            select.select([fd], [], [], timeout)
        except (OSError, ValueError):
            time.sleep(timeout)

    def close(self) -> None:
        if self.connection is not None:
            try:
                self.connection.close()
            except Exception:  # a broken link may fail to close as well; it is dropped either way
                pass
            self.connection = None
