"""The crew web page: static files from this package (no build step, no CDN, nothing from the
internet: it must work on a boat) and two endpoints fed by the dashboard's zenoh subscriptions.

- ``GET /`` and ``/static/...``: the page (``static/index.html``, ``app.js``, ``style.css``);
- ``GET /state.json``: the latest detections, grid (cells base64, row 0 nearest), status and the
  preview's sequence number, as one JSON object the page polls twice a second;
- ``GET /preview.jpg``: the latest preview JPEG (boxes drawn by the publisher).

A stdlib ``ThreadingHTTPServer`` in a daemon thread: a tablet or two, never the perception path.
"""

from __future__ import annotations

import base64
import json
import logging
import threading
import time
from dataclasses import asdict
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

from edge_runtime.interfaces.messages import DetectionsMsg, GridMsg, StatusMsg

STATIC = Path(__file__).parent / "static"
CONTENT_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
                 ".css": "text/css; charset=utf-8", ".png": "image/png", ".svg": "image/svg+xml"}

log = logging.getLogger(__name__)


class CrewState:
    """What the page shows, updated from the dashboard's loop and read by the HTTP threads."""

    def __init__(self, vessel: str = "") -> None:
        self.lock = threading.Lock()
        self.vessel = vessel
        self.detections: dict[str, Any] | None = None
        self.grid: dict[str, Any] | None = None
        self.status: dict[str, Any] | None = None
        self.preview: bytes | None = None
        self.preview_seq = 0

    def set_detections(self, msg: DetectionsMsg, arrival_ns: int) -> None:
        value = asdict(msg) | {"arrival_wall_ns": arrival_ns}
        with self.lock:
            self.detections = value

    def set_grid(self, msg: GridMsg) -> None:
        value = {"seq": msg.seq, "stamp": asdict(msg.stamp), "cell_m": msg.cell_m, "x_min": msg.x_min,
                 "x_max": msg.x_max, "y_min": msg.y_min, "y_max": msg.y_max, "rows": msg.rows, "cols": msg.cols,
                 "cells_b64": base64.b64encode(msg.to_array().tobytes()).decode("ascii")}
        with self.lock:
            self.grid = value

    def set_status(self, msg: StatusMsg) -> None:
        with self.lock:
            self.status = asdict(msg)
            self.vessel = msg.vessel

    def set_preview(self, jpeg: bytes) -> None:
        with self.lock:
            self.preview = jpeg
            self.preview_seq += 1

    def snapshot(self) -> bytes:
        with self.lock:
            value = {"vessel": self.vessel, "server_wall_ns": time.time_ns(), "detections": self.detections,
                     "grid": self.grid, "status": self.status, "preview_seq": self.preview_seq}
        return json.dumps(value, separators=(",", ":")).encode()


def _handler(state: CrewState) -> type[BaseHTTPRequestHandler]:
    class Handler(BaseHTTPRequestHandler):
        server_version = "usv-edge-crew"

        def do_GET(self) -> None:  # noqa: N802 (http.server's name)
            path = self.path.split("?", 1)[0]
            if path == "/state.json":
                self._send(state.snapshot(), "application/json")
            elif path == "/preview.jpg":
                with state.lock:
                    jpeg = state.preview
                if jpeg is None:
                    self.send_error(HTTPStatus.NOT_FOUND, "no preview yet ([outputs] preview_hz = 0, or no frames)")
                else:
                    self._send(jpeg, "image/jpeg")
            else:
                self._static("index.html" if path == "/" else path.removeprefix("/static/"))

        def _static(self, name: str) -> None:
            file = (STATIC / name).resolve()
            if STATIC.resolve() not in file.parents or not file.is_file():
                self.send_error(HTTPStatus.NOT_FOUND, f"no such page: {self.path}")
                return
            self._send(file.read_bytes(), CONTENT_TYPES.get(file.suffix, "application/octet-stream"))

        def _send(self, body: bytes, content_type: str) -> None:
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", content_type)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (http.server's name)
            log.debug("crew page: " + format, *args)

    return Handler


class CrewPageServer:
    """The page's HTTP server in a daemon thread; ``close()`` stops it."""

    def __init__(self, state: CrewState, host: str, port: int) -> None:
        try:
            self.server = ThreadingHTTPServer((host, port), _handler(state))
        except OSError as error:
            raise RuntimeError(f"crew page: cannot listen on {host}:{port}: {error}; change [dashboard] web_port "
                               f"(or --web-port), or stop what holds it") from None
        self.server.daemon_threads = True
        self.url = f"http://{host}:{self.server.server_address[1]}/"
        self.thread = threading.Thread(target=self.server.serve_forever, name="crew-page", daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
