"""Bounded work: at most ``concurrency`` requests computing and ``queue`` waiting; the next
one is refused at once (503 ``overloaded``), because a request that would wait behind a
full queue is better retried elsewhere than answered late.

All of it runs on the event loop thread, so the counters need no lock. The compute itself
runs on a thread pool of ``concurrency`` workers; holding a slot until the worker returns
keeps ``concurrency x LLGD_THREADS`` within the cores.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from typing import AsyncIterator

from .errors import overloaded
from .metrics import Metrics


class Admission:
    def __init__(self, concurrency: int, queue: int, metrics: Metrics) -> None:
        self.concurrency = concurrency
        self.queue = queue
        self.metrics = metrics
        self._slots = asyncio.Semaphore(concurrency)
        self.admitted = 0  # computing + waiting
        self.running = 0

    @asynccontextmanager
    async def slot(self) -> AsyncIterator[bool]:
        """A computing slot; yields whether the request had to wait for it."""
        if self.admitted >= self.concurrency + self.queue:
            self.metrics.shed.inc()
            raise overloaded(f"the service is at capacity ({self.concurrency} computing, {self.queue} waiting); "
                             "retry after the Retry-After seconds, or run more replicas")
        self.admitted += 1
        self._publish()
        try:
            waited = self._slots.locked()  # every slot taken: this request queues
            async with self._slots:
                self.running += 1
                self._publish()
                try:
                    yield waited
                finally:
                    self.running -= 1
        finally:
            self.admitted -= 1
            self._publish()

    def _publish(self) -> None:
        self.metrics.computing.set(self.running)
        self.metrics.queued.set(self.admitted - self.running)
