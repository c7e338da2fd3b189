"""The HTTP API: ``create_app(settings)`` -> a FastAPI app serving one model bundle.

Routes: POST /grasp, GET / (the demo page), /healthz, /readyz, /metrics, /v1/model, /docs (see docs/service.md).
Startup does not block on the model: the bundle is loaded and warmed up on a thread while
the server already answers /healthz, and /readyz stays 503 until it is done (and again once
shutdown begins). Imports ``core`` and ``service`` only: never torch, ``model`` or ``export``.
"""

from __future__ import annotations

import asyncio
import secrets
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from functools import partial
from typing import Any, AsyncIterator

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from core.manifest import BundleError

from .admission import Admission
from .bodies import read_grasp_body
from .demo import mount_demo
from .engine import Answer, Engine
from .errors import STATUS, ApiError, error_body, not_ready
from .logs import LOG
from .metrics import Metrics
from .middleware import CLIENT_CLOSED, Gate
from .schemas import (ODE_DEFAULT_STEPS, SEED_LIMIT, ErrorBody, GraspAnswer, GraspFields, GraspJSON, GraspMultipart,
                      Health, Ready)
from .settings import Settings, load_settings

API_VERSION = "1"


class Service:
    """What the routes share: settings, metrics, the engine once loaded, and the phase."""

    def __init__(self, settings: Settings, bundle: Any = None) -> None:
        self.settings = settings
        self.metrics = Metrics()
        self.preloaded = bundle  # a Bundle already opened (tests share one); else loaded from bundle_dir
        self.engine: Engine | None = None
        self.manifest: Any = None
        self.precision: str | None = None  # float32 or int8, once the bundle is open
        self.phase = "starting"  # -> loading -> warming up -> ready, or failed
        self.error: str | None = None
        self.shutting_down = False
        self.admission: Admission | None = None
        self.executor: ThreadPoolExecutor | None = None

    @property
    def ready(self) -> bool:
        return self.phase == "ready" and not self.shutting_down

    def begin_shutdown(self) -> None:
        """Readiness turns 503 now; requests already accepted still finish."""
        self.shutting_down = True
        self.metrics.ready.set(0)

    def load(self) -> None:
        """Open the bundle, then warm it up with a real request; runs on its own thread."""
        import cv2

        from .runtime import open_served

        s = self.settings
        try:
            self.phase = "loading"
            cv2.setNumThreads(s.onnx_threads)  # OpenCV's resize pool shares the cores too
            if self.preloaded is not None:
                bundle, reason = self.preloaded, "a bundle opened by the caller"
            else:  # the precision by rule on this CPU, with int8's start-up check (core/precision.py)
                bundle, choice = open_served(s.bundle_dir, s.precision, s.device, s.onnx_threads)
                reason = choice.reason
            self.precision = bundle.precision
            LOG.info("precision", extra={"fields": {"precision": bundle.precision, "device": bundle.device,
                                                    "requested": s.precision, "reason": reason}})
            self.metrics.model.labels(bundle.manifest.name, bundle.manifest.version, bundle.precision, bundle.device).set(1)
            self.manifest = bundle.manifest
            engine = Engine(bundle, s.hypotheses, s.min_presence, s.max_pixels, s.text_cache_size)
            self.phase = "warming up"
            start = time.perf_counter()
            engine.warm_up(s.default_steps)
            self.engine = engine
            self.phase = "ready"
            self.metrics.ready.set(0 if self.shutting_down else 1)
            LOG.info("ready", extra={"fields": {
                "bundle": str(s.bundle_dir), "model": bundle.manifest.name, "version": bundle.manifest.version,
                "precision": bundle.precision, "device": bundle.device,
                "warm_up_ms": round((time.perf_counter() - start) * 1e3, 1), "onnx_threads": s.onnx_threads,
                "max_concurrency": s.max_concurrency, "max_queue": s.max_queue, "hypotheses": s.hypotheses}})
        except Exception as exc:  # the service stays up, not ready, and says why
            # A BundleError names the file; anything else (ONNX Runtime refusing a graph, or the
            # warm-up request failing in one) is said with the stage it happened in.
            stage = f"{self.phase} failed: {type(exc).__name__}: {exc}"
            self.error = str(exc) if isinstance(exc, BundleError) else stage
            self.phase = "failed"
            LOG.error("the model bundle could not be loaded; the service will not become ready",
                      exc_info=not isinstance(exc, BundleError),
                      extra={"fields": {"bundle": str(s.bundle_dir), "reason": self.error}})

    def require_ready(self, draining_ok: bool = False) -> Engine:
        """The engine, or 503 ``not_ready``. ``draining_ok``: for POST /grasp, which is still
        served while shutting down: during the drain a load balancer may send requests until
        it has seen /readyz turn 503, and after it the listener is closed."""
        if self.shutting_down and not draining_ok:
            raise not_ready("the service is shutting down; send the request to another replica")
        if self.phase == "failed":
            raise not_ready(f"the model bundle could not be loaded: {self.error}")
        if self.engine is None or self.phase != "ready":
            raise not_ready(f"the model is {self.phase}; retry after the Retry-After seconds")
        return self.engine


