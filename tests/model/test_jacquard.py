"""JacquardDataset on a small dataset written to tmp_path in the release's layout."""

from __future__ import annotations

import math
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.grasp import Grasp
from model.data import DEFAULT_PROMPT
from model.data.sample import DatasetLayoutError
from model.data.jacquard import JacquardDataset, jacquard_lines_to_grasps
from model.data.sample import Sample

H = W = 32  # tiny stand-ins for 1024x1024
RED_BGR = (0, 0, 255)
HASH_A, HASH_B = "1a2b3c4d5e", "0f9e8d7c6b"  # B sorts first although it is in the later part folder

# By eye: centre (100, 100), opening 40, jaws 20. theta = 0: opening along x.
# theta = 30 CLOCKWISE on screen: the opening runs right and DOWN, our angle is -30:
# u = (cos 30, sin 30), v = (-sin 30, cos 30); p0 = c - 20u - 10v, p1 = c + 20u - 10v, ...
S3 = 10.0 * math.sqrt(3.0)
CORNERS_0 = [(80, 90), (120, 90), (120, 110), (80, 110)]
CORNERS_30 = [(100 - S3 + 5, 90 - S3 / 2), (100 + S3 + 5, 110 - S3 / 2),
              (100 + S3 - 5, 110 + S3 / 2), (100 - S3 - 5, 90 + S3 / 2)]
# four lines; the last two share position and angle and differ only in jaw size; the file
# ends without a newline, on a two-digit number
GRASPS_TXT = "100;100;0;40;20\n100;100;30;40;20\n50.5;60.25;-45;30;10\n50.5;60.25;-45;30;12"


def reference_corners(line: str) -> np.ndarray:
    """GR-ConvNet: ``Grasp(np.array([y, x]), -theta / 180 * pi, w, h).as_gr`` written out,
    its (row, col) points turned into (x, y)."""
    x, y, theta, length, width = (float(v) for v in line.split(";"))
    angle = -theta / 180.0 * np.pi
    center = (y, x)
    xo, yo = np.cos(angle), np.sin(angle)
    y1, x1 = center[0] + length / 2 * yo, center[1] - length / 2 * xo
    y2, x2 = center[0] - length / 2 * yo, center[1] + length / 2 * xo
    rc = [(y1 - width / 2 * xo, x1 - width / 2 * yo), (y2 - width / 2 * xo, x2 - width / 2 * yo),
          (y2 + width / 2 * xo, x2 + width / 2 * yo), (y1 + width / 2 * xo, x1 + width / 2 * yo)]
    return np.array([(c, r) for r, c in rc])


def write_jacquard(root: Path, views=6, text=GRASPS_TXT, masks=True) -> list[str]:
    """Two objects of ``views`` views each, nested as in the release; the keys, sorted."""
    keys = []
    for part, obj in (("Jacquard_Dataset_0", HASH_A), ("Jacquard_Dataset_1", HASH_B)):
        folder = root / part / obj
        folder.mkdir(parents=True)
        for k in range(views):
            key = f"{k}_{obj}"
            img = np.zeros((H, W, 3), np.uint8)
            img[:] = RED_BGR
            assert cv2.imwrite(str(folder / f"{key}_RGB.png"), img)
            (folder / f"{key}_grasps.txt").write_text(text)
            (folder / f"{key}_perfect_depth.tiff").write_bytes(b"never read")
            if masks:
                m = np.zeros((H, W), np.uint8)
                m[8:16, 4:12] = 255
                assert cv2.imwrite(str(folder / f"{key}_mask.png"), m)
            keys.append(key)
    return sorted(keys, key=lambda k: (k.split("_", 1)[1], k))


def test_reads_the_release_layout(tmp_path):
    keys = write_jacquard(tmp_path)
    assert keys[0] == f"0_{HASH_B}"
    assert JacquardDataset.SPLITS == ("train", "test")
    test = JacquardDataset(tmp_path)  # found under the Jacquard_Dataset_<n>/ folders
    assert test.keys == keys[10:] == [f"4_{HASH_A}", f"5_{HASH_A}"]  # floor(0.9 * 12) = 10 train
    s = test[0]
    assert isinstance(s, Sample) and s.image.shape == (H, W, 3) and tuple(s.image[0, 0]) == (255, 0, 0)
    assert s.prompt == DEFAULT_PROMPT
    assert s.mask is not None and s.mask.sum() == 64 and s.mask[8, 4]
    assert s.meta == {"dataset": "jacquard", "key": f"4_{HASH_A}", "split": "test", "part": None, "present": True,
                      "prompt_kind": "template", "object": HASH_A}
    g0, g30, g10, g12 = s.grasps  # all four kept: the last two differ only in jaw size
    assert (g0.x, g0.y, g0.width, g0.height, g0.angle) == (100, 100, 40, 20, 0)
    assert (g30.width, g30.height, g30.angle) == (40, 20, -30)
    assert np.allclose(CORNERS_30, [(87.6795, 81.3397), (122.3205, 101.3397), (112.3205, 118.6603), (77.6795, 98.6603)],
                       atol=1e-4)  # p0 -> p1 runs right and down the screen: clockwise
    assert np.allclose(g0.corners(), CORNERS_0) and np.allclose(g30.corners(), CORNERS_30)
    assert np.allclose(g30.corners(), reference_corners("100;100;30;40;20"))
    assert (g10.x, g10.y, g10.width, g10.angle) == (50.5, 60.25, 30, 45) == (g12.x, g12.y, g12.width, g12.angle)
    assert (g10.height, g12.height) == (10, 12)  # the last line, without newline, keeps its last digit
    train = JacquardDataset(tmp_path, "train", prompt="lift it")
    assert train.keys == keys[:10] and train[0].prompt == "lift it"
    with pytest.raises(IndexError):
        test[2]


