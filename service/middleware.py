"""The gate every HTTP request passes, as pure ASGI (no BaseHTTPMiddleware: it would read
bodies its own way and hide where bytes are counted).

In order, before the app sees the request:

1. a request id: the client's ``X-Request-ID`` when it is sane (1-128 visible ASCII
   characters), else a fresh one;
2. the API key, when one is set (every path but /healthz and /readyz): constant-time
   comparison of the bearer token, 401 otherwise, before a byte of the body is read;
3. the body limit: a ``Content-Length`` above ``LLGD_MAX_UPLOAD_BYTES`` is refused at once;
   a chunked body is counted while it streams and refused the moment it crosses the limit
   (413 ``payload_too_large``, and the connection is closed rather than drained);
4. the body, buffered (it is bounded now) and replayed to the app; later ``receive`` calls
   go to the server, so the app can still see a client disconnect. All bodies held at once
   share one budget (``body_budget`` bytes): a flood of large uploads is shed with 503
   ``overloaded`` instead of growing memory without bound before admission control (which
   needs the parsed request) ever sees them. Where the server set a deadline for the
   request (``scope["state"]["read_deadline"]``, service/server.py: LLGD_READ_TIMEOUT from
   its first byte), a body not all in by then is answered 408 ``request_timeout`` and the
   connection closed.

On the way out every answer, errors included, gets ``X-Request-ID`` and ``Server-Timing``;
then the request is counted in the metrics and logged as one JSON line. An exception that
escapes the app becomes a 500 ``internal`` with a log line carrying the traceback.
"""

from __future__ import annotations

import asyncio
import hmac
import re
import time
import uuid
from typing import Any

from starlette.datastructures import Headers, MutableHeaders
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .errors import RETRY_AFTER_OVERLOADED, STATUS, error_body
from .logs import ACCESS, LOG
from .metrics import Metrics, route_label

PUBLIC_PATHS = frozenset({"/healthz", "/readyz"})  # probes must work without the key
_REQUEST_ID = re.compile(r"^[\x21-\x7e]{1,128}$")
CLIENT_CLOSED = 499  # nginx's code for "the client went away before the answer"


class _TooLarge(Exception):
    pass


class _Disconnected(Exception):
    pass


class _OverBudget(Exception):
    pass


class _TimedOut(Exception):
    pass


def server_timing(timings_ms: dict[str, float], total_ms: float) -> str:
    parts = [f"{name};dur={ms:.3f}" for name, ms in timings_ms.items()]
    return ", ".join(parts + [f"total;dur={total_ms:.3f}"])


