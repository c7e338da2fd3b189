"""The error answer: one JSON shape and a stable ``code`` for each thing that can go wrong.

``{"error": {"code": "...", "message": "...", "request_id": "..."}}``; the message says
what to change. Raised as ``ApiError`` anywhere in a request, written by ``error_body``.
"""

from __future__ import annotations

import json

# code -> HTTP status. Clients branch on the code; docs/service.md's "Errors" table lists both.
STATUS = {
    "invalid_image": 400,
    "unauthorized": 401,
    "not_found": 404,
    "method_not_allowed": 405,
    "request_timeout": 408,
    "image_too_large": 413,
    "payload_too_large": 413,
    "unsupported_media_type": 415,
    "invalid_field": 422,
    "internal": 500,
    "overloaded": 503,
    "not_ready": 503,
}

# How long a client should wait before trying again after a 503 (seconds): one or two
# requests' worth of compute frees a slot; loading a bundle takes a few seconds.
RETRY_AFTER_OVERLOADED = 1
RETRY_AFTER_NOT_READY = 5


class ApiError(Exception):
    def __init__(self, code: str, message: str, headers: dict[str, str] | None = None) -> None:
        if code not in STATUS:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message
        self.status = STATUS[code]
        self.headers = dict(headers or {})


def overloaded(message: str) -> ApiError:
    return ApiError("overloaded", message, {"Retry-After": str(RETRY_AFTER_OVERLOADED)})


def not_ready(message: str) -> ApiError:
    return ApiError("not_ready", message, {"Retry-After": str(RETRY_AFTER_NOT_READY)})


def error_body(code: str, message: str, request_id: str) -> bytes:
    return json.dumps({"error": {"code": code, "message": message, "request_id": request_id}}).encode()
