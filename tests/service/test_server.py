"""The service as users run it: ``python -m service`` in its own process, a real uvicorn on
a free loopback port, the tiny bundle. Readiness around warm-up, concurrent requests,
identical answers for identical seeds, limits on the wire, load shedding, the log line,
and SIGTERM with requests in flight."""

from __future__ import annotations

import asyncio
import importlib.util
import json
import signal
import socket
import sys
import time
from pathlib import Path

import httpx
import pytest

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)
PROMPT, start, stop, multipart, without_timing, raw_exchange = (
    live.PROMPT, live.start, live.stop, live.multipart, live.without_timing, live.raw_exchange)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def server(bundle_dir, tmp_path_factory):
    s = start(bundle_dir, tmp_path_factory.mktemp("server"), LLGD_MAX_UPLOAD_BYTES=str(1024 * 1024))
    yield s
    stop(s)


def test_readiness_is_503_until_warmed_up_while_alive(server):
    ready = [status for route, status in server.seen if route == "/readyz"]
    alive = [status for route, status in server.seen if route == "/healthz"]
    assert ready[0] == 503 and ready[-1] == 200 and set(ready) == {503, 200}
    assert set(alive) == {200}  # alive from the first answer, before the model was ready
    warmed = [line for line in server.lines() if line.get("msg") == "ready"]
    assert len(warmed) == 1 and warmed[0]["warm_up_ms"] > 0 and warmed[0]["onnx_threads"] == 1


def test_concurrent_requests_and_identical_answers_for_identical_seeds(server, png):
    async def scenario() -> list[httpx.Response]:
        async with httpx.AsyncClient(base_url=server.url, timeout=60) as client:
            calls = [client.post("/grasp", **multipart(png, seed=seed, num_grasps=4)) for seed in [1, 2] * 8]
            return await asyncio.gather(*calls)

    responses = asyncio.run(scenario())
    assert [r.status_code for r in responses] == [200] * 16
    by_seed: dict[int, list[dict]] = {}
    for r in responses:
        by_seed.setdefault(r.json()["seed"], []).append(without_timing(r.json()))
    assert set(by_seed) == {1, 2}
    for answers in by_seed.values():
        assert all(a == answers[0] for a in answers)
    assert by_seed[1][0]["grasps"] != by_seed[2][0]["grasps"]
    with httpx.Client(base_url=server.url, timeout=60) as client:  # and the same later, sequentially
        again = client.post("/grasp", **multipart(png, seed=1, num_grasps=4)).json()
    assert without_timing(again) == by_seed[1][0]


def test_errors_over_http(server, png):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        cases = [
            (c.post("/grasp", content=b"hello", headers={"content-type": "text/plain"}), 415, "unsupported_media_type"),
            (c.post("/grasp", **multipart(png, steps=0)), 422, "invalid_field"),
            (c.post("/grasp", content=b"{nope", headers={"content-type": "application/json"}), 422, "invalid_field"),
            (c.post("/grasp", **multipart(b"not an image")), 400, "invalid_image"),
            (c.get("/nothing-here"), 404, "not_found"),
        ]
        for r, status, code in cases:
            assert r.status_code == status and r.json()["error"]["code"] == code, r.text
            assert r.json()["error"]["request_id"] == r.headers["x-request-id"] and "total;dur=" in r.headers["server-timing"]
        assert c.get("/readyz").status_code == 200  # still ready after all of it


def test_a_declared_oversized_body_is_refused_before_it_is_sent(server):
    head = (b"POST /grasp HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
            b"Content-Length: 50000000\r\nX-Request-ID: big-1\r\n\r\n")
    answer, _ = raw_exchange(server.port, head)  # not one byte of the body is sent
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b"payload_too_large" in answer and b"x-request-id: big-1" in answer.lower()


def test_a_chunked_body_is_counted_while_it_streams(server):
    head = b"POST /grasp HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nTransfer-Encoding: chunked\r\n\r\n"
    piece = b"A" * 65536
    chunks = [b"%x\r\n%s\r\n" % (len(piece), piece)] * 64  # 4 MiB offered; the limit is 1 MiB
    # The body never ends (no closing 0-length chunk): an answer at all means the server
    # counted as it read, and it comes before the sender is done.
    answer, sent = raw_exchange(server.port, head, chunks, pause=0.01)
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b"payload_too_large" in answer and sent < 64


def test_one_json_log_line_per_request(server, png):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        assert c.post("/grasp", headers={"X-Request-ID": "log-check-1"}, **multipart(png, steps=2)).status_code == 200
        assert c.get("/nothing", headers={"X-Request-ID": "log-check-2"}).status_code == 404
    time.sleep(0.2)
    lines = [line for line in server.lines() if line.get("logger") == "llgd.access"]
    ok = [line for line in lines if line["request_id"] == "log-check-1"]
    assert len(ok) == 1
    line = ok[0]
    assert line["route"] == "/grasp" and line["status"] == 200 and line["prompt_chars"] == len(PROMPT)
    assert line["steps"] == 2 and line["duration_ms"] > 0
    assert set(line["timings_ms"]) == {"queue", "decode", "preprocess", "encode", "denoise"}
    missing = [line for line in lines if line["request_id"] == "log-check-2"]
    assert len(missing) == 1 and missing[0]["status"] == 404 and missing[0]["error"] == "not_found"


def test_metrics_over_http(server, png):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        c.post("/grasp", **multipart(png))
        text = c.get("/metrics").text
    assert 'llgd_requests_total{route="/grasp",status="200"}' in text
    assert 'llgd_stage_duration_seconds_bucket{le="+Inf",stage="denoise"}' in text
    assert "llgd_ready 1.0" in text


