"""Bad and odd input against a real ``python -m service`` process: every case is either a
clear 4xx with the documented code and a message that names what to change, or, for input
that is odd but valid, a correct answer (the same answer as the plain equivalent input).

test_app.py checks the error matrix in process, field by field; this file sends the whole
matrix over the wire to one server and then checks what it must not have cost: the server
is still ready, its resident memory stayed within a stated bound, and a seeded request
gives the same answer as before the matrix. It is one test on purpose, so that under
pytest-xdist the matrix and the checks after it run on the same server, in order.
"""

from __future__ import annotations

import base64
import importlib.util
import io
import json
import struct
import sys
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import httpx
import numpy as np
import pytest

_spec = importlib.util.spec_from_file_location("llgd_service_live", Path(__file__).with_name("live.py"))
live = sys.modules.setdefault("llgd_service_live", importlib.util.module_from_spec(_spec))
_spec.loader.exec_module(live)

pytestmark = pytest.mark.slow
PROMPT = live.PROMPT
LIMIT = 2 * 1024 * 1024  # LLGD_MAX_UPLOAD_BYTES of the server under test
# Resident memory may grow by this much over the whole matrix (allocator arenas, ONNX
# Runtime's buffers for new shapes, the largest decoded image); a leak of the bodies or
# images sent (tens of MiB in all) or a decoded 50,000 x 50,000 image would go far past it.
RSS_GROWTH_BOUND_MIB = 64


@dataclass
class Case:
    name: str
    send: Callable[[httpx.Client], httpx.Response]
    status: int  # 200: an answer, checked by ``check``; else the error's status
    code: str = ""  # the error code
    says: tuple[str, ...] = ()  # words the error message must hold (what to change)
    check: Callable[[dict], None] | None = None


def png_header(width: int, height: int) -> bytes:
    """A PNG signature and a valid IHDR claiming ``width x height``, then no pixels."""
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))


