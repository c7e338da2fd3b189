"""GraspAnythingDataset and safe_pickle on small real datasets written to tmp_path."""

from __future__ import annotations

import hashlib
import math
import os
import pickle
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from core.grasp import Grasp
from model.data import safe_pickle
from model.data.grasp_anything import (
    SPLITS_DIR,
    TEST_FRACTION,
    DatasetLayoutError,
    GraspAnythingDataset,
    held_out_keys,
    label_rows_to_grasps,
    load_split_keys,
    split_names,
    split_order,
    v1_is_test_key,
)
from model.data.sample import Sample

REPO = Path(__file__).resolve().parents[2]


def _keys(version: str, filename: str) -> list[str]:
    return [k for k in (SPLITS_DIR / version / filename).read_text().split() if k]


V1_SEEN = _keys("grasp-anything", "seen.txt")
V1_UNSEEN = _keys("grasp-anything", "unseen.txt")
V2_TRAIN = _keys("grasp-anything++", "train_seen.txt")
V2_TEST_SEEN = _keys("grasp-anything++", "test_seen.txt")
V2_TEST_UNSEEN = _keys("grasp-anything++", "test_unseen.txt")

# Real keys, so the split filtering is exercised. v1: one seen key in test_seen, one in train.
V1_TEST_KEY = next(k for k in V1_SEEN if v1_is_test_key(k))
V1_TRAIN_KEY = next(k for k in V1_SEEN if not v1_is_test_key(k))
V1_UNSEEN_KEY = V1_UNSEEN[0]
V2_TEST_KEYS = [k for k in V2_TEST_SEEN if k.startswith(V2_TEST_SEEN[0].rsplit("_", 1)[0])][:2]
V2_TRAIN_KEY = next(k for k in V2_TRAIN if k not in set(V2_TEST_SEEN))
FAKE_KEY = "0" * 64 + "_0"  # in no split list

H, W = 48, 64
RED_BGR = (0, 0, 255)  # what cv2 writes; the dataset must give RGB (255, 0, 0)


# --------------------------------------------------------------------------- builders


def _split_key(key: str) -> tuple[str, int]:
    image_id, obj = key.rsplit("_", 1)
    return image_id, int(obj)


def _write_image(root: Path, image_id: str, color=RED_BGR) -> None:
    (root / "image").mkdir(parents=True, exist_ok=True)
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = color
    assert cv2.imwrite(str(root / "image" / f"{image_id}.jpg"), img)


def _write_pickle(path: Path, obj, protocol=2) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(pickle.dumps(obj, protocol=protocol))


def _write_label(path: Path, rows) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save(torch.tensor(rows, dtype=torch.float32), path)


