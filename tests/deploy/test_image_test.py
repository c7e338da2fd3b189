"""`make image-test`'s own logic, in seconds (the build itself takes minutes and is run by
hand: docs/deploy.md): how this machine's pip sources become build arguments and
read-only mounts, and the one line it ends with where buildah cannot run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[2]
sys.path.insert(0, str(ROOT))  # deploy/ is a folder of scripts, not an installed package
from deploy import image_test  # noqa: E402


def test_local_sources_are_mounted_read_only_and_urls_pass_as_they_are(tmp_path):
    index, wheels, cert = tmp_path / "pypi" / "simple", tmp_path / "wheels", tmp_path / "ca.pem"
    index.mkdir(parents=True)
    wheels.mkdir()
    cert.write_text("-----BEGIN CERTIFICATE-----\n")
    args, mounts = image_test.build_access({
        "index-url": "https://mirror.example/simple", "extra-index-url": f"file://{index} https://more.example/simple",
        "find-links": str(wheels), "cert": str(cert)})
    got = dict(a.split("=", 1) for a in args)
    assert got["PIP_INDEX_URL"] == got["TORCH_INDEX_URL"] == "https://mirror.example/simple"
    # a local index's pages link to ../../files beside simple/: its parent is what is mounted
    first, second = got["PIP_EXTRA_INDEX_URL"].split()
    assert first.startswith(f"file://{image_test.MOUNTS}/") and first.endswith("-pypi/simple")
    assert second == "https://more.example/simple"
    assert got["PIP_FIND_LINKS"].startswith(image_test.MOUNTS + "/") and got["PIP_CERT"].startswith(image_test.MOUNTS + "/")
    assert sorted(m.split(":")[0] for m in mounts) == sorted(str(p) for p in (index.parent, wheels, cert))
    assert all(m.endswith(":ro") and m.split(":")[1].startswith(image_test.MOUNTS + "/") for m in mounts)


def test_without_pip_configuration_the_build_gets_pypi():
    args, mounts = image_test.build_access({})
    assert args == ["PIP_INDEX_URL=https://pypi.org/simple", "TORCH_INDEX_URL=https://pypi.org/simple"] and not mounts


def test_a_source_that_does_not_exist_is_named(tmp_path):
    with pytest.raises(image_test.Failed, match="names .*nowhere, which does not exist"):
        image_test.build_access({"find-links": str(tmp_path / "nowhere")})


def test_without_buildah_it_ends_with_one_line_saying_so(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "PATH"} | {"PATH": str(tmp_path)}  # no buildah on it
    proc = subprocess.run([sys.executable, "-m", "deploy.image_test", "--work", str(tmp_path / "work")], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "make image-test: buildah is not installed: `apt-get install buildah debootstrap` (as root; make image-test does it as root)"]