# --- OpenAPI: the two request bodies of POST /grasp and the error body --------------------

_ERRORS = {
    400: "invalid_image: the image will not decode, or is in a format not taken",
    401: "unauthorized: a missing or wrong API key",
    413: "payload_too_large or image_too_large",
    415: "unsupported_media_type: the body is neither multipart/form-data nor JSON",
    422: "invalid_field: a field is missing, malformed or out of range",
    500: "internal: a fault of the server (never the client's input)",
    503: "overloaded or not_ready (see Retry-After)",
}


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: {"model": ErrorBody, "description": _ERRORS[c]} for c in codes}


_GRASP_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {"schema": {"$ref": "#/components/schemas/GraspMultipart"},
                                    "encoding": {"image": {"contentType": "image/*, application/octet-stream"}}},
            "application/json": {"schema": {"$ref": "#/components/schemas/GraspJSON"}},
        },
    }
}


def _openapi(app: FastAPI, with_key: bool) -> dict[str, Any]:
    if app.openapi_schema:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in (GraspMultipart, GraspJSON):
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        schemas.update(schema.pop("$defs", {}))
        schemas[model.__name__] = schema
    if with_key:
        doc["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
        doc["security"] = [{"bearer": []}]
        for path in ("/healthz", "/readyz"):
            for op in doc["paths"].get(path, {}).values():
                op["security"] = []
    app.openapi_schema = doc
    return doc


# --- the app ---------------------------------------------------------------------------------


def create_app(settings: Settings | None = None, bundle: Any = None) -> FastAPI:
    """The app for ``settings`` (from the environment when None). ``bundle``: an already
    opened ``runtime.Bundle`` to serve instead of loading ``settings.bundle_dir``."""
    settings = settings or load_settings()
    svc = Service(settings, bundle)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        svc.executor = ThreadPoolExecutor(settings.max_concurrency, thread_name_prefix="llgd-infer")
        svc.admission = Admission(settings.max_concurrency, settings.max_queue, svc.metrics)
        threading.Thread(target=svc.load, name="llgd-load", daemon=True).start()
        try:
            yield
        finally:
            svc.begin_shutdown()
            svc.executor.shutdown(wait=True, cancel_futures=True)

    app = FastAPI(
        title="LLGD grasp service",
        version=API_VERSION,
        description="Language-driven grasp detection: POST an image and a prompt to /grasp, get grasp rectangles.",
        lifespan=lifespan,
        redoc_url=None,
        responses=_errors(401, 413, 500),
    )
    app.state.service = svc
    app.openapi = partial(_openapi, app, settings.api_key is not None)  # type: ignore[method-assign]
    key = settings.api_key.get_secret_value() if settings.api_key else None
    # Bodies held at once: enough for every request that may compute or wait, plus a few
    # being read; beyond it uploads are shed (see middleware.Gate).
    budget = (settings.max_concurrency + settings.max_queue + 4) * settings.max_upload_bytes
    app.add_middleware(Gate, max_body=settings.max_upload_bytes, body_budget=budget, api_key=key, metrics=svc.metrics)

    def answer_error(request: Request, code: str, message: str, headers: dict[str, str] | None = None) -> Response:
        state = request.scope.setdefault("state", {})
        state.setdefault("log", {})["error"] = code  # for the access log line
        body = error_body(code, message, state.get("request_id", ""))
        return Response(body, STATUS[code], headers=headers, media_type="application/json")

    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> Response:
        return answer_error(request, exc.code, exc.message, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> Response:
        parts = [f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors()]
        return answer_error(request, "invalid_field", "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        if exc.status_code == 404:
            return answer_error(request, "not_found", f"there is no route {request.scope['path'][:200]!r}; the routes are "
                                "POST /grasp, GET / (the demo page), /healthz, /readyz, /metrics, /v1/model and /docs")
        if exc.status_code == 405:
            return answer_error(request, "method_not_allowed", f"{request.method} is not allowed on "
                                f"{request.scope['path'][:200]}; use {(exc.headers or {}).get('Allow', 'another method')}",
                                exc.headers)
        code = "invalid_field" if exc.status_code < 500 else "internal"
        return answer_error(request, code, str(exc.detail))

    @app.get("/healthz", response_model=Health, tags=["operations"], summary="The process is alive")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", response_model=Ready, responses=_errors(503), tags=["operations"],
             summary="The bundle is loaded and warmed up, and the service is not shutting down")
    async def readyz() -> dict[str, Any]:
        svc.require_ready()
        return {"status": "ready", "model": {"name": svc.manifest.name, "version": svc.manifest.version, "precision": svc.precision}}

    @app.get("/metrics", tags=["operations"], summary="Prometheus metrics",
             responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}})
    async def metrics() -> Response:
        body, media_type = svc.metrics.render()
        return Response(body, media_type=media_type)

    @app.get("/v1/model", tags=["model"], responses=_errors(503), summary="The model bundle's public manifest")
    async def model_info() -> dict[str, Any]:
        if svc.manifest is None or svc.phase == "failed":  # a bundle that failed its warm-up is not described as served
            svc.require_ready()
        return svc.manifest.public() | {"precision": svc.precision}  # what is served: float32 or int8

    @app.post("/grasp", response_model=GraspAnswer, responses=_errors(400, 413, 415, 422, 503), tags=["grasp"],
              summary="Grasp rectangles for the object a prompt names", openapi_extra=_GRASP_BODY)
    async def grasp(request: Request) -> Response:
        state = request.scope["state"]
        engine = svc.require_ready(draining_ok=True)
        image, fields = read_grasp_body(request.headers.get("content-type"), await request.body())
        steps, seed = _defaults(fields, settings)
        state["log"].update(prompt_chars=len(fields.prompt), steps=steps, sampler=fields.sampler,
                            num_grasps=fields.num_grasps, seed=seed, image_bytes=len(image))
        assert svc.admission is not None and svc.executor is not None
        queued = time.perf_counter()
        async with svc.admission.slot() as waited:
            state["timings"]["queue"] = (time.perf_counter() - queued) * 1e3
            # gone while queued: do not compute for nobody (asked only after a wait: the
            # check costs a task switch, and a request admitted at once has just been read)
            if waited and await request.is_disconnected():
                state["log"]["error"] = "client_closed"
                return Response(status_code=CLIENT_CLOSED)
            run = partial(engine.run, image, fields.prompt, steps, fields.num_grasps, seed, fields.sampler)
            try:
                answer = await asyncio.get_running_loop().run_in_executor(svc.executor, run)
            except ApiError:
                raise
            except Exception:
                LOG.exception("inference failed", extra={"fields": {"request_id": state["request_id"]}})
                raise ApiError("internal", f"inference failed on the server (request id {state['request_id']}); "
                               "it has been logged. Try again, and report the request id if it keeps failing") from None
        state["timings"].update(answer.timings_ms)
        svc.metrics.observe_stages(state["timings"])
        total = (time.perf_counter() - state["start"]) * 1e3
        return JSONResponse(_answer_json(answer, fields, steps, seed, svc.manifest, svc.precision, total))

    mount_demo(app)  # GET / : the demo page (service/static), behind the API key like the rest
    return app


