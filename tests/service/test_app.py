"""The API in process (FastAPI's TestClient) on a real tiny bundle: answers, reproducibility,
the frame of the rectangles, the error matrix, headers, metrics, the API key, OpenAPI."""

from __future__ import annotations

import asyncio
import base64
import json
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from core.grasp import Grasp
from core.sampler import default_time_points
from service.admission import Admission
from service.app import create_app
from service.engine import inside
from service.errors import ApiError
from service.imaging import decode, decode_scaled
from core.merge import merge_rects
from service.metrics import Metrics
from service.settings import Settings

PROMPT = "grasp the red mug by its handle"


def post(client, image: bytes, **fields):
    data = {k: str(v) for k, v in {"prompt": PROMPT, **fields}.items()}
    return client.post("/grasp", files={"image": ("photo.png", image, "image/png")}, data=data)


def post_json(client, image: bytes, **fields):
    return client.post("/grasp", json={"image": base64.b64encode(image).decode(), "prompt": PROMPT, **fields})


def without_timing(answer: dict) -> dict:
    return {k: v for k, v in answer.items() if k != "timing_ms"}


def assert_error(response, status: int, code: str) -> dict:
    assert response.status_code == status, response.text
    body = response.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message", "request_id"}
    assert body["error"]["code"] == code, body
    assert body["error"]["request_id"] == response.headers["x-request-id"]
    assert "server-timing" in response.headers
    assert 10 < len(body["error"]["message"]) < 600  # says what to change, never echoes a huge input
    return body["error"]


# --- answers -------------------------------------------------------------------------------


def test_multipart_answer_has_every_field(client, png, bundle):
    r = post(client, png, seed=7, num_grasps=3)
    assert r.status_code == 200, r.text
    a = r.json()
    assert set(a) == {"found", "presence", "grasps", "image", "prompt", "truncated", "steps", "sampler", "seed",
                      "model", "timing_ms"}
    assert a["found"] is True and 0.0 <= a["presence"] <= 1.0
    assert a["image"] == {"width": 96, "height": 64} and a["prompt"] == PROMPT and a["truncated"] is False
    assert (a["steps"], a["sampler"], a["seed"]) == (3, "consistency", 7)
    assert a["model"] == {"name": bundle.manifest.name, "version": bundle.manifest.version, "precision": "float32"}
    assert set(a["timing_ms"]) == {"decode", "preprocess", "encode", "denoise", "total"}
    assert all(v >= 0 for v in a["timing_ms"].values())
    assert a["timing_ms"]["total"] >= sum(a["timing_ms"][k] for k in ("decode", "preprocess", "encode", "denoise"))
    assert 1 <= len(a["grasps"]) <= 3
    scores = [g["score"] for g in a["grasps"]]
    assert scores == sorted(scores, reverse=True) and all(0 < s <= 1 for s in scores)
    for g in a["grasps"]:
        rect = Grasp(g["x"], g["y"], g["width"], g["height"], g["angle"])
        assert -90 < g["angle"] <= 90
        np.testing.assert_allclose(g["corners"], rect.corners(), atol=1e-9)
    timing = r.headers["server-timing"]
    for stage in ("queue", "decode", "preprocess", "encode", "denoise", "total"):
        assert f"{stage};dur=" in timing


def test_json_and_multipart_give_the_same_answer(client, png):
    a = post(client, png, seed=11, num_grasps=4).json()
    b = post_json(client, png, seed=11, num_grasps=4).json()
    assert without_timing(a) == without_timing(b)
    wrapped = base64.encodebytes(png).decode()  # with line breaks, as `base64` writes it
    c = client.post("/grasp", json={"image": "data:image/png;base64," + wrapped, "prompt": PROMPT, "seed": 11, "num_grasps": 4})
    assert without_timing(c.json()) == without_timing(a)


