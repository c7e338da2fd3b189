"""A corrupt file among many does not stop the pack (model/trainset.build): a truncated
image, ``.pt`` label or pickle is skipped (the readers raise ``CorruptFile`` for exactly
these), named in the log and in the pack's index.json, and the shards stay dense and
consistent, packed at once or resumed; beyond ``max_corrupt`` the pack stops and lists the
files; any other error still stops it; what a reader leaves out of its split (``left_out``)
is logged and recorded too, and a training run records both in its log.jsonl. The datasets
are written in their real formats: model.data.folder.write_folder (PNG and JPEG) and
model.data.synthetic.copy for Grasp-Anything++ as released."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from core.grasp import Grasp
from model import trainset
from model.config import TrainConfig, apply_overrides
from model.data.folder import FolderDataset, write_folder
from model.data.sample import CorruptFile, Sample
from model.data.synthetic.copy import main as copy_main
from model.text import TextFeatures
from model.trainset import CorruptFilesError, Shards

sys.path.insert(0, str(Path(__file__).parent))  # the tests are not a package
from interrupted import FailsAt  # noqa: E402

INPUT, N, SHARD = 32, 7, 3
BAD = 3  # the corrupt sample: in the second shard


@pytest.fixture(scope="module")
def text() -> TextFeatures:
    return TextFeatures()


def _cut(path: Path) -> None:
    """What an interrupted copy leaves: the first half of the file."""
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _photos(tmp_path: Path, image_format: str = "png") -> tuple[Path, list[str]]:
    """N images of distinct pixels, one prompt and a grasp count of their own each (sample k
    has k + 1 grasps, so the offsets show which sample a row holds); sample BAD's file cut."""
    rng = np.random.default_rng(0)
    samples = [Sample(rng.integers(0, 255, (40, 48, 3), np.uint8), f"grasp thing {k}",
                      [Grasp(20 + j, 20, 10, 4, 9.0 * k) for j in range(k + 1)]) for k in range(N)]
    root = write_folder(tmp_path / "photos", samples, image_format=image_format, split_of=lambda s: "train")
    keys = FolderDataset(root, "train").keys
    _cut(root / keys[BAD])
    return root, [str(root / k) for k in keys]


def _pack(out: Path, dataset, text, logs: list | None = None, **kw) -> Path:
    return trainset.build(out, "pack", dataset, INPUT, 1, text, log=(logs if logs is not None else []).append,
                          shard_samples=SHARD, **kw)


@pytest.mark.parametrize("image_format", ["png", "jpg"])
def test_a_truncated_image_among_n_packs_n_minus_1_samples_and_is_named(tmp_path, text, image_format):
    root, files = _photos(tmp_path, image_format)
    dataset = FolderDataset(root, "train")
    with pytest.raises(CorruptFile, match="decode|truncated"):  # a cut JPEG decodes, grey below the cut: refused too
        dataset[BAD]
    logs: list[str] = []
    pack = Shards(_pack(tmp_path, dataset, text, logs, max_corrupt=0.2))
    assert len(pack) == N - 1 and [s["samples"] for s in pack.index["shards"]] == [3, 2, 1]
    kept = [k for k in range(N) if k != BAD]
    got = pack.read(np.arange(N - 1), prompts=True)  # the global indices stay dense: 0 .. N - 2
    assert got.prompts == [f"grasp thing {k}" for k in kept]
    assert [len(g) for g in got.grasps] == [k + 1 for k in kept]
    assert pack.column("counts").tolist() == [k + 1 for k in kept] and pack.index["grasps"] == sum(k + 1 for k in kept)
    (skipped,) = pack.index["skipped"]
    assert (skipped["index"], skipped["file"]) == (BAD, files[BAD])
    assert any(files[BAD] in line and "1 of 7 samples" in line for line in logs), logs
    meta = json.loads((pack.folder / "shard-00001" / "meta.json").read_text())
    assert (meta["start"], meta["stop"], meta["samples"]) == (3, 6, 2) and meta["skipped"] == [skipped]


