"""The documentation's references hold: every relative link and every ``*.md`` it names
exists in the project (a newcomer once followed three pointers to a DESIGN.md the project
does not contain), and every picture in docs/ is shown by some page and, where a model drew
it, by the model the project ships now (docs/pictures.json records which, and how to draw
it again).

And what the docs say of the code is what the code does, where a review found them apart:
the sources docs/data.md counts and names (``sources.SOURCES``), the folders and masks
docs/grasp-anything.md and the reader's docstring give for each release (``_LAYOUTS``, and
what the reader reads), the text features' width (the text encoder's, not MiniLM's 384),
and what the learning check can and cannot show."""

from __future__ import annotations

import ast
import hashlib
import io
import json
import pickle
import re
import tokenize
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


# --- what the docs say of the code ----------------------------------------------------------

NUMBERS = {w: i for i, w in enumerate("zero one two three four five six seven eight nine ten eleven twelve".split())}


def _docstring(relative: str) -> str:
    return ast.get_docstring(ast.parse((ROOT / relative).read_text())) or ""


def _sentences(text: str) -> list[str]:
    return re.split(r"(?<=[.!?])\s+(?=[A-Z*(`-])", " ".join(text.split()))


def test_data_md_counts_and_names_every_source():
    from model.data.sources import SOURCES

    text = (ROOT / "docs" / "data.md").read_text()
    match = re.search(r"\b(\w+) sources exist", text)
    assert match, "docs/data.md says how many sources exist (\"N sources exist\")"
    assert NUMBERS.get(match.group(1).lower()) == len(SOURCES), (
        f"docs/data.md says {match.group(1)!r} sources exist; model/data/sources.py SOURCES has "
        f"{len(SOURCES)}: {', '.join(SOURCES)}")
    intro = text[: text.index("\n## ")]
    missing = [name for name in SOURCES if f"`{name}`" not in intro]
    assert not missing, f"docs/data.md's list of sources lacks {missing} (sources.SOURCES)"


def _release_texts(version: str) -> dict[str, str]:
    """What docs/grasp-anything.md's layout table (the release's row) and the reader's module
    docstring (the release's bullet) say of one release's files."""
    doc = (ROOT / "docs" / "grasp-anything.md").read_text()
    rows = [line for line in doc.splitlines() if line.startswith(f"| `{version}` |")]
    bullet = re.search(rf"^- ``{re.escape(version)}``:(.*?)(?=^- |^\s*$)", _docstring("model/data/grasp_anything.py"),
                       re.S | re.M)
    assert len(rows) == 1 and bullet, \
        f"docs/grasp-anything.md has one table row and the reader's docstring one bullet for {version}"
    return {"docs/grasp-anything.md": rows[0], "model/data/grasp_anything.py's docstring": bullet.group(1)}


def test_grasp_anything_docs_name_every_folder_the_reader_accepts():
    from model.data.grasp_anything import _LAYOUTS

    unnamed = []
    for version, layout in _LAYOUTS.items():
        for where, text in _release_texts(version).items():
            missing = [f"{name}/" for name in (*layout.labels, *layout.text, *layout.masks)
                       if not re.search(rf"(?<!\w){re.escape(name)}/", text)]
            unnamed += [f"{where} does not name {missing} for {version}"] if missing else []
    assert not unnamed, f"{'; '.join(unnamed)} (grasp_anything._LAYOUTS reads them)"


def _write_release(root: Path, version: str) -> None:
    """One scene of ``version`` whose only mask is the whole object's ``mask/<hash>_<obj>.npy``."""
    import cv2
    import numpy as np
    import torch

    stem = "h_0" if version == "grasp-anything" else "h_0_1"
    for folder in ("image", "grasp_label_positive", "mask", "prompt", "grasp_instructions"):
        (root / folder).mkdir(parents=True)
    assert cv2.imwrite(str(root / "image" / "h.jpg"), np.zeros((16, 16, 3), np.uint8))
    torch.save(torch.tensor([[1.0, 8.0, 8.0, 6.0, 3.0, 0.0]]), root / "grasp_label_positive" / f"{stem}.pt")
    if version == "grasp-anything":
        (root / "prompt" / "h.pkl").write_bytes(pickle.dumps(("a scene", ["mug"])))
    else:
        (root / "grasp_instructions" / f"{stem}.pkl").write_bytes(pickle.dumps("grasp the mug by its handle"))
    np.save(root / "mask" / "h_0.npy", np.ones((16, 16), np.uint8))