def test_the_same_seed_gives_the_same_answer_to_the_last_digit(client, png):
    first = post(client, png, seed=2**63 - 1, num_grasps=5).content
    again = post(client, png, seed=2**63 - 1, num_grasps=5).content
    strip = lambda raw: without_timing(json.loads(raw))  # noqa: E731
    assert strip(first) == strip(again)
    assert json.dumps(strip(first)) == json.dumps(strip(again))  # the same digits, not just close
    other = post(client, png, seed=12345, num_grasps=5).json()
    assert other["grasps"] != strip(first)["grasps"]


def test_a_missing_seed_is_drawn_returned_and_reproduces(client, png):
    a = post(client, png).json()
    assert isinstance(a["seed"], int) and 0 <= a["seed"] < 2**63
    b = post(client, png, seed=a["seed"]).json()
    assert without_timing(a) == without_timing(b)
    assert post(client, png).json()["seed"] != a["seed"]


@pytest.mark.parametrize("size", [(200, 50), (40, 160), (333, 217)])
def test_rectangles_are_in_the_original_non_square_frame(client, bundle, encoded, picture, size):
    width, height = size
    image = encoded(picture(width, height, seed=3))
    a = post(client, image, seed=5, num_grasps=8).json()
    assert a["image"] == {"width": width, "height": height}
    for g in a["grasps"]:
        assert 0 <= g["x"] <= width and 0 <= g["y"] <= height
    # the same computation through the library, by hand: the answer is it, in these pixels
    rgb = decode(image, 25_000_000)
    features = bundle.encode([rgb], [PROMPT]).consistency
    vectors = bundle.sample(features, "consistency", 3, np.random.default_rng(5), 8)
    expected = merge_rects(inside(bundle.rects_in_image(vectors, (width, height)), width, height), 8)
    got = [(g["x"], g["y"], g["width"], g["height"], g["angle"], g["score"]) for g in a["grasps"]]
    assert got == [(r.grasp.x, r.grasp.y, r.grasp.width, r.grasp.height, r.grasp.angle, r.score) for r in expected]


