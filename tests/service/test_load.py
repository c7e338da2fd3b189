"""Load, overload and shutdown against a real ``python -m service`` process, driven by an
asyncio httpx client in the test process (the server is its own process).

- Bounded load: 2,000 requests from 32 concurrent clients, 2 computing and 6 waiting at
  most (32 clients overflow the queue). The only failure is 503 ``overloaded`` with
  ``Retry-After`` once the queue is full; every accepted request is answered, and correctly
  (the answer for its seed); one in ten clients gives up mid-request, and afterwards no
  slot, queue place or in-flight count is left behind. (A starved client can, rarely, send
  on a keep-alive connection the server has just closed as idle: allowed only for requests
  the server never received.)
- Clients that hang up during their upload leave no part of the shared body budget behind.
- SIGTERM under load: ``/readyz`` turns 503 first while requests are still served (the
  drain), every request the server accepted is answered (no reset), and the process exits
  by itself within the grace period with 0 or 143.

test_server.py covers the single cases (shedding at once, SIGTERM with a queue, leavers
while queued); these run them at volume and check the books afterwards.
"""

from __future__ import annotations

import asyncio
import base64
import importlib.util
import json
import random
import signal
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

pytestmark = pytest.mark.slow
REQUESTS = 2000
CLIENTS = 32
SEEDS = (1, 2, 3, 4)


@dataclass
class Outcome:
    index: int
    kind: str  # "answer", "abandoned" (the client gave up) or the transport error's class name
    status: int = 0
    body: dict | None = None
    retry_after: str | None = None
    sent: float = 0.0  # monotonic seconds
    done: float = 0.0


def request_kwargs(png: bytes, index: int) -> dict:
    """Half multipart, half JSON; a seed from SEEDS so that every answer can be checked."""
    seed = SEEDS[index % len(SEEDS)]
    headers = {"X-Request-ID": f"load-{index}"}
    if index % 2:
        body = {"image": base64.b64encode(png).decode(), "prompt": live.PROMPT, "seed": seed, "num_grasps": 3}
        return {"content": json.dumps(body), "headers": {**headers, "content-type": "application/json"}}
    return {**live.multipart(png, seed=seed, num_grasps=3), "headers": headers}


async def one(client: httpx.AsyncClient, png: bytes, index: int, give_up: float | None) -> Outcome:
    outcome = Outcome(index, "answer", sent=time.monotonic())
    try:
        call = client.post("/grasp", **request_kwargs(png, index))
        r = await (asyncio.wait_for(call, give_up) if give_up else call)
        outcome.status, outcome.retry_after = r.status_code, r.headers.get("retry-after")
        outcome.body = r.json()
    except (asyncio.TimeoutError, TimeoutError):
        outcome.kind = "abandoned"
    except httpx.TransportError as exc:
        outcome.kind = type(exc).__name__
    outcome.done = time.monotonic()
    return outcome


async def drive(url: str, png: bytes, total: int, clients: int, abandon_every: int = 0) -> list[Outcome]:
    """``total`` requests from ``clients`` concurrent clients; every ``abandon_every``-th one
    gives up after 1-150 ms (during its upload, its wait or its compute)."""
    rng = random.Random(0)
    gives_up = {i: rng.uniform(0.001, 0.15) for i in range(total) if abandon_every and i % abandon_every == 7}
    indices = iter(range(total))
    outcomes: list[Outcome] = []
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(base_url=url, timeout=60, limits=limits) as client:
        async def worker() -> None:
            for i in indices:
                outcomes.append(await one(client, png, i, gives_up.get(i)))

        await asyncio.gather(*[worker() for _ in range(clients)])
    return sorted(outcomes, key=lambda o: o.index)


def references(url: str, png: bytes) -> dict[int, dict]:
    with httpx.Client(base_url=url, timeout=60) as c:
        return {SEEDS[i]: live.without_timing(c.post("/grasp", **request_kwargs(png, i)).json())
                for i in range(len(SEEDS))}


def wait_settled(url: str, timeout: float = 20.0) -> str:
    """Metrics once nothing is computing, queued or in flight but the metrics request itself."""
    deadline = time.monotonic() + timeout
    with httpx.Client(base_url=url, timeout=10) as c:
        while True:
            text = c.get("/metrics").text
            settled = (live.metric(text, "llgd_inference_running"), live.metric(text, "llgd_inference_queued"),
                       live.metric(text, "llgd_requests_in_flight")) == (0, 0, 1)
            if settled or time.monotonic() > deadline:
                return text
            time.sleep(0.05)


