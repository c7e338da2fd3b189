"""The ``llgd-client`` console script, run as a user runs it, against a real service:
its output, its picture, and its exit codes (0 done, 1 refused, 2 usage, 3 no connection)."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

SCRIPT = shutil.which("llgd-client", path=str(Path(sys.executable).parent))


def run(*args: str, **env: str) -> subprocess.CompletedProcess:
    assert SCRIPT, "llgd-client is not installed in this environment: pip install -e './client[draw]' (make install)"
    environ = {k: v for k, v in os.environ.items() if k not in ("LLGD_URL", "LLGD_API_KEY")} | env
    return subprocess.run([SCRIPT, *args], capture_output=True, text=True, env=environ, timeout=120)


def one_line_error(p: subprocess.CompletedProcess) -> str:
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("llgd-client: error: "), p.stderr
    return lines[0]


def test_grasp_prints_a_table(server, scene):
    p = run("grasp", str(scene.path), scene.prompt, "--url", server, "--seed", "3", "--num-grasps", "2")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].startswith("found: yes") and "seed 3" in lines[0] and "llgd-synthetic" in lines[0]
    assert lines[1].split() == ["rank", "x", "y", "width", "height", "angle", "score"]
    assert lines[2].split()[0] == "1" and lines[-1].startswith("timing_ms: decode")


def test_json_prints_the_servers_answer_and_the_url_comes_from_llgd_url(server, scene):
    p = run("grasp", str(scene.path), scene.prompt, "--json", "--seed", "3", "--steps", "1", LLGD_URL=server)
    assert p.returncode == 0, p.stderr
    body = json.loads(p.stdout)
    assert body["found"] and body["steps"] == 1 and len(body["grasps"][0]["corners"]) == 4


def test_out_writes_the_annotated_picture(server, scene, tmp_path):
    out = tmp_path / "pictures" / "annotated.png"
    p = run("grasp", str(scene.path), scene.prompt, "--url", server, "--seed", "3", "--out", str(out))
    assert p.returncode == 0, p.stderr
    assert f"wrote {out}" in p.stdout
    picture = cv2.imread(str(out))
    assert picture is not None
    # Enlarged 3x (224 px -> 672) with a caption band under it, and rectangles drawn on it.
    assert picture.shape[1] == 672 and picture.shape[0] > 672
    plain = cv2.resize(cv2.imread(str(scene.path)), (672, 672), interpolation=cv2.INTER_NEAREST)
    changed = np.any(picture[:672] != plain, axis=2).sum()
    assert changed > 500, changed


def test_a_refusal_exits_1_with_one_line_on_stderr(server, scene):
    p = run("grasp", str(scene.path), scene.prompt, "--url", server, "--steps", "99")
    assert p.returncode == 1 and p.stdout == ""
    assert "HTTP 422 invalid_field" in one_line_error(p)


def test_the_key_comes_from_llgd_api_key(keyed_server, api_key, scene):
    refused = run("grasp", str(scene.path), scene.prompt, "--url", keyed_server)
    assert refused.returncode == 1 and "401 unauthorized" in one_line_error(refused)
    p = run("grasp", str(scene.path), scene.prompt, "--url", keyed_server, LLGD_API_KEY=api_key)
    assert p.returncode == 0, p.stderr
    flag = run("grasp", str(scene.path), scene.prompt, "--url", keyed_server, "--api-key", api_key)
    assert flag.returncode == 0, flag.stderr


@pytest.mark.parametrize("args", [[], ["grasp"], ["grasp", "only-an-image.png"], ["grasp", "x.png", "p", "--steps", "three"],
                                  ["frobnicate"]])
def test_usage_errors_exit_2(args):
    p = run(*args)
    assert p.returncode == 2, (args, p.returncode, p.stderr)
    assert "--help" in one_line_error(p)


def test_a_missing_image_file_exits_2(server, tmp_path):
    p = run("grasp", str(tmp_path / "missing.png"), "grasp the mug", "--url", server)
    assert p.returncode == 2 and "no image file" in one_line_error(p)


def test_no_connection_exits_3(scene):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))  # bound and never listening: connections are refused
        url = f"http://127.0.0.1:{s.getsockname()[1]}"
        p = run("grasp", str(scene.path), scene.prompt, "--url", url)
        health = run("health", "--url", url)
    assert p.returncode == 3 and "could not connect" in one_line_error(p)
    assert health.returncode == 3


def test_health(server, keyed_server):
    p = run("health", "--url", server)
    assert p.returncode == 0 and p.stdout.strip() == "alive and ready", p.stderr
    assert run("health", "--url", keyed_server).returncode == 0  # the probes need no key
