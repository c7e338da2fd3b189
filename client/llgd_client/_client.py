"""``GraspClient`` (blocking) and ``AsyncGraspClient`` (asyncio): one HTTP connection pool
each, closed by ``close()`` or by leaving a ``with`` / ``async with`` block.

Both share ``_Core``: the request they build, when to retry (see ``_retry``) and how an
answer becomes a result or an exception; only the sending and the waiting differ.
"""

from __future__ import annotations

import asyncio
import uuid
from typing import Any

import httpx

from . import _retry
from ._errors import APIError, ConnectionFailed, LLGDError, RequestTimeout
from ._images import ImageInput, encode_image
from ._results import GraspResult
from ._retry import RETRIED_EXCEPTIONS, RETRIED_STATUS, Retry, retry_after_s

__version__ = "0.1.0"

DEFAULT_URL = "http://localhost:8000"
DEFAULT_CONNECT_TIMEOUT_S = 5.0  # a service on the LAN answers a connect in milliseconds
# Reading the answer: a grasp at the default 3 steps takes tens of milliseconds; this leaves
# room for a queue and for sampler="ode" at many steps (pass a larger timeout for more).
DEFAULT_TIMEOUT_S = 30.0

Timeout = float | httpx.Timeout


class _Core:
    def __init__(self, base_url: str, api_key: str | None, timeout: Timeout, retries: int | Retry,
                 jpeg_quality: int | None) -> None:
        if jpeg_quality is not None and not 1 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 1-100, or None to send arrays losslessly; got {jpeg_quality}")
        self.base_url = base_url.rstrip("/")
        self.retry = Retry.of(retries)
        self.jpeg_quality = jpeg_quality
        self.timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout, connect=min(timeout, DEFAULT_CONNECT_TIMEOUT_S))
        self.headers = {"User-Agent": f"llgd-client/{__version__}", "Accept": "application/json"}
        if api_key:
            self.headers["Authorization"] = f"Bearer {api_key}"

    def grasp_form(self, prompt: str, steps: int | None, num_grasps: int, seed: int | None,
                   sampler: str | None) -> dict[str, str]:
        form = {"prompt": prompt, "num_grasps": str(num_grasps)}
        for name, value in (("steps", steps), ("seed", seed), ("sampler", sampler)):
            if value is not None:
                form[name] = str(value)
        return form

    def wait_before_retry(self, retry: int, response: httpx.Response | None) -> float | None:
        """Seconds to wait before retry number ``retry`` (0-based), or None to give up."""
        if retry >= self.retry.attempts:
            return None
        if response is not None:
            after = retry_after_s(response)
            if after is not None:
                return after if after <= self.retry.max_retry_after else None
        return self.retry.backoff_s(retry)

    def transport_error(self, exc: httpx.TransportError, request_id: str) -> LLGDError:
        where = f"{self.base_url}"
        if isinstance(exc, RETRIED_EXCEPTIONS):
            return ConnectionFailed(f"could not connect to {where} ({exc or type(exc).__name__}); is the service "
                                    "running there? (--url / LLGD_URL)", request_id)
        if isinstance(exc, httpx.TimeoutException):
            return RequestTimeout(f"no answer from {where} within the timeout ({type(exc).__name__}); "
                                  "pass a larger timeout for slow requests", request_id)
        return ConnectionFailed(f"the connection to {where} failed: {type(exc).__name__}: {exc}", request_id)

    @staticmethod
    def api_error(response: httpx.Response, request_id: str) -> APIError:
        code, message = f"http_{response.status_code}", response.text[:300].strip() or response.reason_phrase
        try:
            err = response.json()["error"]
            code, message = str(err["code"]), str(err["message"])
            request_id = str(err.get("request_id") or request_id)
        except (ValueError, KeyError, TypeError):
            pass  # not the service's error body (a proxy in between?): keep the status and text
        return APIError(response.status_code, code, message, response.headers.get("x-request-id", request_id),
                        retry_after_s(response))

    @staticmethod
    def result(response: httpx.Response, request_id: str) -> GraspResult:
        return GraspResult.from_json(response.json(), response.headers.get("x-request-id", request_id))