class Gate:
    def __init__(self, app: ASGIApp, *, max_body: int, body_budget: int, api_key: str | None, metrics: Metrics) -> None:
        self.app = app
        self.max_body = max_body
        self.body_budget = body_budget
        self.held = 0  # bytes of request bodies held now, all requests together (event loop only)
        self.api_key = api_key.encode() if api_key else None
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        headers = Headers(scope=scope)
        given = headers.get("x-request-id", "")
        request_id = given if _REQUEST_ID.match(given) else uuid.uuid4().hex
        state: dict[str, Any] = scope.setdefault("state", {})
        state.update(request_id=request_id, start=start, timings={}, log={})
        sent: dict[str, Any] = {"status": None}

        async def send_out(message: Message) -> None:
            if message["type"] == "http.response.start":
                sent["status"] = message["status"]
                out = MutableHeaders(scope=message)
                out["X-Request-ID"] = request_id
                out["Server-Timing"] = server_timing(state["timings"], (time.perf_counter() - start) * 1000.0)
            await send(message)

        async def fail(code: str, message: str, extra: dict[str, str] | None = None) -> None:
            state["log"]["error"] = code
            body = error_body(code, message, request_id)
            head = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
            head += [(k.lower().encode(), v.encode()) for k, v in (extra or {}).items()]
            await send_out({"type": "http.response.start", "status": STATUS[code], "headers": head})
            await send_out({"type": "http.response.body", "body": body})

        held = [0]  # this request's share of self.held
        self.metrics.in_flight.inc()
        try:
            if self.api_key is not None and scope["path"] not in PUBLIC_PATHS and not self._authorized(headers):
                # A body that follows is never read: the connection closes after the answer,
                # else the server would go on receiving (and discarding) all of it to keep it alive.
                extra = {"WWW-Authenticate": "Bearer", **({"Connection": "close"} if _has_body(headers) else {})}
                await fail("unauthorized", "this service needs an API key: send the header `Authorization: Bearer <key>` "
                           "with the key the service was started with (LLGD_API_KEY)", extra)
                return
            try:
                body = await self._read_body(headers, receive, held, state.get("read_deadline"))
            except _OverBudget:
                self.metrics.shed.inc()
                await fail("overloaded", "the service is receiving too many large uploads at once; retry after the "
                           "Retry-After seconds", {"Retry-After": str(RETRY_AFTER_OVERLOADED), "Connection": "close"})
                return
            except _TooLarge:
                await fail("payload_too_large", f"the request body is larger than {self.max_body:,} bytes "
                           "(LLGD_MAX_UPLOAD_BYTES); send a smaller image (JPEG compresses photos well)",
                           {"Connection": "close"})
                return
            except _Disconnected:
                sent["status"] = CLIENT_CLOSED
                return
            except _TimedOut:
                await fail("request_timeout", "the request's body did not all arrive within the server's read timeout "
                           "(LLGD_READ_TIMEOUT, from its first byte); send the whole request at once", {"Connection": "close"})
                return
            await self.app(scope, _replay(body, receive), send_out)
        except Exception:
            if sent["status"] is not None:
                raise  # the answer is on its way; the server closes the connection
            LOG.exception("internal error", extra={"fields": {"request_id": request_id, "path": scope["path"][:200]}})
            await fail("internal", f"the server failed on this request (request id {request_id}); it has been "
                       "logged. Try again, and report the request id if it keeps failing")
        finally:
            self.held -= held[0]
            self.metrics.in_flight.dec()
            self._account(scope, state, sent["status"], start)

    def _authorized(self, headers: Headers) -> bool:
        scheme, _, token = headers.get("authorization", "").partition(" ")
        # compare_digest: the time taken does not depend on where the bytes differ. Header
        # text is latin-1 decoded by the server, so encoding it back gives the sent bytes.
        return scheme.lower() == "bearer" and hmac.compare_digest(token.strip().encode("latin-1"), self.api_key or b"")

    async def _read_body(self, headers: Headers, receive: Receive, held: list[int], deadline: float | None) -> bytes:
        declared = headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.max_body:
            raise _TooLarge  # refused before one byte of it is read
        chunks, size = [], 0
        while True:
            try:  # deadline: the event loop's clock, as the server set it
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                raise _TimedOut from None
            if message["type"] == "http.disconnect":
                raise _Disconnected
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > self.max_body:
                raise _TooLarge
            if self.held + len(chunk) > self.body_budget:
                raise _OverBudget
            self.held += len(chunk)
            held[0] += len(chunk)
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    def _account(self, scope: Scope, state: dict[str, Any], status: int | None, start: float) -> None:
        seconds = time.perf_counter() - start
        status = status or CLIENT_CLOSED
        self.metrics.observe_request(scope["path"], status, seconds)
        fields = {
            "request_id": state["request_id"],
            "method": scope.get("method"),
            "route": route_label(scope["path"]),
            "path": scope["path"][:200],
            "status": status,
            "duration_ms": round(seconds * 1000.0, 3),
            **state["log"],
        }
        if state["timings"]:
            fields["timings_ms"] = {k: round(v, 3) for k, v in state["timings"].items()}
        ACCESS.info("request", extra={"fields": fields})


def _has_body(headers: Headers) -> bool:
    return headers.get("content-length", "0") != "0" or "transfer-encoding" in headers


def _replay(body: bytes, receive: Receive) -> Receive:
    """A receive that hands out the buffered body once, then listens to the server again."""
    pending = [{"type": "http.request", "body": body, "more_body": False}]

    async def replay() -> Message:
        return pending.pop() if pending else await receive()

    return replay
