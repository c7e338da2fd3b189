"""What the benchmarks share: the machine's description, the test image, percentiles, a
process's memory, and a real service process on a free loopback port."""

from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "bench" / "results"
STAGES = ("decode", "preprocess", "encode", "denoise", "total")


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def cpu_flags() -> list[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                have = set(line.split(":", 1)[1].split())
                return [f for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16", "amx_int8") if f in have]
    except OSError:
        pass
    return []


def training_jobs() -> list[str]:
    """Command lines of ``model.train`` processes running now (they share the CPU)."""
    out = subprocess.run(["pgrep", "-af", "model.train"], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "pgrep" not in line and str(os.getpid()) != line.split()[0]]


def machine() -> dict:
    import onnxruntime

    return {
        "cpu": cpu_model(), "cores": len(os.sched_getaffinity(0)), "flags": cpu_flags(),
        "python": platform.python_version(), "onnxruntime": onnxruntime.__version__, "numpy": np.__version__,
        "os": f"{platform.system()} {platform.release()}",
    }


def scene(index: int = 4, size: tuple[int, int] = (640, 480)) -> tuple[np.ndarray, bytes, str]:
    """A synthetic test scene stretched to ``size`` (RGB), as JPEG (quality 90), and its prompt."""
    from model.data.synthetic import SyntheticDataset

    s = SyntheticDataset("test_unseen", index + 1)[index]
    image = cv2.resize(s.image, size, interpolation=cv2.INTER_LINEAR)
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return image, jpeg.tobytes(), s.prompt


def precision(bundle: Path) -> str:
    """What ``LLGD_PRECISION=auto`` serves of ``bundle`` on this machine, by the rule
    (``core.precision``; the start-up check is the service's): 'int8' or 'float32'."""
    from core.precision import choose, cpu_flags, machine as arch

    manifest = json.loads((bundle / "manifest.json").read_text()) if (bundle / "manifest.json").is_file() else {}
    return choose("auto", "cpu", cpu_flags(), arch(), bool(manifest.get("int8"))).precision


def new_prompt(i: int, base: str) -> str:
    """A prompt the service has not seen (a different token sequence per ``i``)."""
    return f"{base} ({i})"


def pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q))


def median(values) -> float:
    return float(np.median(np.asarray(values, dtype=float)))


def rss_mib(pid: int) -> float:
    """A process's VmRSS, MiB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def descendants(pid: int) -> list[int]:
    """A process's children, theirs, and so on (none where it has gone)."""
    try:
        kids = Path(f"/proc/{pid}/task/{pid}/children").read_text().split()
    except OSError:
        return []
    out = [int(k) for k in kids]
    return out + [g for k in out for g in descendants(k)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Server:
    url: str
    process: subprocess.Popen


@contextmanager
def service(bundle: Path, **settings: object) -> Iterator[Server]:
    """``python -m service`` on a free loopback port with LLGD_* ``settings``, ready."""
    import httpx

    port = free_port()
    env = os.environ | {"LLGD_BUNDLE_DIR": str(bundle), "LLGD_PORT": str(port), "LLGD_LOG_LEVEL": "WARNING"}
    env |= {f"LLGD_{k.upper()}": str(v) for k, v in settings.items()}
    proc = subprocess.Popen([sys.executable, "-m", "service"], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        with httpx.Client(base_url=url, timeout=5) as client:
            while True:
                try:
                    if client.get("/readyz").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise RuntimeError(f"the service did not become ready: {proc.stderr.read().decode()[-2000:]}")
                time.sleep(0.1)
        yield Server(url, proc)
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()


def multipart(fields: dict[str, str], jpeg: bytes, boundary: str = "llgd-bench-boundary") -> tuple[bytes, str]:
    """(body, Content-Type) of a multipart/form-data POST /grasp: the text ``fields`` and the
    JPEG as the ``image`` part, built by hand (the boundary never occurs in a JPEG's bytes
    here: the benchmark's one image is checked)."""
    assert boundary.encode() not in jpeg
    head = b"".join(f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
                    for k, v in fields.items())
    image = (f'--{boundary}\r\nContent-Disposition: form-data; name="image"; filename="scene.jpg"\r\n'
             "Content-Type: image/jpeg\r\n\r\n").encode()
    return head + image + jpeg + f"\r\n--{boundary}--\r\n".encode(), f"multipart/form-data; boundary={boundary}"


class LeanClient:
    """One keep-alive HTTP/1.1 connection on a plain socket: the request written in one
    piece, the answer read by its Content-Length. What a client in C or wrk costs, so that
    a latency table measures the service rather than a Python HTTP library (the standard
    library's http.client adds about 0.35 ms a request here, httpx about 1 ms; table 2 has
    rows with httpx)."""

    def __init__(self, url: str, timeout: float = 60.0) -> None:
        host, port = url.removeprefix("http://").rsplit(":", 1)
        self.host = f"{host}:{port}"
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.pending = b""  # bytes read past the last answer (none, with one request at a time)

    def grasp(self, fields: dict[str, str], jpeg: bytes) -> dict:
        body, content_type = multipart(fields, jpeg)
        self.sock.sendall(f"POST /grasp HTTP/1.1\r\nHost: {self.host}\r\nContent-Type: {content_type}\r\n"
                          f"Content-Length: {len(body)}\r\n\r\n".encode() + body)
        data = self.pending
        while b"\r\n\r\n" not in data:
            data += self._recv()
        head, _, data = data.partition(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        lengths = [int(line.split(b":", 1)[1]) for line in lines[1:] if line.lower().startswith(b"content-length:")]
        if not lengths:
            raise RuntimeError(f"the answer has no Content-Length: {head[:300]!r}")
        while len(data) < lengths[0]:
            data += self._recv()
        answer, self.pending = data[: lengths[0]], data[lengths[0]:]
        status = int(lines[0].split()[1])
        if status != 200:
            raise RuntimeError(f"POST /grasp answered {status}: {answer[:500]!r}")
        return json.loads(answer)

    def _recv(self) -> bytes:
        chunk = self.sock.recv(1 << 16)
        if not chunk:
            raise RuntimeError("the service closed the connection")
        return chunk

    def close(self) -> None:
        self.sock.close()


def save(name: str, data: dict) -> Path:
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    path.write_text(json.dumps(data, indent=2) + "\n")
    return path


def table(header: list[str], rows: list[list[object]]) -> str:
    """A Markdown table; floats with 2 decimals unless already formatted."""
    def cell(v: object) -> str:
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(cell(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)
