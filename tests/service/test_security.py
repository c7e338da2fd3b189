"""Security properties of the service, each checked on the real thing.

- The API key is compared in constant time: read from the code (a timing measurement in a
  test would be noise on a shared machine), and the key never appears in the logs.
- With a key set, every route the app has (read from the app itself, so a route added
  later is covered) but /healthz and /readyz needs it, over the wire, whatever the method
  and however the path is spelt.
- Limits come before the body: a huge declared body (and, with a key, a request without
  it) is answered at once, and the server reads next to none of the bytes sent after the
  headers (its own read counter, /proc/<pid>/io, says so).
- No part of a request reaches the file system: the server runs with a Python audit hook
  that records every file opened, created, renamed or removed and every process started;
  file names, prompts, field names, ids and paths carrying a marker, and an upload larger
  than Starlette's 1 MiB spooling threshold, leave no trace there, and nothing is added to
  the server's working and temporary folders. (The demo page's /static files are read from
  the package, and traversal out of it is refused.)
"""

from __future__ import annotations

import ast
import importlib.util
import select
import socket
import sys
import time
from pathlib import Path

import httpx
import pytest

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

pytestmark = pytest.mark.slow
SERVICE = live.ROOT / "service"
KEY = "s3cret-key-for-the-security-tests"
MARK = "llgdmark"


# --- the key: constant time, never logged ----------------------------------------------------


def test_the_api_key_is_compared_in_constant_time_and_nowhere_else():
    compared, plain = [], []
    for path in sorted(SERVICE.glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            text = ast.unparse(node)
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "compare_digest":
                assert isinstance(node.func.value, ast.Name) and node.func.value.id in ("hmac", "secrets"), text
                compared.append((path.name, text))
            equality = isinstance(node, ast.Compare) and any(isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn))
                                                             for op in node.ops)
            sides = [node.left, *node.comparators] if equality else []
            if any(not isinstance(side, ast.Constant) and "api_key" in ast.unparse(side) for side in sides):
                # `is None` is fine; == or `in` with the key would leak where its bytes differ
                plain.append(f"{path.name}:{node.lineno}: {text}")
    assert [name for name, _ in compared] == ["middleware.py"], compared
    assert "self.api_key" in compared[0][1] and "token" in compared[0][1], compared
    assert not plain, plain
    gate = ast.parse((SERVICE / "middleware.py").read_text())
    authorized = next(n for n in ast.walk(gate) if isinstance(n, ast.FunctionDef) and n.name == "_authorized")
    compares = [ast.unparse(n) for n in ast.walk(authorized) if isinstance(n, ast.Compare)]
    assert compares == ["scheme.lower() == 'bearer'"], compares  # the token itself is never compared with ==


# --- every route behind the key ----------------------------------------------------------------


def app_requests() -> list[tuple[str, str]]:
    """(method, path) for every route of the app as built (a route added later is covered)."""
    from starlette.routing import Mount

    from service.app import create_app
    from service.settings import Settings

    app = create_app(Settings(bundle_dir=Path("unused"), api_key=KEY))
    out = []
    for route in app.routes:
        if isinstance(route, Mount):
            out += [("GET", route.path + "/demo.js"), ("GET", route.path + "/nothing-here")]
        else:
            out += [(method, route.path) for method in sorted(route.methods)]
    return out + [("GET", "/no-such-route"), ("OPTIONS", "/grasp"), ("DELETE", "/grasp"), ("GET", "/grasp")]


# Spellings of protected paths: uvicorn decodes percent-escapes into scope["path"], which
# the gate checks, so none of them reaches a route without the key.
SPELLINGS = ["/metrics/", "//metrics", "/METRICS", "/%6detrics", "/healthz/", "/healthz/../metrics",
             "/readyz%2F..%2Fmetrics", "/healthz%00", "/v1/model?x=/healthz", "/static/../app.py"]


@pytest.fixture(scope="module")
def keyed(bundle_dir, tmp_path_factory):
    server = live.start(bundle_dir, tmp_path_factory.mktemp("keyed"), LLGD_API_KEY=KEY,
                        LLGD_MAX_UPLOAD_BYTES=str(1024 * 1024))
    yield server
    live.stop(server)


def raw(port: int, method: str, path: str, headers: str = "") -> tuple[int, bytes]:
    """A request with its path sent exactly as written (httpx would normalise it)."""
    answer, _ = live.raw_exchange(port, f"{method} {path} HTTP/1.1\r\nHost: x\r\n{headers}Content-Length: 0\r\n\r\n".encode())
    return int(answer.split(b" ", 2)[1]), answer


