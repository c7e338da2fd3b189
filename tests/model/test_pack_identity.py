"""The pack's name (model/trainset.training_source) follows what its samples are read from,
not only the folders, the config and the keys: a grasp or prompt corrected in a folder
dataset's labels.jsonl, an image replaced, a Grasp-Anything++ label file touched each name
another pack (so the stale one is never read), while an unchanged dataset, even with its
labels.jsonl written again, keeps its name and the synthetic source keeps the name it always
had. The datasets are written in their real formats (model.data.folder.write_folder, and
model.data.synthetic.copy for Grasp-Anything++'s two roots)."""

from __future__ import annotations

import json
import os
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.grasp import Grasp
from model import trainset
from model.config import TrainConfig, apply_overrides
from model.data.folder import write_folder
from model.data.sample import Sample
from model.data.synthetic.copy import main as copy_main

INPUT = 32


def _config(*keys: str) -> TrainConfig:
    return apply_overrides(TrainConfig(), [f"model.input_size={INPUT}", *keys])


def _photos(tmp_path: Path) -> Path:
    """Eight images of one prompt each, all in the train split (one becomes validation)."""
    samples = [Sample(np.full((40, 48, 3), 25 * k, np.uint8), f"grasp thing {k}", [Grasp(20, 20, 10, 4, 9.0 * k)])
               for k in range(8)]
    return write_folder(tmp_path / "photos", samples, image_format="png", split_of=lambda s: "train")


def _folder_source(root: Path):
    name, train, _ = trainset.training_source(_config("data.source=folder", f"data.root={root}"))
    return name, train


def _edit_line(root: Path, key: str, edit) -> None:
    """Rewrite labels.jsonl with ``edit`` applied to the line of image ``key``, as a user
    correcting a label by hand would."""
    path = root / "labels.jsonl"
    lines = [json.loads(t) for t in path.read_text().splitlines()]
    for line in lines:
        if line["image"] == key:
            edit(line)
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))


def test_an_unchanged_folder_keeps_its_pack_name_even_with_its_labels_written_again(tmp_path):
    root = _photos(tmp_path)
    name, _ = _folder_source(root)
    assert _folder_source(root)[0] == name
    labels = root / "labels.jsonl"
    labels.write_bytes(labels.read_bytes())  # the same labels, a new modification time
    assert _folder_source(root)[0] == name


def _move_grasp(line):
    line["grasps"][0]["x"] += 3.5


def _reword(line):
    line["prompt"] = "grasp the other thing"


@pytest.mark.parametrize("change", ["a grasp corrected", "a prompt corrected", "an image replaced"])
def test_a_corrected_label_or_a_replaced_image_names_another_pack(tmp_path, change):
    root = _photos(tmp_path)
    name, train = _folder_source(root)
    key = train.keys[0]  # a training sample's image (one image is held out to validate)
    if change == "an image replaced":  # the same file name, other pixels: a photo taken again
        assert cv2.imwrite(str(root / key), np.random.default_rng(0).integers(0, 255, (40, 48, 3), np.uint8))
    else:
        _edit_line(root, key, _move_grasp if change == "a grasp corrected" else _reword)
    renamed = _folder_source(root)[0]
    assert renamed != name
    assert _folder_source(root)[0] == renamed  # and it stays put once the data does


def test_a_validation_sample_s_label_does_not_rename_the_training_pack(tmp_path):
    """The name covers the samples packed (sources.Subset forwards its kept samples' content)."""
    root = _photos(tmp_path)
    name, train = _folder_source(root)
    (held,) = {json.loads(t)["image"] for t in (root / "labels.jsonl").read_text().splitlines()} - set(train.keys)

    _edit_line(root, held, _move_grasp)
    assert _folder_source(root)[0] == name


@pytest.fixture()
def ga_copy(tmp_path):
    """Grasp-Anything++ as released: ``images/image/*.jpg``, ``annotations/grasp_label_positive/*.pt``
    and ``annotations/grasp_instructions/*.pkl``, with split lists of its own."""
    out = tmp_path / "ga"
    copy_main(["--layout", "grasp-anything++", "--out", str(out), "--train", "8", "--val", "2", "--test", "2",
               "--workers", "1"])
    return out


