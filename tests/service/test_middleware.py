"""The Gate driven over raw ASGI: what it does before the app sees a request (body limit,
the shared body budget, a client gone during the upload) and the headers on the way out."""

from __future__ import annotations

import asyncio
import json

from service.metrics import Metrics
from service.middleware import Gate


def scope(path: str = "/grasp", headers: list[tuple[bytes, bytes]] | None = None) -> dict:
    return {"type": "http", "method": "POST", "path": path, "headers": headers or []}


def feeder(chunks: list[bytes], then_disconnect: bool = False):
    queue = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1} for i, c in enumerate(chunks)]
    if then_disconnect:
        queue[-1]["more_body"] = True
        queue.append({"type": "http.disconnect"})

    async def receive():
        if queue:
            return queue.pop(0)
        await asyncio.sleep(3600)

    return receive


class Recorder:
    def __init__(self) -> None:
        self.messages: list[dict] = []

    async def __call__(self, message: dict) -> None:
        self.messages.append(message)

    @property
    def status(self) -> int | None:
        return next((m["status"] for m in self.messages if m["type"] == "http.response.start"), None)

    @property
    def headers(self) -> dict[str, str]:
        start = next(m for m in self.messages if m["type"] == "http.response.start")
        return {k.decode(): v.decode() for k, v in start["headers"]}

    @property
    def body(self) -> dict:
        return json.loads(b"".join(m.get("body", b"") for m in self.messages if m["type"] == "http.response.body"))


def holding_app(release: asyncio.Event, seen: list[bytes]):
    """An app that reads its body, then answers 200 once ``release`` is set."""

    async def app(scope, receive, send):
        message = await receive()
        seen.append(message["body"])
        await release.wait()
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": b"{}"})

    return app


def test_bodies_share_one_budget_and_are_shed_beyond_it():
    async def scenario() -> None:
        release, seen, metrics = asyncio.Event(), [], Metrics()
        gate = Gate(holding_app(release, seen), max_body=100, body_budget=150, api_key=None, metrics=metrics)
        first = Recorder()
        task = asyncio.create_task(gate(scope(), feeder([b"a" * 50, b"b" * 40]), first))
        await asyncio.sleep(0.01)
        assert seen == [b"a" * 50 + b"b" * 40] and gate.held == 90
        second = Recorder()
        await gate(scope(), feeder([b"c" * 30, b"d" * 40]), second)  # 90 + 70 > 150
        assert second.status == 503 and second.body["error"]["code"] == "overloaded"
        assert second.headers["retry-after"] == "1" and second.headers["connection"] == "close"
        assert gate.held == 90  # the refused one gave its share back
        release.set()
        await task
        assert first.status == 200 and gate.held == 0
        third = Recorder()
        release.set()
        await gate(scope(), feeder([b"e" * 99]), third)
        assert third.status == 200 and gate.held == 0

    asyncio.run(scenario())


def test_the_limit_counts_streamed_bytes_and_reads_no_further():
    async def scenario() -> None:
        release, seen = asyncio.Event(), []
        release.set()
        gate = Gate(holding_app(release, seen), max_body=100, body_budget=10_000, api_key=None, metrics=Metrics())
        chunks = [b"x" * 60, b"y" * 60, b"z" * 60]
        receive = feeder(chunks)
        out = Recorder()
        await gate(scope(), receive, out)
        assert out.status == 413 and out.body["error"]["code"] == "payload_too_large" and seen == []
        assert out.headers["connection"] == "close"
        assert (await receive())["body"] == b"z" * 60  # the third chunk was never read
        declared = Recorder()
        await gate(scope(headers=[(b"content-length", b"101")]), feeder([b""]), declared)
        assert declared.status == 413

    asyncio.run(scenario())


def test_a_client_gone_during_the_upload_is_not_passed_on():
    async def scenario() -> None:
        release, seen, metrics = asyncio.Event(), [], Metrics()
        gate = Gate(holding_app(release, seen), max_body=100, body_budget=1000, api_key=None, metrics=metrics)
        out = Recorder()
        await gate(scope(), feeder([b"part"], then_disconnect=True), out)
        assert out.messages == [] and seen == [] and gate.held == 0
        assert metrics.requests.labels("/grasp", "499")._value.get() == 1

    asyncio.run(scenario())


def test_an_exception_in_the_app_is_a_500_with_the_request_id():
    async def broken(scope, receive, send):
        raise RuntimeError("boom")

    async def scenario() -> None:
        gate = Gate(broken, max_body=100, body_budget=1000, api_key=None, metrics=Metrics())
        out = Recorder()
        await gate(scope(headers=[(b"x-request-id", b"req-42")]), feeder([b""]), out)
        assert out.status == 500 and out.body["error"] == {
            "code": "internal", "request_id": "req-42", "message": out.body["error"]["message"]}
        assert "req-42" in out.body["error"]["message"]
        assert out.headers["x-request-id"] == "req-42" and "total;dur=" in out.headers["server-timing"]

    asyncio.run(scenario())