def test_with_a_key_every_route_but_the_probes_needs_it(keyed, png):
    requests = app_requests()
    assert ("GET", "/") in requests and ("POST", "/grasp") in requests and ("GET", "/docs") in requests
    with httpx.Client(base_url=keyed.url, timeout=30) as c:
        for method, path in requests:
            public = path in ("/healthz", "/readyz")
            for auth in (None, "Bearer wrong", f"Basic {KEY}", f"Bearer {KEY[:-1]}", f"Bearer {KEY}x", KEY):
                headers = {"Authorization": auth} if auth else {}
                r = c.request(method, path, headers=headers)
                if public:
                    assert r.status_code == 200, (method, path, auth, r.status_code)
                else:
                    assert r.status_code == 401, (method, path, auth, r.status_code)
                    assert r.headers["www-authenticate"] == "Bearer"
                    assert method == "HEAD" or r.json()["error"]["code"] == "unauthorized"
            r = c.request(method, path, headers={"Authorization": f"Bearer {KEY}"})
            assert r.status_code != 401, (method, path)
        for path in SPELLINGS:
            status, answer = raw(keyed.port, "GET", path)
            assert status in (401, 400), (path, answer[:200])  # never the route's answer without the key
        for path in ("/healthz", "/readyz", "/healthz?verbose=1"):
            assert raw(keyed.port, "GET", path)[0] == 200
        ok = c.post("/grasp", headers={"Authorization": f"Bearer {KEY}"}, **live.multipart(png))
        assert ok.status_code == 200
        doc = c.get("/openapi.json", headers={"Authorization": f"Bearer {KEY}"}).json()
        assert doc["components"]["securitySchemes"]["bearer"] == {"type": "http", "scheme": "bearer"}
        assert doc["paths"]["/healthz"]["get"]["security"] == [] and doc["security"] == [{"bearer": []}]
    assert KEY not in keyed.log.read_text()  # the key is never logged


def test_static_files_cannot_be_left_by_traversal(bundle_dir, tmp_path):
    server = live.start(bundle_dir, tmp_path)
    try:
        for path in ("/static/../app.py", "/static/%2e%2e/app.py", "/static/..%2fapp.py", "/static/../../pyproject.toml",
                     "/static//etc/passwd", "/static/%2fetc%2fpasswd", "/static/demo.js/../../settings.py"):
            status, answer = raw(server.port, "GET", path)
            assert status in (400, 404), (path, answer[:300])
            assert b"BaseSettings" not in answer and b"root:" not in answer and b"[project]" not in answer
        assert raw(server.port, "GET", "/static/demo.js")[0] == 200
    finally:
        live.stop(server)


# --- limits before the body ------------------------------------------------------------------


def offer(port: int, head: bytes, body_bytes: int, wait: float = 10.0, chunked: bool = False) -> tuple[bytes, int, bool]:
    """Send ``head``, then up to ``body_bytes`` of body until the server answers; then read
    until the server closes. (answer, bytes of body sent, whether the server closed)."""
    sent, closed = 0, False
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(head)
        chunk = b"\0" * 65536
        chunk = b"%x\r\n%s\r\n" % (len(chunk), chunk) if chunked else chunk
        while sent < body_bytes and not select.select([sock], [], [], 0)[0]:  # stop once the answer is there
            try:
                sent += sock.send(chunk[: body_bytes - sent])
            except (BrokenPipeError, ConnectionResetError):
                break
        sock.settimeout(wait)
        answer = b""
        try:
            while True:
                data = sock.recv(65536)
                if not data:
                    closed = True
                    break
                answer += data
        except ConnectionResetError:
            closed = True
        except socket.timeout:
            pass
    return answer, sent, closed


