"""Faults, provoked for real in a real ``python -m service`` process.

- A bundle with a missing, truncated or altered file, or a graph ONNX Runtime will not
  load, or one that fails its warm-up: the process stays up (``/healthz`` 200), never
  becomes ready, says which file and why on ``/readyz`` and in its log, and serves nothing
  from the bundle (``/grasp`` and ``/v1/model`` are 503 ``not_ready``).
- An inference error inside a request: the bundle's encoder graph is rewritten (and
  re-hashed in the manifest, so it loads) with a guard that is valid ONNX but fails at run
  time for prompts of more than ``GUARD_TOKENS`` tokens, an out-of-range Gather inside
  ONNX Runtime. Such a request gets a 500 ``internal`` with its request id and a log line
  with the traceback; the service goes on serving, with the same answers as before.
"""

from __future__ import annotations

import asyncio
import hashlib
import importlib.util
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Callable

import httpx
import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

pytestmark = pytest.mark.slow
GUARD_TOKENS = 12  # the warm-up prompts have 9 and 4 tokens (with [CLS] and [SEP])
LONG_PROMPT = "please grasp the small red ceramic mug on the left by its curved handle, gently"


def copy_bundle(source: Path, target: Path) -> Path:
    """A copy of the bundle to damage; the large text graph is linked, not copied."""
    target.mkdir(parents=True)
    for f in source.iterdir():
        if f.suffix == ".onnx" and f.stat().st_size > 10 * 1024 * 1024:
            (target / f.name).symlink_to(f.resolve())
        else:
            shutil.copy2(f, target / f.name)
    return target


def rehash(bundle: Path, name: str) -> None:
    """Record ``name``'s present bytes in the manifest, so that the bundle passes its checks."""
    path = bundle / "manifest.json"
    manifest = json.loads(path.read_text())
    manifest["files"][name] = hashlib.sha256((bundle / name).read_bytes()).hexdigest()
    path.write_text(json.dumps(manifest, indent=2))


def guard_encoder(bundle: Path, max_tokens: int) -> None:
    """Make encoder.onnx fail inside ONNX Runtime for more than ``max_tokens`` tokens: it
    gathers entry ``tokens - 1`` of a table of ``max_tokens`` zeros (in bounds, or an
    INVALID_ARGUMENT at run time) and adds it, 0, to ``presence``: answers within the bound
    are unchanged and the nodes cannot be pruned. (Not ``Gather(table, Range(tokens))``:
    ONNX Runtime's optimiser turns that into a Slice, which clamps instead of failing.)"""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    path = bundle / "encoder.onnx"
    model = onnx.load(str(path))
    graph = model.graph
    for node in graph.node:  # whatever produced "presence" now produces "presence_unguarded"
        node.output[:] = ["presence_unguarded" if o == "presence" else o for o in node.output]
        node.input[:] = ["presence_unguarded" if i == "presence" else i for i in node.input]
    graph.initializer.extend([
        numpy_helper.from_array(np.zeros(max_tokens, np.float32), "guard_table"),
        numpy_helper.from_array(np.array(1, np.int64), "guard_one"),
    ])
    graph.node.extend([
        helper.make_node("Shape", ["attention_mask"], ["guard_shape"]),
        helper.make_node("Gather", ["guard_shape", "guard_one"], ["guard_tokens"], axis=0),
        helper.make_node("Sub", ["guard_tokens", "guard_one"], ["guard_last"]),
        helper.make_node("Gather", ["guard_table", "guard_last"], ["guard_value"], axis=0),  # 0.0, or out of range
        helper.make_node("Add", ["presence_unguarded", "guard_value"], ["presence"]),
    ])
    assert TensorProto.FLOAT == graph.output[1].type.tensor_type.elem_type
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    rehash(bundle, "encoder.onnx")


# --- a bundle that cannot be served ----------------------------------------------------------


def missing(b: Path) -> None:
    (b / "consistency.onnx").unlink()


