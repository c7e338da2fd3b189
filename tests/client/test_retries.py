"""Retry and timeout logic with ``httpx.MockTransport``: which answers are retried, how long
the client waits (recorded, not slept), when it gives up, and the timeouts it sends."""

from __future__ import annotations

import asyncio
import email.utils
import time

import httpx
import pytest

import llgd_client
from llgd_client import (APIError, AsyncGraspClient, ConnectionFailed, GraspClient, RequestTimeout, Retry)
from llgd_client import _retry

PNG = b"\x89PNG\r\n\x1a\n" + b"\0" * 32  # never decoded: the transport answers
OK = {
    "found": True, "presence": 0.9, "image": {"width": 64, "height": 48}, "prompt": "grasp the mug",
    "truncated": False, "steps": 3, "sampler": "consistency", "seed": 7, "model": {"name": "m", "version": "1"},
    "timing_ms": {"decode": 1.0, "preprocess": 1.0, "encode": 5.0, "denoise": 1.0, "total": 9.0},
    "grasps": [{"x": 10, "y": 20, "width": 8, "height": 4, "angle": 0, "score": 1.0,
                "corners": [[6, 18], [14, 18], [14, 22], [6, 22]]}],
}


def error(status: int, code: str, **headers: str) -> httpx.Response:
    return httpx.Response(status, json={"error": {"code": code, "message": f"{code} says so", "request_id": "rid"}},
                          headers=headers)


class Script:
    """A transport handler that plays answers (responses or exceptions) in order and keeps the requests."""

    def __init__(self, *answers: httpx.Response | Exception) -> None:
        self.answers = list(answers)
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        answer = self.answers.pop(0)
        if isinstance(answer, Exception):
            raise answer
        return answer


@pytest.fixture
def waits(monkeypatch) -> list[float]:
    recorded: list[float] = []
    monkeypatch.setattr(_retry, "sleep", recorded.append)

    async def record(seconds: float) -> None:
        recorded.append(seconds)

    monkeypatch.setattr(_retry, "async_sleep", record)
    return recorded


def client(script: Script, **kwargs) -> GraspClient:
    return GraspClient("http://llgd.test", transport=httpx.MockTransport(script), **kwargs)


def test_a_503_is_retried_after_its_retry_after(waits):
    script = Script(error(503, "overloaded", **{"Retry-After": "2"}), httpx.Response(200, json=OK))
    with client(script) as c:
        r = c.grasp(PNG, "grasp the mug")
    assert r.found and r.best.x == 10 and waits == [2.0] and len(script.requests) == 2
    # One call, one request id, on every try.
    assert len({req.headers["x-request-id"] for req in script.requests}) == 1


def test_a_retry_after_date_is_honoured(waits):
    when = email.utils.formatdate(time.time() + 5, usegmt=True)
    script = Script(error(503, "not_ready", **{"Retry-After": when}), httpx.Response(200, json=OK))
    with client(script) as c:
        c.grasp(PNG, "grasp the mug")
    assert len(waits) == 1 and 3.0 < waits[0] <= 5.0


def test_without_retry_after_the_backoff_doubles_with_jitter(waits):
    script = Script(*[error(503, "overloaded")] * 3, httpx.Response(200, json=OK))
    with client(script, retries=Retry(attempts=3, backoff=0.5, max_backoff=1.5)) as c:
        c.grasp(PNG, "grasp the mug")
    full = [0.5, 1.0, 1.5]  # 0.5 * 2^n, capped
    assert len(waits) == 3 and all(f / 2 <= w <= f for w, f in zip(waits, full)), waits


def test_retries_are_bounded_then_the_503_is_raised(waits):
    script = Script(*[error(503, "overloaded", **{"Retry-After": "1"})] * 3)
    with client(script, retries=2) as c:
        with pytest.raises(APIError) as failed:
            c.grasp(PNG, "grasp the mug")
    assert (failed.value.status, failed.value.code, failed.value.retry_after) == (503, "overloaded", 1.0)
    assert len(script.requests) == 3 and waits == [1.0, 1.0]


def test_a_retry_after_beyond_the_bound_fails_at_once(waits):
    script = Script(error(503, "not_ready", **{"Retry-After": "120"}))
    with client(script, retries=Retry(max_retry_after=30)) as c:
        with pytest.raises(APIError) as failed:
            c.grasp(PNG, "grasp the mug")
    assert failed.value.retry_after == 120.0 and waits == [] and len(script.requests) == 1


@pytest.mark.parametrize("status,code", [(400, "invalid_image"), (401, "unauthorized"), (413, "payload_too_large"),
                                         (422, "invalid_field"), (429, "too_many"), (500, "internal")])
def test_4xx_and_other_5xx_are_never_retried(waits, status, code):
    script = Script(error(status, code, **{"Retry-After": "1"}), httpx.Response(200, json=OK))
    with client(script) as c:
        with pytest.raises(APIError) as failed:
            c.grasp(PNG, "grasp the mug")
    assert (failed.value.status, failed.value.code, failed.value.request_id) == (status, code, "rid")
    assert len(script.requests) == 1 and waits == []


