"""One exception family: everything the client raises for a failed call is an ``LLGDError``.

- ``APIError``: the server answered with an error (4xx or 5xx); carries the HTTP status and
  the server's ``code``, ``message`` and ``request_id`` from its JSON error body.
- ``ConnectionFailed``: no connection could be made (after the retries).
- ``RequestTimeout``: connected, but no answer within the read timeout (never retried:
  the server may still be computing it).

Mistakes in the call itself (an image path that does not exist, an array of the wrong
shape) raise the usual ``TypeError``, ``ValueError`` or ``FileNotFoundError``.
"""

from __future__ import annotations


class LLGDError(Exception):
    """Base of the family. ``code`` is stable (the server's code, or ``connection_failed``
    / ``timeout``); ``request_id`` names the request in the server's logs."""

    def __init__(self, code: str, message: str, request_id: str | None = None) -> None:
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.request_id = request_id


class APIError(LLGDError):
    """The server refused or failed the request; ``status`` is the HTTP status."""

    def __init__(self, status: int, code: str, message: str, request_id: str | None = None,
                 retry_after: float | None = None) -> None:
        super().__init__(code, message, request_id)
        self.status = status
        self.retry_after = retry_after  # seconds the server asked to wait (503), else None

    def __str__(self) -> str:
        rid = f" (request id {self.request_id})" if self.request_id else ""
        return f"HTTP {self.status} {self.code}: {self.message}{rid}"


class ConnectionFailed(LLGDError):
    def __init__(self, message: str, request_id: str | None = None) -> None:
        super().__init__("connection_failed", message, request_id)


class RequestTimeout(LLGDError):
    def __init__(self, message: str, request_id: str | None = None) -> None:
        super().__init__("timeout", message, request_id)
