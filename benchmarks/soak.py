"""Soak the runtime: `usv-edge run` (the embedded default unless --config) for --duration seconds as
systemd would run it, measured from outside; prints one JSON object.

Per process (the supervisor's table names the pids): RSS and open file descriptors from READY=1 on
(first, last and largest sample; /proc, once a second), restarts, and the WARNING / ERROR lines of
its log. For the whole run: log lines per minute, the time from launch to READY=1 (first perception
output published), and the watchdog: the runtime gets a NOTIFY_SOCKET and WATCHDOG_USEC (1 s by
default, so pings come every 0.5 s and a withheld ping shows to the half second) and the longest gap
between WATCHDOG=1 pings is reported. With --kill NAME --kill-every S the named process is SIGKILLed
every S seconds after READY, and each kill reports how long until the watchdog pings again after
the pause the kill caused (every critical process running, beating and producing again: the
restart time the unit's WatchdogSec must cover; 0 when no ping was missed).

    .venv/bin/python benchmarks/soak.py --duration 600
    .venv/bin/python benchmarks/soak.py --duration 120 --kill perception --kill-every 30
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from edge_runtime.runtime.health import proc_rss_mb, read_health
from edge_runtime.runtime.shm import owned_instance

LOG_LINE = re.compile(r"^\S+ \S+ (?P<process>[^\[\s]+)\[(?P<pid>\d+)\] (?P<level>WARNING|ERROR|CRITICAL) ")
SUPERVISOR_NAME = "MainProcess"  # multiprocessing's name for the supervisor itself


def open_fds(pid: int) -> int | None:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return None


class Notifications:
    """The NOTIFY_SOCKET end: every datagram with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(0.2)
        self.received: list[tuple[float, str]] = []
        self._thread = threading.Thread(target=self._receive, daemon=True)
        self._running = True
        self._thread.start()

    def _receive(self) -> None:
        while self._running:
            try:
                data = self.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            self.received.append((time.monotonic(), data.decode(errors="replace")))

    def times(self, state: str) -> list[float]:
        return [t for t, text in self.received if state in text.split("\n")]

    def close(self) -> None:
        self._running = False
        self._thread.join(1)
        self.sock.close()


class LogCounter:
    """Reads the runtime's stderr: WARNING and ERROR lines per process name, and all lines."""

    def __init__(self, stream) -> None:
        self.lines = 0
        self.by_process: dict[str, dict[str, int]] = {}
        self.last: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines += 1
            self.last = (self.last + [line.rstrip()])[-5:]
            match = LOG_LINE.match(line)
            if match:
                name = "supervisor" if match["process"] == SUPERVISOR_NAME else match["process"]
                counts = self.by_process.setdefault(name, {"warnings": 0, "errors": 0})
                counts["warnings" if match["level"] == "WARNING" else "errors"] += 1

    def join(self) -> None:
        self._thread.join(5)