def test_a_resumed_pack_keeps_the_skipped_sample_and_the_totals(tmp_path, text):
    root, files = _photos(tmp_path)
    dataset = FolderDataset(root, "train")
    at_once = Shards(_pack(tmp_path / "once", dataset, text, max_corrupt=0.2))
    with pytest.raises(RuntimeError, match="interrupted"):  # in the third shard, after the one with the corrupt file
        _pack(tmp_path / "resumed", FailsAt(dataset, 6), text, max_corrupt=0.2)
    assert (tmp_path / "resumed" / "pack" / "shard-00001").is_dir()
    resumed = Shards(_pack(tmp_path / "resumed", dataset, text, max_corrupt=0.2))
    assert resumed.index == at_once.index and len(resumed) == N - 1
    assert resumed.index["skipped"][0]["file"] == files[BAD]
    np.testing.assert_array_equal(resumed.read(np.arange(N - 1)).images, at_once.read(np.arange(N - 1)).images)


def test_beyond_max_corrupt_the_pack_stops_and_lists_the_files(tmp_path, text):
    root, files = _photos(tmp_path)
    with pytest.raises(CorruptFilesError) as stop:  # the default, 0.1 % of 7 samples: none may be skipped
        _pack(tmp_path, FolderDataset(root, "train"), text)
    message = str(stop.value)
    assert "\n" not in message and "1 of 7 samples" in message and files[BAD] in message
    assert "max_corrupt=0.001" in message and "--set max_corrupt=" in message
    assert not (tmp_path / "pack" / trainset.INDEX).exists()
    _cut(Path(files[6]))  # a second one, in the third shard
    with pytest.raises(CorruptFilesError) as stop:  # 0.2 allows one: the second stops it
        _pack(tmp_path, FolderDataset(root, "train"), text, max_corrupt=0.2)
    assert "2 of 7 samples" in str(stop.value) and files[BAD] in str(stop.value) and files[6] in str(stop.value)
    assert len(Shards(_pack(tmp_path, FolderDataset(root, "train"), text, max_corrupt=0.3))) == N - 2  # raised: it goes on


# --------------------------------------------------------------------------- Grasp-Anything++


@pytest.fixture()
def ga_copy(tmp_path):
    """Grasp-Anything++ as released (two roots, 416×416 JPEGs, .pt labels, pickled
    instructions), with split lists of its own: one sample a scene."""
    out = tmp_path / "ga"
    copy_main(["--layout", "grasp-anything++", "--out", str(out), "--train", "10", "--val", "2", "--test", "2",
               "--workers", "1"])
    return out


def _ga_config(root: Path, tmp_path: Path, *keys: str) -> TrainConfig:
    return apply_overrides(TrainConfig(), [
        "data.source=grasp-anything++", f"data.root={root / 'images'}", f"data.annotations_root={root / 'annotations'}",
        f"data.splits_dir={root / 'splits'}", "data.val_split=val", f"model.input_size={INPUT}", "data_workers=1",
        f"shard_samples={SHARD}", f"cache_dir={tmp_path / 'cache'}", *keys])


def test_a_truncated_jpeg_label_and_pickle_of_grasp_anything_are_skipped_and_named(ga_copy, tmp_path, text):
    cfg = _ga_config(ga_copy, tmp_path, "max_corrupt=0.5")
    _, train, _ = trainset.training_source(cfg)
    metas = [train[i].meta for i in range(len(train))]
    image = ga_copy / "images" / "image" / f"{metas[1]['image_id']}.jpg"
    label = Path(metas[4]["label_file"])
    instruction = ga_copy / "annotations" / "grasp_instructions" / f"{Path(metas[7]['label_file']).stem}.pkl"
    for path in (image, label, instruction):
        _cut(path)
    logs: list[str] = []
    name, train, _ = trainset.training_source(cfg)
    pack = Shards(trainset.build_for(cfg, name, train, text, logs.append))
    assert len(pack) == len(metas) - 3
    assert [(s["index"], s["file"]) for s in pack.index["skipped"]] == [(1, str(image)), (4, str(label)), (7, str(instruction))]
    line = next(line for line in logs if "skipped" in line)
    assert all(str(p) in line for p in (image, label, instruction)) and f"3 of {len(metas)} samples" in line
    kept = [m["key"] for k, m in enumerate(metas) if k not in (1, 4, 7)]
    prompts = pack.read(np.arange(len(pack)), prompts=True).prompts
    assert prompts == [train[k].prompt for k in range(len(metas)) if k not in (1, 4, 7)] and len(kept) == len(prompts)


