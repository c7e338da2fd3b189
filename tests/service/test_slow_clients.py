"""Slow and idle clients against a real ``python -m service`` (service/server.py): 64
connections that send a request's headers and then a body byte a second, 64 that send
nothing, a few that send their headers a byte a second and a few that send a blank line a
second (which begins no request). None of them holds a compute
slot or a queue place; good requests are answered meanwhile; the idle ones are closed
after LLGD_IDLE_TIMEOUT, the trickling ones answered 408 at LLGD_READ_TIMEOUT from their
first byte and closed. Short timeouts here (the defaults are 30 s and 5 s); every wait is
bounded. The figures are printed (pytest -s), not asserted."""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import httpx
import pytest

from bench.slow_clients import SlowClients, status_of

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

pytestmark = pytest.mark.slow
READ, IDLE = 4.0, 1.5


def test_slow_and_idle_clients_are_closed_and_hold_nothing(bundle_dir, tmp_path, png):
    server = live.start(bundle_dir, tmp_path, LLGD_READ_TIMEOUT=str(READ), LLGD_IDLE_TIMEOUT=str(IDLE),
                        LLGD_MAX_CONCURRENCY="2", LLGD_MAX_QUEUE="4")
    slow = None
    try:
        # the start says which precision it serves and why (a float32-only bundle here)
        chosen = [line for line in server.lines() if line.get("msg") == "precision"]
        assert len(chosen) == 1 and chosen[0]["precision"] == "float32" and "no int8 graphs" in chosen[0]["reason"], chosen
        with httpx.Client(base_url=server.url, timeout=30) as client:
            def p50() -> float:
                walls = []
                for i in range(15):
                    t = time.perf_counter()
                    r = client.post("/grasp", **live.multipart(png, seed=i))
                    assert r.status_code == 200, r.text
                    walls.append(time.perf_counter() - t)
                return sorted(walls)[len(walls) // 2] * 1e3

            unloaded = p50()
            slow = SlowClients(server.port, trickle=64, idle=64, header_trickle=4, blank_lines=4, limit=READ + 30).start()
            time.sleep(0.5)
            loaded = p50()  # good requests are served while 136 slow connections are held
            metrics = client.get("/metrics").text
            # none of the slow connections has a compute slot or a queue place
            assert live.metric(metrics, "llgd_inference_running") == 0 and live.metric(metrics, "llgd_inference_queued") == 0
        assert slow.wait_closed(READ + 15), f"{slow.open()} slow connections still open"
        idle, trickle, headers, blank = (slow.seconds_to_close(k) for k in ("idle", "trickle", "header-trickle", "blank-lines"))
        print(json.dumps({"p50_ms_unloaded": round(unloaded, 1), "p50_ms_loaded": round(loaded, 1),
                          "idle_closed_s": [round(idle[0], 1), round(idle[-1], 1)],
                          "trickle_closed_s": [round(trickle[0], 1), round(trickle[-1], 1)]}))
        assert len(idle) == 64 and len(trickle) == 64 and len(headers) == 4
        # idle: closed by the idle timer, long before the read deadline
        assert all(IDLE - 0.2 <= s < READ for s in idle), idle
        # blank lines begin no request: they do not extend the silence
        assert len(blank) == 4 and all(IDLE - 0.2 <= s < READ for s in blank), blank
        # trickling bodies: a 408 in the API's error format, from the Gate
        for h in (h for h in slow.held if h.kind == "trickle"):
            assert status_of(h.answer) == 408, h.answer[:300]
            body = json.loads(h.answer.partition(b"\r\n\r\n")[2])
            assert body["error"]["code"] == "request_timeout" and "LLGD_READ_TIMEOUT" in body["error"]["message"]
        assert all(s >= READ - 0.2 for s in trickle), trickle
        # trickling headers: the app never saw them; a bare 408 from the server layer
        assert all(status_of(h.answer) == 408 for h in slow.held if h.kind == "header-trickle")
        logged = [line for line in server.access() if line.get("status") == 408]
        assert len(logged) == 64  # the Gate's answers are in the access log (the header ones never reached it)
        assert live.stop(server) in (0, 143, -15)  # uvicorn re-raises SIGTERM
    finally:
        if slow is not None:
            slow.stop()
        live.stop(server)
