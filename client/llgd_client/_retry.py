"""When to try a request again, and how long to wait first.

Retried: a connection that could not be made (``httpx.ConnectError``,
``httpx.ConnectTimeout``: nothing reached the server) and a 503 (the server is overloaded
or not ready yet and says so). Never a 4xx (the request itself is wrong), never another
5xx, never a read timeout (the server may still be computing it). The wait is the server's
``Retry-After`` when it sends one, else exponential backoff with jitter; both bounded.
"""

from __future__ import annotations

import asyncio
import random
import time
from dataclasses import dataclass
from email.utils import parsedate_to_datetime

import httpx

DEFAULT_RETRIES = 3  # tries after the first one
DEFAULT_BACKOFF_S = 0.25  # first backoff; doubled at each retry
MAX_BACKOFF_S = 4.0
MAX_RETRY_AFTER_S = 30.0  # a server asking for a longer wait gets an error at once instead

RETRIED_EXCEPTIONS = (httpx.ConnectError, httpx.ConnectTimeout)
RETRIED_STATUS = 503


@dataclass(frozen=True)
class Retry:
    """``attempts`` retries after the first try; backoff ``backoff * 2**n`` seconds capped at
    ``max_backoff`` (the wait is drawn between half of it and all of it, so clients that
    failed together do not come back together); a ``Retry-After`` up to ``max_retry_after``
    seconds is waited exactly."""

    attempts: int = DEFAULT_RETRIES
    backoff: float = DEFAULT_BACKOFF_S
    max_backoff: float = MAX_BACKOFF_S
    max_retry_after: float = MAX_RETRY_AFTER_S

    def __post_init__(self) -> None:
        if self.attempts < 0 or self.backoff < 0 or self.max_backoff < 0 or self.max_retry_after < 0:
            raise ValueError(f"retry settings must not be negative: {self}")

    def backoff_s(self, retry: int) -> float:
        """The wait before retry number ``retry`` (0-based) when the server named none."""
        full = min(self.max_backoff, self.backoff * 2.0**retry)
        return full / 2.0 + random.uniform(0.0, full / 2.0)

    @classmethod
    def of(cls, retries: "int | Retry") -> "Retry":
        return retries if isinstance(retries, Retry) else cls(attempts=int(retries))


def retry_after_s(response: httpx.Response) -> float | None:
    """``Retry-After`` in seconds: delta-seconds or an HTTP date; None when absent or unreadable."""
    value = response.headers.get("retry-after", "").strip()
    if not value:
        return None
    if value.isdigit():
        return float(value)
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    return max(0.0, when.timestamp() - time.time())


def sleep(seconds: float) -> None:
    """The synchronous wait (a module function so that tests can record the waits)."""
    time.sleep(seconds)


async def async_sleep(seconds: float) -> None:
    """The asyncio wait (likewise a module function, for the tests)."""
    await asyncio.sleep(seconds)