def test_a_photo_sized_jpeg_is_decoded_small_and_answered_in_its_own_pixels(client, bundle, encoded, picture):
    """640x480 decodes at 1/2, 1/4 or 1/8 (imaging.decode_scaled: 1/4 for the default model's
    128 pixels); the answer is that computation with every rectangle scaled back, in the
    640x480 frame."""
    image = encoded(cv2.resize(picture(160, 120, seed=3), (640, 480), interpolation=cv2.INTER_NEAREST), ".jpg")
    a = post(client, image, seed=5, num_grasps=8).json()
    assert a["image"] == {"width": 640, "height": 480}
    rgb, factor = decode_scaled(image, 25_000_000, lambda w, h: bundle.transform((w, h)).resized_size)
    assert factor > 1 and rgb.shape == (480 // factor, 640 // factor, 3)
    features = bundle.encode([rgb], [PROMPT]).consistency
    vectors = bundle.sample(features, "consistency", 3, np.random.default_rng(5), 8)
    rects = bundle.rects_in_image(vectors, (640 // factor, 480 // factor))
    rects[:, :4] *= factor
    expected = merge_rects(inside(rects, 640, 480), 8)
    got = [(g["x"], g["y"], g["width"], g["height"], g["angle"], g["score"]) for g in a["grasps"]]
    assert got == [(r.grasp.x, r.grasp.y, r.grasp.width, r.grasp.height, r.grasp.angle, r.score) for r in expected]


def test_below_min_presence_nothing_is_found(make_client, png):
    with make_client(min_presence=1.0) as c:
        a = post(c, png, seed=1, num_grasps=5).json()
    assert a["found"] is False and a["grasps"] == [] and 0 <= a["presence"] < 1.0


@pytest.mark.parametrize("steps", [1, 2, 3, 10, 20])
def test_every_step_count_runs_and_is_deterministic(client, png, steps):
    a = post(client, png, seed=3, steps=steps).json()
    assert a["steps"] == steps and a["grasps"]
    assert without_timing(post(client, png, seed=3, steps=steps).json()) == without_timing(a)


def test_step_counts_without_stored_time_points_use_the_default_rule(bundle):
    assert bundle.points(3) == bundle.manifest.time_points[3]  # stored: the tuned ones
    assert 10 not in bundle.manifest.time_points
    assert bundle.points(10) == default_time_points(10, bundle.schedule)


def test_the_ode_sampler(client, png):
    a = post(client, png, seed=3, sampler="ode").json()
    assert a["sampler"] == "ode" and a["steps"] == 100 and a["grasps"]
    b = post(client, png, seed=3, sampler="ode", steps=7).json()
    assert b["steps"] == 7 and without_timing(post(client, png, seed=3, sampler="ode", steps=7).json()) == without_timing(b)
    assert post(client, png, sampler="ode", steps=1000).status_code == 200


def test_a_long_prompt_is_cut_and_the_answer_says_so(client, png):
    long = " ".join(["grasp the small red mug by its curved handle"] * 20)[:1000]
    a = post(client, png, prompt=long).json()
    assert a["truncated"] is True and a["prompt"] == long.strip()


def test_odd_prompts_and_whitespace(client, png):
    a = post(client, png, prompt="  grasp the 🍵 cup\t\x01\x7f  ").json()
    assert a["prompt"] == "grasp the 🍵 cup\t\x01\x7f"
    assert post(client, png, prompt="x" * 1000).status_code == 200
    assert post(client, png, prompt="  " + "x" * 1000 + "  ").status_code == 200


@pytest.mark.parametrize("kind", ["jpeg", "webp", "bmp", "gif", "gray", "rgba", "16-bit", "1x1", "20000x10"])
def test_formats_and_odd_images_are_answered(client, encoded, picture, kind):
    import cv2

    image = picture(50, 30)
    data = {
        "jpeg": lambda: encoded(image, ".jpg"),
        "webp": lambda: encoded(image, ".webp"),
        "bmp": lambda: encoded(image, ".bmp"),
        "gif": lambda: encoded(image, ".gif"),
        "gray": lambda: encoded(image[:, :, 0], ".png"),
        "rgba": lambda: encoded(np.dstack([image, np.full(image.shape[:2], 90, np.uint8)]), ".png"),
        "16-bit": lambda: encoded(image.astype(np.uint16) * 257, ".png"),
        "1x1": lambda: encoded(image[:1, :1], ".png"),
        "20000x10": lambda: encoded(cv2.resize(image, (20_000, 10)), ".png"),
    }[kind]()
    r = client.post("/grasp", files={"image": ("x.jpg", data, "image/jpeg")}, data={"prompt": PROMPT})  # names lie
    assert r.status_code == 200, r.text
    expected = {"1x1": (1, 1), "20000x10": (20_000, 10)}.get(kind, (50, 30))
    assert (r.json()["image"]["width"], r.json()["image"]["height"]) == expected


# --- errors --------------------------------------------------------------------------------


def test_415_for_a_body_that_is_neither_multipart_nor_json(client, png):
    for headers in ({"content-type": "text/plain"}, {"content-type": "application/x-www-form-urlencoded"},
                    {"content-type": "image/png"}, {}):
        r = client.post("/grasp", content=png, headers=headers)
        err = assert_error(r, 415, "unsupported_media_type")
        assert "multipart/form-data" in err["message"] and "application/json" in err["message"]


JSON_CASES = [
    ({"image": None}, "image"),
    ({"prompt": None}, "prompt"),
    ({"prompt": ""}, "prompt"),
    ({"prompt": " \n\t "}, "prompt"),
    ({"prompt": "x" * 1001}, "prompt"),
    ({"prompt": "x" * 100_000}, "prompt"),
    ({"prompt": 5}, "prompt"),
    ({"prompt": "grasp \ud800 it"}, "prompt"),
    ({"steps": 0}, "steps"),
    ({"steps": -1}, "steps"),
    ({"steps": 21}, "steps"),
    ({"steps": 10**30}, "steps"),
    ({"steps": 2.5}, "steps"),
    ({"num_grasps": 1.5}, "num_grasps"),
    ({"seed": 7.25}, "seed"),
    ({"steps": "3"}, "steps"),
    ({"steps": True}, "steps"),
    ({"steps": 1001, "sampler": "ode"}, "steps"),
    ({"num_grasps": 0}, "num_grasps"),
    ({"num_grasps": 65}, "num_grasps"),
    ({"num_grasps": 10**9}, "num_grasps"),
    ({"seed": -1}, "seed"),
    ({"seed": 2**63}, "seed"),
    ({"seed": 2**64 + 1}, "seed"),
    ({"seed": 1e30}, "seed"),
    ({"sampler": "ddim"}, "sampler"),
    ({"colour": "red"}, "colour"),
    ({"image": 12}, "image"),
    ({"image": "not base64 at all!"}, "base64"),
]


@pytest.mark.parametrize("change,named", JSON_CASES)
def test_422_for_each_bad_json_field(client, png, change, named):
    body = {"image": base64.b64encode(png).decode(), "prompt": PROMPT, **change}
    body = {k: v for k, v in body.items() if v is not None}
    raw = json.dumps(body)  # ASCII with escapes: it can carry a lone surrogate, as JSON may
    err = assert_error(client.post("/grasp", content=raw, headers={"content-type": "application/json"}), 422, "invalid_field")
    assert named in err["message"]


@pytest.mark.parametrize(
    "raw",
    [b"{", b"[1, 2]", b'"just a string"', b"\xff\xfe not utf-8", b"{\"seed\": " + b"9" * 5000 + b"}", b"[" * 100_000],
)
def test_422_for_malformed_json(client, raw):
    assert_error(client.post("/grasp", content=raw, headers={"content-type": "application/json"}), 422, "invalid_field")


@pytest.mark.parametrize(
    "fields,named",
    [
        ({"steps": "3.5"}, "steps"),
        ({"seed": "7.25"}, "seed"),
        ({"steps": "three"}, "steps"),
        ({"steps": "1" * 500}, "steps"),
        ({"seed": "0" * 5000 + "1"}, "seed"),
        ({"seed": "-5"}, "seed"),
        ({"seed": str(2**64)}, "seed"),
        ({"num_grasps": "65"}, "num_grasps"),
        ({"sampler": "DDPM"}, "sampler"),
        ({"prompt": "   "}, "prompt"),
        ({"unknown": "1"}, "unknown"),
    ],
)
def test_422_for_each_bad_multipart_field(client, png, fields, named):
    err = assert_error(post(client, png, **fields), 422, "invalid_field")
    assert named in err["message"]


def test_422_for_missing_or_doubled_multipart_parts(client, png):
    err = assert_error(client.post("/grasp", data={"prompt": PROMPT}, files={"other": ("a", b"x")}), 422, "invalid_field")
    assert "image" in err["message"]
    err = assert_error(client.post("/grasp", files={"image": ("a.png", png, "image/png")}), 422, "invalid_field")
    assert "prompt" in err["message"]
    two = [("image", ("a.png", png, "image/png")), ("image", ("b.png", png, "image/png"))]
    err = assert_error(client.post("/grasp", files=two, data={"prompt": PROMPT}), 422, "invalid_field")
    assert "two images" in err["message"]
    err = assert_error(client.post("/grasp", files=[("image", ("a.png", png)), ("prompt", (None, "a")),
                                                    ("prompt", (None, "b"))]), 422, "invalid_field")
    assert "twice" in err["message"]


@pytest.mark.parametrize(
    "content_type,body",
    [
        ("multipart/form-data", b"--x\r\n"),  # no boundary parameter
        ("multipart/form-data; boundary=xyz", b"--xyz\r\nContent-Disposition: form-data; name=\"prompt\"\r\n\r\nhi"),
        ("multipart/form-data; boundary=xyz", b"garbage without any boundary"),
        ("multipart/form-data; boundary=xyz", b"--xyz\r\nContent-Disposition: form-data\r\n\r\nhi\r\n--xyz--\r\n"),
        ("multipart/form-data; boundary=xyz", b"--xyz\r\nno headers here\r\n--xyz--\r\n"),
    ],
)
def test_422_for_malformed_multipart(client, content_type, body):
    assert_error(client.post("/grasp", content=body, headers={"content-type": content_type}), 422, "invalid_field")


def test_400_for_images_that_will_not_decode(client, png):
    for data in (b"", b"\x00" * 1000, png[: len(png) // 2], b"II*\x00" + png):
        err = assert_error(post(client, data), 400, "invalid_image")
        assert "send a JPEG, PNG, WebP, BMP or GIF" in err["message"]
    base64_garbage = base64.b64encode(b"definitely not an image").decode()
    assert_error(client.post("/grasp", json={"image": base64_garbage, "prompt": PROMPT}), 400, "invalid_image")


def test_413_for_too_many_bytes_declared_or_streamed(make_client, encoded, picture):
    small = encoded(picture(16, 12))
    assert len(small) < 2000
    with make_client(max_upload_bytes=4096) as c:
        big = b"\x89PNG" + b"\x00" * 5000
        err = assert_error(post(c, big), 413, "payload_too_large")  # Content-Length is declared
        assert "4,096" in err["message"] and "LLGD_MAX_UPLOAD_BYTES" in err["message"]

        def chunks():  # no Content-Length: the body is counted as it arrives
            yield b'{"prompt": "x", "image": "'
            for _ in range(10):
                yield b"A" * 1000
            yield b'"}'

        r = c.post("/grasp", content=chunks(), headers={"content-type": "application/json"})
        assert "content-length" not in r.request.headers
        assert_error(r, 413, "payload_too_large")
        assert post(c, small).status_code == 200  # under the limit: answered


def test_413_for_too_many_pixels(make_client, encoded, picture):
    with make_client(max_pixels=1000) as c:
        err = assert_error(post(c, encoded(picture(50, 30))), 413, "image_too_large")
        assert "50x30" in err["message"]
        assert post(c, encoded(picture(40, 25))).status_code == 200


def test_404_and_405_use_the_error_body(client):
    assert_error(client.get("/nowhere"), 404, "not_found")
    err = assert_error(client.get("/grasp"), 405, "method_not_allowed")
    assert "POST" in err["message"]


# --- readiness -----------------------------------------------------------------------------


def test_503_not_ready_until_started(bundle, bundle_dir, png):
    app = create_app(Settings(bundle_dir=bundle_dir, threads=1), bundle=bundle)
    client = TestClient(app)  # no `with`: the lifespan (load + warm-up) has not run
    assert client.get("/healthz").json() == {"status": "ok"}
    err = assert_error(client.get("/readyz"), 503, "not_ready")
    assert client.get("/readyz").headers["retry-after"] == "5"
    assert "starting" in err["message"]
    assert_error(post(client, png), 503, "not_ready")
    with client:
        deadline = time.monotonic() + 60
        while client.get("/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert client.get("/readyz").json()["status"] == "ready"
        assert post(client, png).status_code == 200


def test_a_broken_bundle_never_becomes_ready_and_says_which_file(bundle_dir, tmp_path, png):
    broken = tmp_path / "bundle"
    broken.mkdir()
    for f in bundle_dir.iterdir():
        if f.name != "score.onnx":
            (broken / f.name).symlink_to(f)
    with TestClient(create_app(Settings(bundle_dir=broken, threads=1))) as client:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            message = client.get("/readyz").json()["error"]["message"]
            if "could not be loaded" in message:
                break
            time.sleep(0.02)
        assert "score.onnx is missing" in message
        assert_error(post(client, png), 503, "not_ready")
        assert client.get("/healthz").status_code == 200


# --- headers, metrics, model, OpenAPI --------------------------------------------------------


def test_request_ids_are_echoed_or_made(client, png):
    assert client.get("/healthz", headers={"X-Request-ID": "robot-7:42"}).headers["x-request-id"] == "robot-7:42"
    r = post(client, b"", seed=1)
    assert r.json()["error"]["request_id"] == r.headers["x-request-id"]
    for bad in ("has spaces", "x" * 129, "new\x7fline"):
        made = client.get("/healthz", headers={"X-Request-ID": bad}).headers["x-request-id"]
        assert made != bad and len(made) == 32
    a, b = client.get("/healthz").headers["x-request-id"], client.get("/healthz").headers["x-request-id"]
    assert a != b


@pytest.mark.parametrize("method,path", [("GET", "/healthz"), ("GET", "/readyz"), ("GET", "/metrics"), ("GET", "/v1/model"),
                                         ("GET", "/docs"), ("GET", "/openapi.json"), ("GET", "/missing"), ("POST", "/grasp"),
                                         ("DELETE", "/grasp")])
def test_every_answer_has_request_id_and_server_timing(client, method, path):
    r = client.request(method, path)
    assert r.headers["x-request-id"] and "total;dur=" in r.headers["server-timing"]


def test_metrics_content(make_client, png):
    with make_client() as c:
        assert post(c, png).status_code == 200
        post(c, b"junk")
        text = c.get("/metrics").text
    assert 'llgd_requests_total{route="/grasp",status="200"} 1.0' in text
    assert 'llgd_requests_total{route="/grasp",status="400"} 1.0' in text
    for stage in ("queue", "decode", "preprocess", "encode", "denoise"):
        assert f'llgd_stage_duration_seconds_count{{stage="{stage}"}} 1.0' in text
    assert 'llgd_request_duration_seconds_bucket{le="+Inf",route="/grasp"} 2.0' in text
    assert "llgd_requests_in_flight 1.0" in text  # this very request
    assert "llgd_requests_shed_total 0.0" in text and "llgd_ready 1.0" in text
    assert "llgd_inference_running 0.0" in text and "llgd_inference_queued 0.0" in text
    assert 'precision="float32"' in next(line for line in text.splitlines() if line.startswith("llgd_model_info{"))


def test_v1_model_is_the_public_manifest(client, bundle):
    info = client.get("/v1/model").json()
    assert info == json.loads(json.dumps(bundle.manifest.public() | {"precision": "float32"}))
    assert "files" not in info and info["name"] == bundle.manifest.name


def test_openapi_declares_both_bodies_and_the_error_body(client):
    doc = client.get("/openapi.json").json()
    op = doc["paths"]["/grasp"]["post"]
    content = op["requestBody"]["content"]
    assert set(content) == {"multipart/form-data", "application/json"}
    schemas = doc["components"]["schemas"]
    multipart = schemas[content["multipart/form-data"]["schema"]["$ref"].rsplit("/", 1)[1]]
    assert multipart["properties"]["image"]["format"] == "binary" and set(multipart["required"]) == {"image", "prompt"}
    assert set(schemas[content["application/json"]["schema"]["$ref"].rsplit("/", 1)[1]]["required"]) == {"image", "prompt"}
    for status in ("400", "401", "413", "415", "422", "500", "503"):
        assert op["responses"][status]["content"]["application/json"]["schema"]["$ref"].endswith("/ErrorBody")
    assert op["responses"]["200"]["content"]["application/json"]["schema"]["$ref"].endswith("/GraspAnswer")
    assert "ErrorDetail" in schemas and "invalid_field" in schemas["ErrorDetail"]["properties"]["code"]["enum"]
    assert client.get("/docs").status_code == 200 and "swagger" in client.get("/docs").text.lower()


# --- the API key ---------------------------------------------------------------------------


def test_the_api_key_guards_everything_but_the_probes(make_client, png):
    with make_client(api_key="k3y-for-tests") as c:
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        for method, path in [("GET", "/metrics"), ("GET", "/docs"), ("GET", "/openapi.json"), ("GET", "/v1/model"),
                             ("POST", "/grasp"), ("GET", "/missing")]:
            r = c.request(method, path)
            assert_error(r, 401, "unauthorized")
            assert r.headers["www-authenticate"] == "Bearer"
        for wrong in ("Bearer k3y-for-test", "Bearer k3y-for-tests2", "Basic k3y-for-tests", "k3y-for-tests", "Bearer "):
            assert post_headers(c, png, {"Authorization": wrong}).status_code == 401
        ok = {"Authorization": "Bearer k3y-for-tests"}
        assert post_headers(c, png, ok).status_code == 200
        assert post_headers(c, png, {"Authorization": "bearer k3y-for-tests"}).status_code == 200
        assert c.get("/metrics", headers=ok).status_code == 200
        doc = c.get("/openapi.json", headers=ok).json()
        assert doc["components"]["securitySchemes"]["bearer"]["scheme"] == "bearer"
        # refused before the body is read: a huge declared body gets 401, not 413
        r = c.post("/grasp", content=b"x" * 100, headers={"content-length": str(10**9), "content-type": "application/json"})
        assert r.status_code == 401


def post_headers(client, image: bytes, headers: dict[str, str]):
    return client.post("/grasp", files={"image": ("a.png", image, "image/png")}, data={"prompt": PROMPT}, headers=headers)


# --- admission -----------------------------------------------------------------------------


def test_admission_bounds_computing_and_waiting_and_sheds_at_once():
    async def scenario() -> None:
        metrics = Metrics()
        admission = Admission(concurrency=1, queue=1, metrics=metrics)
        release = asyncio.Event()
        entered = []

        async def request(name: str) -> None:
            async with admission.slot():
                entered.append(name)
                await release.wait()

        first = asyncio.create_task(request("first"))
        await asyncio.sleep(0)
        second = asyncio.create_task(request("second"))  # waits for the slot
        await asyncio.sleep(0)
        assert entered == ["first"] and (admission.admitted, admission.running) == (2, 1)
        with pytest.raises(ApiError) as err:
            async with admission.slot():
                pass
        assert err.value.code == "overloaded" and err.value.status == 503 and err.value.headers["Retry-After"] == "1"
        assert metrics.shed._value.get() == 1
        release.set()
        await asyncio.gather(first, second)
        assert entered == ["first", "second"] and admission.admitted == 0 and admission.running == 0
        async with admission.slot():  # free again
            pass

    asyncio.run(scenario())


@pytest.mark.parametrize("field", ["steps", "num_grasps", "seed"])
def test_integer_fields_take_what_their_schema_says(client, png, field):
    """JSON Schema's ``integer`` (the OpenAPI document's type for these fields) admits 3.0 and
    refuses 3.5: the service agrees, in JSON and in multipart form fields, and answers 3.0
    as 3."""
    jsonschema_rs = pytest.importorskip("jsonschema_rs", reason="schemathesis' validator, with the dev extra")

    doc = client.get("/openapi.json").json()
    schema = doc["components"]["schemas"]["GraspJSON"]["properties"][field]
    validator = jsonschema_rs.validator_for(schema)
    assert validator.is_valid(3.0) and validator.is_valid(3) and not validator.is_valid(3.5)
    image = base64.b64encode(png).decode()
    whole = client.post("/grasp", json={"image": image, "prompt": PROMPT, field: 3.0})
    assert whole.status_code == 200, whole.text
    answered = whole.json()
    assert (len(answered["grasps"]) <= 3) if field == "num_grasps" else (answered[field] == 3)
    assert client.post("/grasp", json={"image": image, "prompt": PROMPT, field: 3.5}).status_code == 422
    form = post(client, png, **{field: "3.0"})
    assert form.status_code == 200, form.text
    err = assert_error(post(client, png, **{field: "3.5"}), 422, "invalid_field")
    assert field in err["message"] and "whole number" in err["message"]
