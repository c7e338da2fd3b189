"""The documentation's references hold: every relative link and every ``*.md`` it names
exists in the project (a newcomer once followed three pointers to a DESIGN.md the project
does not contain), and every picture in docs/ is shown by some page and, where a model drew
it, by the model the project ships now (docs/pictures.json records which, and how to draw
it again)."""

from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
PICTURES = ROOT / "docs" / "pictures.json"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_links_and_named_pages_exist(page):
    text = page.read_text()
    missing = []
    for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text):
        if "://" not in target and not target.startswith("mailto:") and not (page.parent / target).exists():
            missing.append(target)
    for name in re.findall(r"(?<![\w/.-])([\w./-]+\.md)\b", text):
        if not any((base / name).exists() for base in (page.parent, ROOT, ROOT / "docs")):
            missing.append(name)
    assert not missing, f"{page.relative_to(ROOT)} points to what the project does not contain: {sorted(set(missing))}"


def test_every_picture_is_shown_and_recorded():
    shown = set()
    for page in PAGES:
        for target in re.findall(r"!\[[^\]]*\]\(([^)\s]+)\)", page.read_text()):
            shown.add((page.parent / target).resolve())
    pictures = {p.resolve() for p in (ROOT / "docs").glob("*.png")}
    assert not pictures - shown, f"pictures no page shows (remove them): {sorted(p.name for p in pictures - shown)}"
    records = json.loads(PICTURES.read_text())
    assert set(records) == {p.name for p in pictures}, "docs/pictures.json lists exactly the pictures in docs/"
    for name, record in records.items():
        assert record["command"], name
        assert _sha256(ROOT / "docs" / name) == record["sha256"], \
            f"docs/{name} changed without its record: update docs/pictures.json"


def test_pictures_a_model_drew_are_of_the_shipped_model():
    for name, record in json.loads(PICTURES.read_text()).items():
        if record.get("model") is None:
            continue  # a picture of the data (the contact sheet), not of a model's answers
        model = ROOT / record["model"]
        assert _sha256(model) == record["model_sha256"], (
            f"docs/{name} was drawn by another {record['model']} than the one committed: draw it again "
            f"({record['command']}) and update its record in docs/pictures.json")
