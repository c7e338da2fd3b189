"""The Docker image's runtime stage, proved without a Docker engine: a fresh virtual
environment gets exactly what the Dockerfile's runtime stage installs (its own pip command,
on requirements/serve.lock), a folder gets exactly what that stage copies (core/, service/,
the lock, the default bundle exported as the build stage exports it), and the Dockerfile's
own CMD, with its ENV, serves a real /grasp request from there; its HEALTHCHECK command
passes while the server is up and fails once it is gone.

Slow (a venv, the lock's wheels from pip's cache or PyPI, an export of the committed model),
and part of the normal suite: it is what keeps the Dockerfile honest here.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import pytest

from core.grasp import Grasp
from model.data.synthetic import SyntheticDataset
from service.schemas import ErrorBody, GraspAnswer

ROOT = Path(__file__).parents[2]
pytestmark = pytest.mark.slow

# Libraries a wheel may need from the system: what python:3.11-slim (Debian) carries. A
# dependency that needs more (libGL, libglib) would install here and break in the image.
BASE_IMAGE_LIBS = {"linux-vdso.so.1", "ld-linux-x86-64.so.2", "libc.so.6", "libm.so.6", "libdl.so.2", "libpthread.so.0",
                   "librt.so.1", "libutil.so.1", "libstdc++.so.6", "libgcc_s.so.1", "libz.so.1"}


def _lock_pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements" / "serve.lock").read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line and not line.startswith("-"):
            name, _, version = line.partition("==")
            pins[_canonical(name)] = version.split(";")[0].strip()
    return pins


def _canonical(name: str) -> str:
    return name.strip().lower().replace("_", "-").replace(".", "-")


@pytest.fixture(scope="module")
def venv(tmp_path_factory, runtime_stage, built_once) -> Path:
    """A fresh venv with the runtime stage's one pip install, run as the Dockerfile runs it."""
    tag = runtime_stage.base.split(":")[1].split("-")[0]
    assert f"{sys.version_info.major}.{sys.version_info.minor}" == tag, \
        f"this test runs Python {sys.version_info[:2]}, the image Python {tag}: the lock may not even install"
    with built_once(tmp_path_factory, "runtime-venv") as (path, build):
        if build:
            subprocess.run([sys.executable, "-m", "venv", str(path)], check=True, timeout=300)
            (args,) = runtime_stage.pip_installs()
            # --no-cache-dir keeps the image small; here pip's download cache is welcome.
            args = [a for a in args if a != "--no-cache-dir"]
            proc = subprocess.run([str(path / "bin" / "python"), "-m", "pip", "install", "-q", *args], cwd=ROOT,
                                  capture_output=True, text=True, timeout=1200)
            assert proc.returncode == 0, proc.stderr[-3000:]
    check = subprocess.run([str(path / "bin" / "python"), "-m", "pip", "check"], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, f"the lock is not complete under --no-deps: {check.stdout}"
    return path


@pytest.fixture(scope="module")
def app_dir(tmp_path_factory, built_once, copy_context, build_tree, export_argv, isolated, runtime_stage) -> Path:
    """The image's WORKDIR: what the runtime stage COPYs from the context, and the bundle it
    COPYs from the build stage, exported with the build stage's own command in a folder
    holding exactly what that stage copies (the build_tree fixture), nothing else importable."""
    with built_once(tmp_path_factory, "runtime-image") as (image, build):
        app = image / "app"
        if build:
            _fill(app, runtime_stage, copy_context, build_tree, export_argv, isolated)
    return app


def _fill(app: Path, runtime_stage, copy_context, build_tree: Path, export_argv: list[str], isolated) -> None:
    app.mkdir(parents=True)
    copy_context(runtime_stage, app)
    (from_build,) = [c for c in runtime_stage.all("COPY") if "from" in c.flags()]
    words = list(export_argv)
    words[words.index("--out") + 1] = str(app / from_build.words()[-1])
    # Fewer parity samples than the image build: parity itself is tested in tests/export.
    proc = isolated(words + ["--parity-samples", "20"], build_tree, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    for path in [app, *app.rglob("*")]:  # the image's files belong to root; the service only reads them
        path.chmod(path.stat().st_mode & ~0o222)


def _image_env(runtime_stage, venv: Path, app: Path, **overrides: str) -> dict[str, str]:
    """The container's environment: the runtime stage's ENV (with /app mapped onto the
    copy), the venv's python first on PATH, and nothing from this test process."""
    workdir = runtime_stage.workdir().rstrip("/")
    env = {k: v.replace(workdir, str(app), 1) if v.startswith(workdir + "/") else v for k, v in runtime_stage.env().items()}
    # The image's user has no home folder: a HOME that does not exist shows any write to it.
    env |= {"PATH": f"{venv / 'bin'}:/usr/bin:/bin", "HOME": str(app.parent / "no-home"), "LANG": "C.UTF-8"}
    return env | overrides


def _files(folder: Path) -> set[str]:
    return {str(p.relative_to(folder)) for p in folder.rglob("*")}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server(venv, app_dir, runtime_stage, tmp_path_factory):
    port = _free_port()
    env = _image_env(runtime_stage, venv, app_dir, LLGD_HOST="127.0.0.1", LLGD_PORT=str(port))
    command = runtime_stage.last("CMD").exec_form()
    executable = shutil.which(command[0], path=env["PATH"])
    assert executable == str(venv / "bin" / "python"), executable
    log = tmp_path_factory.mktemp("log") / "service.log"
    files_before = _files(app_dir.parent)
    with open(log, "w") as out:
        proc = subprocess.Popen([executable, *command[1:]], cwd=app_dir, env=env, stdout=out, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 180
    while True:
        assert proc.poll() is None, f"the service exited ({proc.returncode}): {log.read_text()[-3000:]}"
        try:
            if httpx.get(url + "/readyz", timeout=5).status_code == 200:
                break
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"not ready after 180 s: {log.read_text()[-3000:]}"
        time.sleep(0.3)
    yield {"url": url, "proc": proc, "env": env, "log": log, "files_before": files_before}
    if proc.poll() is None:
        proc.kill()
        proc.wait(10)


def test_the_venv_holds_exactly_the_lock_and_no_torch(venv, app_dir):
    python = str(venv / "bin" / "python")
    listed = json.loads(subprocess.run([python, "-m", "pip", "list", "--format=json"], capture_output=True, text=True,
                                       check=True, timeout=120).stdout)
    installed = {_canonical(p["name"]): p["version"] for p in listed if _canonical(p["name"]) not in ("pip", "setuptools")}
    assert installed == _lock_pins()
    for module in ("torch", "model", "export"):
        proc = subprocess.run([python, "-c", f"import {module}"], cwd=app_dir, capture_output=True, text=True, timeout=60)
        assert proc.returncode != 0 and "ModuleNotFoundError" in proc.stderr, f"{module} is importable in the runtime"


def test_the_venv_needs_no_system_library_the_slim_image_lacks(venv):
    if shutil.which("ldd") is None:
        pytest.skip("no ldd on this machine")
    needed: dict[str, str] = {}
    for lib in (venv / "lib").rglob("*.so*"):
        out = subprocess.run(["ldd", str(lib)], capture_output=True, text=True, timeout=60).stdout
        for line in out.splitlines():
            name, _, where = line.strip().partition(" => ")
            if name == "statically linked":
                continue
            name = name.split()[0].rsplit("/", 1)[-1]  # /lib64/ld-linux-x86-64.so.2 (0x...) has no "=>"
            if "not found" in where:
                pytest.fail(f"{lib.name} needs {name}, which is not on this machine either")
            if str(venv) not in where:  # bundled inside a wheel's .libs folder: travels with it
                needed[name] = lib.name
    extra = {name: by for name, by in needed.items() if name not in BASE_IMAGE_LIBS}
    assert not extra, f"libraries python:slim does not carry (library: needed by): {extra}"


def test_the_image_command_answers_a_real_grasp_request(server, app_dir):
    sample = next(s for s in SyntheticDataset("test_unseen", 20) if s.present)
    ok, png = cv2.imencode(".png", cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR))
    assert ok
    files = {"image": ("scene.png", png.tobytes(), "image/png")}
    data = {"prompt": sample.prompt, "num_grasps": "3", "seed": "11"}
    with httpx.Client(base_url=server["url"], timeout=60) as client:
        r = client.post("/grasp", files=files, data=data)
        assert r.status_code == 200, r.text
        assert r.headers["x-request-id"] and "total" in r.headers["server-timing"]
        answer = GraspAnswer.model_validate(r.json())
        again = client.post("/grasp", files=files, data=data).json()
    manifest = json.loads((app_dir / "bundles" / "default" / "manifest.json").read_text())
    height, width = sample.image.shape[:2]
    assert (answer.image.width, answer.image.height) == (width, height)
    assert (answer.model.name, answer.model.version) == (manifest["name"], manifest["version"]) and answer.seed == 11 and answer.prompt == sample.prompt
    assert answer.found and 1 <= len(answer.grasps) <= 3
    for g in answer.grasps:
        assert 0 <= g.x <= width and 0 <= g.y <= height and g.width > 0 and g.height > 0 and -90 < g.angle <= 90
        expected = Grasp(g.x, g.y, g.width, g.height, g.angle).corners()
        assert abs(expected - g.corners).max() < 0.05, (expected, g.corners)
    assert answer.timing_ms.total >= answer.timing_ms.denoise > 0
    assert again["grasps"] == r.json()["grasps"], "the same seed must give the same grasps"


def test_bad_input_gets_a_clear_error_and_the_service_stays_up(server):
    with httpx.Client(base_url=server["url"], timeout=60) as client:
        r = client.post("/grasp", files={"image": ("x.png", b"not an image", "image/png")}, data={"prompt": "grasp the mug"})
        assert r.status_code == 400, r.text
        assert ErrorBody.model_validate(r.json()).error.code == "invalid_image"
        assert client.get("/healthz").status_code == 200


def test_health_check_passes_while_up_and_fails_once_stopped(server, runtime_stage, app_dir):
    command = runtime_stage.last("HEALTHCHECK").exec_form()
    env = server["env"]
    executable = shutil.which(command[0], path=env["PATH"])

    def health() -> int:
        return subprocess.run([executable, *command[1:]], cwd=app_dir, env=env, capture_output=True, timeout=30).returncode

    assert health() == 0
    # SIGTERM, as `docker stop` sends it: the process drains, exits by itself, and the check fails.
    proc = server["proc"]
    proc.send_signal(signal.SIGTERM)
    limit = float(env["LLGD_DRAIN_SECONDS"]) + float(env["LLGD_GRACE_SECONDS"]) + 10
    proc.wait(limit)
    assert proc.returncode in (0, -signal.SIGTERM), server["log"].read_text()[-3000:]
    assert health() != 0
    # Nothing was written beside the code, the bundle or in HOME: a read-only root file
    # system (deploy/k8s, compose.yaml) holds. (Permissions alone prove nothing to root.)
    assert _files(app_dir.parent) == server["files_before"]