def sample(pids: dict[str, int], samples: dict[str, dict[str, list[float]]]) -> None:
    for name, pid in pids.items():
        rss, fds = proc_rss_mb(pid), open_fds(pid)
        if rss and fds is not None:  # 0 MB: a process being reaped
            per = samples.setdefault(name, {"rss_mb": [], "fds": []})
            per["rss_mb"].append(round(rss, 1))
            per["fds"].append(fds)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     epilog=__doc__.split("\n\n", 1)[1], formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--duration", type=float, default=600.0, metavar="S", help="seconds to run (default 600)")
    parser.add_argument("--config", type=Path, metavar="FILE", help="TOML configuration (default: the embedded one)")
    parser.add_argument("--watchdog-s", type=float, default=1.0, metavar="S",
                        help="WATCHDOG_USEC given to the runtime, in seconds (default 1: pings every 0.5 s)")
    parser.add_argument("--kill", metavar="NAME", help="a process of the table to SIGKILL again and again")
    parser.add_argument("--kill-every", type=float, default=30.0, metavar="S", help="seconds between kills (default 30)")
    args = parser.parse_args(argv)

    folder = Path(tempfile.mkdtemp(prefix="usv-soak-"))
    notifications = Notifications(folder / "notify")
    env = dict(os.environ, NOTIFY_SOCKET=str(folder / "notify"), WATCHDOG_USEC=str(int(args.watchdog_s * 1e6)),
               PYTHONUNBUFFERED="1")
    command = [str(Path(sys.executable).with_name("usv-edge")), "run", "--duration", f"{args.duration:g}", "--quiet"]
    if args.config:
        command += ["--config", str(args.config)]
    launched = time.monotonic()
    runtime = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    logs = LogCounter(runtime.stderr)
    instance = owned_instance("usv", runtime.pid)  # default_instance of the embedded default's vessel name
    samples: dict[str, dict[str, list[float]]] = {}
    table: dict = {}
    kills: list[dict] = []
    next_kill: float | None = None
    try:
        while runtime.poll() is None:
            supervisor = read_health(instance, ["supervisor"])["supervisor"]
            if supervisor is not None:
                table = supervisor.extra.get("processes", table)
            pids = {"supervisor": runtime.pid} | {n: p["pid"] for n, p in table.items() if p.get("pid")}
            ready = notifications.times("READY=1")
            if ready:  # from the first output on: start-up (imports, model load) is not growth
                sample(pids, samples)
            now = time.monotonic()
            if args.kill and ready and next_kill is None:
                next_kill = now + args.kill_every
            if next_kill is not None and now >= next_kill and table.get(args.kill, {}).get("pid"):
                os.kill(table[args.kill]["pid"], signal.SIGKILL)
                kills.append({"process": args.kill, "at_s": round(now - launched, 2)})
                next_kill = now + args.kill_every
            time.sleep(1.0)
    except KeyboardInterrupt:
        runtime.send_signal(signal.SIGINT)
    finally:
        runtime.wait(30)
        logs.join()
        notifications.close()
    ended = time.monotonic()

    pings = notifications.times("WATCHDOG=1")
    ready = notifications.times("READY=1")
    gaps = [b - a for a, b in zip(pings, pings[1:])]
    withheld = [(a, b) for a, b in zip(pings, pings[1:]) if b - a > 2 * args.watchdog_s / 2]  # a ping missed
    for number, kill in enumerate(kills):
        at = launched + kill["at_s"]
        until = launched + kills[number + 1]["at_s"] if number + 1 < len(kills) else ended
        # the ping withheld after the kill (the supervisor notices within its poll): when pings came again
        after = [b for a, b in withheld if at - args.watchdog_s <= a < until]
        kill["watchdog_again_after_s"] = round(after[0] - at, 2) if after else 0.0
    minutes = max(ended - launched, 1e-9) / 60
    processes = {}
    for name, per in samples.items():
        processes[name] = {
            "rss_mb": {"start": per["rss_mb"][0], "end": per["rss_mb"][-1], "max": max(per["rss_mb"])},
            "fds": {"start": per["fds"][0], "end": per["fds"][-1], "max": max(per["fds"])},
            "restarts": table.get(name, {}).get("restarts", 0),
            **logs.by_process.get(name, {"warnings": 0, "errors": 0}),
        }
    report = {
        "command": " ".join(command),
        "exit_code": runtime.returncode,
        "ran_s": round(ended - launched, 1),
        "startup_to_ready_s": round(ready[0] - launched, 2) if ready else None,
        "watchdog": {"usec_s": args.watchdog_s, "pings": len(pings),
                     "max_gap_s": round(max(gaps), 2) if gaps else None},
        "kills": kills,
        "log_lines": logs.lines,
        "log_lines_per_minute": round(logs.lines / minutes, 1),
        "warnings_per_minute": round(sum(p["warnings"] for p in logs.by_process.values()) / minutes, 1),
        "processes": processes,
    }
    if runtime.returncode != 0:
        report["last_log_lines"] = logs.last
    print(json.dumps(report))
    return 0 if runtime.returncode == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
