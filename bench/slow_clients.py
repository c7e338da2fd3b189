"""Slow and idle clients against a real service: how much they slow good requests, and how
long until the server has closed them (service/server.py: LLGD_READ_TIMEOUT, LLGD_IDLE_TIMEOUT).

    .venv/bin/python -m bench.slow_clients --bundle bundles/default [--read-timeout 30 --idle-timeout 5]

``trickle`` connections send a POST /grasp's headers and then one body byte a second;
``idle`` connections connect and send nothing. Good requests (one client, keep-alive, a
640x480 JPEG at 3 steps) are timed before and while they are held. Standard library only
for the slow connections; loopback only.
"""

from __future__ import annotations

import argparse
import json
import select
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

HEAD = (b"POST /grasp HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary=x\r\n"
        b"Content-Length: 100000\r\n\r\n")


@dataclass
class Held:
    sock: socket.socket
    kind: str  # "trickle", "idle", "header-trickle" or "blank-lines" (CRLF a second, which begins no request)
    opened: float
    closed: float | None = None  # monotonic time the server closed it
    answer: bytes = b""
    sent: int = 0


@dataclass
class SlowClients:
    """Opens ``trickle`` + ``idle`` (+ ``header_trickle``) connections to 127.0.0.1:``port``
    and keeps each going (a byte a second) on a thread until the server closes it or
    ``limit`` seconds pass."""

    port: int
    trickle: int = 64
    idle: int = 64
    header_trickle: int = 0
    blank_lines: int = 0
    limit: float = 120.0
    held: list[Held] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "SlowClients":
        now = time.monotonic()
        for kind, count in (("trickle", self.trickle), ("idle", self.idle), ("header-trickle", self.header_trickle),
                            ("blank-lines", self.blank_lines)):
            for _ in range(count):
                sock = socket.create_connection(("127.0.0.1", self.port), timeout=5)
                if kind == "trickle":
                    sock.sendall(HEAD)
                sock.setblocking(False)
                self.held.append(Held(sock, kind, now))
        self._thread = threading.Thread(target=self._run, name="slow-clients", daemon=True)
        self._thread.start()
        return self

    def open(self) -> int:
        return sum(h.closed is None for h in self.held)

    def wait_closed(self, timeout: float) -> bool:
        """Until every connection is closed by the server (True) or ``timeout`` s (False)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.open() == 0:
                return True
            time.sleep(0.05)
        return self.open() == 0

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        for h in self.held:
            h.sock.close()

    def seconds_to_close(self, kind: str) -> list[float]:
        return sorted(h.closed - h.opened for h in self.held if h.kind == kind and h.closed is not None)

    def _run(self) -> None:
        end = time.monotonic() + self.limit
        next_byte = time.monotonic() + 1.0
        while not self._stop.is_set() and time.monotonic() < end and self.open():
            live = [h for h in self.held if h.closed is None]
            readable, _, _ = select.select([h.sock for h in live], [], [], 0.05)
            ready = set(readable)
            for h in live:
                if h.sock in ready:
                    self._read(h)
            if time.monotonic() >= next_byte:  # one more byte from each trickling connection
                next_byte += 1.0
                for h in live:
                    if h.closed is None and h.kind != "idle":
                        self._send_byte(h)

    def _read(self, h: Held) -> None:
        try:
            data = h.sock.recv(65536)
        except BlockingIOError:
            return
        except (ConnectionResetError, OSError):
            data = b""
        if data:
            h.answer += data
        else:
            h.closed = time.monotonic()

    def _send_byte(self, h: Held) -> None:
        byte = {"header-trickle": HEAD[h.sent:h.sent + 1], "blank-lines": b"\r\n"}.get(h.kind, b"-")
        try:
            h.sock.send(byte)
            h.sent += 1
        except (BlockingIOError, BrokenPipeError, ConnectionResetError, OSError):
            pass  # the server has closed it: the next read says so


def status_of(answer: bytes) -> int | None:
    """The status code of a raw HTTP answer, None when there was none."""
    if not answer.startswith(b"HTTP/1.1 "):
        return None
    return int(answer.split(b" ", 2)[1])


def main() -> None:
    from .common import LeanClient, pct, scene, service

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--bundle", type=Path, default=Path("bundles/default"))
    parser.add_argument("--read-timeout", type=float, default=30.0)
    parser.add_argument("--idle-timeout", type=float, default=5.0)
    parser.add_argument("--requests", type=int, default=60)
    parser.add_argument("--precision", default="float32", help="LLGD_PRECISION of the service (pinned: the figures compare)")
    args = parser.parse_args()
    _, jpeg, prompt = scene()
    settings = {"read_timeout": args.read_timeout, "idle_timeout": args.idle_timeout, "precision": args.precision}
    with service(args.bundle, **settings) as server:
        port = int(server.url.rsplit(":", 1)[1])

        def p50() -> float:
            client, walls = LeanClient(server.url), []
            for i in range(10 + args.requests):
                t = time.perf_counter()
                client.grasp({"prompt": prompt, "steps": "3", "seed": str(i)}, jpeg)
                if i >= 10:
                    walls.append((time.perf_counter() - t) * 1e3)
            client.close()
            return pct(walls, 50)

        unloaded = p50()
        slow = SlowClients(port, limit=args.read_timeout + 30).start()
        loaded = p50()
        still_open = slow.open()
        all_closed = slow.wait_closed(args.read_timeout + 20)
        slow.stop()
    statuses = sorted({str(status_of(h.answer)) for h in slow.held if h.kind == "trickle"})
    print(json.dumps({
        "p50_ms_unloaded": round(unloaded, 1), "p50_ms_loaded": round(loaded, 1),
        "slow_connections": len(slow.held), "open_after_loaded_run": still_open, "all_closed": all_closed,
        "idle_closed_after_s": [round(x, 1) for x in (min(slow.seconds_to_close("idle"), default=0), max(slow.seconds_to_close("idle"), default=0))],
        "trickle_closed_after_s": [round(x, 1) for x in (min(slow.seconds_to_close("trickle"), default=0), max(slow.seconds_to_close("trickle"), default=0))],
        "trickle_answers": statuses, "settings": settings,
    }, indent=2))


if __name__ == "__main__":
    main()
