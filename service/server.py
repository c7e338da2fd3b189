"""uvicorn's HTTP protocol with deadlines for slow and idle clients.

uvicorn (0.5x) times out only the silence between two requests of a keep-alive connection
(``timeout_keep_alive``). A connection that sends nothing after it opens, or a request whose
headers or body trickle in at a byte a second, is held for ever; enough of them exhaust the
process's file descriptors. Here, per connection:

- no request under way (just opened, or between requests): closed after
  ``LLGD_IDLE_TIMEOUT`` seconds of silence (uvicorn's keep-alive timer covers the time
  between requests, set to the same value in ``__main__``);
- a request: its headers and body must all have arrived within ``LLGD_READ_TIMEOUT``
  seconds of its first byte: a deadline for the whole request, since any idle timer is
  reset by each byte of a trickle. Past it, while the headers are incomplete (the app has
  not seen the request) the answer is a bare 408 written here and the connection closes;
  once the app reads the body, ``middleware.Gate`` holds the same deadline (from
  ``scope["state"]["read_deadline"]``, this loop's clock) and answers 408 in the API's
  error format. Should an app not read the body, the connection is closed a second later.

Neither kind reaches admission control: the Gate reads the whole body before the route
asks for a compute slot or a queue place.
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from .errors import error_body

BACKSTOP_SECONDS = 1.0  # after the deadline, for an app that does not read the body


class DeadlineProtocol(HttpToolsProtocol):
    """``HttpToolsProtocol`` with an idle timer from the connection's start and a deadline
    per request (class attributes ``read_timeout`` and ``idle_timeout``: ``with_timeouts``)."""

    read_timeout = 30.0
    idle_timeout = 5.0

    @classmethod
    def with_timeouts(cls, read_timeout: float, idle_timeout: float) -> type["DeadlineProtocol"]:
        return type("DeadlineProtocol", (cls,), {"read_timeout": read_timeout, "idle_timeout": idle_timeout})

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._deadline: asyncio.TimerHandle | None = None
        self._idle: asyncio.TimerHandle | None = None
        self._request_open = False  # between a request's first byte and its last
        self._idle_since = self.loop.time()
        self._arm_idle()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_timers()
        super().connection_lost(exc)

    def data_received(self, data: bytes) -> None:
        if self._idle is not None:
            self._idle.cancel()
            self._idle = None
        super().data_received(data)
        # Bytes that began no request (the blank lines HTTP allows before one) do not extend
        # the silence: the idle deadline still counts from when the connection went idle.
        # (uvicorn's own keep-alive timer is cancelled by any byte, so it is not enough.)
        if not self._request_open and self._between_requests():
            self._arm_idle()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        self._idle_since = self.loop.time()

    def _between_requests(self) -> bool:
        return self.cycle is None or self.cycle.response_complete

    def _arm_idle(self) -> None:
        if not self.transport.is_closing():
            self._idle = self.loop.call_at(self._idle_since + self.idle_timeout, self._on_idle)

    # the parser's callbacks: a request begins, and ends
    def on_message_begin(self) -> None:
        super().on_message_begin()
        self._request_open = True
        deadline = self.loop.time() + self.read_timeout
        self.scope["state"]["read_deadline"] = deadline
        if self._deadline is not None:
            self._deadline.cancel()
        self._deadline = self.loop.call_at(deadline, self._on_deadline)

    def on_message_complete(self) -> None:
        self._request_open = False
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None
        super().on_message_complete()

    def _cancel_timers(self) -> None:
        for timer in (getattr(self, "_idle", None), getattr(self, "_deadline", None)):
            if timer is not None:
                timer.cancel()
        self._idle = self._deadline = None

    def _on_idle(self) -> None:
        self._idle = None
        if not self._request_open and self._between_requests() and not self.transport.is_closing():
            self.transport.close()

    def _on_deadline(self) -> None:
        self._deadline = None
        if not self._request_open or self.transport.is_closing():
            return
        headers_in = self.cycle is not None and self.cycle.scope is self.scope
        if not headers_in:  # the app has not seen this request: answer here
            body = error_body("request_timeout", f"the request's headers did not all arrive within {self.read_timeout:g} s "
                              "(LLGD_READ_TIMEOUT); send the whole request at once", "")
            self.transport.write(b"HTTP/1.1 408 Request Timeout\r\ncontent-type: application/json\r\n"
                                 b"content-length: " + str(len(body)).encode() + b"\r\nconnection: close\r\n\r\n" + body)
            self.transport.close()
            return
        # the Gate answers 408 at this instant while it reads the body; close if nobody does
        self._deadline = self.loop.call_later(BACKSTOP_SECONDS, self._backstop)

    def _backstop(self) -> None:
        self._deadline = None
        if self._request_open and not self.transport.is_closing() and not (self.cycle and self.cycle.response_started):
            self.transport.close()
