"""The runtime needs only core/ and service/: importing the service (and building its app)
in a fresh process must not import torch, ``model`` or ``export``."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).parents[2]
FORBIDDEN = ("torch", "model", "export", "transformers", "sentence_transformers")


def test_importing_the_service_imports_no_training_code(tmp_path):
    script = textwrap.dedent(f"""
        import sys, importlib.abc
        FORBIDDEN = {FORBIDDEN!r}
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in FORBIDDEN:
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Block())
        import service.app, service.__main__, service.runtime
        from service.settings import Settings
        service.app.create_app(Settings(bundle_dir={str(tmp_path)!r}))
        leaked = sorted(m for m in sys.modules if m.split(".")[0] in FORBIDDEN)
        print("leaked:", leaked)
    """)
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip() == "leaked: []"


def test_the_service_package_never_names_the_training_packages():
    for path in (ROOT / "service").rglob("*.py"):
        for line in path.read_text().splitlines():
            words = line.strip().split()
            if words[:1] in (["import"], ["from"]) and len(words) > 1:
                assert words[1].split(".")[0] not in FORBIDDEN, f"{path.name}: {line.strip()}"