def truncated(b: Path) -> None:
    data = (b / "score.onnx").read_bytes()
    (b / "score.onnx").write_bytes(data[: len(data) // 2])


def altered(b: Path) -> None:
    data = bytearray((b / "encoder.onnx").read_bytes())
    data[len(data) // 2] ^= 0x01  # one bit
    (b / "encoder.onnx").write_bytes(bytes(data))


def altered_tokenizer(b: Path) -> None:
    text = (b / "tokenizer.json").read_text()
    (b / "tokenizer.json").write_text(text.replace('"[UNK]"', '"[UNKNOWN]"', 1))


def truncated_manifest(b: Path) -> None:
    text = (b / "manifest.json").read_text()
    (b / "manifest.json").write_text(text[: len(text) // 2])


def garbage_graph(b: Path) -> None:
    """Bytes that are no ONNX model, with a matching hash: they pass the check and fail to load."""
    (b / "score.onnx").write_bytes(b"this is not a protobuf" * 100)
    rehash(b, "score.onnx")


def fails_warm_up(b: Path) -> None:
    """A valid graph that fails on the warm-up's own prompt (more than 2 tokens)."""
    guard_encoder(b, 2)


FAULTS: list[tuple[Callable[[Path], None], tuple[str, ...]]] = [
    (missing, ("consistency.onnx", "missing")),
    (truncated, ("score.onnx", "sha256", "altered or truncated")),
    (altered, ("encoder.onnx", "sha256", "altered or truncated")),
    (altered_tokenizer, ("tokenizer.json", "sha256")),
    (truncated_manifest, ("manifest.json", "not valid JSON")),
    (garbage_graph, ("loading failed", "score.onnx", "INVALID_PROTOBUF")),
    (fails_warm_up, ("warming up failed", "Gather", "indices")),
]


@pytest.mark.parametrize("damage,says", FAULTS, ids=[f.__name__ for f, _ in FAULTS])
def test_a_damaged_bundle_never_becomes_ready_and_says_which_file_and_why(bundle_dir, tmp_path, png, damage, says):
    broken = copy_bundle(bundle_dir, tmp_path / "bundle")
    damage(broken)
    server = live.spawn(broken, tmp_path)
    try:
        live.wait_listening(server)
        seen, message = [], ""
        with httpx.Client(base_url=server.url, timeout=10) as c:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:  # loading runs on a thread; wait for its verdict
                r = c.get("/readyz")
                seen.append(r.status_code)
                message = r.json()["error"]["message"] if r.status_code == 503 else ""
                if "could not be loaded" in message:
                    break
                time.sleep(0.05)
            assert set(seen) == {503}, seen  # never ready, not even for a moment
            for word in says:
                assert word in message, (word, message)
            assert r.headers["retry-after"] == "5" and r.json()["error"]["code"] == "not_ready"
            assert c.get("/healthz").status_code == 200  # alive: an orchestrator sees why, not a crash loop
            grasp = c.post("/grasp", **live.multipart(png))
            assert grasp.status_code == 503 and grasp.json()["error"]["code"] == "not_ready"
            assert "could not be loaded" in grasp.json()["error"]["message"]
            model = c.get("/v1/model")
            assert model.status_code == 503 and model.json()["error"]["code"] == "not_ready"
            assert live.metric(c.get("/metrics").text, "llgd_ready") == 0
            time.sleep(0.3)
            assert c.get("/readyz").status_code == 503 and server.proc.poll() is None  # and it stays that way
        logged = [line for line in server.lines() if "could not be loaded" in line.get("msg", "")]
        assert len(logged) == 1 and all(word in logged[0]["reason"] for word in says), logged
    finally:
        code = live.stop(server)
    assert code in (0, 143, -15)  # a clean stop even so


# --- an inference error inside a request -----------------------------------------------------


def test_an_inference_error_is_a_500_with_the_request_id_and_the_service_goes_on(bundle_dir, tmp_path, png):
    guarded = copy_bundle(bundle_dir, tmp_path / "bundle")
    guard_encoder(guarded, GUARD_TOKENS)
    server = live.start(guarded, tmp_path)  # the warm-up's short prompts pass the guard
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            before = c.post("/grasp", **live.multipart(png, seed=3, num_grasps=3))
            assert before.status_code == 200, before.text

            r = c.post("/grasp", headers={"X-Request-ID": "fault-1"}, **live.multipart(png, prompt=LONG_PROMPT))
            assert r.status_code == 500, r.text
            error = r.json()["error"]
            assert error["code"] == "internal" and error["request_id"] == "fault-1" == r.headers["x-request-id"]
            assert "fault-1" in error["message"] and "Gather" not in error["message"]  # no internals to the client

            async def mixed() -> list[httpx.Response]:  # failures and answers side by side, under the limits
                async with httpx.AsyncClient(base_url=server.url, timeout=60) as ac:
                    calls = [ac.post("/grasp", **live.multipart(png, seed=3, num_grasps=3,
                                                             **({"prompt": LONG_PROMPT} if i % 2 else {})))
                             for i in range(12)]
                    return await asyncio.gather(*calls)

            statuses = [x.status_code for x in asyncio.run(mixed())]
            assert statuses == [200, 500] * 6, statuses

            after = c.post("/grasp", **live.multipart(png, seed=3, num_grasps=3))
            assert after.status_code == 200
            assert live.without_timing(after.json()) == live.without_timing(before.json())
            assert c.get("/readyz").status_code == 200
            metrics = c.get("/metrics").text
            assert 'llgd_requests_total{route="/grasp",status="500"} 7.0' in metrics
            assert live.metric(metrics, "llgd_inference_running") == 0 and live.metric(metrics, "llgd_inference_queued") == 0
        time.sleep(0.2)
        lines = server.lines()
        failed = [line for line in lines if line.get("msg") == "inference failed"]
        assert len(failed) == 7 and failed[0]["request_id"] == "fault-1"
        assert "Gather" in failed[0]["exception"] or "indices" in failed[0]["exception"], failed[0]  # the traceback, logged
        access = [line for line in lines if line.get("request_id") == "fault-1" and line.get("logger") == "llgd.access"]
        assert len(access) == 1 and access[0]["status"] == 500 and access[0]["error"] == "internal"
        assert LONG_PROMPT not in json.dumps(failed[0])  # the log has the fault, never the client's input
        assert server.proc.poll() is None
    finally:
        live.stop(server)
