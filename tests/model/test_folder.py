"""FolderDataset and write_folder on small folders written to tmp_path (real PNG/JPEG files)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.grasp import Grasp
from model.data import SyntheticDataset
from model.data.folder import LABELS_FILE, FolderDataset, write_folder
from model.data.grasp_anything import v1_is_test_key
from model.data.sample import DatasetLayoutError
from model.data.sample import Sample

H, W = 24, 32
RED_BGR = (0, 0, 255)  # what cv2 writes; the reader must give RGB (255, 0, 0)
REPO = Path(__file__).resolve().parents[2]


def _image(path: Path, color=RED_BGR, shape=(H, W)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((*shape, 3), np.uint8)
    img[:] = color
    assert cv2.imwrite(str(path), img)


def _labels(root: Path, lines) -> Path:
    """labels.jsonl from dicts (dumped) and strings (written as they are)."""
    root.mkdir(parents=True, exist_ok=True)
    text = "".join((l if isinstance(l, str) else json.dumps(l)) + "\n" for l in lines)
    (root / LABELS_FILE).write_text(text)
    return root / LABELS_FILE


# An API answer, corrected by hand: corners and score are there and must be ignored.
API_GRASP = {"x": 12.5, "y": 10.0, "width": 8.0, "height": 3.0, "angle": 30.0,
             "corners": [[0, 0], [1, 0], [1, 1], [0, 1]], "score": 0.93}


def _small(root: Path) -> None:
    _image(root / "photos" / "a.png")
    _image(root / "photos" / "b.jpg", color=(255, 0, 0))
    mask = np.zeros((H, W), np.uint8)
    mask[2:10, 4:20] = 7  # nonzero, not 255: still the target
    (root / "masks").mkdir()
    assert cv2.imwrite(str(root / "masks" / "a_handle.png"), mask)
    _labels(root, [
        {"image": "photos/a.png", "prompt": "grasp the red mug by its handle", "grasps": [API_GRASP],
         "split": "train", "part": "handle", "mask": "masks/a_handle.png"},
        "",  # blank lines are fine
        {"image": "./photos/a.png", "prompt": "  grasp the red mug  ", "grasps": [
            {"x": 5, "y": 6, "width": 4, "height": 2, "angle": -120},
            {"x": 7.25, "y": 8, "width": 1, "height": 1, "angle": 90}]},
        {"image": "photos/b.jpg", "prompt": "grasp the banana", "grasps": [], "split": "test"},
    ])


def test_reads_samples_in_api_conventions(tmp_path):
    _small(tmp_path)
    train = FolderDataset(tmp_path, "train")
    assert FolderDataset.SPLITS == ("train", "test")
    assert len(train) == 2 and train.keys == ["photos/a.png", "photos/a.png"]  # ./ normalised: one image
    s = train[0]
    assert isinstance(s, Sample)
    assert s.image.shape == (H, W, 3) and s.image.dtype == np.uint8
    assert tuple(s.image[0, 0]) == (255, 0, 0)  # RGB
    assert s.prompt == "grasp the red mug by its handle"
    assert s.grasps == [Grasp(12.5, 10.0, 8.0, 3.0, 30.0)]
    assert s.mask is not None and s.mask.dtype == bool and s.mask.sum() == 8 * 16 and s.mask[2, 4]
    assert s.meta == {"dataset": "folder", "key": "photos/a.png", "split": "train", "part": "handle",
                      "present": True, "prompt_kind": "label", "line": 1}
    s2 = train[-1]
    assert s2.prompt == "grasp the red mug" and s2.mask is None and s2.meta["part"] is None
    assert s2.meta["line"] == 3  # the blank line counts
    # line 3 gives no split: it follows line 1 of the same image (train), whatever the hash says
    assert [(g.x, g.y, g.width, g.height, g.angle) for g in s2.grasps] == [(5, 6, 4, 2, 60), (7.25, 8, 1, 1, 90)]
    test = FolderDataset(tmp_path, "test")
    assert test.keys == ["photos/b.jpg"]
    absent = test[0]
    assert absent.grasps == [] and absent.meta["present"] is False and not absent.present
    assert tuple(absent.image[0, 0]) == pytest.approx((0, 0, 255), abs=2)  # JPEG, blue in RGB
    with pytest.raises(IndexError):
        test[1]
    with pytest.raises(IndexError):
        test[-2]


def test_default_split_is_image_wise_by_hash(tmp_path):
    lines = []
    for i in range(60):
        _image(tmp_path / "img" / f"{i:02d}.png", shape=(4, 4))
        for j in range(2):  # two prompts per image: both must land in the same split
            lines.append({"image": f"img/{i:02d}.png", "prompt": f"grasp thing {j}",
                          "grasps": [{"x": 1, "y": 1, "width": 1, "height": 1, "angle": 0}]})
    _labels(tmp_path, lines)
    train, test = FolderDataset(tmp_path, "train"), FolderDataset(tmp_path, "test")
    keys = [f"img/{i:02d}.png" for i in range(60)]
    expected_test = {k for k in keys if v1_is_test_key(k)}
    assert 0 < len(expected_test) < 15  # about 10% of 60
    assert set(test.keys) == expected_test and set(train.keys) == set(keys) - expected_test
    assert len(test) == 2 * len(expected_test) and len(train) + len(test) == 120
    assert [s.meta["split"] for s in test] == ["test"] * len(test)


def test_splits_dir_replaces_the_default(tmp_path):
    _small(tmp_path)
    splits = tmp_path / "lists"
    splits.mkdir()
    (splits / "val.txt").write_text("photos/b.jpg\n\n")
    (splits / "train.txt").write_text("photos/b.jpg\nphotos/a.png\nphotos/b.jpg\n")  # a repeat is skipped
    val = FolderDataset(tmp_path, "val", splits_dir=splits)  # any name with a list file
    assert val.keys == ["photos/b.jpg"] and val[0].meta["split"] == "val"
    # the list wins over the lines' own "split" fields
    # in the list's order, the lines of one image in file order
    train = FolderDataset(tmp_path, "train", splits_dir=splits)
    assert train.keys == ["photos/b.jpg", "photos/a.png", "photos/a.png"]
    assert [s.meta["line"] for s in train] == [4, 1, 3]
    with pytest.raises(DatasetLayoutError, match=r"lists.test\.txt"):
        FolderDataset(tmp_path, "test", splits_dir=splits)
    (splits / "test.txt").write_text("photos/a.png\nphotos/zzz.png\n")
    with pytest.raises(DatasetLayoutError, match="photos/zzz.png"):
        FolderDataset(tmp_path, "test", splits_dir=splits)


def test_unknown_split_and_empty_split(tmp_path):
    _small(tmp_path)
    with pytest.raises(ValueError, match="valid splits: train, test"):
        FolderDataset(tmp_path, "val")
    _labels(tmp_path, [{"image": "photos/a.png", "prompt": "p", "grasps": [], "split": "train"}])
    with pytest.raises(DatasetLayoutError, match="split 'test' .* holds no line"):
        FolderDataset(tmp_path, "test")


def test_no_labels_file_says_what_was_found(tmp_path):
    _image(tmp_path / "a.png")
    with pytest.raises(DatasetLayoutError, match=r"no labels\.jsonl .* a\.png"):
        FolderDataset(tmp_path)


GOOD = {"image": "photos/a.png", "prompt": "grasp it",
        "grasps": [{"x": 1, "y": 2, "width": 3, "height": 4, "angle": 5}]}
_LINE = '{"image": "photos/a.png", "prompt": "p", "grasps": [{"x": %s, "y": 2, "width": %s, "height": 4, "angle": 5}]}'


def _with(**changes):
    line = json.loads(json.dumps(GOOD))
    for k, v in changes.items():
        if v is _DROP:
            del line[k]
        else:
            line[k] = v
    return line


def _with_grasp(**changes):
    g = dict(GOOD["grasps"][0], **changes)
    return _with(grasps=[g])


_DROP = object()


@pytest.mark.parametrize("bad, says", [
    ('{"image": "photos/a.png", "prompt": "grasp it", "grasps": [}', "not valid JSON"),
    ('["photos/a.png", "grasp it", []]', "expected a JSON object"),
    (_with(prompt=_DROP), "missing field 'prompt'"),
    (_with(grasps=_DROP), "missing field 'grasps'"),
    (_with(prompt=3), "prompt must be a non-empty string"),
    (_with(prompt="  "), "prompt must be a non-empty string"),
    (_with(grasps={"x": 1}), "grasps must be a list"),
    (_with(grasps=[[1, 2, 3, 4, 5]]), r"grasps\[0\] must be an object"),
    (_with(grasps=[{"x": 1, "y": 2, "width": 3, "height": 4}]), r"grasps\[0\] lacks angle"),
    (_with_grasp(width=-3), "width and height must be > 0"),
    (_with_grasp(height=0), "width and height must be > 0"),
    (_with_grasp(x="12"), r"grasps\[0\]\.x must be a number"),
    (_with_grasp(y=True), r"grasps\[0\]\.y must be a number"),
    (_LINE % ("NaN", "3"), r"grasps\[0\]\.x must be finite"),  # Python's json reads NaN
    (_LINE % ("1", "1e999"), r"grasps\[0\]\.width must be finite"),  # and overflows to inf
    (_LINE % ("1", "1" + "0" * 400), r"grasps\[0\]\.width must be finite"),  # an int too big for a float
    (_with(image="../outside.png"), "escapes the folder"),
    (_with(image="photos/../../outside.png"), "escapes the folder"),
    (_with(image="/etc/a.png"), "is absolute"),
    (_with(image=7), "image must be a non-empty path string"),
    (_with(image="photos/a.txt"), "not an image file name"),
    (_with(split="val"), "split must be one of train, test"),
    (_with(part=""), "part must be a non-empty string"),
    (_with(mask="masks/a.jpg"), "mask must be a PNG"),
    (_with(mask="../m.png"), "escapes the folder"),
    (_with(image="photos/missing.png"), r"not in .*line 3: photos/missing\.png"),
    (_with(mask="masks/missing.png"), r"line 3: masks/missing\.png"),
])
def test_malformed_line_names_file_and_line(tmp_path, bad, says):
    _image(tmp_path / "photos" / "a.png")
    path = _labels(tmp_path, [GOOD, "   ", bad, GOOD])
    with pytest.raises(DatasetLayoutError) as info:
        FolderDataset(tmp_path, "train")
    message = str(info.value)
    assert str(path) in message and "line 3" in message
    assert re.search(says, message), message


def test_conflicting_splits_of_one_image(tmp_path):
    _image(tmp_path / "photos" / "a.png")
    path = _labels(tmp_path, [_with(split="train"), _with(split="test", prompt="other")])
    with pytest.raises(DatasetLayoutError, match=rf"{path}, line 2: .*line 1 gives it 'train'"):
        FolderDataset(tmp_path, "train")


def test_mask_of_another_size_is_an_error_naming_the_line(tmp_path):
    _image(tmp_path / "photos" / "a.png")
    (tmp_path / "m").mkdir()
    assert cv2.imwrite(str(tmp_path / "m" / "small.png"), np.ones((H // 2, W), np.uint8))
    path = _labels(tmp_path, [_with(mask="m/small.png", split="train")])
    ds = FolderDataset(tmp_path, "train")
    with pytest.raises(ValueError, match=rf"{path}, line 1: .*small\.png: mask is 32x12"):
        ds[0]


# --------------------------------------------------------------------------- write_folder


def _synthetic(n=8) -> list[Sample]:
    ds = SyntheticDataset("test_seen", size=n, image_size=48, absent_fraction=0.3)
    return [ds[i] for i in range(n)]


def _fields(grasps):
    return [(g.x, g.y, g.width, g.height, g.angle) for g in grasps]


def test_write_folder_round_trip_png(tmp_path):
    samples = _synthetic()
    assert any(not s.present for s in samples) and any(s.present for s in samples)
    splits = {id(s): ("test" if i % 4 == 0 else "train") for i, s in enumerate(samples)}
    out = write_folder(tmp_path / "copy", iter(samples), image_format="png", split_of=lambda s: splits[id(s)])
    assert out == tmp_path / "copy" and (out / LABELS_FILE).is_file()
    umask = os.umask(0o022)
    os.umask(umask)
    assert (out / LABELS_FILE).stat().st_mode & 0o777 == 0o666 & ~umask  # not private to this user
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    back = [*FolderDataset(out, "train"), *FolderDataset(out, "test")]
    order = [i for i in range(len(samples)) if i % 4 != 0] + [i for i in range(len(samples)) if i % 4 == 0]
    for i, b in zip(order, back):
        s = samples[i]
        assert b.prompt == s.prompt
        assert _fields(b.grasps) == _fields(s.grasps)  # exactly: floats are printed to round-trip
        assert b.present == s.present and b.meta["part"] == s.meta["part"]
        assert np.array_equal(b.image, s.image)  # PNG is lossless
        assert np.array_equal(b.mask, s.mask)


def test_write_folder_jpeg_and_shared_images(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    image[:, : W // 2] = (200, 30, 40)
    g = Grasp(10.123456789, 5.5, 7.25, 2.0, -33.3333333)
    a = Sample(image, "grasp the left half", [g], meta={"part": "left", "key": "k1"})
    b = Sample(image.copy(), "grasp the purple cow", [], meta={"present": False})
    out = write_folder(tmp_path / "o", [a, b], quality=90)
    assert [p.suffix for p in (out / "images").iterdir()] == [".jpg"]  # one image, two lines
    lines = [json.loads(t) for t in (out / LABELS_FILE).read_text().splitlines()]
    assert lines[0]["image"] == lines[1]["image"] and "split" not in lines[0] and "mask" not in lines[0]
    assert lines[0]["grasps"] == [{"x": g.x, "y": g.y, "width": g.width, "height": g.height, "angle": g.angle}]
    assert lines[1]["grasps"] == [] and "part" not in lines[1]
    split = "test" if v1_is_test_key(lines[0]["image"]) else "train"
    back = FolderDataset(out, split)
    assert len(back) == 2 and _fields(back[0].grasps) == _fields([g]) and back[1].present is False
    diff = np.abs(back[0].image.astype(int) - image)
    assert diff.mean() < 3 and diff[:, 2:10].max() <= 4  # JPEG: close (the colour edge blurs), not equal


def test_write_folder_refuses_what_the_format_cannot_say(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    with pytest.raises(ValueError, match="present target without a grasp"):
        write_folder(tmp_path / "a", [Sample(image, "p", [])])
    with pytest.raises(ValueError, match="absent target with 1 grasps"):
        write_folder(tmp_path / "b", [Sample(image, "p", [Grasp(1, 1, 1, 1)], meta={"present": False})])
    g = [Grasp(1, 1, 1, 1)]
    splits = iter(["train", "test"])
    with pytest.raises(ValueError, match="earlier sample of the same image"):
        write_folder(tmp_path / "c", [Sample(image, "p", g), Sample(image, "q", g)], split_of=lambda s: next(splits))
    with pytest.raises(ValueError, match="image_format"):
        write_folder(tmp_path / "d", [], image_format="gif")


def test_write_folder_is_atomic(tmp_path):
    image = np.zeros((H, W, 3), np.uint8)
    good = Sample(image, "first", [Grasp(3, 3, 2, 2)])
    out = write_folder(tmp_path / "o", [good], split_of=lambda s: "train")
    before = (out / LABELS_FILE).read_text()

    def failing():
        yield Sample(image + 1, "second", [Grasp(4, 4, 2, 2)])
        raise RuntimeError("the source broke half-way")

    with pytest.raises(RuntimeError, match="half-way"):
        write_folder(out, failing())
    assert (out / LABELS_FILE).read_text() == before  # the old folder still reads as it was
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    assert [s.prompt for s in FolderDataset(out, "train")] == ["first"]


def test_check_command(tmp_path):
    _small(tmp_path)
    out = subprocess.run([sys.executable, "-m", "model.data.folder", str(tmp_path)], capture_output=True, text=True,
                         cwd=REPO, check=True).stdout
    assert "train: 2 lines, 1 images, 0 absent targets, 3 grasps, 1 lines with a part" in out
    assert "test: 1 lines, 1 images, 1 absent targets, 0 grasps, 0 lines with a part" in out
    (tmp_path / LABELS_FILE).write_text('{"image": "photos/a.png"}\n')
    bad = subprocess.run([sys.executable, "-m", "model.data.folder", str(tmp_path)], capture_output=True, text=True,
                         cwd=REPO)
    assert bad.returncode == 1 and "line 1: missing field 'prompt'" in bad.stdout
