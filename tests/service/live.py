"""Helpers for the tests that drive a real ``python -m service`` process (bad input, fuzzing,
load, faults, security). Not a test module: each of those files loads it by its path (see
their first lines), because test modules are imported with --import-mode=importlib and
cannot import one another.

Only the standard library and httpx: what a client of the service would have.
"""

from __future__ import annotations

import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx

ROOT = Path(__file__).parents[2]
PROMPT = "grasp the red mug by its handle"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    proc: subprocess.Popen
    url: str
    port: int
    log: Path
    seen: list[tuple[str, int]] = field(default_factory=list)  # (route, status) while starting

    def lines(self) -> list[dict]:
        out = []
        for line in self.log.read_text(errors="replace").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                pass
        return out

    def access(self) -> list[dict]:
        return [line for line in self.lines() if line.get("logger") == "llgd.access"]

    def rss_kib(self) -> int:
        """Resident memory of the server process now (VmRSS, KiB)."""
        return _status_kib(self.proc.pid, "VmRSS")

    def peak_rss_kib(self) -> int:
        return _status_kib(self.proc.pid, "VmHWM")


def _status_kib(pid: int, key: str) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise AssertionError(f"no {key} in /proc/{pid}/status")


def spawn(bundle_dir: Path, tmp: Path, argv: list[str] | None = None, cwd: Path | None = None, **env: str) -> Server:
    """Start the service (``argv`` replaces ``python -m service``) without waiting for it."""
    port = free_port()
    values = {"LLGD_BUNDLE_DIR": str(bundle_dir), "LLGD_HOST": "127.0.0.1", "LLGD_PORT": str(port),
              "LLGD_MIN_PRESENCE": "0", "LLGD_HYPOTHESES": "8", "LLGD_THREADS": "1", "LLGD_DRAIN_SECONDS": "0.3"}
    values.update(env)
    base = {k: v for k, v in os.environ.items() if not k.startswith("LLGD_")}
    log = tmp / f"server-{port}.log"
    with open(log, "w") as sink:  # the child keeps its own copy of the descriptor
        proc = subprocess.Popen(argv or [sys.executable, "-m", "service"], cwd=cwd or ROOT, env=base | values,
                                stdout=subprocess.DEVNULL, stderr=sink)
    return Server(proc, f"http://127.0.0.1:{port}", port, log)


def wait_listening(server: Server, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    with httpx.Client(base_url=server.url, timeout=5) as client:
        while time.monotonic() < deadline:
            assert server.proc.poll() is None, server.log.read_text()[-3000:]
            try:
                client.get("/healthz")
                return
            except httpx.TransportError:
                time.sleep(0.02)
    raise AssertionError("the service did not listen:\n" + server.log.read_text()[-3000:])


def start(bundle_dir: Path, tmp: Path, argv: list[str] | None = None, cwd: Path | None = None, **env: str) -> Server:
    """Start the service and wait until /readyz is 200."""
    server = spawn(bundle_dir, tmp, argv, cwd, **env)
    deadline = time.monotonic() + 120
    with httpx.Client(base_url=server.url, timeout=5) as client:
        while time.monotonic() < deadline:
            assert server.proc.poll() is None, server.log.read_text()[-3000:]
            try:
                ready = client.get("/readyz")
                server.seen += [("/readyz", ready.status_code), ("/healthz", client.get("/healthz").status_code)]
                if ready.status_code == 200:
                    return server
            except httpx.TransportError:
                pass  # not listening yet
            time.sleep(0.02)
    stop(server)
    raise AssertionError("the service did not become ready:\n" + server.log.read_text()[-3000:])


def stop(server: Server, timeout: float = 30.0) -> int:
    if server.proc.poll() is None:
        server.proc.send_signal(signal.SIGTERM)
        try:
            server.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            server.proc.kill()
            server.proc.wait()
    return server.proc.returncode


def metric(text: str, name: str) -> float:
    """The value of an unlabelled sample in Prometheus text."""
    found = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    assert found, f"no {name} in the metrics"
    return float(found.group(1))


def multipart(image: bytes, filename: str = "photo.png", **fields) -> dict:
    """httpx keyword arguments for a multipart POST /grasp."""
    return {"files": {"image": (filename, image, "image/png")},
            "data": {k: str(v) for k, v in {"prompt": PROMPT, **fields}.items()}}


def without_timing(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k != "timing_ms"}


def raw_exchange(port: int, head: bytes, chunks: list[bytes] = (), pause: float = 0.0) -> tuple[bytes, int]:
    """Send ``head`` then ``chunks`` (``pause`` s apart) until the server answers; (answer, chunks sent).
    The answer is read until the server closes or its whole declared body is in."""
    sent = 0
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(head)
        for chunk in chunks:
            if select.select([sock], [], [], 0)[0]:
                break  # the answer came before the whole body
            try:
                sock.sendall(chunk)
            except (BrokenPipeError, ConnectionResetError):
                break
            sent += 1
            time.sleep(pause)
        answer = b""
        try:
            while not _complete(answer):
                data = sock.recv(65536)
                if not data:
                    break
                answer += data
        except (ConnectionResetError, socket.timeout):
            pass
    return answer, sent


def _complete(answer: bytes) -> bool:
    head, sep, body = answer.partition(b"\r\n\r\n")
    if not sep:
        return False
    length = re.search(rb"(?im)^content-length:\s*(\d+)", head)
    return bool(length) and len(body) >= int(length.group(1))


def error_of(answer: bytes) -> tuple[int, dict]:
    """(status, JSON body) of a raw HTTP/1.1 answer."""
    head, _, body = answer.partition(b"\r\n\r\n")
    return int(head.split(b" ", 2)[1]), json.loads(body)