def test_connection_errors_are_retried(waits):
    script = Script(httpx.ConnectError("refused"), httpx.ConnectTimeout("slow"), httpx.Response(200, json=OK))
    with client(script) as c:
        assert c.grasp(PNG, "grasp the mug").found
    assert len(script.requests) == 3 and len(waits) == 2


def test_connection_errors_give_up_after_the_retries(waits):
    script = Script(*[httpx.ConnectError("refused")] * 4)
    with client(script, retries=3) as c:
        with pytest.raises(ConnectionFailed) as failed:
            c.health()
    assert failed.value.code == "connection_failed" and len(script.requests) == 4 and len(waits) == 3


def test_a_read_timeout_is_not_retried(waits):
    script = Script(httpx.ReadTimeout("no answer"), httpx.Response(200, json=OK))
    with client(script) as c:
        with pytest.raises(RequestTimeout) as failed:
            c.grasp(PNG, "grasp the mug")
    assert failed.value.code == "timeout" and len(script.requests) == 1 and waits == []


def test_a_broken_connection_after_sending_is_not_retried(waits):
    script = Script(httpx.RemoteProtocolError("server disconnected"), httpx.Response(200, json=OK))
    with client(script) as c:
        with pytest.raises(ConnectionFailed):
            c.grasp(PNG, "grasp the mug")
    assert len(script.requests) == 1 and waits == []


def test_ready_does_not_wait_out_a_503(waits):
    script = Script(error(503, "not_ready", **{"Retry-After": "5"}))
    with client(script) as c:
        assert c.ready() is False
    assert waits == [] and len(script.requests) == 1


def test_an_error_that_is_not_the_services_keeps_status_and_text(waits):
    script = Script(httpx.Response(502, text="<html>Bad Gateway</html>"))
    with client(script) as c:
        with pytest.raises(APIError) as failed:
            c.model_info()
    assert (failed.value.status, failed.value.code) == (502, "http_502") and "Bad Gateway" in failed.value.message


def test_the_default_timeouts_are_named_and_sent(waits):
    script = Script(httpx.Response(200, json={"status": "ok"}), httpx.Response(200, json={"status": "ok"}))
    with client(script) as c:
        c.health()
    with client(script, timeout=2.0) as c:
        c.health()
    default, custom = (req.extensions["timeout"] for req in script.requests)
    assert default == {"connect": llgd_client.DEFAULT_CONNECT_TIMEOUT_S, "read": llgd_client.DEFAULT_TIMEOUT_S,
                       "write": llgd_client.DEFAULT_TIMEOUT_S, "pool": llgd_client.DEFAULT_TIMEOUT_S}
    assert custom == {"connect": 2.0, "read": 2.0, "write": 2.0, "pool": 2.0}


def test_the_request_carries_the_image_fields_and_key(waits):
    script = Script(httpx.Response(200, json=OK))
    with client(script, api_key="sekret") as c:
        c.grasp(PNG, "grasp the mug", steps=5, num_grasps=2, seed=11, sampler="ode")
    req = script.requests[0]
    body = req.read()
    assert req.headers["authorization"] == "Bearer sekret" and req.url.path == "/grasp"
    assert req.headers["content-type"].startswith("multipart/form-data")
    assert PNG in body
    for name, value in (("prompt", "grasp the mug"), ("steps", "5"), ("num_grasps", "2"), ("seed", "11"),
                        ("sampler", "ode")):
        assert f'name="{name}"\r\n\r\n{value}\r\n'.encode() in body


def test_the_async_client_retries_the_same_way(waits):
    script = Script(httpx.ConnectError("refused"), error(503, "overloaded", **{"Retry-After": "1"}),
                    httpx.Response(200, json=OK), error(422, "invalid_field"), httpx.ReadTimeout("slow"))

    async def main() -> None:
        async with AsyncGraspClient("http://llgd.test", transport=httpx.MockTransport(script)) as c:
            assert (await c.grasp(PNG, "grasp the mug")).found
            with pytest.raises(APIError):
                await c.grasp(PNG, "grasp the mug", steps=99)
            with pytest.raises(RequestTimeout):
                await c.grasp(PNG, "grasp the mug")

    asyncio.run(main())
    assert len(script.requests) == 5 and len(waits) == 2 and waits[1] == 1.0


def test_the_public_api_is_exactly_all():
    public = {n for n in dir(llgd_client) if not n.startswith("_")} - {"cli"}  # cli: the console script's module
    assert set(llgd_client.__all__) | {"__version__"} >= public, public - set(llgd_client.__all__)
    assert all(hasattr(llgd_client, n) for n in llgd_client.__all__)


def test_the_package_ships_py_typed():
    from importlib.resources import files

    assert files("llgd_client").joinpath("py.typed").is_file()