@pytest.mark.parametrize("version", ["grasp-anything", "grasp-anything++"])
def test_grasp_anything_docs_say_whether_a_whole_object_mask_is_read(tmp_path, version):
    """The base release's mask is its label stem's, ``<hash>_<obj>.npy``; a Grasp-Anything++
    part's mask matches its full label stem only. The docs name ``<hash>_<obj>.npy`` as a
    release's mask exactly when its reader reads it."""
    from model.data.grasp_anything import GraspAnythingDataset

    _write_release(tmp_path, version)
    read = GraspAnythingDataset(tmp_path, "all", version=version)[0].mask is not None
    for where, text in _release_texts(version).items():
        named = "<hash>_<obj>.npy" in text
        assert named == read, (f"{where} {'names' if named else 'does not name'} <hash>_<obj>.npy as a {version} "
                               f"mask, but the reader {'reads' if read else 'does not read'} it")


@pytest.mark.parametrize("path", ["export/bundle.py", "service/runtime.py"])
def test_the_text_features_width_is_not_written_as_minilm_s(path):
    """The text features are (B, L, T) with T the text encoder's width, the manifest's
    ``text.dim``; MiniLM's 384 (the manifest's default) is one tower's."""
    from core.manifest import Text

    minilm = str(Text.model_fields["dim"].default)
    source = (ROOT / path).read_text()
    tree = ast.parse(source)
    texts = [ast.get_docstring(node) or "" for node in ast.walk(tree)
             if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))]
    tokens = tokenize.generate_tokens(io.StringIO(source).readline)
    texts += [tok.string for tok in tokens if tok.type == tokenize.COMMENT]
    wrong = [line.strip() for text in texts for line in text.splitlines() if re.search(rf"\b{minilm}\b", line)]
    assert not wrong, f"{path} gives the text width as MiniLM's {minilm} (say the manifest's text.dim): {wrong}"


# The learning check trains on a synthetic copy that writes each grasp's angle negated, which
# the reader negates back, and compares one training run per arm; what describes it says so.
LEARNING_CHECK_LIMITS = {"the angle convention": r"angle[- ]convention", "one run per arm": r"one training run per arm"}


def _learning_check_passages() -> dict[str, str]:
    passages = {"bench/learning_check.py's docstring": _docstring("bench/learning_check.py")}
    for page in PAGES:
        for section in re.split(r"^(?=#{1,6} )", page.read_text(), flags=re.M):
            if "learning_check" in section:
                passages[f"{page.relative_to(ROOT)}, {section.splitlines()[0]!r}"] = section
    return passages


def test_the_learning_check_states_its_limits():
    passages = _learning_check_passages()
    assert len(passages) > 1, "the docs describe bench/learning_check.py"
    unstated = []
    for where, text in passages.items():
        text = " ".join(text.split())
        missing = [limit for limit, pattern in LEARNING_CHECK_LIMITS.items() if not re.search(pattern, text)]
        unstated += [f"{where} lacks {missing}"] if missing else []
    assert not unstated, f"the learning check is described without its limits: {'; '.join(unstated)}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_a_150_step_run_is_not_called_agreement(page):
    """The learning check's 150-step runs reach H ≈ 0.06: they show the path runs, not that the
    two sources agree in quality. A sentence citing them gives the H reached and says so."""
    for sentence in _sentences(page.read_text()):
        if not re.search(r"\b150[- ]steps?\b", sentence):
            continue
        assert "within a point" not in sentence and "train like" not in sentence, (
            f"{page.relative_to(ROOT)} calls a 150-step run agreement: {sentence!r}")
        assert re.search(r"H ≈ 0\.\d+", sentence) and "not that" in sentence, (
            f"{page.relative_to(ROOT)} cites a 150-step run without the H it reached and what it does not show: "
            f"{sentence!r}")
