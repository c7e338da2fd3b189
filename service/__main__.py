"""Serve the model bundle over HTTP: ``python -m service``.

Every setting comes from ``LLGD_*`` environment variables (docs/service.md); a wrong one
stops the start with one line naming it (exit status 2).

SIGTERM (or Ctrl-C): /readyz turns 503 at once, requests keep being served for
``LLGD_DRAIN_SECONDS`` so a load balancer can take this replica out, then the listener
closes, requests in flight finish (up to ``LLGD_GRACE_SECONDS``) and the process exits by
itself; uvicorn then re-raises the signal, so the status is 143 (or 0 when stopped
otherwise). A second signal skips the drain.
"""

from __future__ import annotations

import math
import signal
import sys
import threading
from types import FrameType

import uvicorn

from core.manifest import BundleError, load_manifest
from core.precision import choose

from .app import Service, create_app
from .logs import LOG, configure
from .runtime import DeviceError, providers
from .server import DeadlineProtocol
from .settings import SettingsError, available_cores, load_settings, unknown_variables


class GracefulServer(uvicorn.Server):
    """uvicorn's server with readiness turned off before it starts to stop."""

    def __init__(self, config: uvicorn.Config, service: Service, drain_seconds: float) -> None:
        super().__init__(config)
        self.service = service
        self.drain_seconds = drain_seconds
        self._drain: threading.Timer | None = None

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        first = not self.service.shutting_down
        self.service.begin_shutdown()  # before anything else: /readyz answers 503 from here on
        if first and self.drain_seconds > 0:
            LOG.info("shutting down: draining", extra={"fields": {"signal": signal.Signals(sig).name,
                                                                  "drain_seconds": self.drain_seconds}})
            self._drain = threading.Timer(self.drain_seconds, super().handle_exit, (sig, frame))
            self._drain.daemon = True
            self._drain.start()
            return
        if self._drain is not None:
            self._drain.cancel()
        super().handle_exit(sig, frame)


def main() -> int:
    try:
        settings = load_settings()
    except SettingsError as exc:
        print(f"llgd service: {exc}", file=sys.stderr)
        return 2
    if not settings.bundle_dir.is_dir():
        print(f"llgd service: invalid setting: LLGD_BUNDLE_DIR={str(settings.bundle_dir)!r}: no such folder; "
              "build the default bundle with `make bundle` or point LLGD_BUNDLE_DIR at one", file=sys.stderr)
        return 2
    try:  # LLGD_DEVICE=cuda without CUDA: refused here, in one line, not after the start
        import onnxruntime

        providers(settings.device, onnxruntime.get_available_providers())
    except DeviceError as exc:
        print(f"llgd service: {exc}", file=sys.stderr)
        return 2
    try:  # LLGD_PRECISION=int8 of a float32-only bundle: refused in one line too
        has_int8 = load_manifest(settings.bundle_dir, verify=False).int8 is not None
        choose(settings.precision, settings.device, frozenset(), "", has_int8)  # forced choices do not read the flags
    except BundleError:
        pass  # a broken bundle: the load says why (/readyz stays 503 with the reason)
    except ValueError as exc:
        print(f"llgd service: {exc}", file=sys.stderr)
        return 2
    configure(settings.log_level)
    for name in unknown_variables():
        LOG.warning("ignoring an environment variable that is no setting", extra={"fields": {"variable": name}})
    if settings.max_concurrency * settings.onnx_threads > available_cores():
        LOG.warning("LLGD_MAX_CONCURRENCY x LLGD_THREADS is more than the cores: requests will preempt each other "
                    "(set LLGD_THREADS=0 to share the cores out)", extra={"fields": {
                        "max_concurrency": settings.max_concurrency, "threads": settings.onnx_threads,
                        "cores": available_cores()}})
    app = create_app(settings)
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_config=None,  # logs.configure already routes uvicorn's loggers to JSON
        access_log=False,  # the Gate writes one richer line per request
        timeout_graceful_shutdown=math.ceil(settings.grace_seconds),
        # slow and idle clients (service/server.py); uvicorn's own keep-alive timer is the
        # idle time between two requests of a connection
        http=DeadlineProtocol.with_timeouts(settings.read_timeout, settings.idle_timeout),
        timeout_keep_alive=settings.idle_timeout,  # type: ignore[arg-type]  (uvicorn takes a float here)
        lifespan="on",
    )
    GracefulServer(config, app.state.service, settings.drain_seconds).run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
