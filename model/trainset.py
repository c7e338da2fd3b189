"""A packed training set: the samples of any source (``model.data.sources``) read or
rendered once, passed through the input pipeline, and kept in one memory-mapped array, with
the frozen text encoder's features of every distinct prompt. Training then reads batches
from memory instead of re-decoding.

Files under ``<cache>/<name>/``: ``images.npy`` (N, S, S, 3), ``labels.npz`` (grasp vectors,
counts, anchors, presence, prompt ids), ``prompts.json`` and ``text.npz`` (float16 token
features of each distinct prompt). A folder is complete once ``done`` exists, so an
interrupted build starts again rather than being used half-written.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterable

import numpy as np

from .data import sources
from .data.synthetic import DATASET_VERSION, SyntheticDataset
from .pipeline import ENCODING, anchor_of, at_input_size, grasps_to_model, model_image, transform_for

MAX_GRASPS = 8

_SOURCE = None  # the dataset being packed: set before the pool forks, read by its workers


def _render(args: tuple[int, int, int]) -> tuple[int, np.ndarray, list, list, list, list]:
    input_size, start, stop = args
    images = np.empty((stop - start, input_size, input_size, 3), np.uint8)
    vectors, prompts, present, anchors = [], [], [], []
    for k, i in enumerate(range(start, stop)):
        s = _SOURCE[i]
        tf = transform_for(s.image, input_size)
        images[k] = model_image(s.image, input_size)
        v = grasps_to_model(s.grasps, tf)[:MAX_GRASPS]
        vectors.append(v)
        anchors.append(anchor_of(v))
        prompts.append(s.prompt)
        present.append(s.present)
    return start, images, vectors, prompts, present, anchors


@dataclass
class PackedSet:
    images: np.ndarray  # (N, S, S, 3) uint8, memory-mapped
    grasps: np.ndarray  # (N, MAX_GRASPS, 6) float32 model vectors
    counts: np.ndarray  # (N,) grasps per sample
    anchors: np.ndarray  # (N, 2)
    present: np.ndarray  # (N,) bool
    prompt_ids: np.ndarray  # (N,) index into prompts
    prompts: list[str]
    text: list[np.ndarray]  # per distinct prompt: (L, 384) float16

    def __len__(self) -> int:
        return len(self.images)


def folder_name(split: str, seed: int, size: int, input_size: int) -> str:
    """Names everything a synthetic set's packed contents depend on, so that a stale cache
    is never read."""
    encoding = ENCODING.name.replace("/", "-")
    return f"{DATASET_VERSION}-{split}-seed{seed}-n{size}-{input_size}px-{encoding}"


def source_folder_name(source: str, identity: str, size: int, input_size: int) -> str:
    """The same for a dataset read from disk: ``identity`` names its folders, split and keys
    in order (``model.data.sources``), hashed."""
    encoding = ENCODING.name.replace("/", "-")
    digest = hashlib.sha256(identity.encode()).hexdigest()[:16]
    return f"{source}-{digest}-n{size}-{input_size}px-{encoding}"


def build(out_dir: Path, name: str, dataset, input_size: int, workers: int = 2, text_features=None, log=print) -> Path:
    """Read, pack and embed every sample of ``dataset`` (an indexable of ``Sample``s) into
    ``out_dir/name`` (skipped when that folder is complete)."""
    global _SOURCE
    folder = Path(out_dir) / name
    if (folder / "done").exists():
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    size = len(dataset)
    images = np.lib.format.open_memmap(folder / "images.npy", "w+", np.uint8, (size, input_size, input_size, 3))
    grasps = np.zeros((size, MAX_GRASPS, 6), np.float32)
    counts = np.zeros(size, np.int64)
    anchors = np.zeros((size, 2), np.float32)
    present = np.zeros(size, bool)
    prompts: list[str] = [""] * size

    chunk = 500
    jobs = [(input_size, a, min(a + chunk, size)) for a in range(0, size, chunk)]
    start_time, done = time.perf_counter(), 0
    _SOURCE = dataset
    with get_context("fork").Pool(workers) as pool:
        for start, imgs, vecs, prs, pres, ancs in pool.imap_unordered(_render, jobs):
            stop = start + len(imgs)
            images[start:stop] = imgs
            for k, v in enumerate(vecs):
                counts[start + k] = len(v)
                grasps[start + k, : len(v)] = v
            anchors[start:stop] = ancs
            present[start:stop] = pres
            prompts[start:stop] = prs
            done += len(imgs)
            rate = done / (time.perf_counter() - start_time)
            log(f"packed {done}/{size} samples ({rate:.0f}/s, {(size - done) / rate:.0f} s left)")
    _SOURCE = None
    images.flush()

    distinct = sorted(set(prompts))
    index = {p: i for i, p in enumerate(distinct)}
    log(f"embedding {len(distinct)} distinct prompts with the frozen text encoder")
    text_features.add(distinct)
    feats = [text_features._cache[p] for p in distinct]
    lengths = np.array([len(f) for f in feats])
    np.savez(folder / "text.npz", features=np.concatenate(feats), lengths=lengths)
    (folder / "prompts.json").write_text(json.dumps(distinct))
    np.savez(
        folder / "labels.npz", grasps=grasps, counts=counts, anchors=anchors, present=present,
        prompt_ids=np.array([index[p] for p in prompts]),
    )
    (folder / "done").write_text(f"{size} samples\n")
    return folder


def load(folder: Path) -> PackedSet:
    folder = Path(folder)
    if not (folder / "done").exists():
        raise FileNotFoundError(f"{folder} is not a complete packed training set (no 'done' file)")
    labels = np.load(folder / "labels.npz")
    text = np.load(folder / "text.npz")
    splits = np.cumsum(text["lengths"])[:-1]
    return PackedSet(
        images=np.load(folder / "images.npy", mmap_mode="r"),
        grasps=labels["grasps"], counts=labels["counts"], anchors=labels["anchors"],
        present=labels["present"], prompt_ids=labels["prompt_ids"],
        prompts=json.loads((folder / "prompts.json").read_text()),
        text=np.split(text["features"], splits),
    )


def training_source(cfg) -> tuple[str, Any, Callable[[], Iterable]]:
    """The training samples of ``cfg.data``'s source: (the packed folder's name, the
    dataset to pack, a function giving the validation samples, made one at a time as they
    are iterated).

    The synthetic source draws ``train_samples`` scenes of ``train_seed`` and validates on
    ``val_samples`` of ``val_seed``; a source on disk trains on its training split less the
    validation keys (``model.data.sources.train_and_validation``), whose samples are kept
    at the model's input size (``pipeline.at_input_size``)."""
    data, size = cfg.data, cfg.model.input_size
    if data.source == sources.SYNTHETIC:
        name = folder_name("train", cfg.train_seed, cfg.train_samples, size)
        return (name, SyntheticDataset("train", cfg.train_samples, seed=cfg.train_seed),
                lambda: SyntheticDataset("train", cfg.val_samples, seed=cfg.val_seed))
    train, val = sources.train_and_validation(data)
    folders = {k: str(Path(v).resolve()) if v and k in ("root", "annotations_root", "splits_dir") else v
               for k, v in data.to_dict().items()}
    identity = json.dumps({"data": folders, "keys": train.keys}, sort_keys=True)
    return (source_folder_name(data.source, identity, len(train), size), train,
            lambda: (at_input_size(s, size) for s in val))