def _defaults(fields: GraspFields, settings: Settings) -> tuple[int, int]:
    """The steps and seed of a request: given, or the defaults (a fresh seed is drawn from
    the OS and returned, so the answer can be reproduced)."""
    steps = fields.steps or (settings.default_steps if fields.sampler == "consistency" else ODE_DEFAULT_STEPS)
    seed = fields.seed if fields.seed is not None else secrets.randbelow(SEED_LIMIT)
    return steps, seed


def _answer_json(a: Answer, fields: GraspFields, steps: int, seed: int, manifest: Any, precision: str | None,
                 total_ms: float) -> dict[str, Any]:
    grasps = [
        {"x": r.grasp.x, "y": r.grasp.y, "width": r.grasp.width, "height": r.grasp.height, "angle": r.grasp.angle,
         "corners": r.grasp.corners().tolist(), "score": r.score}
        for r in a.grasps
    ]
    return {
        "found": a.found,
        "presence": a.presence,
        "grasps": grasps,
        "image": {"width": a.image_size[0], "height": a.image_size[1]},
        "prompt": fields.prompt,
        "truncated": a.truncated,
        "steps": steps,
        "sampler": fields.sampler,
        "seed": seed,
        "model": {"name": manifest.name, "version": manifest.version, "precision": precision},
        "timing_ms": {**{k: a.timings_ms[k] for k in ("decode", "preprocess", "encode", "denoise")}, "total": total_ms},
    }