class GraspClient:
    """A blocking client of the LLGD service.

    >>> with GraspClient("http://localhost:8000", api_key=None) as client:
    ...     result = client.grasp("scene.png", "grasp the red mug by its handle")
    ...     result.best

    ``timeout``: seconds (connect capped at ``DEFAULT_CONNECT_TIMEOUT_S``) or an
    ``httpx.Timeout``. ``retries``: how many times to retry a refused connection or a 503,
    or a ``Retry``. ``jpeg_quality``: numpy arrays are sent losslessly (BMP while small,
    else PNG) unless this names a JPEG quality (1-100). ``transport``: an ``httpx``
    transport (tests)."""

    def __init__(self, base_url: str = DEFAULT_URL, api_key: str | None = None, timeout: Timeout = DEFAULT_TIMEOUT_S,
                 retries: int | Retry = _retry.DEFAULT_RETRIES, *, jpeg_quality: int | None = None,
                 transport: httpx.BaseTransport | None = None) -> None:
        self._core = _Core(base_url, api_key, timeout, retries, jpeg_quality)
        self._http = httpx.Client(base_url=self._core.base_url, headers=self._core.headers,
                                  timeout=self._core.timeout, transport=transport)

    def grasp(self, image: ImageInput, prompt: str, *, steps: int | None = None, num_grasps: int = 1,
              seed: int | None = None, sampler: str | None = None) -> GraspResult:
        """Grasp rectangles for what ``prompt`` names in ``image`` (a path, the bytes of an
        image file, or an RGB numpy array), best first."""
        name, data, media = encode_image(image, self._core.jpeg_quality)  # once, whatever the retries
        form = self._core.grasp_form(prompt, steps, num_grasps, seed, sampler)
        response, rid = self._send("POST", "/grasp", files={"image": (name, data, media)}, data=form)
        return self._core.result(response, rid)

    def health(self) -> bool:
        """True when the process answers ``/healthz``."""
        self._send("GET", "/healthz")
        return True

    def ready(self) -> bool:
        """True when the model is loaded and warmed up; False while it is not (a 503)."""
        try:
            self._send("GET", "/readyz", retry_503=False)
        except APIError as exc:
            if exc.status == RETRIED_STATUS:
                return False
            raise
        return True

    def model_info(self) -> dict[str, Any]:
        """The public part of the served bundle's manifest (``GET /v1/model``)."""
        response, _ = self._send("GET", "/v1/model")
        return response.json()

    def _send(self, method: str, path: str, *, retry_503: bool = True, **kwargs: Any) -> tuple[httpx.Response, str]:
        rid = uuid.uuid4().hex  # one id for all tries of this call, so the server's logs tie them together
        retry = 0
        while True:
            try:
                response = self._http.request(method, path, headers={"X-Request-ID": rid}, **kwargs)
            except RETRIED_EXCEPTIONS as exc:
                wait = self._core.wait_before_retry(retry, None)
                if wait is None:
                    raise self._core.transport_error(exc, rid) from exc
                _retry.sleep(wait)
                retry += 1
                continue
            except httpx.TransportError as exc:
                raise self._core.transport_error(exc, rid) from exc
            if response.status_code == RETRIED_STATUS and retry_503:
                wait = self._core.wait_before_retry(retry, response)
                if wait is not None:
                    _retry.sleep(wait)
                    retry += 1
                    continue
            if response.is_error:
                raise self._core.api_error(response, rid)
            return response, rid

    def close(self) -> None:
        self._http.close()

    @property
    def is_closed(self) -> bool:
        return self._http.is_closed

    def __enter__(self) -> "GraspClient":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class AsyncGraspClient:
    """The asyncio twin of ``GraspClient``: the same arguments, methods to ``await``."""

    def __init__(self, base_url: str = DEFAULT_URL, api_key: str | None = None, timeout: Timeout = DEFAULT_TIMEOUT_S,
                 retries: int | Retry = _retry.DEFAULT_RETRIES, *, jpeg_quality: int | None = None,
                 transport: httpx.AsyncBaseTransport | None = None) -> None:
        self._core = _Core(base_url, api_key, timeout, retries, jpeg_quality)
        self._http = httpx.AsyncClient(base_url=self._core.base_url, headers=self._core.headers,
                                       timeout=self._core.timeout, transport=transport)

    async def grasp(self, image: ImageInput, prompt: str, *, steps: int | None = None, num_grasps: int = 1,
                    seed: int | None = None, sampler: str | None = None) -> GraspResult:
        # Reading a file and encoding an array are blocking work: off the event loop.
        name, data, media = await asyncio.to_thread(encode_image, image, self._core.jpeg_quality)
        form = self._core.grasp_form(prompt, steps, num_grasps, seed, sampler)
        response, rid = await self._send("POST", "/grasp", files={"image": (name, data, media)}, data=form)
        return self._core.result(response, rid)

    async def health(self) -> bool:
        await self._send("GET", "/healthz")
        return True

    async def ready(self) -> bool:
        try:
            await self._send("GET", "/readyz", retry_503=False)
        except APIError as exc:
            if exc.status == RETRIED_STATUS:
                return False
            raise
        return True

    async def model_info(self) -> dict[str, Any]:
        response, _ = await self._send("GET", "/v1/model")
        return response.json()

    async def _send(self, method: str, path: str, *, retry_503: bool = True,
                    **kwargs: Any) -> tuple[httpx.Response, str]:
        rid = uuid.uuid4().hex
        retry = 0
        while True:
            try:
                response = await self._http.request(method, path, headers={"X-Request-ID": rid}, **kwargs)
            except RETRIED_EXCEPTIONS as exc:
                wait = self._core.wait_before_retry(retry, None)
                if wait is None:
                    raise self._core.transport_error(exc, rid) from exc
                await _retry.async_sleep(wait)
                retry += 1
                continue
            except httpx.TransportError as exc:
                raise self._core.transport_error(exc, rid) from exc
            if response.status_code == RETRIED_STATUS and retry_503:
                wait = self._core.wait_before_retry(retry, response)
                if wait is not None:
                    await _retry.async_sleep(wait)
                    retry += 1
                    continue
            if response.is_error:
                raise self._core.api_error(response, rid)
            return response, rid

    async def aclose(self) -> None:
        await self._http.aclose()

    @property
    def is_closed(self) -> bool:
        return self._http.is_closed

    async def __aenter__(self) -> "AsyncGraspClient":
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()
