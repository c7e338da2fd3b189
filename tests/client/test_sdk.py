"""The SDK against a real uvicorn process serving the committed default model."""

from __future__ import annotations

import asyncio
import re

import numpy as np
import pytest

from core.grasp import Grasp as CoreGrasp
from llgd_client import (APIError, AsyncGraspClient, ConnectionFailed, Grasp, GraspClient, GraspResult, LLGDError,
                         Retry)

SEED = 3


def test_path_bytes_and_rgb_array_give_the_same_answer(server, scene):
    with GraspClient(server) as client:
        from_path = client.grasp(scene.path, scene.prompt, seed=SEED, num_grasps=3)
        from_bytes = client.grasp(scene.path.read_bytes(), scene.prompt, seed=SEED, num_grasps=3)
        from_array = client.grasp(scene.image, scene.prompt, seed=SEED, num_grasps=3)
        swapped = client.grasp(np.ascontiguousarray(scene.image[:, :, ::-1]), scene.prompt, seed=SEED, num_grasps=3)
    assert from_path.grasps == from_bytes.grasps == from_array.grasps
    assert from_path.presence == from_array.presence
    # Arrays are RGB: the same pixels in BGR order are another picture to the model.
    assert (swapped.presence, swapped.grasps) != (from_array.presence, from_array.grasps)


def test_a_large_array_goes_losslessly_and_gives_its_files_answer(server, scene, tmp_path):
    import cv2

    big = np.ascontiguousarray(np.repeat(np.repeat(scene.image, 6, axis=0), 6, axis=1))  # 1344 px: sent as PNG
    path = tmp_path / "big.png"
    assert cv2.imwrite(str(path), cv2.cvtColor(big, cv2.COLOR_RGB2BGR))
    with GraspClient(server) as client:
        from_array = client.grasp(big, scene.prompt, seed=SEED)
        from_file = client.grasp(path, scene.prompt, seed=SEED)
    assert from_array.image_size == (1344, 1344) and from_array.grasps == from_file.grasps


def test_the_result_is_typed_and_consistent(server, scene):
    with GraspClient(server) as client:
        r = client.grasp(scene.path, scene.prompt, steps=1, seed=SEED)
    assert isinstance(r, GraspResult) and r.found and r.image_size == (224, 224)
    assert (r.steps, r.seed, r.sampler, r.prompt) == (1, SEED, "consistency", scene.prompt)
    assert r.model[0] == "llgd-synthetic"
    assert set(r.timing_ms) == {"decode", "preprocess", "encode", "denoise", "total"}
    assert re.fullmatch(r"[0-9a-f]{32}", r.request_id)
    best = r.best
    assert isinstance(best, Grasp) and best is r.grasps[0] and 0.0 < best.score <= 1.0
    # The corners the server sent are the rectangle its centre, size and angle describe.
    expected = CoreGrasp(best.x, best.y, best.width, best.height, best.angle).corners()
    np.testing.assert_allclose(np.array(best.corners), expected, atol=1e-3)


def test_a_jpeg_quality_sends_arrays_as_jpeg(server, scene):
    with GraspClient(server, jpeg_quality=90) as client:
        r = client.grasp(scene.image, scene.prompt, seed=SEED)
    assert r.found and r.image_size == (224, 224)


def test_an_absent_target_is_not_found_and_has_no_best(server):
    from model.data.synthetic import SyntheticDataset

    s = next(s for s in SyntheticDataset("test_seen", 60) if not s.present)
    with GraspClient(server) as client:
        r = client.grasp(s.image, s.prompt, seed=SEED)
    assert not r.found and r.best is None and r.grasps == ()


def test_refusals_carry_the_servers_code_message_and_request_id(server, scene):
    with GraspClient(server) as client:
        with pytest.raises(APIError) as bad_steps:
            client.grasp(scene.path, scene.prompt, steps=99)
        with pytest.raises(APIError) as bad_image:
            client.grasp(b"this is not an image", scene.prompt)
    assert (bad_steps.value.status, bad_steps.value.code) == (422, "invalid_field")
    assert "steps" in bad_steps.value.message and re.fullmatch(r"[0-9a-f]{32}", bad_steps.value.request_id)
    assert (bad_image.value.status, bad_image.value.code) == (400, "invalid_image")
    assert isinstance(bad_image.value, LLGDError) and str(bad_image.value).startswith("HTTP 400 invalid_image")


def test_bad_arguments_fail_before_sending(server, tmp_path):
    with GraspClient(server) as client:
        with pytest.raises(FileNotFoundError):
            client.grasp(tmp_path / "missing.png", "grasp the mug")
        with pytest.raises(TypeError):
            client.grasp(np.zeros((8, 8, 3), np.float32), "grasp the mug")
        with pytest.raises(ValueError):
            client.grasp(np.zeros((8, 8, 5), np.uint8), "grasp the mug")
    with pytest.raises(ValueError):
        GraspClient(server, jpeg_quality=0)


def test_health_ready_and_model_info(server):
    with GraspClient(server) as client:
        assert client.health() is True and client.ready() is True
        info = client.model_info()
    assert info["name"] == "llgd-synthetic"


def test_the_api_key_is_sent_as_a_bearer_token(keyed_server, api_key, scene):
    with GraspClient(keyed_server) as anonymous:
        assert anonymous.health() and anonymous.ready()  # the probes need no key
        with pytest.raises(APIError) as refused:
            anonymous.grasp(scene.path, scene.prompt)
        with pytest.raises(APIError):
            anonymous.model_info()
    assert (refused.value.status, refused.value.code) == (401, "unauthorized")
    with GraspClient(keyed_server, api_key=api_key) as client:
        assert client.grasp(scene.path, scene.prompt, seed=SEED).found
        assert client.model_info()["name"] == "llgd-synthetic"


def test_the_async_client_gives_the_sync_answers(server, scene):
    with GraspClient(server) as client:
        expected = client.grasp(scene.path, scene.prompt, seed=SEED, num_grasps=2)

    async def main() -> tuple[list[GraspResult], bool, bool]:
        async with AsyncGraspClient(server) as client:
            assert await client.health() and await client.ready()
            assert (await client.model_info())["name"] == "llgd-synthetic"
            results = await asyncio.gather(*[client.grasp(img, scene.prompt, seed=SEED, num_grasps=2)
                                             for img in (scene.path, scene.image, scene.path.read_bytes())])
            with pytest.raises(APIError):
                await client.grasp(scene.path, scene.prompt, num_grasps=0)
            open_inside = not client.is_closed
        return list(results), open_inside, client.is_closed

    results, open_inside, closed_after = asyncio.run(main())
    assert [r.grasps for r in results] == [expected.grasps] * 3
    assert open_inside and closed_after


def test_leaving_the_with_block_closes_the_connections(server):
    with GraspClient(server) as client:
        client.health()
        assert not client.is_closed
    assert client.is_closed


def test_nothing_listening_raises_connection_failed(scene):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}"  # bound, never listening: refused
        with GraspClient(url, retries=Retry(attempts=2, backoff=0.01)) as client:
            with pytest.raises(ConnectionFailed) as failed:
                client.grasp(scene.path, scene.prompt)
    assert failed.value.code == "connection_failed" and url in failed.value.message