def zero_png(width: int, height: int) -> bytes:
    """A complete, valid RGB PNG of ``width x height`` black pixels: a few hundred KiB that
    would decode to width * height * 3 bytes (a decompression bomb at large sizes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    packer, row = zlib.compressobj(9), b"\x00" * (1 + 3 * width)  # filter byte + pixels
    idat = b"".join(packer.compress(row) for _ in range(height)) + packer.flush()
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def pillow(image: np.ndarray, fmt: str, mode: str | None = None) -> bytes:
    Image = pytest.importorskip("PIL.Image")  # installed with the train extra (matplotlib)
    out = io.BytesIO()
    picture = Image.fromarray(image)
    (picture.convert(mode) if mode else picture).save(out, fmt)
    return out.getvalue()


def post(c: httpx.Client, image: bytes | None = b"", filename: str = "photo.png", **fields) -> httpx.Response:
    return c.post("/grasp", **live.multipart(image, filename, **fields))


def post_json(c: httpx.Client, body: object, **headers: str) -> httpx.Response:
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    return c.post("/grasp", content=raw, headers={"content-type": "application/json", **headers})


def b64(data: bytes) -> str:
    return base64.b64encode(data).decode()


def cases(encoded, picture) -> list[Case]:
    rgb = picture(50, 30, seed=4)
    png = encoded(rgb)
    jpeg = encoded(rgb, ".jpg")
    gray = rgb[:, :, 1]
    seeded = dict(seed=21, num_grasps=3)

    def same_as(reference: bytes, **fields) -> Callable[[dict], None]:
        """The answer equals the one for ``reference`` (a plain PNG of the same pixels)."""
        holder: dict[str, dict] = {}

        def check(answer: dict) -> None:
            expected = holder["expected"]
            assert live.without_timing(answer) == expected, (answer, expected)

        check.reference = (reference, fields)  # type: ignore[attr-defined]
        check.holder = holder  # type: ignore[attr-defined]
        return check

    def sized(width: int, height: int) -> Callable[[dict], None]:
        def check(answer: dict) -> None:
            assert answer["image"] == {"width": width, "height": height}
            assert 0.0 <= answer["presence"] <= 1.0 and answer["grasps"]
            for g in answer["grasps"]:
                assert 0 <= g["x"] <= width and 0 <= g["y"] <= height and g["width"] > 0 and 0 < g["score"] <= 1

        return check

    odd_prompt = "  grasp the \U0001f375 cup\x00\x07\x1b  "

    def trimmed(answer: dict) -> None:
        sized(50, 30)(answer)
        assert answer["prompt"] == odd_prompt.strip()

    random_bytes = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    tiff = encoded(rgb, ".tiff")
    ppm = encoded(rgb, ".ppm")
    damaged = bytearray(png)
    at = damaged.find(b"IDAT")
    damaged[at + 20 : at + 40] = bytes(20)  # the zlib stream no longer checks out
    wide = encoded(cv2.resize(rgb, (20_000, 10), interpolation=cv2.INTER_AREA))
    two_images = [("image", ("a.png", png, "image/png")), ("image", ("b.png", png, "image/png"))]
    boundary = "b" * 200

    def many_parts(c: httpx.Client) -> httpx.Response:
        body = b"".join(b"--x\r\nContent-Disposition: form-data; name=\"f%d\"\r\n\r\nv\r\n" % i for i in range(100))
        return c.post("/grasp", content=body + b"--x--\r\n", headers={"content-type": "multipart/form-data; boundary=x"})

    def long_boundary(c: httpx.Client) -> httpx.Response:
        body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"a.png\"\r\n\r\n").encode()
        body += png + f"\r\n--{boundary}\r\nContent-Disposition: form-data; name=\"prompt\"\r\n\r\n{PROMPT}\r\n".encode()
        body += f"--{boundary}\r\nContent-Disposition: form-data; name=\"seed\"\r\n\r\n21\r\n".encode()
        body += f"--{boundary}\r\nContent-Disposition: form-data; name=\"num_grasps\"\r\n\r\n3\r\n--{boundary}--\r\n".encode()
        return c.post("/grasp", content=body, headers={"content-type": f"multipart/form-data; boundary={boundary}"})

    def chunked_over(c: httpx.Client) -> httpx.Response:
        def body():
            yield b'{"prompt": "x", "image": "'
            for _ in range(LIMIT // 65536 + 4):
                yield b"A" * 65536
            yield b'"}'

        return c.post("/grasp", content=body(), headers={"content-type": "application/json"})

    return [
        # --- images -------------------------------------------------------------------------
        Case("zero bytes", lambda c: post(c, b""), 400, "invalid_image", ("empty",)),
        Case("random bytes", lambda c: post(c, random_bytes), 400, "invalid_image", ("format",)),
        Case("truncated JPEG", lambda c: post(c, jpeg[: len(jpeg) // 2]), 400, "invalid_image", ("truncated",)),
        Case("JPEG without its end marker", lambda c: post(c, jpeg[:-2]), 400, "invalid_image", ("truncated",)),
        Case("PNG whose IDAT is damaged", lambda c: post(c, bytes(damaged)), 400, "invalid_image", ("PNG",)),
        Case("PNG header claiming 50,000 x 50,000", lambda c: post(c, png_header(50_000, 50_000)), 413,
             "image_too_large", ("50000x50000", "LLGD_MAX_PIXELS")),
        Case("TIFF", lambda c: post(c, tiff), 400, "invalid_image", ("TIFF", "JPEG, PNG")),
        Case("PPM", lambda c: post(c, ppm), 400, "invalid_image", ("format",)),
        Case("PNG", lambda c: post(c, png, **seeded), 200, check=sized(50, 30)),
        Case("JPEG", lambda c: post(c, jpeg), 200, check=sized(50, 30)),
        Case("WebP", lambda c: post(c, encoded(rgb, ".webp")), 200, check=sized(50, 30)),
        Case("BMP (the same pixels as the PNG)", lambda c: post(c, encoded(rgb, ".bmp"), **seeded), 200,
             check=same_as(png, **seeded)),
        Case("GIF", lambda c: post(c, encoded(rgb, ".gif")), 200, check=sized(50, 30)),
        Case("grayscale PNG", lambda c: post(c, encoded(gray), **seeded), 200,
             check=same_as(encoded(np.dstack([gray] * 3)), **seeded)),
        Case("RGBA PNG", lambda c: post(c, encoded(np.dstack([rgb, np.full(gray.shape, 77, np.uint8)])), **seeded),
             200, check=same_as(png, **seeded)),
        Case("16-bit PNG", lambda c: post(c, encoded(rgb.astype(np.uint16) * 257), **seeded), 200,
             check=same_as(png, **seeded)),
        Case("CMYK JPEG", lambda c: post(c, pillow(rgb, "JPEG", "CMYK")), 200, check=sized(50, 30)),
        Case("1 x 1", lambda c: post(c, encoded(rgb[:1, :1])), 200, check=sized(1, 1)),
        Case("20,000 x 10", lambda c: post(c, wide), 200, check=sized(20_000, 10)),
        Case("a lying file name and type", lambda c: c.post("/grasp", files={"image": ("../../etc/passwd", png, "text/plain")},
             data={"prompt": PROMPT, "seed": "21", "num_grasps": "3"}), 200, check=same_as(png, **seeded)),
        # --- fields -------------------------------------------------------------------------
        Case("no image", lambda c: c.post("/grasp", data={"prompt": PROMPT}), 415, "unsupported_media_type",
             ("multipart/form-data",)),  # httpx sends a form without files urlencoded
        Case("no image part, a file part misnamed", lambda c: c.post("/grasp", data={"prompt": PROMPT},
             files={"photo": ("a.png", png)}), 422, "invalid_field", ("unknown field 'photo'", "named 'image'")),
        Case("no image part", lambda c: c.post("/grasp", files={"prompt": (None, PROMPT)}), 422, "invalid_field",
             ("image is required",)),
        Case("no prompt", lambda c: c.post("/grasp", files={"image": ("a.png", png)}), 422, "invalid_field",
             ("prompt is required",)),
        Case("two images", lambda c: c.post("/grasp", files=two_images, data={"prompt": PROMPT}), 422, "invalid_field",
             ("two images",)),
        Case("empty prompt", lambda c: post(c, png, prompt=""), 422, "invalid_field", ("prompt", "1-1000")),
        Case("whitespace prompt", lambda c: post(c, png, prompt=" \t\n "), 422, "invalid_field", ("prompt", "1-1000")),
        Case("prompt of 100,000 characters", lambda c: post(c, png, prompt="x" * 100_000), 422, "invalid_field",
             ("prompt", "1-1000")),
        Case("control characters and emoji", lambda c: post(c, png, prompt=odd_prompt), 200, check=trimmed),
        Case("steps 0", lambda c: post(c, png, steps=0), 422, "invalid_field", ("steps", "1-20")),
        Case("steps negative", lambda c: post(c, png, steps=-3), 422, "invalid_field", ("steps",)),
        Case("steps huge", lambda c: post(c, png, steps=10**30), 422, "invalid_field", ("steps",)),
        Case("steps a float", lambda c: post(c, png, steps="2.5"), 422, "invalid_field", ("steps", "integer")),
        Case("steps a string", lambda c: post(c, png, steps="three"), 422, "invalid_field", ("steps", "integer")),
        Case("steps 21 for consistency", lambda c: post(c, png, steps=21), 422, "invalid_field", ("steps", "1-20")),
        Case("num_grasps huge", lambda c: post(c, png, num_grasps=10**9), 422, "invalid_field", ("num_grasps", "1-64")),
        Case("seed negative", lambda c: post(c, png, seed=-1), 422, "invalid_field", ("seed", "2^63")),
        Case("seed 2^63", lambda c: post(c, png, seed=2**63), 422, "invalid_field", ("seed",)),
        Case("seed beyond 64 bits", lambda c: post(c, png, seed=2**64 + 5), 422, "invalid_field", ("seed",)),
        Case("seed 2^63 - 1", lambda c: post(c, png, seed=2**63 - 1), 200, check=sized(50, 30)),
        Case("unknown sampler", lambda c: post(c, png, sampler="ddim"), 422, "invalid_field", ("sampler", "consistency")),
        Case("unknown field", lambda c: post(c, png, colour="red"), 422, "invalid_field", ("colour",)),
        Case("JSON steps 3.5", lambda c: post_json(c, {"image": b64(png), "prompt": PROMPT, "steps": 3.5}), 422,
             "invalid_field", ("steps",)),
        Case("JSON steps \"3\"", lambda c: post_json(c, {"image": b64(png), "prompt": PROMPT, "steps": "3"}), 422,
             "invalid_field", ("steps",)),
        Case("JSON seed true", lambda c: post_json(c, {"image": b64(png), "prompt": PROMPT, "seed": True}), 422,
             "invalid_field", ("seed",)),
        Case("JSON seed of 5,000 digits", lambda c: post_json(c, b'{"prompt": "x", "image": "", "seed": ' + b"9" * 5000 + b"}"),
             422, "invalid_field", ("JSON",)),
        Case("JSON prompt null", lambda c: post_json(c, {"image": b64(png), "prompt": None}), 422, "invalid_field",
             ("prompt",)),
        # --- bodies -------------------------------------------------------------------------
        Case("over the limit, Content-Length", lambda c: post(c, b"\x89PNG" + bytes(LIMIT + 1000)), 413,
             "payload_too_large", ("2,097,152", "LLGD_MAX_UPLOAD_BYTES")),
        Case("over the limit, chunked", chunked_over, 413, "payload_too_large", ("LLGD_MAX_UPLOAD_BYTES",)),
        Case("text/plain", lambda c: c.post("/grasp", content=png, headers={"content-type": "text/plain"}), 415,
             "unsupported_media_type", ("multipart/form-data", "application/json")),
        Case("urlencoded form", lambda c: c.post("/grasp", data={"prompt": PROMPT}), 415, "unsupported_media_type",
             ("multipart/form-data",)),
        Case("no Content-Type", lambda c: c.post("/grasp", content=png), 415, "unsupported_media_type", ("none",)),
        Case("multipart without a boundary", lambda c: c.post("/grasp", content=b"--x\r\n\r\n",
             headers={"content-type": "multipart/form-data"}), 422, "invalid_field", ("boundary",)),
        Case("multipart without its closing boundary", lambda c: c.post(
             "/grasp", content=b"--x\r\nContent-Disposition: form-data; name=\"prompt\"\r\n\r\nhi",
             headers={"content-type": "multipart/form-data; boundary=x"}), 422, "invalid_field", ("multipart",)),
        Case("multipart of 100 parts", many_parts, 422, "invalid_field", ("parts",)),
        Case("multipart with a 200-character boundary", long_boundary, 200, check=same_as(png, **seeded)),
        Case("malformed JSON", lambda c: post_json(c, b'{"image": "abc", "prompt": '), 422, "invalid_field", ("JSON",)),
        Case("JSON array", lambda c: post_json(c, [1, 2]), 422, "invalid_field", ("object",)),
        Case("JSON nested 100,000 deep", lambda c: post_json(c, b"[" * 100_000), 422, "invalid_field", ("JSON",)),
        Case("invalid base64", lambda c: post_json(c, {"image": "not*base64!", "prompt": PROMPT}), 422, "invalid_field",
             ("base64",)),
        Case("base64 of no image", lambda c: post_json(c, {"image": b64(b"hello world"), "prompt": PROMPT}), 400,
             "invalid_image", ("format",)),
        Case("base64 data: URL with line breaks", lambda c: post_json(c, {
             "image": "data:image/png;base64," + base64.encodebytes(png).decode(), "prompt": PROMPT, **seeded}), 200,
             check=same_as(png, **seeded)),
        Case("JSON in UTF-16", lambda c: post_json(c, json.dumps({"image": b64(png), "prompt": PROMPT, **seeded}).encode("utf-16")),
             200, check=same_as(png, **seeded)),
    ]


def test_the_bad_input_matrix_leaves_the_service_ready_bounded_and_unchanged(bundle_dir, tmp_path, encoded, picture):
    server = live.start(bundle_dir, tmp_path, LLGD_MAX_UPLOAD_BYTES=str(LIMIT))
    probe = encoded(picture(96, 64, seed=9))
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            for _ in range(3):  # the first requests allocate ONNX Runtime's buffers: not a leak
                assert post(c, probe, seed=5).status_code == 200
            before = post(c, probe, seed=5, num_grasps=4).json()
            rss_before = server.rss_kib()

            matrix = cases(encoded, picture)
            failures, statuses = [], {}
            for case in matrix:
                reference = getattr(case.check, "reference", None)
                if reference:
                    image, fields = reference
                    r = post(c, image, **fields)
                    assert r.status_code == 200, r.text
                    case.check.holder["expected"] = live.without_timing(r.json())  # type: ignore[union-attr]
                try:
                    r = case.send(c)
                    statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
                    assert r.status_code == case.status, f"status {r.status_code}: {r.text[:300]}"
                    assert r.headers["x-request-id"] and "total;dur=" in r.headers["server-timing"]
                    if case.status == 200:
                        case.check(r.json())  # type: ignore[misc]
                    else:
                        error = r.json()["error"]
                        assert error["code"] == case.code, error
                        assert error["request_id"] == r.headers["x-request-id"]
                        assert 10 < len(error["message"]) < 600, error  # says what to change, echoes nothing huge
                        for word in case.says:
                            assert word in error["message"], (word, error["message"])
                        if r.status_code == 413 and case.code == "payload_too_large":
                            assert r.headers["connection"] == "close"  # not drained
                except Exception as exc:  # every case runs; all failures are reported together
                    failures.append(f"{case.name}: {type(exc).__name__}: {exc}"[:800])
            assert len(matrix) >= 30
            assert not failures, "\n".join(failures)

            assert c.get("/readyz").status_code == 200
            rss_after = server.rss_kib()
            after = post(c, probe, seed=5, num_grasps=4).json()
            assert live.without_timing(after) == live.without_timing(before)
            metrics = c.get("/metrics").text
            assert live.metric(metrics, "llgd_inference_running") == 0 and live.metric(metrics, "llgd_inference_queued") == 0
        growth_mib = (rss_after - rss_before) / 1024
        print(f"\n{len(matrix)} cases; statuses {dict(sorted(statuses.items()))}; "
              f"RSS {rss_before / 1024:.0f} -> {rss_after / 1024:.0f} MiB ({growth_mib:+.1f} MiB)")
        assert growth_mib < RSS_GROWTH_BOUND_MIB
        assert not [line for line in server.access() if line["status"] >= 500 and line["route"] != "/readyz"]
        assert server.proc.poll() is None
    finally:
        live.stop(server)


def test_a_decompression_bomb_is_refused_before_it_is_decoded(bundle_dir, tmp_path):
    """A real, complete PNG of 6,000 x 5,000 black pixels (30 MP, over the default 25 MP
    limit): ~90 KiB on the wire, 90 MB decoded. It is refused from its header, so the
    server's peak resident memory does not move by anything like the decoded size."""
    bomb = zero_png(6000, 5000)
    assert len(bomb) < 200_000
    server = live.start(bundle_dir, tmp_path)
    try:
        with httpx.Client(base_url=server.url, timeout=60) as c:
            peak_before = server.peak_rss_kib()
            for _ in range(5):
                r = post(c, bomb)
                assert r.status_code == 413 and r.json()["error"]["code"] == "image_too_large", r.text
                assert "6000x5000" in r.json()["error"]["message"]
            data_url = {"image": b64(bomb), "prompt": PROMPT}
            assert post_json(c, data_url).status_code == 413
            peak_after = server.peak_rss_kib()
            assert c.get("/readyz").status_code == 200
        assert (peak_after - peak_before) / 1024 < 40, (peak_before, peak_after)  # 90 MB decoded would show
    finally:
        live.stop(server)

