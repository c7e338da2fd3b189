"""Settings: LLGD_* variables, defaults, and a start refused with one line naming a bad one."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from service.settings import MIB, SettingsError, available_cores, load_settings

ROOT = Path(__file__).parents[2]


@pytest.fixture(autouse=True)
def clean_env(monkeypatch):
    for name in list(os.environ):
        if name.startswith("LLGD_"):
            monkeypatch.delenv(name)


def test_defaults():
    s = load_settings()
    assert str(s.bundle_dir) == "bundles/default" and (s.host, s.port) == ("127.0.0.1", 8000)
    assert s.max_upload_bytes == 10 * MIB and s.max_pixels == 25_000_000
    assert (s.max_concurrency, s.max_queue, s.hypotheses, s.default_steps) == (2, 16, 16, 3)
    assert s.min_presence == 0.5 and s.api_key is None and s.log_level == "INFO"
    assert s.onnx_threads == max(1, available_cores() // 2)
    assert (s.precision, s.device, s.read_timeout, s.idle_timeout) == ("auto", "cpu", 30.0, 5.0)


def test_environment_variables_are_read(monkeypatch):
    monkeypatch.setenv("LLGD_PORT", "9123")
    monkeypatch.setenv("LLGD_API_KEY", "s3cret")
    monkeypatch.setenv("LLGD_LOG_LEVEL", "debug")
    monkeypatch.setenv("LLGD_THREADS", "3")
    monkeypatch.setenv("LLGD_MAX_CONCURRENCY", "1")
    s = load_settings()
    assert s.port == 9123 and s.api_key.get_secret_value() == "s3cret" and s.log_level == "DEBUG"
    assert s.onnx_threads == 3  # given explicitly: not derived from the cores
    assert "s3cret" not in repr(s)


@pytest.mark.parametrize(
    "name,value",
    [
        ("LLGD_PORT", "eighty"),
        ("LLGD_PORT", "70000"),
        ("LLGD_MAX_CONCURRENCY", "0"),
        ("LLGD_MAX_QUEUE", "-1"),
        ("LLGD_MIN_PRESENCE", "1.5"),
        ("LLGD_DEFAULT_STEPS", "21"),
        ("LLGD_MAX_UPLOAD_BYTES", "10"),
        ("LLGD_LOG_LEVEL", "chatty"),
        ("LLGD_HYPOTHESES", "0"),
        ("LLGD_API_KEY", "  "),
        ("LLGD_PRECISION", "bf16"),
        ("LLGD_DEVICE", "tpu"),
        ("LLGD_READ_TIMEOUT", "0"),
        ("LLGD_IDLE_TIMEOUT", "-1"),
    ],
)
def test_a_wrong_value_is_refused_naming_the_variable(monkeypatch, name, value):
    monkeypatch.setenv(name, value)
    with pytest.raises(SettingsError) as err:
        load_settings()
    message = str(err.value)
    assert name in message and "\n" not in message
    if name == "LLGD_API_KEY":
        assert "(hidden)" in message


def run_service(env: dict[str, str]) -> subprocess.CompletedProcess:
    clean = {k: v for k, v in os.environ.items() if not k.startswith("LLGD_")}
    return subprocess.run([sys.executable, "-m", "service"], env=clean | env, cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


def test_python_m_service_stops_on_a_wrong_setting_with_one_line():
    proc = run_service({"LLGD_MAX_QUEUE": "lots"})
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "LLGD_MAX_QUEUE='lots'" in lines[0], proc.stderr


def test_python_m_service_stops_without_a_bundle_folder(tmp_path):
    proc = run_service({"LLGD_BUNDLE_DIR": str(tmp_path / "nowhere")})
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "LLGD_BUNDLE_DIR" in lines[0] and "make bundle" in lines[0], proc.stderr


def test_unknown_llgd_variables_are_reported(monkeypatch):
    from service.settings import unknown_variables

    monkeypatch.setenv("LLGD_MAX_CONCURENCY", "4")  # sic
    monkeypatch.setenv("LLGD_PORT", "8001")
    monkeypatch.setenv("LLGD_URL", "http://127.0.0.1:8001")  # the client's, in the same shell
    assert unknown_variables() == ["LLGD_MAX_CONCURENCY"]


def test_every_llgd_variable_the_client_reads_is_known_to_the_service():
    """A variable the client reads is no typo to the service's start (which warns about
    those): each is a setting or one of CLIENT_VARIABLES."""
    from service.settings import CLIENT_VARIABLES, ENV_PREFIX, Settings

    root = Path(__file__).parents[2] / "client" / "llgd_client"
    read = {m for f in root.glob("*.py") for m in re.findall(r"\bLLGD_[A-Z_]+\b", f.read_text())}
    assert "LLGD_URL" in read, read
    settings = {ENV_PREFIX + name.upper() for name in Settings.model_fields}
    assert read <= settings | CLIENT_VARIABLES, sorted(read - settings - CLIENT_VARIABLES)
    assert not CLIENT_VARIABLES & settings


def test_int8_on_cuda_is_refused_in_one_line(monkeypatch):
    monkeypatch.setenv("LLGD_DEVICE", "CUDA")
    monkeypatch.setenv("LLGD_PRECISION", "int8")
    with pytest.raises(SettingsError) as err:
        load_settings()
    assert "LLGD_PRECISION=int8 with LLGD_DEVICE=cuda" in str(err.value) and "\n" not in str(err.value)


def test_python_m_service_refuses_cuda_where_onnx_runtime_has_none(tmp_path):
    """This ONNX Runtime (the serve extra's, CPU only) has no CUDA provider: the start stops
    with one line naming the serve-gpu extra, before any model is loaded."""
    import onnxruntime

    if "CUDAExecutionProvider" in onnxruntime.get_available_providers():
        pytest.skip("this ONNX Runtime has CUDA")
    proc = run_service({"LLGD_BUNDLE_DIR": str(tmp_path), "LLGD_DEVICE": "cuda"})
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "LLGD_DEVICE=cuda" in lines[0] and "serve-gpu" in lines[0], proc.stderr


def test_python_m_service_refuses_int8_of_a_float32_only_bundle(bundle_dir):
    proc = run_service({"LLGD_BUNDLE_DIR": str(bundle_dir), "LLGD_PRECISION": "int8"})
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "no int8 graphs" in lines[0] and "--quantize int8" in lines[0], proc.stderr
