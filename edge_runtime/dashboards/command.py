"""`usv-edge foxglove`: the dashboard process on its own, on a shore computer or a laptop that
reaches the runtime's zenoh (edge_runtime/dashboards/process.py does the work; imported only when
the command runs, so `usv-edge --help` stays fast)."""

from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

from edge_runtime.cli_support import add_runtime_endpoint_args, runtime_endpoints
from edge_runtime.config import DashboardConfig


def register(commands: argparse._SubParsersAction) -> None:
    parser = commands.add_parser(
        "foxglove",
        help="serve a runtime live to Foxglove / Lichtblick (WebSocket) and to the crew web page",
        description="Subscribe to a running usv-edge over zenoh and serve it:\n"
        "  - to Foxglove or Lichtblick: open a connection to ws://HOST:8765 (Foxglove WebSocket);\n"
        "    deploy/foxglove/usv-edge-layout.json is a layout with every panel;\n"
        "  - to a browser: the crew page on http://HOST:8080/ (health, camera, water ahead).\n"
        "On the vessel the same runs as the runtime's `dashboard` process ([dashboard] enabled = true).",
        epilog="examples:\n  usv-edge foxglove\n  usv-edge foxglove --connect tcp/10.0.0.5:7447 --host 0.0.0.0\n"
        "  usv-edge foxglove --prefix usv/vessel-1/perception --web-port 0   # no crew page",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_runtime_endpoint_args(parser)
    parser.add_argument("--host", default="127.0.0.1", help="address both servers bind (default %(default)s; "
                        "0.0.0.0 = every interface)")
    parser.add_argument("--port", type=int, default=8765, help="Foxglove WebSocket port (default %(default)s; 0 = off)")
    parser.add_argument("--web-port", type=int, default=8080, help="crew page port (default %(default)s; 0 = off)")
    parser.add_argument("--tls-cert", type=Path, metavar="PEM", help="certificate: serve wss:// only (with --tls-key)")
    parser.add_argument("--tls-key", type=Path, metavar="PEM", help="PKCS#8 private key of --tls-cert")
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: until Ctrl-C)")
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from edge_runtime.dashboards.process import Dashboard, serve

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s", stream=sys.stderr)
    if bool(args.tls_cert) != bool(args.tls_key):
        print("usv-edge foxglove: --tls-cert and --tls-key go together", file=sys.stderr)
        return 2
    section = DashboardConfig(True, args.host, args.port, str(args.tls_cert or ""), str(args.tls_key or ""),
                              args.host, args.web_port)
    end = None if args.duration is None else time.monotonic() + args.duration

    def started(dashboard: "Dashboard") -> None:
        scheme = "wss" if args.tls_cert else "ws"
        print(f"Foxglove: {scheme}://{args.host}:{dashboard.foxglove_port}" if dashboard.server else "Foxglove: off",
              f"| crew page: {dashboard.page.url}" if dashboard.page else "| crew page: off", flush=True)

    try:
        serve(runtime_endpoints(args), args.prefix, section,
              lambda: end is not None and time.monotonic() >= end, started)
    except (RuntimeError, ValueError, OSError) as error:
        print(f"usv-edge foxglove: {error}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        pass
    return 0
