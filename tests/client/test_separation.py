"""The client and the service are separate: the service never imports ``llgd_client`` (it
runs in an image without it), and the client imports nothing of the project."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).parents[2]
PROJECT = ("core", "model", "export", "service", "bench")


def imports_of(folder: Path) -> set[str]:
    names = set()
    for path in folder.rglob("*.py"):
        for line in path.read_text().splitlines():
            words = line.strip().split()
            if words[:1] in (["import"], ["from"]) and len(words) > 1 and not words[1].startswith("."):
                names.add(words[1].split(".")[0])
    return names


def test_the_service_never_imports_the_client():
    assert "llgd_client" not in imports_of(ROOT / "service")
    script = "import sys, service.app, service.demo; print(sorted(m for m in sys.modules if m.startswith('llgd_client')))"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr[-2000:]


def test_the_client_imports_nothing_of_the_project():
    assert not imports_of(ROOT / "client" / "llgd_client") & set(PROJECT)
    # Importing it needs httpx only: numpy and OpenCV load when a picture or an array asks.
    script = "import sys, llgd_client, llgd_client.cli; print(sorted({'numpy', 'cv2'} & set(sys.modules)))"
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT / "client",
                          timeout=120)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr[-2000:]