def _write_mask(path: Path, shape=(H, W)) -> np.ndarray:
    path.parent.mkdir(parents=True, exist_ok=True)
    m = np.zeros(shape, np.uint8)
    m[: shape[0] // 2, : shape[1] // 4] = 7  # nonzero, not 1: must still read as True
    np.save(path, m)
    return m


LABEL_ROWS = [[1.0, 20.0, 10.0, 12.0, 6.0, 30.0], [0.5, 30.0, 20.0, 8.0, 4.0, -45.0]]
NAMES = ["red mug", "blue bowl", "spoon"]


def build_v1(root: Path, prompt_dir="prompt", keys=(V1_TEST_KEY, V1_TRAIN_KEY, V1_UNSEEN_KEY, FAKE_KEY)):
    for key in keys:
        image_id, obj = _split_key(key)
        _write_image(root, image_id)
        _write_label(root / "grasp_label_positive" / f"{key}.pt", LABEL_ROWS)
        _write_pickle(root / prompt_dir / f"{image_id}.pkl", ("a scene with things", NAMES))
        _write_mask(root / "mask" / f"{key}.npy")


def build_v2(
    root: Path,
    ann: Path | None = None,
    labels="positive_grasp",
    masks="mask",
    mask_by_stem=True,
    mask_shape=(H, W),
):
    ann = ann or root
    keys = [*V2_TEST_KEYS, V2_TRAIN_KEY, FAKE_KEY]
    instructions = {}
    for n, key in enumerate(keys):
        image_id, obj = _split_key(key)
        _write_image(root, image_id)
        _write_pickle(ann / "prompt" / f"{image_id}.pkl", ("a scene", NAMES))
        for part in ("0", "1"):
            stem = f"{key}_{part}"
            _write_label(ann / labels / f"{stem}.pt", LABEL_ROWS)
            text = f"hold object {obj} by part {part}"
            # Forgiving instruction formats: str, list, tuple, dict holding one sentence.
            stored = [text, [text], (text,), {"instruction": text}][(2 * n + int(part)) % 4]
            _write_pickle(ann / "grasp_instructions" / f"{stem}.pkl", stored)
            instructions[stem] = text
            if mask_by_stem:
                _write_mask(ann / masks / f"{stem}.npy", mask_shape)
        if not mask_by_stem:
            _write_mask(ann / masks / f"{key}.npy", mask_shape)
    return instructions


# --------------------------------------------------------------------------- label conversion


def gr_convnet_polygon(row) -> np.ndarray:
    """The reference: GR-ConvNet ``Grasp(center=[y, x], angle=-theta rad, length=w,
    width=h).as_gr`` written out, as (row, col) points, converted to (x, y)."""
    _, x, y, w, h, theta = row
    a = -theta / 180.0 * math.pi
    cy, cx, L, Wd = y, x, w, h
    xo, yo = math.cos(a), math.sin(a)
    y1, x1 = cy + L / 2 * yo, cx - L / 2 * xo
    y2, x2 = cy - L / 2 * yo, cx + L / 2 * xo
    pts_rc = [
        (y1 - Wd / 2 * xo, x1 - Wd / 2 * yo),
        (y2 - Wd / 2 * xo, x2 - Wd / 2 * yo),
        (y2 + Wd / 2 * xo, x2 + Wd / 2 * yo),
        (y1 + Wd / 2 * xo, x1 + Wd / 2 * yo),
    ]
    return np.array([(c, r) for r, c in pts_rc])


def _same_points(a: np.ndarray, b: np.ndarray) -> bool:
    """Same set of 4 points (any order)."""
    return all(np.min(np.linalg.norm(b - p, axis=1)) < 1e-6 for p in a) and all(
        np.min(np.linalg.norm(a - p, axis=1)) < 1e-6 for p in b
    )


def test_theta_clockwise_becomes_negative_angle():
    (g,) = label_rows_to_grasps([[1, 100, 50, 40, 20, 30]])
    assert (g.x, g.y, g.width, g.height, g.angle) == (100, 50, 40, 20, -30)


def test_theta_90_corners_by_eye():
    (g,) = label_rows_to_grasps(torch.tensor([1.0, 100, 50, 40, 20, 90]))  # single (6,) row
    c = g.corners()
    assert np.allclose([c[:, 1].min(), c[:, 1].max()], [30, 70])  # opening 40 along y
    assert np.allclose([c[:, 0].min(), c[:, 0].max()], [90, 110])  # jaws 20 along x


def test_theta_0_corners_by_eye():
    (g,) = label_rows_to_grasps(np.array([[1.0, 100, 50, 40, 20, 0]]))
    c = g.corners()
    assert np.allclose([c[:, 0].min(), c[:, 0].max()], [80, 120])
    assert np.allclose([c[:, 1].min(), c[:, 1].max()], [40, 60])


@pytest.mark.parametrize("theta", [0, 30, -30, 45, 90, -90, 120, 179, -170])
def test_corners_match_gr_convnet_reference(theta):
    row = [0.9, 123.4, 56.7, 40.0, 15.0, theta]
    (g,) = label_rows_to_grasps([row])
    assert _same_points(g.corners(), gr_convnet_polygon(row))


def test_random_rows_match_reference():
    rng = np.random.default_rng(0)
    rows = np.column_stack(
        [rng.uniform(0, 1, 50), rng.uniform(0, 416, (50, 2)), rng.uniform(1, 80, (50, 2)), rng.uniform(-180, 180, 50)]
    )
    grasps = label_rows_to_grasps(rows)
    assert len(grasps) == 50
    for g, row in zip(grasps, rows):
        assert _same_points(g.corners(), gr_convnet_polygon(row))


def test_invalid_rows_dropped():
    rows = [
        [1, 10, 10, 5, 5, 0],
        [1, float("nan"), 10, 5, 5, 0],
        [1, 10, 10, 0, 5, 0],
        [1, 10, 10, 5, -1, 0],
        [1, 10, 10, 5, 5, float("inf")],
    ]
    assert label_rows_to_grasps(rows) == [Grasp(10, 10, 5, 5, 0)]
    assert label_rows_to_grasps(torch.zeros((0, 6))) == []
    with pytest.raises(ValueError, match="6"):
        label_rows_to_grasps([[1, 2, 3]])


# --------------------------------------------------------------------------- splits


def test_v1_hash_division_deterministic_disjoint_90_10():
    train = load_split_keys("grasp-anything", "train")
    test = load_split_keys("grasp-anything", "test_seen")
    seen = set(V1_SEEN)
    assert train | test == seen and not train & test
    assert abs(len(test) / len(seen) - TEST_FRACTION) < 0.015
    # The rule, written out; and independent of Python's hash seed (rerun in a subprocess).
    rule = {k for k in V1_SEEN if int(hashlib.sha256(k.encode()).hexdigest()[:8], 16) % 10 == 0}
    assert test == rule
    out = subprocess.run(
        [sys.executable, "-c", "from model.data.grasp_anything import load_split_keys as f;"
         "print(len(f('grasp-anything', 'test_seen')))"],
        cwd=REPO, env={**os.environ, "PYTHONHASHSEED": "123", "PYTHONPATH": str(REPO)},
        capture_output=True, text=True, check=True,
    )
    assert int(out.stdout) == len(test)


def test_split_lists_match_shipped_files():
    assert load_split_keys("grasp-anything++", "train") == set(V2_TRAIN)
    assert load_split_keys("grasp-anything++", "test_seen") == set(V2_TEST_SEEN)
    assert load_split_keys("grasp-anything++", "test_unseen") == set(V2_TEST_UNSEEN)
    assert load_split_keys("grasp-anything", "test_unseen") == set(V1_UNSEEN)
    assert split_names("grasp-anything++") == ("train", "test_seen", "test_unseen")


# --------------------------------------------------------------------------- v1


@pytest.mark.parametrize("prompt_dir", ["prompt", "scene_description"])
def test_v1_read_back(tmp_path, prompt_dir):
    build_v1(tmp_path, prompt_dir)
    ds = GraspAnythingDataset(tmp_path, "test_seen")
    assert ds.version == "grasp-anything" and len(ds) == 1 and ds.keys == [V1_TEST_KEY]
    s = ds[0]
    assert isinstance(s, Sample)
    assert s.image.shape == (H, W, 3) and s.image.dtype == np.uint8
    assert np.abs(s.image.astype(int) - [255, 0, 0]).max() <= 3  # RGB, not BGR
    image_id, obj = _split_key(V1_TEST_KEY)
    assert s.prompt == "grasp the " + NAMES[obj]
    assert s.grasps == label_rows_to_grasps(LABEL_ROWS)
    assert s.grasps[0].angle == -30
    assert s.mask.dtype == bool and s.mask.shape == (H, W)
    assert s.mask[: H // 2, : W // 4].all() and s.mask.sum() == (H // 2) * (W // 4)
    assert s.meta == {
        "dataset": "grasp-anything",
        "key": V1_TEST_KEY,
        "image_id": image_id,
        "object_id": obj,
        "part": None,
        "split": "test_seen",
        "label_file": str(tmp_path / "grasp_label_positive" / f"{V1_TEST_KEY}.pt"),
        "prompt_kind": "object",
        "present": True,
    }


def test_v1_split_filtering(tmp_path):
    build_v1(tmp_path)
    assert GraspAnythingDataset(tmp_path, "train").keys == [V1_TRAIN_KEY]
    assert sorted(GraspAnythingDataset(tmp_path, "seen").keys) == sorted([V1_TEST_KEY, V1_TRAIN_KEY])
    assert GraspAnythingDataset(tmp_path, "unseen").keys == [V1_UNSEEN_KEY]
    assert GraspAnythingDataset(tmp_path, "test_unseen").keys == [V1_UNSEEN_KEY]


def test_v1_mask_absent_is_none(tmp_path):
    build_v1(tmp_path)
    (tmp_path / "mask" / f"{V1_TEST_KEY}.npy").unlink()
    assert GraspAnythingDataset(tmp_path, "test_seen")[0].mask is None


# --------------------------------------------------------------------------- v2


def _check_v2(ds, instructions, split="test_seen"):
    assert ds.version == "grasp-anything++"
    assert sorted(set(ds.keys)) == sorted(V2_TEST_KEYS)  # train and fake keys excluded
    assert len(ds) == 2 * len(V2_TEST_KEYS)  # two parts each
    for s in ds:
        stem = f"{s.meta['key']}_{s.meta['part']}"
        assert s.prompt == instructions[stem]
        assert s.meta["prompt_kind"] == "instruction" and s.meta["split"] == split
        assert s.meta["object_id"] == _split_key(s.meta["key"])[1]
        assert s.meta["label_file"].endswith(f"{stem}.pt")
        assert s.grasps == label_rows_to_grasps(LABEL_ROWS)
        assert s.mask.shape == (H, W) and s.mask.dtype == bool
        assert s.mask[: H // 2, : W // 4].all() and s.mask.sum() == (H // 2) * (W // 4)


def test_v2_positive_grasp_and_mask(tmp_path):
    instructions = build_v2(tmp_path)
    _check_v2(GraspAnythingDataset(tmp_path, "test_seen"), instructions)
    assert set(GraspAnythingDataset(tmp_path, "train").keys) == {V2_TRAIN_KEY}


def test_v2_grasp_label_part_mask_separate_annotations_resized_mask(tmp_path):
    root, ann = tmp_path / "images", tmp_path / "ann"
    # Part masks at half resolution: resized (nearest) to the image.
    instructions = build_v2(root, ann, "grasp_label", "part_mask", mask_shape=(H // 2, W // 2))
    ds = GraspAnythingDataset(root, "test_seen", annotations_root=ann, version="grasp-anything++")
    _check_v2(ds, instructions)


def test_v2_object_masks_are_not_part_masks(tmp_path):
    # a <hash>_<obj>.npy mask is the whole object's: a part's mask matches its full stem only
    build_v2(tmp_path, mask_by_stem=False)
    assert all(s.mask is None for s in GraspAnythingDataset(tmp_path, "test_seen"))


BASE_ROWS = [[1.0, 5.0, 5.0, 3.0, 2.0, 0.0]]  # the base release's whole-object labels
NEGATIVE_ROWS = [[0.0, 40.0, 40.0, 9.0, 9.0, 80.0]]


def build_as_released(images: Path, ann: Path, keys=None) -> dict[str, str]:
    """The Grasp-Anything++ download as released (annotations only: grasp_instructions/,
    grasp_label_positive/, grasp_label_negative/, part_mask/), its images in the base
    Grasp-Anything release's root, which holds its own grasp_label_positive/ (whole
    objects), mask/ and scene_description/ beside image/."""
    instructions = {}
    for key in keys or [*V2_TEST_KEYS, V2_TRAIN_KEY]:
        image_id, obj = _split_key(key)
        _write_image(images, image_id)
        _write_label(images / "grasp_label_positive" / f"{key}.pt", BASE_ROWS)
        _write_mask(images / "mask" / f"{key}.npy")
        _write_pickle(images / "scene_description" / f"{image_id}.pkl", ("a scene", NAMES))
        for part in ("skin", "stem"):
            stem = f"{key}_{part}"
            _write_label(ann / "grasp_label_positive" / f"{stem}.pt", LABEL_ROWS)
            _write_label(ann / "grasp_label_negative" / f"{stem}.pt", NEGATIVE_ROWS)
            instructions[stem] = f"Lift object {obj} by its {part}."
            _write_pickle(ann / "grasp_instructions" / f"{stem}.pkl", instructions[stem])
            _write_mask(ann / "part_mask" / f"{stem}.npy")
    return instructions


def test_v2_as_released_two_roots(tmp_path):
    images, ann = tmp_path / "grasp-anything", tmp_path / "grasp-anything++"
    instructions = build_as_released(images, ann)
    ds = GraspAnythingDataset(images, "test_seen", annotations_root=ann, version="grasp-anything++")
    assert sorted(set(ds.keys)) == sorted(V2_TEST_KEYS) and len(ds) == 2 * len(V2_TEST_KEYS)
    for s in ds:
        stem = f"{s.meta['key']}_{s.meta['part']}"
        assert s.prompt == instructions[stem]
        # positives of the annotations root only: never the negatives, never the base release's labels
        assert s.meta["label_file"] == str(ann / "grasp_label_positive" / f"{stem}.pt")
        assert s.grasps == label_rows_to_grasps(LABEL_ROWS)
        assert s.mask is not None and s.mask.sum() == (H // 2) * (W // 4)
    # the base release's own mask/ (whole objects) is never a part mask
    (ann / "part_mask").rename(tmp_path / "elsewhere")
    ds = GraspAnythingDataset(images, "test_seen", annotations_root=ann, version="grasp-anything++")
    assert all(s.mask is None for s in ds)


def test_v2_lgd_layout_masks_beside_the_images(tmp_path):
    # LGD's loader: positive_grasp/ and grasp_instructions/, with prompt/ and mask/ beside image/
    images, ann = tmp_path / "images", tmp_path / "ann"
    instructions = build_v2(images, ann, "positive_grasp", "mask")
    (ann / "mask").rename(images / "mask")
    (ann / "prompt").rename(images / "prompt")
    ds = GraspAnythingDataset(images, "test_seen", annotations_root=ann, version="grasp-anything++")
    _check_v2(ds, instructions)


def test_own_split_lists_keep_their_order_and_all_leaves_out_the_test_lists(tmp_path):
    images, ann, lists = tmp_path / "images", tmp_path / "ann", tmp_path / "splits"
    keys = [*V2_TEST_KEYS, V2_TRAIN_KEY]
    build_as_released(images, ann, keys)
    lists.mkdir()
    (lists / "train.txt").write_text("\n".join(reversed(keys)) + "\n")
    (lists / "test_seen.txt").write_text(keys[0] + "\n")
    (lists / "test_unseen.txt").write_text("")
    ds = GraspAnythingDataset(images, "train", annotations_root=ann, version="grasp-anything++", splits_dir=lists)
    assert ds.keys == [k for k in reversed(keys) for _ in range(2)]  # the list's order, parts together
    every = GraspAnythingDataset(images, "all", annotations_root=ann, version="grasp-anything++", splits_dir=lists)
    assert set(every.keys) == set(keys[1:])
    with pytest.raises(DatasetLayoutError,
                       match=r"no split list .*val\.txt \(it holds test_seen.txt, test_unseen.txt, train.txt\)"):
        GraspAnythingDataset(images, "val", annotations_root=ann, version="grasp-anything++", splits_dir=lists)


# Real seen keys on both sides of the v1 hash rule, so that a list the rule filtered would lose some.
V1_RULE_TEST = [k for k in V1_SEEN if v1_is_test_key(k)][:3]
V1_RULE_TRAIN = [k for k in V1_SEEN if not v1_is_test_key(k)][:3]


def _write_lists(folder: Path, **lists: list[str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for split, keys in lists.items():
        (folder / f"{split}.txt").write_text("".join(f"{k}\n" for k in keys))
    return folder


def test_v1_own_split_lists_are_taken_as_written(tmp_path):
    # the base release's layout (grasp_label_positive/, scene_description/, mask/ beside image/)
    # with lists of one's own that mix keys the hash rule puts in train and in test_seen:
    # they are the split as listed, in the list's order, never divided again by the rule
    unseen = V1_UNSEEN[:2]
    build_v1(tmp_path / "ga", "scene_description", keys=[*V1_RULE_TEST, *V1_RULE_TRAIN, *unseen])
    train = [V1_RULE_TRAIN[1], V1_RULE_TEST[0], V1_RULE_TRAIN[0], V1_RULE_TEST[1]]
    test_seen = [V1_RULE_TRAIN[2], V1_RULE_TEST[2]]
    lists = _write_lists(tmp_path / "splits", train=train, test_seen=test_seen, test_unseen=unseen[:1])
    for split, keys in (("train", train), ("test_seen", test_seen), ("test_unseen", unseen[:1])):
        assert GraspAnythingDataset(tmp_path / "ga", split, splits_dir=lists).keys == keys
        assert list(split_order("grasp-anything", split, lists)) == keys
    # data.train=all: every key in neither test list of one's own, whichever side of the rule
    assert held_out_keys("grasp-anything", lists) == {*test_seen, unseen[0]}
    every = GraspAnythingDataset(tmp_path / "ga", "all", splits_dir=lists)
    assert sorted(every.keys) == sorted([*train, unseen[1]])
    # the shipped lists (no splits_dir) still divide seen by the rule
    assert GraspAnythingDataset(tmp_path / "ga", "train").keys == sorted(V1_RULE_TRAIN)
    assert GraspAnythingDataset(tmp_path / "ga", "test_seen").keys == sorted(V1_RULE_TEST)


def test_own_split_lists_errors_are_the_other_readers(tmp_path):
    # as Cornell, Jacquard and folder (model.data.common.read_split_order): a missing list names
    # its path and what the folder holds, a key without a label file is counted and named
    build_v1(tmp_path / "ga", keys=[*V1_RULE_TEST, *V1_RULE_TRAIN])
    lists = _write_lists(tmp_path / "splits", train=[*V1_RULE_TRAIN, FAKE_KEY, "not_a_key"], test_seen=V1_RULE_TEST)
    with pytest.raises(DatasetLayoutError, match=r"2 of its 5 keys are not in this grasp-anything dataset") as e:
        GraspAnythingDataset(tmp_path / "ga", "train", splits_dir=lists)
    message = str(e.value)
    assert str(lists / "train.txt") in message and f"e.g. {FAKE_KEY}, not_a_key)" in message
    assert f"{sorted([*V1_RULE_TEST, *V1_RULE_TRAIN])[0]}.pt" in message  # what its label files look like
    with pytest.raises(DatasetLayoutError, match=r"no split list .*seen\.txt \(it holds test_seen.txt, train.txt\)"):
        GraspAnythingDataset(tmp_path / "ga", "seen", splits_dir=lists)
    with pytest.raises(DatasetLayoutError,
                       match=r"no split list .*test_unseen\.txt .*; write it, or name it unseen\.txt"):
        GraspAnythingDataset(tmp_path / "ga", "all", splits_dir=lists)  # held out: every test list
    with pytest.raises(DatasetLayoutError, match=r"no split list .*nowhere.train\.txt \(that folder does not exist\)"):
        GraspAnythingDataset(tmp_path / "ga", "train", splits_dir=tmp_path / "nowhere")
    (lists / "test_seen.txt").write_text("\n")
    with pytest.raises(DatasetLayoutError, match=r"test_seen\.txt: lists no key"):
        GraspAnythingDataset(tmp_path / "ga", "test_seen", splits_dir=lists)
    # the release's own name for a whole split is read as well: unseen.txt for test_unseen
    (lists / "unseen.txt").write_text(f"{V1_RULE_TRAIN[0]}\n")
    assert GraspAnythingDataset(tmp_path / "ga", "test_unseen", splits_dir=lists).keys == [V1_RULE_TRAIN[0]]


def test_own_split_keys_without_instructions_are_left_out_not_unknown(tmp_path):
    # Grasp-Anything++'s public test release lacks the instructions of part of its label
    # files: a listed key whose label files have no instruction is skipped and counted,
    # only a key with no label file at all is unknown
    images, ann = tmp_path / "grasp-anything", tmp_path / "grasp-anything++"
    keys = [*V2_TEST_KEYS, V2_TRAIN_KEY]
    build_as_released(images, ann, keys)
    for part in ("skin", "stem"):
        (ann / "grasp_instructions" / f"{keys[1]}_{part}.pkl").unlink()
    lists = _write_lists(tmp_path / "splits", test_seen=keys)
    with pytest.warns(UserWarning, match="2 of 6 label files"):
        ds = GraspAnythingDataset(images, "test_seen", annotations_root=ann, version="grasp-anything++",
                                  on_missing="skip", splits_dir=lists)
    assert ds.keys == [keys[0], keys[0], keys[2], keys[2]] and ds.left_out == {"no instruction file": 2}
    (lists / "test_seen.txt").write_text("\n".join([*keys, FAKE_KEY]) + "\n")
    with pytest.raises(DatasetLayoutError, match=rf"1 of its 4 keys .*e\.g\. {FAKE_KEY}\)"):
        GraspAnythingDataset(images, "test_seen", annotations_root=ann, version="grasp-anything++",
                             on_missing="skip", splits_dir=lists)


def test_the_index_of_a_large_split_holds_about_a_hundred_bytes_a_sample(tmp_path):
    """At a million samples the reader's index must not hold a dataset's worth of Python
    objects (a list of path records took ~2 KB a sample, 2 GB at 1M, copied into every
    forked packer worker): what the reader keeps once built is measured with tracemalloc.
    The files need only exist for the index (they are read when a sample is)."""
    import tracemalloc

    images, ann, lists, n = tmp_path / "images", tmp_path / "ann", tmp_path / "splits", 3000
    for folder in (images / "image", ann / "grasp_label_positive", ann / "grasp_instructions", ann / "part_mask"):
        folder.mkdir(parents=True)
    keys = [f"{hashlib.sha256(str(i).encode()).hexdigest()}_{i % 3}" for i in range(n)]
    for i, key in enumerate(keys):
        (images / "image" / f"{key.split('_')[0]}.jpg").touch()
        stem = f"{key}_{i % 2}"
        (ann / "grasp_label_positive" / f"{stem}.pt").touch()
        (ann / "grasp_instructions" / f"{stem}.pkl").touch()
        if i % 5 == 0:
            (ann / "part_mask" / f"{stem}.npy").touch()
    lists.mkdir()
    (lists / "train.txt").write_text("\n".join(reversed(keys)) + "\n")
    (lists / "test_seen.txt").write_text("")
    (lists / "test_unseen.txt").write_text("")
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        ds = GraspAnythingDataset(images, "train", annotations_root=ann, version="grasp-anything++", splits_dir=lists)
        kept = sum(d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename"))
    finally:
        tracemalloc.stop()
    assert len(ds) == n and ds.keys == list(reversed(keys))
    assert kept / n < 200, f"the reader keeps {kept / n:.0f} bytes a sample"
    last = ds._items[n - 1]  # the first key of the listing: its paths rebuilt from the index
    assert (last.key, last.part) == (keys[0], "0")
    assert last.label == str(ann / "grasp_label_positive" / f"{keys[0]}_0.pt")
    assert last.image == str(images / "image" / f"{keys[0].split('_')[0]}.jpg")
    assert last.mask == str(ann / "part_mask" / f"{keys[0]}_0.npy") and ds._items[n - 2].mask is None


# --------------------------------------------------------------------------- errors


def test_empty_folder_names_layouts_tried(tmp_path):
    with pytest.raises(DatasetLayoutError) as e:
        GraspAnythingDataset(tmp_path)
    msg = str(e.value)
    for text in ("grasp-anything:", "grasp-anything++:", "grasp_label_positive/", "scene_description/",
                 "positive_grasp/", "grasp_label/", "grasp_instructions/", "image/", "is empty"):
        assert text in msg


def test_unrelated_folder_lists_what_was_found(tmp_path):
    for name in ("images", "labels", "readme.txt"):
        (tmp_path / name).mkdir() if "." not in name else (tmp_path / name).write_text("x")
    with pytest.raises(DatasetLayoutError, match="3 entries") as e:
        GraspAnythingDataset(tmp_path)
    assert "images/, labels/, readme.txt" in str(e.value)


def test_missing_root(tmp_path):
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        GraspAnythingDataset(tmp_path / "nope")


def test_unknown_split_lists_valid_ones(tmp_path):
    build_v2(tmp_path)
    with pytest.raises(ValueError, match="train, test_seen, test_unseen") as e:
        GraspAnythingDataset(tmp_path, "seen")
    assert "'seen'" in str(e.value)
    build_v1(tmp_path / "v1")
    with pytest.raises(ValueError, match="seen, unseen, train, test_seen, test_unseen"):
        GraspAnythingDataset(tmp_path / "v1", "val")


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError, match="on_missing"):
        GraspAnythingDataset(tmp_path, on_missing="ignore")
    with pytest.raises(ValueError, match="version"):
        GraspAnythingDataset(tmp_path, version="grasp-anything-v3")


def test_split_selects_nothing(tmp_path):
    build_v1(tmp_path, keys=(FAKE_KEY,))
    with pytest.raises(DatasetLayoutError, match="selects none of the 1 label files") as e:
        GraspAnythingDataset(tmp_path, "test_seen")
    assert FAKE_KEY in str(e.value)


def test_missing_images_named_and_skip(tmp_path):
    instructions = build_v2(tmp_path)
    image_id = _split_key(V2_TEST_KEYS[0])[0]
    (tmp_path / "image" / f"{image_id}.jpg").unlink()
    # Both test keys share an image (same hash): all 4 test label files lack it.
    other = next(k for k in V2_TEST_SEEN if _split_key(k)[0] != image_id)
    _write_image(tmp_path, _split_key(other)[0])
    _write_label(tmp_path / "positive_grasp" / f"{other}_0.pt", LABEL_ROWS)
    _write_pickle(tmp_path / "grasp_instructions" / f"{other}_0.pkl", "pick it up")
    with pytest.raises(DatasetLayoutError) as e:
        GraspAnythingDataset(tmp_path, "test_seen")
    msg = str(e.value)
    assert "4 of 5 label files" in msg and str(tmp_path / "image" / f"{image_id}.jpg") in msg
    assert "on_missing='skip'" in msg
    with pytest.warns(UserWarning, match="4 of 5") as record:
        ds = GraspAnythingDataset(tmp_path, "test_seen", on_missing="skip")
    assert len(record) == 1  # once, not per file
    assert ds.keys == [other] and ds[0].prompt == "pick it up"


def test_missing_instruction_named(tmp_path):
    build_v2(tmp_path)
    stem = f"{V2_TEST_KEYS[0]}_1"
    (tmp_path / "grasp_instructions" / f"{stem}.pkl").unlink()
    with pytest.raises(DatasetLayoutError, match="1 without instruction") as e:
        GraspAnythingDataset(tmp_path, "test_seen")
    assert f"{stem}.pkl" in str(e.value)


def test_everything_missing_with_skip_still_errors(tmp_path):
    build_v1(tmp_path)
    (tmp_path / "image" / f"{_split_key(V1_TEST_KEY)[0]}.jpg").unlink()
    with pytest.warns(UserWarning), pytest.raises(DatasetLayoutError, match="no sample is left"):
        GraspAnythingDataset(tmp_path, "test_seen", on_missing="skip")


def test_label_without_valid_row_names_file(tmp_path):
    build_v1(tmp_path)
    label = tmp_path / "grasp_label_positive" / f"{V1_TEST_KEY}.pt"
    _write_label(label, [[1, 10, 10, 0, 5, 0]])
    with pytest.raises(ValueError, match="no valid grasp row") as e:
        GraspAnythingDataset(tmp_path, "test_seen")[0]
    assert str(label) in str(e.value)


def test_undecodable_image_names_file(tmp_path):
    build_v1(tmp_path)
    image = tmp_path / "image" / f"{_split_key(V1_TEST_KEY)[0]}.jpg"
    image.write_bytes(b"not a jpeg")
    with pytest.raises(ValueError, match="decode") as e:
        GraspAnythingDataset(tmp_path, "test_seen")[0]
    assert str(image) in str(e.value)


# --------------------------------------------------------------------------- indexing


def test_indexing_and_iteration(tmp_path):
    build_v2(tmp_path)
    ds = GraspAnythingDataset(tmp_path, "test_seen")
    n = len(ds)
    assert n == 4
    assert ds[-1].meta == ds[n - 1].meta and ds[-n].meta == ds[0].meta
    for bad in (n, -n - 1, 100):
        with pytest.raises(IndexError, match=f"index {bad} out of range.*{n} samples"):
            ds[bad]
    assert [s.meta["label_file"] for s in ds] == [ds[i].meta["label_file"] for i in range(n)]


def test_label_loader_imports_torch_lazily():
    code = (
        "import sys, model.data; before = 'torch' in sys.modules;"
        "import model.data.grasp_anything; print(before or 'torch' not in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env={**os.environ, "PYTHONPATH": str(REPO)},
                         capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"


# --------------------------------------------------------------------------- safe pickle


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo hi",))


class _EvilTouch:
    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (os.system, (f"touch {self.path}",))


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_safe_pickle_refuses_os_system(tmp_path, protocol):
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps(_Evil(), protocol=protocol))
    with pytest.raises(safe_pickle.UnsafePickleError) as e:
        safe_pickle.load_pickle(path)
    assert isinstance(e.value, pickle.UnpicklingError)
    assert str(path) in str(e.value) and "system" in str(e.value)
    with pytest.raises(safe_pickle.UnsafePickleError, match="<bytes>"):
        safe_pickle.loads(path.read_bytes())


@pytest.mark.parametrize("protocol", range(pickle.HIGHEST_PROTOCOL + 1))
def test_safe_pickle_accepts_plain_data(protocol):
    data = {
        "list": [1, 2.5, None, True],
        "tuple": ("scene", ["mug", "bowl"]),
        "set": {1, 2},
        "frozenset": frozenset({"a"}),
        "str": "grasp the mug ünïcode",
        "bytes": b"\x00\xffraw",
        "nested": {0: [(1, 2)]},
    }
    assert safe_pickle.loads(pickle.dumps(data, protocol=protocol)) == data


def test_safe_pickle_refuses_other_builtins():
    with pytest.raises(safe_pickle.UnsafePickleError, match="builtins.eval"):
        safe_pickle.loads(b"cbuiltins\neval\n(S'1+1'\ntR.")


def test_dataset_refuses_malicious_instruction(tmp_path):
    build_v2(tmp_path)
    marker = tmp_path / "pwned"
    stem = f"{V2_TEST_KEYS[0]}_0"
    _write_pickle(tmp_path / "grasp_instructions" / f"{stem}.pkl", _EvilTouch(marker))
    ds = GraspAnythingDataset(tmp_path, "test_seen")
    i = ds.keys.index(V2_TEST_KEYS[0])  # part 0 sorts first
    with pytest.raises(safe_pickle.UnsafePickleError, match=stem):
        ds[i]
    assert not marker.exists()