def test_any_other_error_still_stops_the_pack(ga_copy, tmp_path, text):
    """A label file that reads but holds no valid grasp is a dataset's mistake to fix, not
    a damaged file: the pack stops there, as on a bug of ours."""
    cfg = _ga_config(ga_copy, tmp_path, "max_corrupt=0.5")
    name, train, _ = trainset.training_source(cfg)
    torch.save(torch.tensor([[1.0, 10, 10, 0, 5, 0]]), train[2].meta["label_file"])  # width 0
    name, train, _ = trainset.training_source(cfg)
    with pytest.raises(ValueError, match="no valid grasp row") as stop:
        trainset.build_for(cfg, name, train, text, lambda m: None)
    assert not isinstance(stop.value, CorruptFile)


def test_what_the_reader_left_out_is_logged_and_recorded(ga_copy, tmp_path, text):
    """A label file without its instruction (part of the public test release lacks them) is
    left out of the split by the reader; the pack's log and index.json say so."""
    cfg = _ga_config(ga_copy, tmp_path)
    _, train, _ = trainset.training_source(cfg)
    (ga_copy / "annotations" / "grasp_instructions" / f"{Path(train[0].meta['label_file']).stem}.pkl").unlink()
    logs: list[str] = []
    with pytest.warns(UserWarning, match="without instruction file"):
        folder, _ = trainset.pack(cfg, text, logs.append)
    assert Shards(folder).index["left_out"] == {"no instruction file": 1}
    assert any("left out by the reader: 1 no instruction file" in line for line in logs), logs
    logs.clear()
    with pytest.warns(UserWarning, match="without instruction file"):
        trainset.pack(cfg, text, logs.append)  # a complete pack says it again
    assert any("left out by the reader: 1 no instruction file" in line for line in logs), logs


def test_a_validation_sample_with_a_corrupt_file_is_skipped_with_a_warning_naming_it(tmp_path):
    """Validation reads about 1,000 samples before the pack: at 0.1 % corrupt, one of them
    often is, and it must not stop the run either."""
    root, files = _photos(tmp_path)
    cfg = apply_overrides(TrainConfig(), ["data.source=folder", f"data.root={root}", f"model.input_size={INPUT}"])
    _, train, validation = trainset.training_source(cfg)
    held = [f for f in files if f not in {str(root / k) for k in train.keys}]  # the validation image (one of seven)
    _cut(Path(held[0]))
    with pytest.warns(UserWarning, match=held[0]):
        assert list(validation()) == []  # its only sample skipped


TINY = ["model.input_size=32", "model.width=8", "model.dim=32", "model.heads=2", "model.fusion_layers=1",
        "model.condition_dim=32", "model.hidden=64", "model.local_grid=3", "batch_size=4", "warmup_steps=1",
        "log_every=1", "data_workers=1", "tune_steps=2", "N=50", "eval_every_minutes=1000", "bf16=false", "max_steps=1"]


def test_a_training_run_records_the_skipped_files_in_its_log(tmp_path):
    from model.train import train

    rng = np.random.default_rng(1)
    samples = [Sample(rng.integers(0, 255, (40, 48, 3), np.uint8), f"grasp thing {k}", [Grasp(20, 20, 10, 4, 0.0)])
               for k in range(40)]
    root = write_folder(tmp_path / "photos", samples, image_format="png", split_of=lambda s: "train")
    cfg = apply_overrides(TrainConfig(), TINY + ["data.source=folder", f"data.root={root}", "max_corrupt=0.1",
                                                 f"run_dir={tmp_path / 'run'}", f"cache_dir={tmp_path / 'cache'}"])
    _, source, _ = trainset.training_source(cfg)
    bad = root / source.keys[-1]  # a training sample's, not a validation one's
    _cut(bad)
    train(cfg)
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    (data,) = [r for r in rows if r["kind"] == "data"]
    assert [s["file"] for s in data["skipped"]] == [str(bad)] and data["samples"] == len(source) - 1
    assert data["left_out"] == {}