def test_bounded_load_sheds_only_with_retry_after_and_answers_every_accepted_request(bundle_dir, tmp_path, encoded,
                                                                                   picture):
    png = encoded(picture(48, 32, seed=6), ".jpg")  # small: the clients' own CPU is the limit on a busy machine
    # 2 computing (the default) and a queue of 6, so that 32 clients overflow it for certain
    # on a machine where the clients themselves get little CPU
    server = live.start(bundle_dir, tmp_path, LLGD_MAX_QUEUE="6")
    try:
        expected = references(server.url, png)
        assert len({json.dumps(a["grasps"]) for a in expected.values()}) == len(SEEDS)  # the seeds differ
        rss_before = server.rss_kib()
        started = time.monotonic()
        outcomes = asyncio.run(drive(server.url, png, REQUESTS, CLIENTS, abandon_every=10))
        seconds = time.monotonic() - started
        kinds = Counter(o.kind for o in outcomes)
        answered = [o for o in outcomes if o.kind == "answer"]
        statuses = Counter(o.status for o in answered)

        assert len(outcomes) == REQUESTS
        assert set(statuses) <= {200, 503}, statuses
        assert statuses[200] > REQUESTS // 10 and statuses[503] > 0, statuses  # it was loaded past its queue
        for o in answered:
            if o.status == 503:
                assert o.body["error"]["code"] == "overloaded" and o.retry_after == "1", o
            else:
                seed = SEEDS[o.index % len(SEEDS)]
                assert live.without_timing(o.body) == expected[seed], o.index  # the right answer, under load

        metrics = wait_settled(server.url)
        assert live.metric(metrics, "llgd_inference_running") == 0
        assert live.metric(metrics, "llgd_inference_queued") == 0
        assert live.metric(metrics, "llgd_requests_in_flight") == 1  # only this scrape: nothing leaked
        # the server's books agree with the clients': every answer it counted, every one it shed
        assert live.metric(metrics, "llgd_requests_shed_total") >= statuses[503]
        time.sleep(0.2)
        logged = {line["request_id"]: line for line in server.access() if line["request_id"].startswith("load-")}
        # A transport error is allowed only for a request the server never received: on a
        # starved client, a pooled keep-alive connection the server has just closed as idle
        # (uvicorn's 5 s keep-alive timeout) can meet the next request. No accepted request
        # may see one (that would be a reset), and they must stay rare.
        unsent = [o for o in outcomes if o.kind not in ("answer", "abandoned")]
        assert all(f"load-{o.index}" not in logged for o in unsent), unsent
        assert len(unsent) <= REQUESTS // 200 and {o.kind for o in unsent} <= {"ReadError", "RemoteProtocolError"}, kinds
        for o in answered:  # each answer is the server's logged one (an abandoned request may be logged 499)
            assert logged[f"load-{o.index}"]["status"] == o.status
        with httpx.Client(base_url=server.url, timeout=60) as c:  # and it serves as before
            assert c.get("/readyz").status_code == 200
            again = c.post("/grasp", **request_kwargs(png, 0)).json()
            assert live.without_timing(again) == expected[SEEDS[0]]
        rss_after = server.rss_kib()
        left = Counter(line["status"] for i, line in logged.items() if int(i.split("-")[1]) in
                       {o.index for o in outcomes if o.kind == "abandoned"})
        print(f"\n{REQUESTS} requests, {CLIENTS} clients, {seconds:.1f} s: {dict(kinds)}; answered {dict(statuses)}; "
              f"abandoned ones as the server logged them {dict(left)}; "
              f"RSS {rss_before / 1024:.0f} -> {rss_after / 1024:.0f} MiB")
    finally:
        live.stop(server)