def _ga_source(root: Path):
    keys = ["data.source=grasp-anything++", f"data.root={root / 'images'}", f"data.annotations_root={root / 'annotations'}",
            f"data.splits_dir={root / 'splits'}", "data.val_split=val"]
    name, train, _ = trainset.training_source(_config(*keys))
    return name, train


def test_a_grasp_anything_label_file_touched_or_an_instruction_rewritten_names_another_pack(ga_copy):
    name, train = _ga_source(ga_copy)
    assert _ga_source(ga_copy)[0] == name
    sample = train[len(train) // 2]
    label = Path(sample.meta["label_file"])
    st = label.stat()
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))  # `touch`: a label file written again
    touched = _ga_source(ga_copy)[0]
    assert touched != name
    instruction = ga_copy / "annotations" / "grasp_instructions" / f"{label.stem}.pkl"
    instruction.write_bytes(pickle.dumps(sample.prompt + " carefully"))
    assert _ga_source(ga_copy)[0] not in (name, touched)


def test_the_synthetic_source_keeps_the_pack_name_it_always_had():
    """A function of its seed and size only (model.trainset.folder_name), as before."""
    default = apply_overrides(TrainConfig(), ["model.input_size=128"])  # the CNN's size, given (its default may be "not given")
    assert trainset.training_source(default)[0] == "synthetic-v1-train-seed0-n160000-128px-xy-logwh-cos2a-sin2a-v1-shards"
    cfg = apply_overrides(TrainConfig(), ["train_samples=500", "train_seed=3", "model.input_size=64"])
    assert trainset.training_source(cfg)[0] == "synthetic-v1-train-seed3-n500-64px-xy-logwh-cos2a-sin2a-v1-shards"


def test_grasp_anything_s_fast_content_records_are_the_readers_generic_ones(ga_copy):
    """GraspAnythingDataset.iter_content builds its paths from the index's arrays (no
    ``_Item`` a sample, for speed at a million): the same records as ``Reader.iter_content``
    makes from ``_files``."""
    from model.data.sample import Reader

    reader = _ga_source(ga_copy)[1].reader
    assert list(reader.iter_content()) == list(Reader.iter_content(reader))
    assert list(reader.iter_content([3, 0])) == list(Reader.iter_content(reader, [3, 0]))
    assert all(size is not None for _, stamps in reader.iter_content() for _, size, _ in stamps)


def _cornell(root: Path) -> Path:
    """Twelve images as released (``<dd>/pcdXXXXr.png`` with ``pcdXXXXcpos.txt``): the first
    ten are ``train``; the cpos file is read by the reader's constructor."""
    for i in range(12):
        folder = root / f"{i // 6 + 1:02d}"
        folder.mkdir(parents=True, exist_ok=True)
        assert cv2.imwrite(str(folder / f"pcd{100 + i:04d}r.png"), np.full((30, 40, 3), 9 * i, np.uint8))
        (folder / f"pcd{100 + i:04d}cpos.txt").write_text("10 10\n30 10\n30 20\n10 20\n")
    return root


def _jacquard(root: Path) -> Path:
    """Two objects of six views as released (``<hash>/<k>_<hash>_RGB.png`` with ``_grasps.txt``)."""
    for obj in ("1a2b3c4d5e", "0f9e8d7c6b"):
        folder = root / "Jacquard_Dataset_0" / obj
        folder.mkdir(parents=True)
        for k in range(6):
            assert cv2.imwrite(str(folder / f"{k}_{obj}_RGB.png"), np.full((30, 40, 3), 20 * k, np.uint8))
            (folder / f"{k}_{obj}_grasps.txt").write_text("20;15;0;12;6\n")
    return root


@pytest.mark.parametrize("source, write, label_of", [
    ("cornell", _cornell, lambda root, key: next(root.glob(f"*/{key}cpos.txt"))),
    ("jacquard", _jacquard, lambda root, key: next(root.glob(f"*/*/{key}_grasps.txt"))),
])
def test_a_cornell_or_jacquard_label_file_touched_names_another_pack(tmp_path, source, write, label_of):
    root = write(tmp_path / source)
    cfg = _config(f"data.source={source}", f"data.root={root}")
    name, train, _ = trainset.training_source(cfg)
    assert trainset.training_source(cfg)[0] == name
    label = label_of(root, train.keys[0])
    st = label.stat()
    os.utime(label, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    assert trainset.training_source(cfg)[0] != name
