"""The data interface (model/data/sources.py) and the synthetic copies in real layouts
(model/data/synthetic/copy.py): every source opens through one registry, the validation
keys are fixed by the keys alone and left out of training, and a copy of synthetic scenes
in the Grasp-Anything++ or folder layout reads and packs back to the same grasps."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from core.grasp import as_array
from model import trainset
from model.config import TrainConfig, apply_overrides
from model.data.folder import FolderDataset
from model.data.grasp_anything import GraspAnythingDataset
from model.data.common import DEFAULT_PROMPT
from model.data.sample import DatasetLayoutError
from model.data.sources import SOURCES, VAL_MAX, DataConfig, evaluation_splits, open_split, train_and_validation, validation_keys
from model.data.synthetic import SyntheticDataset
from model.data.synthetic.copy import at_release_size
from model.data.synthetic.copy import main as copy_main

TRAIN, VAL, TEST = 24, 6, 6
REPO = Path(__file__).resolve().parents[2]


def _copy(tmp_path_factory, layout: str):
    out = tmp_path_factory.mktemp("copies") / layout
    copy_main(["--layout", layout, "--out", str(out), "--train", str(TRAIN), "--val", str(VAL),
               "--test", str(TEST), "--workers", "1"])
    return out


@pytest.fixture(scope="module")
def ga_copy(tmp_path_factory):
    return _copy(tmp_path_factory, "grasp-anything++")


@pytest.fixture(scope="module")
def folder_copy(tmp_path_factory):
    return _copy(tmp_path_factory, "folder")


def ga_config(root) -> DataConfig:
    return DataConfig(source="grasp-anything++", root=str(root / "images"), annotations_root=str(root / "annotations"),
                      splits_dir=str(root / "splits"), val_split="val")


def _same_grasps(a, b) -> None:
    np.testing.assert_allclose(as_array(a), as_array(b), atol=1e-4)


def test_every_source_is_registered_with_its_test_splits():
    assert set(SOURCES) == {"synthetic", "grasp-anything", "grasp-anything++", "cornell", "jacquard", "folder"}
    assert evaluation_splits(DataConfig()) == ("test_seen", "test_unseen")
    assert evaluation_splits(DataConfig(source="cornell", root=".")) == ("test",)


@pytest.mark.parametrize("overrides, message", [
    (["data.source=imagenet"], "data.source must be one of"),
    (["data.source=cornell"], "needs data.root"),
    (["data.source=folder", "data.root=.", "data.train=all"], "grasp-anything"),
])
def test_bad_data_keys_say_what_is_wrong(overrides, message):
    with pytest.raises(ValueError, match=message):
        apply_overrides(TrainConfig(), overrides).checked()


def test_a_folder_that_is_not_there_is_named_when_the_data_is_read():
    data = apply_overrides(TrainConfig(), ["data.source=folder", "data.root=/nonexistent/photos"]).checked().data
    with pytest.raises(ValueError, match="data.root: /nonexistent/photos is not a folder"):
        train_and_validation(data)


def test_validation_keys_are_fixed_by_the_keys_alone():
    keys = [f"scene{i}" for i in range(400)]
    chosen = validation_keys(keys)
    assert len(chosen) == 50  # 5 % is 20: a small set keeps min(50, a fifth)
    # 5 % of 2,000; a fifth of 100 and of 10; 50 of 300 photos (model.finetune's documented set), not 15
    assert [len(validation_keys([f"k{i}" for i in range(n)])) for n in (2000, 100, 10, 300)] == [100, 20, 2, 50]
    assert validation_keys(list(reversed(keys)) + keys[:50]) == chosen  # order and repeats do not matter
    assert len(validation_keys([f"k{i}" for i in range(100_000)])) == VAL_MAX
    assert len(validation_keys(["a", "b"])) == 1
    with pytest.raises(DatasetLayoutError, match="at least 2"):
        validation_keys(["only"])


def test_the_grasp_anything_copy_reads_back_the_synthetic_scenes(ga_copy):
    data = ga_config(ga_copy)
    train, val = train_and_validation(data)
    scenes = [at_release_size(s) for s in SyntheticDataset("train", TRAIN, seed=0) if s.present]
    assert len(train) == len(scenes) and not set(train.keys) & set(val.keys)
    for got, want in zip(train, scenes):  # the synthetic index order, kept
        assert got.image.shape == (416, 416, 3) and got.prompt == want.prompt
        assert got.meta["part"] == (want.meta["part"] or "whole")
        _same_grasps(got.grasps, want.grasps)
    assert len(val) == sum(s.present for s in SyntheticDataset("train", VAL, seed=7_000_001))
    for split in ("test_seen", "test_unseen"):
        assert len(open_split(data, split)) == sum(s.present for s in SyntheticDataset(split, TEST))
    # without a validation list, the validation keys come out of the training keys
    train2, val2 = train_and_validation(DataConfig(**{**data.to_dict(), "val_split": ""}))
    assert len(train2) + len(val2) == len(train) and set(val2.keys) == validation_keys(train.keys)


def test_the_copy_packs_to_the_synthetic_source_s_grasps(ga_copy, tmp_path):
    cfg = apply_overrides(TrainConfig(), ["model.input_size=64", f"train_samples={TRAIN}", "data_workers=1"])
    cfg.data = ga_config(ga_copy)
    name, source, _ = trainset.training_source(cfg)
    from model.text import TextFeatures

    text = TextFeatures()
    packed = trainset.Shards(trainset.build(tmp_path, name, source, 64, 1, text, log=lambda m: None))
    cfg.data = DataConfig()
    name, source, _ = trainset.training_source(cfg)
    reference = trainset.Shards(trainset.build(tmp_path, name, source, 64, 1, text, log=lambda m: None))
    rows = np.flatnonzero(reference.column("present"))  # the copy holds the present targets only
    assert len(packed) == len(rows) and packed.column("present").all()
    got, want = packed.read(np.arange(len(packed)), prompts=True), reference.read(rows, prompts=True)
    assert [len(g) for g in got.grasps] == [len(g) for g in want.grasps]
    np.testing.assert_allclose(np.concatenate(got.grasps), np.concatenate(want.grasps), atol=2e-4)  # float32 labels at 416 px
    assert got.prompts == want.prompts
    # the images differ by the scaling and the JPEG only
    diff = np.abs(got.images.astype(int) - want.images.astype(int)).mean()
    assert diff < 4, diff


def test_the_folder_copy_reads_back_with_its_absent_targets(folder_copy):
    train = FolderDataset(folder_copy, "train")
    scenes = [at_release_size(s) for s in SyntheticDataset("train", TRAIN, seed=0)]
    scenes += [at_release_size(s) for s in SyntheticDataset("train", VAL, seed=7_000_001)]
    assert len(train) == len(scenes)
    for got, want in zip(train, scenes):
        assert got.prompt == want.prompt and got.present == want.present
        _same_grasps(got.grasps, want.grasps)
    test = FolderDataset(folder_copy, "test")
    assert len(test) == TEST and [s.prompt for s in test] == [s.prompt for s in SyntheticDataset("test_unseen", TEST)]
    data = DataConfig(source="folder", root=str(folder_copy), splits_dir=str(folder_copy / "splits"), val_split="val")
    t, v = train_and_validation(data)
    assert (len(t), len(v)) == (TRAIN, VAL)


# --------------------------------------------------------------------------- data.prompt


def _write_cornell(root: Path, n: int = 10) -> Path:
    """Cornell as released: ``<dd>/pcdXXXXr.png`` with ``pcdXXXXcpos.txt`` beside it (4 corner lines ``x y``)."""
    (root / "01").mkdir(parents=True)
    for i in range(n):
        assert cv2.imwrite(str(root / "01" / f"pcd{100 + i:04d}r.png"), np.full((24, 32, 3), 90, np.uint8))
        (root / "01" / f"pcd{100 + i:04d}cpos.txt").write_text("10 10\n20 10\n20 14\n10 14\n")
    return root


def _write_jacquard(root: Path, n: int = 10) -> Path:
    """Jacquard as released: ``<hash>/<k>_<hash>_RGB.png`` with ``<k>_<hash>_grasps.txt`` (``x;y;θ;opening;jaws``)."""
    folder = root / "Jacquard_Dataset_0" / "1a2b3c"
    folder.mkdir(parents=True)
    for k in range(n):
        assert cv2.imwrite(str(folder / f"{k}_1a2b3c_RGB.png"), np.full((24, 32, 3), 90, np.uint8))
        (folder / f"{k}_1a2b3c_grasps.txt").write_text("12;12;30;8;4\n")
    return root


@pytest.mark.parametrize("source", ["synthetic", "folder", "grasp-anything", "grasp-anything++"])
@pytest.mark.parametrize("prompt", ["grasp the mug", DEFAULT_PROMPT])
def test_data_prompt_is_refused_where_the_samples_have_their_own(source, prompt):
    # a prompt given for a source whose samples carry their own was silently ignored; given on
    # purpose it is refused, even when it is the sentence Cornell and Jacquard default to
    overrides = [f"data.source={source}", f"data.prompt={prompt}"] + ([] if source == "synthetic" else ["data.root=."])
    with pytest.raises(ValueError) as e:
        apply_overrides(TrainConfig(), overrides).checked()
    assert str(e.value) == ("data.prompt applies to cornell and jacquard only (sources without language); "
                            f"data.source={source} gives each sample its own prompt: drop data.prompt")


@pytest.mark.parametrize("source, write", [("cornell", _write_cornell), ("jacquard", _write_jacquard)])
def test_data_prompt_is_every_sample_s_prompt_of_cornell_and_jacquard(tmp_path, source, write):
    root = write(tmp_path / source)
    given = apply_overrides(TrainConfig(), [f"data.source={source}", f"data.root={root}",
                                            "data.prompt=pick up the thing"]).checked().data
    assert {s.prompt for s in open_split(given, "train")} == {"pick up the thing"}
    # not given: the default sentence, while the config records that none was given
    default = apply_overrides(TrainConfig(), [f"data.source={source}", f"data.root={root}"]).checked().data
    assert default.prompt == "" and [s.prompt for s in open_split(default, "test")] == [DEFAULT_PROMPT]
    with pytest.raises(ValueError, match="data.prompt must be a sentence, got ' '; leave it out for 'grasp the object"):
        apply_overrides(TrainConfig(), [f"data.source={source}", f"data.root={root}", "data.prompt= "]).checked()


def test_records_of_the_old_prompt_default_still_load():
    # the committed default model's record (from before data sources: no data section)
    record = torch.load(REPO / "models" / "default" / "model.pt", map_location="cpu", weights_only=True)
    assert TrainConfig.from_dict(record["train_config"]).data == DataConfig()
    # a data section as recorded while data.prompt defaulted to "grasp the object" for every
    # source: there the prompt was never given, so it reads as not given
    old = {"source": "synthetic", "root": "", "annotations_root": "", "splits_dir": "", "train": "official",
           "val_split": "", "prompt": DEFAULT_PROMPT}
    assert DataConfig.from_dict(old).checked() == DataConfig()
    assert DataConfig.from_dict({**old, "source": "folder", "root": "/photos"}).checked().prompt == ""
    assert DataConfig.from_dict({**old, "source": "cornell", "root": "/cornell"}).checked().prompt == DEFAULT_PROMPT
    with pytest.raises(ValueError, match="data.prompt applies to cornell and jacquard only"):
        DataConfig.from_dict({**old, "source": "folder", "root": "/photos", "prompt": "grasp the mug"}).checked()