def test_clients_gone_during_their_upload_leave_no_body_budget_behind(bundle_dir, tmp_path, encoded, picture):
    """The body budget is (1 + 4 + 4) x 1 MiB here. 30 clients each send half of a 0.9 MiB
    body and hang up: 13.5 MiB that, if any of it stayed counted, would make the next
    large uploads be shed with 503. They are all answered."""
    limit = 1024 * 1024
    server = live.start(bundle_dir, tmp_path, LLGD_MAX_CONCURRENCY="1", LLGD_MAX_QUEUE="4",
                        LLGD_MAX_UPLOAD_BYTES=str(limit))
    try:
        declared = int(0.9 * limit)
        head = (b"POST /grasp HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                b"Content-Length: %d\r\nX-Request-ID: leaver-%d\r\n\r\n")
        for i in range(30):
            with socket.create_connection(("127.0.0.1", server.port)) as sock:
                sock.sendall(head % (declared, i) + b"{" + b" " * (declared // 2))
            time.sleep(0.01)
        metrics = wait_settled(server.url)
        assert live.metric(metrics, "llgd_requests_in_flight") == 1
        big = encoded(picture(96, 64, seed=1))
        padded = json.dumps({"image": base64.b64encode(big).decode(), "prompt": live.PROMPT, "seed": 1})
        padded = padded[:-1] + " " * (declared - len(padded)) + "}"  # 0.9 MiB of valid JSON
        with httpx.Client(base_url=server.url, timeout=60) as c:
            statuses = [c.post("/grasp", content=padded, headers={"content-type": "application/json"}).status_code
                        for _ in range(12)]
            assert statuses == [200] * 12, statuses  # 12 x 0.9 MiB > the budget: only a freed budget takes them
            assert live.metric(c.get("/metrics").text, "llgd_requests_shed_total") == 0
        time.sleep(0.2)
        leavers = [line for line in server.access() if line["request_id"].startswith("leaver-")]
        assert len(leavers) == 30 and {line["status"] for line in leavers} == {499}
    finally:
        live.stop(server)


def test_sigterm_under_load_drains_answers_every_accepted_request_and_exits(bundle_dir, tmp_path, png):
    drain, grace = 1.0, 10.0
    server = live.start(bundle_dir, tmp_path, LLGD_DRAIN_SECONDS=str(drain), LLGD_GRACE_SECONDS=str(grace))

    async def scenario() -> tuple[list[Outcome], list[tuple[float, int | str]], float]:
        stop = asyncio.Event()
        outcomes: list[Outcome] = []
        counter = iter(range(10**6))
        limits = httpx.Limits(max_connections=CLIENTS, max_keepalive_connections=CLIENTS)
        async with httpx.AsyncClient(base_url=server.url, timeout=30, limits=limits) as client:
            async def worker() -> None:
                while not stop.is_set():
                    outcome = await one(client, png, next(counter), None)
                    outcomes.append(outcome)
                    if outcome.kind == "ConnectError":  # the listener has closed: this client is done
                        return

            async def probe() -> tuple[list[tuple[float, int | str]], float]:
                await asyncio.sleep(1.0)  # under load first
                signalled = time.monotonic()
                server.proc.send_signal(signal.SIGTERM)
                seen: list[tuple[float, int | str]] = []
                fresh = httpx.Limits(max_keepalive_connections=0)  # a new connection each time, as a prober's
                async with httpx.AsyncClient(base_url=server.url, timeout=5, limits=fresh) as prober:
                    while time.monotonic() - signalled < drain + grace:
                        try:
                            seen.append((time.monotonic(), (await prober.get("/readyz")).status_code))
                        except httpx.TransportError as exc:
                            seen.append((time.monotonic(), type(exc).__name__))
                            break
                        await asyncio.sleep(0.02)
                await asyncio.sleep(0.5)
                stop.set()
                return seen, signalled

            workers = [asyncio.create_task(worker()) for _ in range(CLIENTS)]
            readiness, signalled = await probe()
            await asyncio.gather(*workers)
        return outcomes, readiness, signalled

    try:
        outcomes, readiness, signalled = asyncio.run(scenario())
        code = server.proc.wait(drain + grace + 10)
        exited = time.monotonic()
        assert code in (0, 143, -signal.SIGTERM), code
        assert exited - signalled < drain + grace, exited - signalled  # by itself, within the grace period

        statuses = [s for _, s in readiness]
        assert statuses[0] == 503, statuses  # readiness turned first...
        assert set(statuses[:-1]) == {503}, statuses  # then the listener closes: refused, or closed unanswered
        assert statuses[-1] in (503, "ConnectError", "RemoteProtocolError", "ReadError"), statuses
        during_drain = [o for o in outcomes if o.sent > readiness[0][0] and o.kind == "answer" and o.status == 200]
        assert during_drain, "no request was served during the drain"  # ...while requests were still served

        time.sleep(0.2)
        logged = {line["request_id"]: line["status"] for line in server.access() if line["request_id"].startswith("load-")}
        for o in outcomes:
            accepted = f"load-{o.index}" in logged
            if accepted:  # every request the server took was answered, with what it logged: no reset
                assert o.kind == "answer" and o.status == logged[f"load-{o.index}"], o
            else:  # refused at the door (listener closed) or a keep-alive connection closed while idle
                assert o.kind in ("ConnectError", "RemoteProtocolError", "ReadError"), o
        answered = Counter(o.status for o in outcomes if o.kind == "answer")
        assert set(answered) <= {200, 503}, answered
        for o in outcomes:
            if o.kind == "answer" and o.status == 503:
                assert o.body["error"]["code"] in ("overloaded", "not_ready") and o.retry_after, o
        print(f"\nSIGTERM under load: {len(outcomes)} requests; answered {dict(answered)}; "
              f"not taken {dict(Counter(o.kind for o in outcomes if o.kind != 'answer'))}; "
              f"{len(during_drain)} served during the {drain} s drain; exit {code} after {exited - signalled:.2f} s")
    finally:
        live.stop(server)