def test_reference_drops_a_digit_we_do_not():
    last = GRASPS_TXT.splitlines(keepends=True)[-1]
    assert [float(v) for v in last[:-1].split(";")][-1] == 1.0  # the reference's l[:-1]
    assert jacquard_lines_to_grasps(GRASPS_TXT)[-1].height == 12.0


@pytest.mark.parametrize("line", ["100;100;0;40;20", "100;100;30;40;20", "123.4;56.7;-75;33;11",
                                  "10;20;90;15;5", "10;20;-170;15;5", "512;512;179.5;80;25"])
def test_corners_match_gr_convnet(line):
    (g,) = jacquard_lines_to_grasps(line + "\n")
    assert _same_rectangle(g.corners(), reference_corners(line))


def _same_rectangle(a, b) -> bool:
    """Same 4 points in any order (a turn by 180 degrees starts the cycle elsewhere)."""
    return all(np.min(np.linalg.norm(b - p, axis=1)) < 1e-9 for p in a)


def test_same_order_as_reference_for_folded_angles():
    # theta in [-90, 90): no fold, the reference's corner order exactly
    rng = np.random.default_rng(1)
    for _ in range(100):
        x, y = rng.uniform(0, 1024, 2)
        theta, opening, jaws = rng.uniform(-89.9, 89.9), rng.uniform(1, 90), rng.uniform(1, 40)
        line = f"{x};{y};{theta};{opening};{jaws}"
        (g,) = jacquard_lines_to_grasps(line)
        assert np.allclose(g.corners(), reference_corners(line))


def test_lines_dropped_and_malformed(tmp_path):
    text = "\n1;2;3;0;5\n1;2;3;4;-1\nnan;2;3;4;5\n\n7;8;9;10;11\r\n"  # blank, sizes <= 0, NaN, CRLF
    assert jacquard_lines_to_grasps(text) == [Grasp(7, 8, 10, 11, -9)]
    with pytest.raises(ValueError, match=r"f\.txt, line 2: expected 'x;y;theta;opening;jaws'"):
        jacquard_lines_to_grasps("1;2;3;4;5\n1;2;3;4\n", "f.txt")
    with pytest.raises(ValueError, match="line 1: .*'1,2,3,4,5'"):
        jacquard_lines_to_grasps("1,2,3,4,5")
    keys = write_jacquard(tmp_path, views=1, masks=False)
    bad = tmp_path / "Jacquard_Dataset_0" / HASH_A / f"0_{HASH_A}_grasps.txt"
    bad.write_text("1;2;3;4;5\n\nx;2;3;4;5\n")
    ds = JacquardDataset(tmp_path, "train")  # floor(0.9 * 2) = 1: the first key, HASH_B's
    assert ds.keys == keys[:1] and ds[0].mask is None
    with pytest.raises(ValueError, match=rf"{bad}, line 3"):
        JacquardDataset(tmp_path, "test")[0]
    bad.write_text("1;2;3;0;5\n")
    with pytest.raises(ValueError, match="no valid grasp line"):
        JacquardDataset(tmp_path, "test")[0]


def test_splits_dir(tmp_path):
    keys = write_jacquard(tmp_path, views=3)
    lists = tmp_path / "lists"
    lists.mkdir()
    (lists / "test.txt").write_text(f"2_{HASH_A}\n0_{HASH_B}\n")
    assert JacquardDataset(tmp_path, "test", splits_dir=lists).keys == [f"2_{HASH_A}", f"0_{HASH_B}"]
    with pytest.raises(DatasetLayoutError, match=r"lists.train\.txt"):
        JacquardDataset(tmp_path, "train", splits_dir=lists)
    (lists / "train.txt").write_text("0_nothere\n")
    with pytest.raises(DatasetLayoutError, match="0_nothere"):
        JacquardDataset(tmp_path, "train", splits_dir=lists)
    assert len(keys) == 6


def test_layout_errors_and_links(tmp_path):
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        JacquardDataset(tmp_path / "none")
    (tmp_path / "empty" / "x").mkdir(parents=True)
    with pytest.raises(DatasetLayoutError, match=r"expected <hash>/<k>_<hash>_RGB\.png"):
        JacquardDataset(tmp_path / "empty")
    write_jacquard(tmp_path / "a", views=2)
    (tmp_path / "a" / "Jacquard_Dataset_0" / HASH_A / f"1_{HASH_A}_RGB.png").unlink()
    with pytest.raises(DatasetLayoutError, match=rf"no RGB image beside them .*1_{HASH_A}_RGB\.png"):
        JacquardDataset(tmp_path / "a")
    keys = write_jacquard(tmp_path / "b", views=2)
    # a link back up the tree is walked once, not forever; a second link to one folder adds nothing
    os.symlink(tmp_path / "b", tmp_path / "b" / "Jacquard_Dataset_0" / "loop")
    os.symlink(tmp_path / "b" / "Jacquard_Dataset_1", tmp_path / "b" / "again")
    assert JacquardDataset(tmp_path / "b", "train").keys + JacquardDataset(tmp_path / "b", "test").keys == keys
    copy = tmp_path / "b" / "Jacquard_Dataset_2" / HASH_A
    copy.mkdir(parents=True)
    for p in (tmp_path / "b" / "Jacquard_Dataset_0" / HASH_A).iterdir():
        (copy / p.name).write_bytes(p.read_bytes())
    with pytest.raises(DatasetLayoutError, match=f"0_{HASH_A} is twice"):
        JacquardDataset(tmp_path / "b")
    with pytest.raises(ValueError, match="valid splits: train, test"):
        JacquardDataset(tmp_path / "a", "val")
