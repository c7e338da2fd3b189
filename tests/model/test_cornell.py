"""CornellDataset on a small dataset written to tmp_path in the release's layout."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.grasp import Grasp, angle_difference
from model.data import DEFAULT_PROMPT
from model.data.cornell import CornellDataset, read_cpos
from model.data.sample import DatasetLayoutError
from model.data.sample import Sample

H, W = 24, 32  # tiny stand-ins for 480x640
RED_BGR = (0, 0, 255)

# Rectangles written out by hand as (x, y) corners; y points down.
HORIZONTAL = [(10.0, 20.0), (50.0, 20.0), (50.0, 30.0), (10.0, 30.0)]  # opening 40 along x, jaws 10
S3 = 10.0 * math.sqrt(3.0)
# Turned 30 degrees counter-clockwise on screen about (100, 100): opening 40, jaws 20.
TURNED_30 = [(100 - S3 - 5, 110 - S3 / 2), (100 + S3 - 5, 90 - S3 / 2),
             (100 + S3 + 5, 90 + S3 / 2), (100 - S3 + 5, 110 + S3 / 2)]
ROUNDED = [(253.0, 319.7), (309.0, 324.0), (307.0, 350.0), (251.0, 345.0)]  # hand-drawn, like the release
NAN_RECT = [(10.0, 20.0), (float("nan"), float("nan")), (50.0, 30.0), (10.0, 30.0)]


def reference(corners_xy):
    """GR-ConvNet ``GraspRectangle`` (points stored (row, col) = (y, x)), as
    (cx, cy, length, width, angle in degrees)."""
    pts = np.array([(y, x) for x, y in corners_xy], dtype=np.float64)
    dx, dy = pts[1, 1] - pts[0, 1], pts[1, 0] - pts[0, 0]
    angle = (np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2
    width = math.hypot(pts[2, 1] - pts[1, 1], pts[2, 0] - pts[1, 0])
    cy, cx = pts.mean(axis=0)
    return cx, cy, math.hypot(dx, dy), width, math.degrees(angle)


def _cpos_text(rects) -> str:
    lines = []
    for rect in rects:
        for x, y in rect:
            lines.append("NaN NaN" if math.isnan(x) else f"{x:.6f} {y:.6f}")  # as the release writes them
    return "\n".join(lines) + "\n"


def write_cornell(root: Path, n=12, per_folder=6, rects=None) -> list[str]:
    """``n`` images pcd0100.. in folders 01, 02, ...; returns the keys in sorted order."""
    keys = []
    for i in range(n):
        folder = root / f"{i // per_folder + 1:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        key = f"pcd{100 + i:04d}"
        img = np.zeros((H, W, 3), np.uint8)
        img[:] = RED_BGR
        assert cv2.imwrite(str(folder / f"{key}r.png"), img)
        (folder / f"{key}cpos.txt").write_text(_cpos_text(rects or [HORIZONTAL, NAN_RECT, TURNED_30]))
        (folder / f"{key}cneg.txt").write_text(_cpos_text([HORIZONTAL]))  # never read
        (folder / f"{key}.txt").write_text("# point cloud, never read\n")
        keys.append(key)
    return keys


def test_reads_the_release_layout(tmp_path):
    keys = write_cornell(tmp_path)
    assert CornellDataset.SPLITS == ("train", "test")
    test = CornellDataset(tmp_path)  # default split: test
    assert len(test) == 2 and test.keys == keys[10:]  # floor(0.9 * 12) = 10 train
    s = test[0]
    assert isinstance(s, Sample) and s.image.shape == (H, W, 3) and tuple(s.image[0, 0]) == (255, 0, 0)
    assert s.prompt == DEFAULT_PROMPT == "grasp the object"
    assert s.mask is None
    assert s.meta == {"dataset": "cornell", "key": "pcd0110", "split": "test", "part": None, "present": True,
                      "prompt_kind": "template", "file": "02/pcd0110", "skipped_rectangles": 1}
    assert len(s.grasps) == 2  # the NaN rectangle is skipped whole
    h, t = s.grasps
    assert (h.x, h.y, h.width, h.height, h.angle) == (30.0, 25.0, 40.0, 10.0, 0.0)
    assert (t.x, t.y, t.width, t.height, t.angle) == pytest.approx((100, 100, 40, 20, 30))
    assert np.allclose(h.corners(), HORIZONTAL) and np.allclose(t.corners(), TURNED_30, atol=1e-5)
    train = CornellDataset(tmp_path, "train", prompt="  pick it up ")
    assert train.keys == keys[:10] and train[0].prompt == "pick it up" and train[-1].meta["split"] == "train"
    with pytest.raises(IndexError):
        test[2]


@pytest.mark.parametrize("rect", [HORIZONTAL, TURNED_30, ROUNDED, HORIZONTAL[::-1], TURNED_30[1:] + TURNED_30[:1]])
def test_conversion_matches_gr_convnet(tmp_path, rect):
    path = tmp_path / "pcd0100cpos.txt"
    path.write_text(_cpos_text([rect]))
    (g,), skipped = read_cpos(path)
    cx, cy, length, width, angle = reference(rect)
    assert skipped == 0
    assert (g.x, g.y, g.width, g.height) == pytest.approx((cx, cy, length, width), abs=1e-5)  # floats, not rounded
    assert angle_difference(g, Grasp(0, 0, 1, 1, angle)) < 1e-5


def test_split_is_the_sorted_list_and_all_nan_images_are_left_out(tmp_path):
    keys = write_cornell(tmp_path, n=21, per_folder=10)
    # the last image: every rectangle NaN
    (tmp_path / "03" / "pcd0120cpos.txt").write_text(_cpos_text([NAN_RECT, NAN_RECT]))
    train, test = CornellDataset(tmp_path, "train"), CornellDataset(tmp_path, "test")
    assert train.keys == keys[:18]  # floor(0.9 * 21) = 18: the division counts the empty image
    assert test.keys == keys[18:20] and test.left_out == {"no usable rectangle (all NaN or zero size)": 1}
    assert train.left_out == {}


def test_flat_layout_and_splits_dir(tmp_path):
    keys = write_cornell(tmp_path / "x", n=4)
    flat = tmp_path / "flat"
    flat.mkdir()
    for p in (tmp_path / "x" / "01").iterdir():
        p.rename(flat / p.name)
    assert CornellDataset(flat, "train").keys == keys[:3]
    lists = tmp_path / "lists"
    lists.mkdir()
    (lists / "test.txt").write_text("pcd0102\npcd0100\n")
    ds = CornellDataset(flat, "test", splits_dir=lists)
    assert ds.keys == ["pcd0102", "pcd0100"]  # the list's order
    with pytest.raises(DatasetLayoutError, match=r"lists.train\.txt"):
        CornellDataset(flat, "train", splits_dir=lists)
    (lists / "train.txt").write_text("pcd0101\npcd9999\n")
    with pytest.raises(DatasetLayoutError, match="pcd9999"):
        CornellDataset(flat, "train", splits_dir=lists)


@pytest.mark.parametrize("text, says", [
    ("1 2\n3 4\n5 6\n", "3 non-blank lines, expected 4"),
    ("1 2\n3 4 5\n5 6\n7 8\n", r"line 2: expected two numbers 'x y', got '3 4 5'"),
    ("1 2\n3 4\nfive 6\n7 8\n", r"line 3: expected two numbers"),
])
def test_malformed_cpos_names_file_and_line(tmp_path, text, says):
    write_cornell(tmp_path, n=2)
    bad = tmp_path / "01" / "pcd0101cpos.txt"
    bad.write_text(text)
    with pytest.raises(ValueError, match=says) as info:
        CornellDataset(tmp_path, "test")
    assert str(bad) in str(info.value)


def test_layout_errors(tmp_path):
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        CornellDataset(tmp_path / "nothing")
    (tmp_path / "01").mkdir()
    (tmp_path / "01" / "readme.txt").write_text("hi")
    with pytest.raises(DatasetLayoutError, match=r"expected <dd>/pcdXXXXr\.png .*sub-folders: 01"):
        CornellDataset(tmp_path)
    write_cornell(tmp_path / "d", n=2)
    (tmp_path / "d" / "01" / "pcd0101r.png").unlink()
    with pytest.raises(DatasetLayoutError, match=r"no image beside them .*pcd0101r\.png"):
        CornellDataset(tmp_path / "d")
    write_cornell(tmp_path / "e", n=2, per_folder=1)
    (tmp_path / "e" / "02" / "pcd0101r.png").rename(tmp_path / "e" / "02" / "pcd0100r.png")
    (tmp_path / "e" / "02" / "pcd0101cpos.txt").rename(tmp_path / "e" / "02" / "pcd0100cpos.txt")
    with pytest.raises(DatasetLayoutError, match="pcd0100 is twice"):
        CornellDataset(tmp_path / "e")
    write_cornell(tmp_path / "f", n=2)
    with pytest.raises(ValueError, match="valid splits: train, test"):
        CornellDataset(tmp_path / "f", "test_seen")
    with pytest.raises(ValueError, match="prompt must be a non-empty string"):
        CornellDataset(tmp_path / "f", prompt="")