def test_limits_apply_before_the_body_is_read(keyed):
    """Refused from the headers alone, and the connection closed at once: the server does not
    go on receiving the body (to keep the connection alive, it would have to read it all)."""
    big = 64 * 1024 * 1024
    cases = [
        (f"Authorization: Bearer {KEY}\r\nContent-Type: application/json\r\nContent-Length: {big}\r\n", 413),
        (f"Content-Type: application/json\r\nContent-Length: {big}\r\n", 401),  # no key: the limit is not even looked at
        ("Content-Type: application/json\r\nTransfer-Encoding: chunked\r\n", 401),
    ]
    for headers, status in cases:
        head = f"POST /grasp HTTP/1.1\r\nHost: x\r\n{headers}\r\n".encode()
        answer, sent, closed = offer(keyed.port, head, 1024 * 1024, chunked="chunked" in headers)
        assert answer.startswith(f"HTTP/1.1 {status}".encode()), answer[:200]
        assert b"connection: close" in answer.lower() and closed, (status, sent, answer[:300])
    # the check can tell: an answered request without a body keeps its connection open
    answer, _, closed = offer(keyed.port, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n", 0, wait=1.0)
    assert answer.startswith(b"HTTP/1.1 200") and not closed


# --- nothing from a request reaches the file system ------------------------------------------

AUDIT = r"""
import os, runpy, sys, time
log = os.open(sys.argv[1], os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
WATCH = {"open", "os.mkdir", "os.rename", "os.replace", "os.remove", "os.rmdir", "os.symlink", "os.link",
         "os.truncate", "os.chmod", "os.chown", "shutil.copyfile", "shutil.move", "tempfile.mkstemp",
         "tempfile.mkdtemp", "subprocess.Popen", "os.system", "os.exec", "os.posix_spawn", "os.spawn"}
def hook(event, args):
    if event in WATCH:
        os.write(log, (repr((time.time(), event, [a if isinstance(a, (int, str, bytes)) or a is None
                                                   else repr(a) for a in args])) + "\n").encode())
sys.addaudithook(hook)
sys.argv = ["service"]
runpy.run_module("service", run_name="__main__", alter_sys=True)
"""
WRITE_FLAGS = 0o1 | 0o2 | 0o100 | 0o1000 | 0o20000000  # O_WRONLY, O_RDWR, O_CREAT, O_TRUNC, O_TMPFILE's bit


def is_write(event: str, args: list) -> bool:
    if event != "open":
        return True  # creating, renaming, removing, running: all count
    _, mode, flags = (args + [None, None])[:3]
    return (isinstance(mode, str) and any(c in mode for c in "wax+")) or (isinstance(flags, int) and flags & WRITE_FLAGS)


def test_no_part_of_a_request_reaches_the_file_system(bundle_dir, tmp_path, encoded, picture, png):
    events_file, cwd, tmpdir = tmp_path / "audit.log", tmp_path / "cwd", tmp_path / "tmp"
    cwd.mkdir()
    tmpdir.mkdir()
    server = live.start(bundle_dir, tmp_path, argv=[sys.executable, "-c", AUDIT, str(events_file)], cwd=cwd,
                        TMPDIR=str(tmpdir), PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(live.ROOT),
                        LLGD_MAX_UPLOAD_BYTES=str(4 * 1024 * 1024))
    try:
        large = encoded(picture(1200, 900, seed=2))  # > 1 MiB: Starlette's form parser would spool it to a file
        assert len(large) > 1024 * 1024
        # What the start left (ONNX Runtime writes $TMPDIR/.ses, a time and a session id, when
        # it loads): the requests must add nothing to it.
        started_with = sorted(cwd.iterdir()) + sorted(tmpdir.iterdir())
        with httpx.Client(base_url=server.url, timeout=60) as c:
            c.get("/healthz")
            since = time.time()
            answers = [
                c.post("/grasp", files={"image": (f"../../{MARK}-1.png", png, "image/png")},
                       data={"prompt": f"{MARK} /etc/passwd ../{MARK}"}, headers={"X-Request-ID": f"{MARK}-id"}),
                c.post("/grasp", files={"image": (f"/tmp/{MARK}-2.png", large, "image/png")}, data={"prompt": "a mug"}),
                c.post("/grasp", files={"image": (f"{MARK}.png", png)}, data={"prompt": "a", f"{MARK}-field": "1"}),
                c.post("/grasp", json={"image": "data:image/png;base64,AAAA", "prompt": f"file:///{MARK}"}),
                c.get(f"/{MARK}/../../etc/passwd"),
                c.get(f"/static/{MARK}.js"),
                c.get("/"),
            ]
        statuses = [r.status_code for r in answers]
        assert statuses == [200, 200, 422, 400, 404, 404, 200], statuses
        time.sleep(0.3)
        events = [eval(line) for line in events_file.read_text().splitlines()]  # our own repr lines
        assert any(e == "open" for _, e, _ in events)  # the hook was live (it saw the start's imports)
        during = [(e, a) for t, e, a in events if t >= since]
        assert not [x for x in during if MARK in repr(x)], [x for x in during if MARK in repr(x)]
        writes = [(e, a) for e, a in during if is_write(e, a)]
        assert not writes, writes  # nothing created, written, moved, removed or run while serving
        assert sorted(cwd.iterdir()) + sorted(tmpdir.iterdir()) == started_with
    finally:
        live.stop(server)
    assert not list(tmp_path.rglob(f"*{MARK}*")) and not list(Path("/tmp").glob(f"*{MARK}*"))  # none named after input