def test_overload_is_shed_at_once_with_retry_after(bundle_dir, tmp_path, png):
    s = start(bundle_dir, tmp_path, LLGD_MAX_CONCURRENCY="1", LLGD_MAX_QUEUE="2")
    try:
        async def scenario() -> list[httpx.Response]:
            limits = httpx.Limits(max_connections=64)
            async with httpx.AsyncClient(base_url=s.url, timeout=60, limits=limits) as client:
                slow = multipart(png, sampler="ode", steps=1000)
                return await asyncio.gather(*[client.post("/grasp", **slow) for _ in range(40)])

        responses = asyncio.run(scenario())
        statuses = [r.status_code for r in responses]
        shed = [r for r in responses if r.status_code == 503]
        assert set(statuses) <= {200, 503} and shed and statuses.count(200) >= 3
        for r in shed:
            assert r.json()["error"]["code"] == "overloaded" and r.headers["retry-after"] == "1"
            assert r.elapsed.total_seconds() < 5  # refused at once, not after waiting
        with httpx.Client(base_url=s.url, timeout=30) as c:
            metrics = c.get("/metrics").text
            assert f"llgd_requests_shed_total {float(len(shed))}" in metrics
            assert c.post("/grasp", **multipart(png)).status_code == 200  # and serving again
    finally:
        stop(s)


def test_sigterm_turns_readiness_off_finishes_accepted_requests_and_exits(bundle_dir, tmp_path, png):
    s = start(bundle_dir, tmp_path, LLGD_MAX_CONCURRENCY="1", LLGD_MAX_QUEUE="32", LLGD_DRAIN_SECONDS="0.5")

    async def scenario() -> tuple[list[httpx.Response], list[int]]:
        limits = httpx.Limits(max_connections=64)
        async with httpx.AsyncClient(base_url=s.url, timeout=60, limits=limits) as client:
            slow = multipart(png, sampler="ode", steps=1000)
            in_flight = [asyncio.create_task(client.post("/grasp", **slow)) for _ in range(20)]
            async with httpx.AsyncClient(base_url=s.url, timeout=10) as probe:
                deadline = time.monotonic() + 30
                while True:  # until the server has accepted most: one computing, >= 10 queued
                    text = (await probe.get("/metrics")).text
                    queued = float(text.split("\nllgd_inference_queued ")[1].split()[0])
                    if "llgd_inference_running 1.0" in text and queued >= 10:
                        break
                    assert time.monotonic() < deadline, text
                    await asyncio.sleep(0.005)
                s.proc.send_signal(signal.SIGTERM)
                readiness = []
                for _ in range(5):  # during the drain the listener is still open
                    readiness.append((await probe.get("/readyz")).status_code)
                    await asyncio.sleep(0.02)
            return await asyncio.gather(*in_flight), readiness

    try:
        responses, readiness = asyncio.run(scenario())
        assert set(readiness) == {503}
        assert [r.status_code for r in responses] == [200] * 20  # every accepted request answered
        code = s.proc.wait(30)  # and the process exits by itself
        assert code in (0, 143, -signal.SIGTERM)
        lines = s.lines()
        assert any(line.get("msg") == "shutting down: draining" for line in lines)
        done = [line for line in lines if line.get("logger") == "llgd.access" and line.get("route") == "/grasp"]
        assert len(done) == 20 and {line["status"] for line in done} == {200}
    finally:
        stop(s)


def test_clients_that_leave_while_queued_free_their_slots_and_cost_no_compute(bundle_dir, tmp_path, png):
    import base64

    s = start(bundle_dir, tmp_path, LLGD_MAX_CONCURRENCY="1", LLGD_MAX_QUEUE="16")
    body = json.dumps({"image": base64.b64encode(png).decode(), "prompt": PROMPT, "sampler": "ode",
                       "steps": 1000}).encode()
    try:
        async def scenario() -> list[httpx.Response]:
            async with httpx.AsyncClient(base_url=s.url, timeout=60) as client:
                slow = multipart(png, sampler="ode", steps=1000)
                ahead = [asyncio.create_task(client.post("/grasp", **slow)) for _ in range(4)]
                await asyncio.sleep(0.02)
                for i in range(6):  # send a whole request, then hang up while it waits its turn
                    with socket.create_connection(("127.0.0.1", s.port)) as sock:
                        sock.sendall(b"POST /grasp HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                                     b"X-Request-ID: leaver-%d\r\nContent-Length: %d\r\n\r\n%s" % (i, len(body), body))
                return await asyncio.gather(*ahead)

        assert [r.status_code for r in asyncio.run(scenario())] == [200] * 4
        with httpx.Client(base_url=s.url, timeout=30) as c:
            assert c.post("/grasp", **multipart(png)).status_code == 200  # no slot was lost
            metrics = c.get("/metrics").text
        assert "llgd_inference_running 0.0" in metrics and "llgd_inference_queued 0.0" in metrics
        time.sleep(0.2)
        leavers = [line for line in s.lines() if str(line.get("request_id", "")).startswith("leaver-")]
        assert len(leavers) == 6
        # A leaver that reaches a free slot before its hang-up is seen is computed (a race
        # on a loaded machine); the ones still queued must be dropped unseen by the networks.
        gone = [line for line in leavers if line["status"] == 499]
        assert len(gone) >= 4, [line["status"] for line in leavers]
        assert all(line.get("error") == "client_closed" for line in gone)
        assert all("denoise" not in line.get("timings_ms", {}) for line in gone)  # never computed
    finally:
        stop(s)
