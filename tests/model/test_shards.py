"""The pack's shards (model/trainset.py) and the stream that reads them (model/stream.py),
on small synthetic and folder datasets with the real text encoder: a pack interrupted and
resumed is the one packed at once, stale and half-written shards are refused, every grasp
of a sample is kept, and the readers of 2 gloo processes × 2 loader workers each draw from
their own part, together from all of it."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from core.grasp import Grasp
from model import trainset
from model.config import TrainConfig, apply_overrides
from model.data.folder import FolderDataset, write_folder
from model.data.sample import Sample
from model.data.synthetic import SyntheticDataset
from model.stream import ShardStream, WeightedDraws, batch_of, loader, part_indices
from model.text import TextFeatures
from model.trainset import ShardError, Shards

sys.path.insert(0, str(Path(__file__).parent))  # the tests are not a package
from interrupted import FailsAt  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SIZE, SHARD, INPUT = 50, 20, 32


@pytest.fixture(scope="module")
def text() -> TextFeatures:
    return TextFeatures()


def _pack(folder: Path, dataset, text, name="pack", shard=SHARD) -> Path:
    return trainset.build(folder, name, dataset, INPUT, 1, text, log=lambda m: None, shard_samples=shard)


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def whole(tmp_path_factory, text) -> Path:
    return _pack(tmp_path_factory.mktemp("whole"), SyntheticDataset("train", SIZE, seed=3), text)


def test_a_pack_interrupted_and_resumed_is_the_pack_made_at_once(whole, tmp_path, text):
    dataset = SyntheticDataset("train", SIZE, seed=3)
    with pytest.raises(Exception, match="interrupted"):
        _pack(tmp_path, FailsAt(dataset, 45), text)  # in the third shard
    folder = tmp_path / "pack"
    assert not (folder / trainset.INDEX).exists()
    assert sorted(p.name for p in folder.iterdir()) == ["shard-00000", "shard-00001", "shard-00002.tmp"]
    finished = (folder / "shard-00000" / "images.npy").stat().st_mtime_ns
    assert _pack(tmp_path, dataset, text) == folder
    assert (folder / "shard-00000" / "images.npy").stat().st_mtime_ns == finished  # not packed again
    assert _files(folder) == _files(whole)


def test_the_pack_holds_the_samples_in_order(whole):
    pack, dataset = Shards(whole), SyntheticDataset("train", SIZE, seed=3)
    assert len(pack) == SIZE and [s["samples"] for s in pack.index["shards"]] == [20, 20, 10]
    idx = [49, 0, 21, 20, 19]
    got = pack.read(idx, prompts=True)
    for k, i in enumerate(idx):
        want = dataset[i]
        assert got.prompts[k] == want.prompt and got.present[k] == want.present
        assert len(got.grasps[k]) == len(want.grasps) and got.text[k].dtype == np.float16
    # read in any order, the same rows
    again = pack.read(sorted(idx))
    np.testing.assert_array_equal(got.images[np.argsort(idx)], again.images)
    with pytest.raises(IndexError):
        pack.read([SIZE])


def test_a_stale_pack_or_shard_is_refused(whole, tmp_path, text):
    dataset = SyntheticDataset("train", SIZE, seed=3)
    # the same name packed with another shard size: the index's identity differs
    with pytest.raises(ShardError, match="stale"):
        _pack(whole.parent, dataset, text, shard=25)
    # an unfinished pack beside a shard of another pack
    folder = tmp_path / "pack"
    with pytest.raises(Exception, match="interrupted"):
        _pack(tmp_path, FailsAt(dataset, 25), text)
    meta_path = folder / "shard-00000" / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["identity"]["text_encoder"] = "another/encoder"
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ShardError, match="shard-00000 is stale.*another/encoder"):
        _pack(tmp_path, dataset, text)


def test_a_half_written_shard_is_refused(whole, tmp_path):
    import shutil

    copy = tmp_path / "pack"
    shutil.copytree(whole, copy)
    Shards(copy).read([0, 25])
    path = copy / "shard-00001" / "images.npy"
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(ShardError, match="shard-00001/images.npy is .* bytes, its meta.json says"):
        Shards(copy).read([25])
    (copy / trainset.INDEX).unlink()
    with pytest.raises(ShardError, match="not a complete pack"):
        Shards(copy)


def test_a_sample_keeps_all_its_30_grasps(tmp_path, text):
    image = np.full((60, 80, 3), 90, np.uint8)
    many = [Grasp(10 + 2 * k, 20 + k, 12, 4, 3.0 * k) for k in range(30)]
    samples = [Sample(image, "grasp the long bar", many), Sample(image, "grasp the cube", many[:2])]
    root = write_folder(tmp_path / "photos", samples, image_format="png", split_of=lambda s: "train")
    pack = Shards(_pack(tmp_path, FolderDataset(root, "train"), text))
    got = pack.read([0, 1], prompts=True)
    counts = {p: len(g) for p, g in zip(got.prompts, got.grasps)}
    assert counts == {"grasp the long bar": 30, "grasp the cube": 2}
    batch = batch_of(got)
    assert batch["grasps"].shape[1] == 30 and sorted(batch["grasp_mask"].sum(1).tolist()) == [2, 30]


def test_a_real_source_is_balanced_by_its_readers_parts_not_by_the_synthetic_grammar(tmp_path, text):
    """A folder's ``part`` field decides a sample's part: a prompt that only happens to read
    like the synthetic grammar's ("by its handle") with no part field is the whole object,
    and a part the grammar does not know ("spout") is counted as given."""
    image = np.full((60, 80, 3), 90, np.uint8)
    grasp = [Grasp(30, 30, 12, 4, 0.0)]
    samples = [Sample(image, "grasp the mug by its handle", grasp),  # no part field: whole
               Sample(image, "hold the kettle at the spout", grasp, meta={"part": "spout"}),
               Sample(image, "grasp the pan by its handle", grasp, meta={"part": "handle"})]
    root = write_folder(tmp_path / "photos", samples, image_format="png", split_of=lambda s: "train")
    pack = Shards(_pack(tmp_path, FolderDataset(root, "train"), text))
    assert pack.part_frequencies() == {"": 1 / 3, "spout": 1 / 3, "handle": 1 / 3}
    synthetic = Shards(_pack(tmp_path, SyntheticDataset("train", 20, seed=0), text, name="synthetic"))
    scenes = SyntheticDataset("train", 20, seed=0)
    assert sum(synthetic.part_frequencies().values()) == pytest.approx(1.0)
    assert synthetic.column("part_ids").shape == (20,)
    named = {p: sum((scenes[i].meta["part"] or "") == p for i in range(20)) / 20 for p in synthetic.part_frequencies()}
    assert named == synthetic.part_frequencies()


def test_the_pack_command_packs_a_training_configuration_ahead_of_training(tmp_path):
    """``python -m model.trainset`` with model.train's keys: the folder it prints is the
    complete pack of the source's training split, where model.train looks for it."""
    samples = [Sample(np.full((40, 40, 3), 10 * k, np.uint8), f"grasp thing {k}", [Grasp(20, 20, 10, 4, 9.0 * k)])
               for k in range(12)]
    root = write_folder(tmp_path / "photos", samples, image_format="png", split_of=lambda s: "train")
    keys = ["data.source=folder", f"data.root={root}", f"model.input_size={INPUT}", f"cache_dir={tmp_path / 'cache'}",
            "data_workers=1", "shard_samples=5"]
    done = subprocess.run([sys.executable, "-m", "model.trainset", *[a for kv in keys for a in ("--set", kv)]], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    folder = Path(done.stdout.strip())
    assert folder == tmp_path / "cache" / trainset.training_source(apply_overrides(TrainConfig(), keys))[0]
    pack = Shards(folder)
    train_split = FolderDataset(root, "train")
    assert len(pack) == len(train_split) - len(trainset.sources.validation_keys(train_split.keys))
    assert [s["samples"] for s in pack.index["shards"]] == [5] * (len(pack) // 5) + ([len(pack) % 5] if len(pack) % 5 else [])
    assert "data: folder" in done.stderr and "packed" in done.stderr


def test_the_parts_interleave_and_cover_the_pack():
    parts = [part_indices(10, p, 4) for p in range(4)]
    assert np.array_equal(np.sort(np.concatenate(parts)), np.arange(10))
    assert parts[1].tolist() == [1, 5, 9]
    with pytest.raises(ValueError, match="fewer than its 12 readers"):
        part_indices(10, 0, 12)


def test_weighted_draws_are_numpys_choice_made_once():
    """The stream's sampler draws exactly what ``rng.choice(N, n, p=)`` draws from the same
    generator state (the batches of every recipe stay what they were), without rebuilding
    the distribution each call."""
    weights = np.random.default_rng(3).random(10_000) ** 4 + 1e-3
    p = weights / weights.sum()
    draws, old, new = WeightedDraws(p), np.random.default_rng([0, 7]), np.random.default_rng([0, 7])
    for n in (64, 1, 300):
        assert np.array_equal(draws(new, n), old.choice(len(p), n, p=p))


def test_draws_follow_the_part_balance(whole):
    pack = Shards(whole)
    idx = np.arange(len(pack))
    names = np.array([sh.parts[j] for sh in map(pack.shard, range(len(pack.index["shards"]))) for j in sh.part_ids])
    assert len(names) == len(pack)
    uniform, balanced = pack.draw_weights(idx, 0.0), pack.draw_weights(idx, 0.5)
    assert np.allclose(uniform, 1)
    balanced /= balanced.sum()
    freq = {n: np.mean(names == n) for n in set(names)}
    share = {n: balanced[names == n].sum() for n in set(names)}
    rare, common = min(freq, key=freq.get), max(freq, key=freq.get)
    assert share[rare] > freq[rare] and share[common] < freq[common]
    assert np.isclose(share[rare] / share[common], (freq[rare] / freq[common]) ** 0.5)


def test_one_process_stream_draws_from_the_whole_pack(whole):
    stream = ShardStream(whole, 16, 0.0, [0])
    seen = set()
    for _, batch in zip(range(30), loader(stream, 0, pin_memory=False)):
        seen.update(batch["index"].tolist())
        assert batch["image"].shape == (16, 3, INPUT, INPUT)
    assert seen == set(range(SIZE))


def test_two_gloo_processes_with_two_workers_each_read_their_own_parts(whole, tmp_path):
    out = tmp_path / "seen"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(REPO / "tests" / "model" / "shard_readers.py"), str(whole), str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=REPO,
                          env=os.environ | {"OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)})
    assert proc.returncode == 0, proc.stderr[-3000:]
    readers = {}
    for rank in (0, 1):
        for worker, seen in json.loads((out / f"rank{rank}.json").read_text()).items():
            readers[(rank, int(worker))] = set(seen)
    assert len(readers) == 4
    for (rank, worker), seen in readers.items():  # each reader drew from its part, and all of it
        assert seen == set(part_indices(SIZE, rank * 2 + worker, 4).tolist()), (rank, worker)
    assert set().union(*readers.values()) == set(range(SIZE))


def test_a_replay_share_of_every_batch_comes_from_the_replay_pack(whole, tmp_path, text):
    """A fine-tune's replay: round(share × batch) samples of each batch from the second
    pack, after the main pack's, each as that pack holds it."""
    replay = _pack(tmp_path, SyntheticDataset("train", 30, seed=99), text, name="replay")
    stream = ShardStream(whole, 10, 0.0, [0], replay=replay, replay_share=0.3)
    main, other = Shards(whole), Shards(replay)
    seen = set()
    for _, batch in zip(range(100), loader(stream, 0, pin_memory=False)):  # 300 replayed draws of 30 samples
        index = batch["index"].numpy()
        assert (index[:7] < SIZE).all() and (index[7:] >= SIZE).all()
        seen.update(index[7:] - SIZE)
        expected = batch_of(main.read(index[:7]) + other.read(index[7:] - SIZE))
        for key in ("image", "grasps", "text"):
            assert torch.equal(batch[key], expected[key]), key
    assert seen == set(range(30))
    with pytest.raises(ValueError, match="leaves no sample"):
        ShardStream(whole, 10, 0.0, [0], replay=replay, replay_share=0.99)


def test_a_source_pack_is_named_by_its_keys_fed_one_at_a_time_as_by_their_list():
    """``source_digest`` hashes the keys as they stream; without content records its digest
    is that of the JSON of the whole list (what named the packs before the names covered
    what each sample is read from: tests/model/test_pack_identity.py)."""
    import hashlib
    import json

    from model.trainset import source_digest

    folders = {"root": "/data/ga", "source": "grasp-anything++", "splits_dir": None}
    for keys in ([], ["a_1"], ["a_1", "b_2", 'q"uote_3', "ünï_4"]):
        whole = hashlib.sha256(json.dumps({"data": folders, "keys": keys}, sort_keys=True).encode()).hexdigest()
        assert source_digest(folders, iter(keys)) == whole
