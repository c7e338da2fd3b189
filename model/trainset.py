"""The packed training set, in shards: the samples of any source (``model.data.sources``)
read or rendered once by parallel processes, passed through the input pipeline, and written
to disk in pieces of ``shard_samples`` samples, so that training streams them from disk
(``model.stream``) and neither the packer nor a trainer holds a dataset in memory.

``<cache>/<name>/shard-00000/`` ... each hold (n samples, m grasps, p distinct prompts):

    images.npy      (n, S, S, 3) uint8   the model's input images (letterboxed, S = input size)
    grasps.npy      (m, 6) float32       every grasp of every sample, as model vectors
    offsets.npy     (n + 1,) int64       sample i's grasps are grasps[offsets[i]:offsets[i + 1]]
    anchors.npy     (n, 2) float32       the grounding target (pipeline.anchor_of)
    present.npy     (n,) bool            whether the prompt's target is in the image
    prompt_ids.npy  (n,) int32           into prompts.json, the shard's distinct prompts
    part_ids.npy    (n,) int32           into parts.json, the part each prompt names ("" = whole object)
    text.npy        (Σ L, D) float16     the frozen text encoder's token features of each distinct
    text_offsets.npy (p + 1,) int64      prompt, computed once a prompt and shard
    image_tokens.npy (n, N, D') float16  only in a pack for a frozen pretrained image tower
                                         (networks.ImageFeatures): its patch tokens of each image
    meta.json       the pack's identity, the shard's sample range and each file's size

``index.json`` lists the shards with their sample counts and named-part counts, the samples
skipped for a corrupt file (``skipped``: each one's index in the source, file and error; also
in its shard's meta.json, so a resumed pack keeps them) and what the source's reader left out
of its split (``left_out``, by reason); it is written last, so a pack without it is
unfinished. A sample whose file is corrupt (``CorruptFile``: a truncated image, ``.pt`` or
pickle) is left out of its shard, whose rows stay dense, up to ``max_corrupt`` of the samples;
beyond, the pack stops (``CorruptFilesError``) and names them. A shard is written to ``shard-K.tmp/``
and renamed when complete: an interrupted pack redoes only its unfinished shards. A shard
whose identity (format, source, input size, encoding, text encoder, image tower if any,
shard size) is not the pack's, or whose files are not the size its meta.json says, is refused, never read.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import os
import shutil
import sys
import warnings
from collections import Counter
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from .data import sources
from .data.sample import CorruptFile, DatasetLayoutError
from .data.synthetic import DATASET_VERSION, SyntheticDataset
from .data.synthetic.prompts import named_part
from .pipeline import ENCODING, anchor_of, at_input_size, grasps_to_model, model_image, transform_for

FORMAT = "llgd-shards/1"
SHARD_SAMPLES = 1000  # ~49 MB of 128-px images a shard: few enough files at 1M samples
INDEX = "index.json"
ARRAYS = ("images", "grasps", "offsets", "anchors", "present", "prompt_ids", "part_ids", "text", "text_offsets")
TOKENS = "image_tokens"  # the array a pack for a frozen image tower adds
MAX_CORRUPT = 0.001  # TrainConfig.max_corrupt's default (read there): the share of samples a pack may skip for a corrupt file
SHOWN = 5  # corrupt files a message names

_SOURCE = None  # the dataset being packed: set before the pool forks, read by its workers


class ShardError(Exception):
    """A pack that must not be read: stale (another identity) or half-written."""


class CorruptFilesError(DatasetLayoutError):
    """More of the source's samples have a corrupt file than ``max_corrupt`` allows: a
    dataset's fault, said in one line with the files to replace (a DatasetLayoutError, as a
    layout mistake is)."""


def caches_image_tokens(cfg) -> bool:
    """Whether ``cfg``'s packs store a frozen pretrained image tower's patch tokens."""
    from .towers import is_pretrained

    m = cfg.model
    return cfg.image_feature_cache and is_pretrained(m.encoder) and not m.encoder_train_layers


def features_tag(cfg) -> str:
    """What a pack's folder name adds for its features: nothing for MiniLM's text and no
    image tokens (the names packs always had), else a hash of the text encoder's spec and
    of the image tower's, so that switching encoders never meets a "stale" pack (its
    meta.json's identity still refuses other weights under the same folder)."""
    specs = ([] if cfg.model.text_encoder == "minilm" else [f"text={cfg.model.text_encoder}"]) + (
        [f"image={cfg.model.encoder}"] if caches_image_tokens(cfg) else [])
    return "-features-" + hashlib.sha256(" ".join(specs).encode()).hexdigest()[:8] if specs else ""


def folder_name(split: str, seed: int, size: int, input_size: int, tag: str = "") -> str:
    """Names everything a synthetic set's packed contents depend on, so that a stale cache
    is never read (``tag``: ``features_tag``)."""
    encoding = ENCODING.name.replace("/", "-")
    return f"{DATASET_VERSION}-{split}-seed{seed}-n{size}-{input_size}px-{encoding}{tag}-shards"


def source_folder_name(source: str, digest: str, size: int, input_size: int, tag: str = "") -> str:
    """The same for a dataset read from disk: ``digest`` (``source_digest``) names its
    folders, split, keys in order and what each sample is read from."""
    encoding = ENCODING.name.replace("/", "-")
    return f"{source}-{digest[:16]}-n{size}-{input_size}px-{encoding}{tag}-shards"


def source_digest(folders: dict[str, Any], keys: Iterable[str], content: Iterable[Any] | None = None) -> str:
    """sha256 of ``json.dumps({"data": folders, "keys": [*keys]}, sort_keys=True)``, fed a
    key at a time: a million keys are never one list and one string (~0.2 GB). With
    ``content`` (the reader's ``iter_content``: each sample's labels held in memory and the
    name, size and modification time of each file it reads), ``, "content": [...]`` follows
    the keys, fed a record at a time too: a label, prompt, mask or image changed on disk
    names another pack, so that a stale one is never read."""
    h = hashlib.sha256(('{"data": ' + json.dumps(folders, sort_keys=True) + ', "keys": [').encode())
    for i, key in enumerate(keys):
        h.update(((", " if i else "") + json.dumps(key)).encode())
    if content is not None:
        h.update(b'], "content": [')
        for i, record in enumerate(content):
            h.update(((", " if i else "") + json.dumps(record)).encode())
    h.update(b"]}")
    return h.hexdigest()


def identity_of(name: str, input_size: int, text_encoder: str, shard_samples: int,
                image_tower: str | None = None) -> dict[str, Any]:
    """What a shard's contents depend on besides its samples (which ``name`` names)."""
    identity = {"format": FORMAT, "name": name, "input_size": input_size, "encoding": ENCODING.name,
                "text_encoder": text_encoder, "shard_samples": shard_samples}
    return identity | ({"image_tower": image_tower} if image_tower else {})


def _shard_name(k: int) -> str:
    return f"shard-{k:05d}"


def part_of(sample, synthetic: bool) -> str:
    """The part a sample's prompt names, for part balancing ("" = the whole object): the
    synthetic grammar's reading of a synthetic prompt (``named_part``), else the reader's
    own ``meta["part"]`` (Grasp-Anything++'s label stems, a folder's ``part`` field), never
    the grammar: real prompts that happen to match its phrases are not parts."""
    if synthetic:
        return named_part(sample.prompt) or ""
    return str(sample.meta.get("part") or "")


def _pack_shard(job: tuple[int, int, int, int, str]) -> tuple[int, list[str], dict[str, int], int, list[dict]]:
    """Render samples [start, stop) of the source into ``tmp``: everything but the text
    features, which the parent computes. A sample whose file is corrupt (``CorruptFile``,
    and nothing else) is left out: the shard's rows are the samples read, in order. Returns
    (k, the shard's distinct prompts, its named-part counts, its grasp count, the samples
    skipped: index, file, error)."""
    k, start, stop, input_size, tmp = job
    out = Path(tmp)
    images = np.lib.format.open_memmap(out / "images.npy", "w+", np.uint8, (stop - start, input_size, input_size, 3))
    vectors, prompts, present, anchors, part_of_sample = [], [], [], [], []
    synthetic = isinstance(_SOURCE, SyntheticDataset)
    skipped: list[dict[str, Any]] = []
    for i in range(start, stop):
        try:
            s = _SOURCE[i]
        except CorruptFile as exc:  # a damaged file of the dataset's: counted, and the limit checked by build
            skipped.append({"index": i, "file": exc.path, "error": exc.reason[:300]})
            continue
        part_of_sample.append(part_of(s, synthetic))
        images[len(vectors)] = model_image(s.image, input_size)  # the next row: skipped samples take none
        v = grasps_to_model(s.grasps, transform_for(s.image, input_size)).astype(np.float32).reshape(-1, 6)
        vectors.append(v)
        anchors.append(anchor_of(v))
        prompts.append(s.prompt)
        present.append(s.present)
    images.flush()
    del images
    if skipped:
        _keep_rows(out / "images.npy", len(vectors))
    distinct = sorted(set(prompts))
    prompt_index = {p: i for i, p in enumerate(distinct)}
    parts = sorted(set(part_of_sample))
    np.save(out / "grasps.npy", np.concatenate(vectors) if vectors else np.zeros((0, 6), np.float32))
    np.save(out / "offsets.npy", np.concatenate([[0], np.cumsum([len(v) for v in vectors])]).astype(np.int64))
    np.save(out / "anchors.npy", np.asarray(anchors, np.float32).reshape(-1, 2))
    np.save(out / "present.npy", np.asarray(present, bool))
    np.save(out / "prompt_ids.npy", np.array([prompt_index[p] for p in prompts], np.int32))
    np.save(out / "part_ids.npy", np.array([parts.index(p) for p in part_of_sample], np.int32))
    (out / "prompts.json").write_text(json.dumps(distinct))
    (out / "parts.json").write_text(json.dumps(parts))
    return k, distinct, dict(Counter(part_of_sample)), sum(len(v) for v in vectors), skipped


def _keep_rows(path: Path, n: int) -> None:
    """Cut the memory-mapped ``.npy`` at ``path`` to its first ``n`` rows (the samples read,
    where some were skipped), a shard's worth at a time, through a file renamed over it."""
    full = np.load(path, mmap_mode="r")
    part = path.with_name("kept-" + path.name)
    kept = np.lib.format.open_memmap(part, "w+", full.dtype, (n, *full.shape[1:]))
    kept[:] = full[:n]
    kept.flush()
    del kept, full
    os.replace(part, path)


def _corrupt_line(skipped: list[dict[str, Any]], size: int) -> str:
    """How many samples were skipped for a corrupt file, and the first files."""
    files = list(dict.fromkeys(s["file"] for s in skipped))
    shown = ", ".join(files[:SHOWN]) + (f" and {len(files) - SHOWN} more" if len(files) > SHOWN else "")
    return (f"{len(skipped)} of {size} samples ({len(skipped) / max(size, 1):.2%}) skipped: a file of theirs is corrupt "
            f"({len(files)} file{'s' if len(files) > 1 else ''}: {shown}; e.g. {skipped[0]['error']})")


def _check_corrupt(skipped: list[dict[str, Any]], size: int, max_corrupt: float, folder: Path) -> None:
    """CorruptFilesError where more than ``max_corrupt`` of the ``size`` samples were skipped."""
    if len(skipped) > max_corrupt * size:
        raise CorruptFilesError(
            f"{_corrupt_line(skipped, size)}: more than max_corrupt={max_corrupt:g} allows, so the pack at {folder} "
            f"stopped; replace those files or drop their samples (the dataset then names another pack), or raise the limit "
            f"(--set max_corrupt={max(2 * len(skipped) / max(size, 1), 0.01):.2g}: the pack goes on from its finished shards)")


def data_record(index: dict[str, Any]) -> list[str]:
    """The lines a pack's ``index`` gives the log about what it could not hold: the samples
    skipped for a corrupt file, and what the source's reader left out of its split."""
    lines = []
    if index.get("skipped"):
        lines.append(_corrupt_line(index["skipped"], index["samples"] + len(index["skipped"])) + "; all in index.json")
    if index.get("left_out"):
        lines.append("left out by the reader: " + ", ".join(f"{n} {why}" for why, n in index["left_out"].items()))
    return lines


def _finish_shard(tmp: Path, final: Path, distinct: list[str], text_features, meta: dict[str, Any],
                  image_features=None) -> None:
    """Add the text features of the shard's prompts (and the image tower's tokens of its
    images), then its meta.json, then rename it into place: the rename is what makes it
    complete."""
    feats = text_features.encode(distinct)
    np.save(tmp / "text.npy", np.concatenate(feats).astype(np.float16) if feats
            else np.zeros((0, text_features.dim), np.float16))  # every sample of the shard skipped
    np.save(tmp / "text_offsets.npy", np.concatenate([[0], np.cumsum([len(f) for f in feats])]).astype(np.int64))
    arrays = ARRAYS
    if image_features is not None:
        np.save(tmp / f"{TOKENS}.npy", image_features.encode(np.load(tmp / "images.npy", mmap_mode="r")))
        arrays += (TOKENS,)
    meta = meta | {"files": {a: (tmp / f"{a}.npy").stat().st_size for a in arrays}}
    (tmp / "meta.json").write_text(json.dumps(meta, indent=1))
    os.replace(tmp, final)


def _give_back_freed_memory() -> None:
    """Return the heap freed since the last shard to the system (glibc's malloc_trim): the
    text encoder's buffers for each shard's prompts are freed but kept by the allocator, and
    the packer's anonymous memory grew ~4 MB a shard without this (flat with it, measured
    over 45 shards). Elsewhere than glibc there is nothing to call."""
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


def _large_blocks_from_mmap() -> None:
    """Have glibc serve blocks of 1 MiB and more (the text encoder's activations) by mmap,
    given back whole when freed. By default glibc raises that threshold each time such a
    block is freed, up to 32 MiB, and then serves them from its heap, where they fragment:
    the packer's peak then grew with the number of shards (by 41 to 53 MiB from 5 to 45,
    bench/shards_scale.py). Set for the packer's own process (``main``) only: the setting
    lasts for the process, and a trainer under it ran 30-75 % slower a step (1.45-1.93
    against 1.08-1.11 s, the default configuration), so model.train, which packs in its
    own process where the pack is missing, keeps glibc's default. Elsewhere than glibc
    there is nothing to set."""
    try:
        ctypes.CDLL("libc.so.6").mallopt(-3, 1 << 20)  # M_MMAP_THRESHOLD
    except (OSError, AttributeError):
        pass


def _checked_meta(shard: Path, identity: dict[str, Any]) -> dict[str, Any]:
    """A finished shard's meta.json, after checking that it belongs to this pack and that
    its files are whole; else a ShardError that says what to do."""
    try:
        meta = json.loads((shard / "meta.json").read_text())
    except (OSError, ValueError) as exc:
        raise ShardError(f"{shard} has no readable meta.json ({exc}): it is half-written; remove it and pack again") from None
    if meta.get("identity") != identity:
        raise ShardError(f"{shard} is stale: it was packed as {json.dumps(meta.get('identity'))}, this pack is "
                         f"{json.dumps(identity)}; remove {shard.parent} and pack again")
    for name, size in meta["files"].items():
        path = shard / f"{name}.npy"
        if not path.exists() or path.stat().st_size != size:
            got = path.stat().st_size if path.exists() else "missing"
            raise ShardError(f"{path} is {got} bytes, its meta.json says {size}: the shard is half-written or "
                             f"damaged; remove {shard} and pack again")
    return meta


def build(out_dir: Path, name: str, dataset, input_size: int, workers: int = 2, text_features=None, log=print,
          shard_samples: int = SHARD_SAMPLES, image_features=None, max_corrupt: float = MAX_CORRUPT) -> Path:
    """Read, pack and embed every sample of ``dataset`` (an indexable of ``Sample``s) into
    shards under ``out_dir/name``, with a frozen image tower's tokens where
    ``image_features`` (``networks.ImageFeatures``) is given. A complete pack is left as it
    is; an unfinished one goes on from its finished shards (each checked); a stale one is
    refused (ShardError). Samples with a corrupt file are skipped, logged and recorded, up
    to ``max_corrupt`` of them (a share of ``len(dataset)``); beyond, CorruptFilesError,
    checked as each shard finishes. What ``dataset.left_out`` (a reader's) counts is logged
    and recorded too."""
    global _SOURCE
    folder = Path(out_dir) / name
    identity = identity_of(name, input_size, text_features.name, shard_samples,
                           image_features.name if image_features is not None else None)
    if (folder / INDEX).exists():
        index = json.loads((folder / INDEX).read_text())
        if index.get("identity") != identity:
            raise ShardError(f"{folder} is stale: it was packed as {json.dumps(index.get('identity'))}, this pack is "
                             f"{json.dumps(identity)}; remove it and pack again")
        for line in data_record(index):
            log(f"{folder.name}: {line}")
        return folder
    folder.mkdir(parents=True, exist_ok=True)
    size = len(dataset)
    ranges = [(a, min(a + shard_samples, size)) for a in range(0, size, shard_samples)]
    shards: list[dict[str, Any]] = [{}] * len(ranges)
    jobs = []
    for k, (start, stop) in enumerate(ranges):
        final, tmp = folder / _shard_name(k), folder / (_shard_name(k) + ".tmp")
        if tmp.exists():  # an interrupted shard: never read, redone
            shutil.rmtree(tmp)
        if final.exists():
            meta = _checked_meta(final, identity)
            if (meta["start"], meta["stop"]) != (start, stop):
                raise ShardError(f"{final} holds samples {meta['start']}..{meta['stop']}, this pack puts {start}..{stop} "
                                 f"there; remove {folder} and pack again")
            shards[k] = meta
        else:
            tmp.mkdir()
            jobs.append((k, start, stop, input_size, str(tmp)))
    if len(jobs) < len(ranges):
        log(f"packing {folder}: {len(ranges) - len(jobs)} of {len(ranges)} shards are already packed")
    skipped = lambda: [x for meta in shards for x in meta.get("skipped", [])]  # noqa: E731 (in shard order)
    _check_corrupt(skipped(), size, max_corrupt, folder)  # a resumed pack counts its finished shards' too
    if jobs:
        from tqdm import tqdm

        bar = tqdm(total=size, initial=size - sum(stop - start for _, start, stop, _, _ in jobs), unit="sample",
                   desc="packing", file=sys.stderr, mininterval=1 if sys.stderr.isatty() else 30)
        _SOURCE = dataset
        try:
            with get_context("fork").Pool(workers) as pool:
                for k, distinct, parts, grasps, left in pool.imap_unordered(_pack_shard, jobs):
                    start, stop = ranges[k]
                    meta = {"identity": identity, "shard": k, "start": start, "stop": stop,
                            "samples": stop - start - len(left), "grasps": grasps, "parts": parts, "skipped": left}
                    _finish_shard(folder / (_shard_name(k) + ".tmp"), folder / _shard_name(k), distinct, text_features, meta,
                                  image_features)
                    _give_back_freed_memory()
                    shards[k] = meta
                    bar.update(stop - start)
                    if left:
                        bar.write(f"shard {k}: " + _corrupt_line(left, stop - start))
                        _check_corrupt(skipped(), size, max_corrupt, folder)
        finally:
            _SOURCE = None
            bar.close()
    index = {"identity": identity, "samples": sum(s["samples"] for s in shards), "grasps": sum(s["grasps"] for s in shards),
             "shards": [{"name": _shard_name(k), "samples": s["samples"], "grasps": s["grasps"], "parts": s["parts"]}
                        for k, s in enumerate(shards)],
             "skipped": skipped(), "left_out": dict(getattr(dataset, "left_out", None) or {})}
    (folder / (INDEX + ".tmp")).write_text(json.dumps(index, indent=1))
    os.replace(folder / (INDEX + ".tmp"), folder / INDEX)
    log(f"packed {index['samples']} samples, {index['grasps']} grasps, in {len(shards)} shards at {folder}")
    for line in data_record(index):
        log(f"{folder.name}: {line}")
    return folder


class Shard:
    """One shard's arrays, memory-mapped (the page cache holds what is read, not the process)."""

    def __init__(self, path: Path, tokens: bool = False) -> None:
        self.path = path
        for name in ARRAYS + ((TOKENS,) if tokens else ()):
            setattr(self, name, np.load(path / f"{name}.npy", mmap_mode="r"))
        self.parts: list[str] = json.loads((path / "parts.json").read_text())

    def prompts(self) -> list[str]:
        return json.loads((self.path / "prompts.json").read_text())

    def text_of(self, prompt_id: int) -> np.ndarray:
        return self.text[self.text_offsets[prompt_id] : self.text_offsets[prompt_id + 1]]

    def grasps_of(self, i: int) -> np.ndarray:
        return self.grasps[self.offsets[i] : self.offsets[i + 1]]


@dataclass
class Samples:
    """Samples read from the shards, in the order asked for."""

    # (B, S, S, 3) uint8, or where the pack stores a frozen image tower's patch tokens (what
    # the model reads instead of the image: TowerEncoder), those, (B, N, D') float16
    images: np.ndarray
    grasps: list[np.ndarray]  # (K_i, 6) float32 model vectors, all of each sample's
    anchors: np.ndarray  # (B, 2)
    present: np.ndarray  # (B,) bool
    text: list[np.ndarray]  # (L_i, D) float16 token features
    prompts: list[str] | None = None  # with ``prompts=True`` only

    def __add__(self, other: "Samples") -> "Samples":
        """These samples, then ``other``'s (a batch drawn from two packs)."""
        prompts = self.prompts + other.prompts if self.prompts is not None and other.prompts is not None else None
        return Samples(np.concatenate([self.images, other.images]), self.grasps + other.grasps,
                       np.concatenate([self.anchors, other.anchors]), np.concatenate([self.present, other.present]),
                       self.text + other.text, prompts)


class Shards:
    """A complete pack: its index, and samples read by global index (0 .. len - 1, in the
    source's order). Shards are opened when first read."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        if not (self.folder / INDEX).exists():
            raise ShardError(f"{self.folder} is not a complete pack (no {INDEX}): pack it with model.train, which "
                             "goes on from its finished shards")
        self.index = json.loads((self.folder / INDEX).read_text())
        self.identity = self.index["identity"]
        self.tokens = "image_tower" in self.identity  # read in place of the images
        counts = [s["samples"] for s in self.index["shards"]]
        self.starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._open: dict[int, Shard] = {}

    def __len__(self) -> int:
        return int(self.starts[-1])

    def shard(self, k: int) -> Shard:
        if k not in self._open:
            path = self.folder / self.index["shards"][k]["name"]
            _checked_meta(path, self.identity)
            self._open[k] = Shard(path, self.tokens)
        return self._open[k]

    def locate(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(shard, row in shard) of global indices."""
        k = np.searchsorted(self.starts, idx, side="right") - 1
        return k, idx - self.starts[k]

    def part_frequencies(self) -> dict[str, float]:
        """Each named part's share of all samples ("" = whole-object prompts), from the index."""
        total = Counter()
        for s in self.index["shards"]:
            total.update(s["parts"])
        return {p: n / len(self) for p, n in total.items()}

    def read(self, idx: Sequence[int], prompts: bool = False) -> Samples:
        idx = np.asarray(idx, np.int64)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self)):
            raise IndexError(f"sample indices must lie in 0..{len(self) - 1}")
        side = self.identity["input_size"]
        images = (np.empty((len(idx), *self.shard(0).image_tokens.shape[1:]), np.float16) if self.tokens
                  else np.empty((len(idx), side, side, 3), np.uint8))
        grasps: list = [None] * len(idx)
        text: list = [None] * len(idx)
        names: list = [None] * len(idx)
        anchors = np.empty((len(idx), 2), np.float32)
        present = np.empty(len(idx), bool)
        shard_of, row_of = self.locate(idx)
        for k in np.unique(shard_of):
            sh = self.shard(int(k))
            where = np.flatnonzero(shard_of == k)
            rows = row_of[where]
            order = np.argsort(rows, kind="stable")  # memmap reads go in file order
            images[where[order]] = (sh.image_tokens if self.tokens else sh.images)[rows[order]]
            anchors[where], present[where] = sh.anchors[rows], sh.present[rows]
            shard_prompts = sh.prompts() if prompts else None
            for w, r in zip(where, rows):
                grasps[w] = np.array(sh.grasps_of(r))
                pid = int(sh.prompt_ids[r])
                text[w] = np.asarray(sh.text_of(pid))
                if prompts:
                    names[w] = shard_prompts[pid]
        return Samples(images, grasps, anchors, present, text, names if prompts else None)

    def grasps(self, idx: Sequence[int]) -> list[np.ndarray]:
        """Every grasp of each sample ``idx`` (K_i, 6), in memory: what a refit trains on."""
        shard_of, row_of = self.locate(np.asarray(idx, np.int64))
        return [np.array(self.shard(int(k)).grasps_of(int(r))) for k, r in zip(shard_of, row_of)]

    def column(self, name: str) -> np.ndarray:
        """One per-sample array over the whole pack (``present``, ``part_ids``, grasp
        ``counts``): small columns, for a refit's row selection and the tests."""
        parts = []
        for k in range(len(self.index["shards"])):
            sh = self.shard(k)
            parts.append(np.diff(sh.offsets) if name == "counts" else np.asarray(getattr(sh, name)))
        return np.concatenate(parts)

    def draw_weights(self, idx: np.ndarray, balance: float) -> np.ndarray:
        """Unnormalised draw weights of the samples ``idx``: frequency(named part)^-balance
        over the whole pack (whole-object prompts count as one more "part"), so that
        rarely named parts are not starved whichever part of the pack a reader holds."""
        freq = self.part_frequencies()
        shard_of, row_of = self.locate(np.asarray(idx, np.int64))
        out = np.empty(len(idx))
        for k in np.unique(shard_of):
            sh = self.shard(int(k))
            where = np.flatnonzero(shard_of == k)
            weight_of_part = np.array([freq[p] ** -balance for p in sh.parts])
            out[where] = weight_of_part[sh.part_ids[row_of[where]]]
        return out


def replay_source(cfg) -> tuple[str, SyntheticDataset]:
    """The synthetic scenes a fine-tune on another source replays (``cfg.replay``): the
    first ``replay_samples`` of ``train_seed``, the same pack the synthetic source makes of
    that many scenes."""
    size = cfg.model.input_size
    return (folder_name("train", cfg.train_seed, cfg.replay_samples, size, features_tag(cfg)),
            SyntheticDataset("train", cfg.replay_samples, seed=cfg.train_seed))


def build_for(cfg, name: str, dataset, text_features, log=print) -> Path:
    """``build`` with ``cfg``'s pack settings and features (a frozen tower's image tokens
    where ``caches_image_tokens``)."""
    from .networks import ImageFeatures

    image_features = ImageFeatures(cfg.model) if caches_image_tokens(cfg) else None
    return build(Path(cfg.cache_dir), name, dataset, cfg.model.input_size, cfg.data_workers, text_features, log,
                 cfg.shard_samples, image_features, cfg.max_corrupt)


def pack(cfg, text_features, log=print, training=None) -> tuple[Path, Path | None]:
    """Pack ``cfg``'s training set (and its replay set, with ``cfg.replay``) into
    ``cfg.cache_dir``, or go on packing them: (the pack, the replay pack or None).
    ``training``: what ``training_source(cfg)`` returned, where the caller has it (the
    reader's index and the pack's digest are built once: minutes at 1M samples)."""
    name, source, _ = training or training_source(cfg)
    folder = build_for(cfg, name, source, text_features, log)
    if not cfg.replay:
        return folder, None
    log(f"replay: {cfg.replay:.0%} of every batch from {cfg.replay_samples} synthetic training scenes")
    return folder, build_for(cfg, *replay_source(cfg), text_features, log)


def main(argv: list[str] | None = None) -> None:
    """``python -m model.trainset --set data.source=... [--set ...]``: pack a training
    configuration's training set ahead of training, with the same keys as model.train
    (which packs it too where it is missing, and finds it packed here)."""
    from dataclasses import replace

    from .cli import Parser
    from .config import load_config
    from .data.sources import located
    from .data.sources import describe
    from .text import TextFeatures

    parser = Parser(description="Pack the training set of a model.train configuration into shards.")
    parser.add_argument("--config", help="JSON file with TrainConfig fields")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config field")
    args = parser.parse_args(argv)
    cfg = load_config(args.config, args.set)
    # as model.train settles them: the input size the pack is named by, the dataset's folders
    cfg = replace(cfg, model=cfg.model.resolved())
    located(cfg.data)
    log = lambda msg: print(msg, file=sys.stderr, flush=True)  # noqa: E731
    log(f"data: {describe(cfg.data)}")
    _large_blocks_from_mmap()  # set before packing: the forked workers inherit it
    for folder in filter(None, pack(cfg, TextFeatures(spec=cfg.model.text_encoder), log)):
        print(folder)


def training_source(cfg) -> tuple[str, Any, Callable[[], Iterable]]:
    """The training samples of ``cfg.data``'s source: (the pack's folder name, the
    dataset to pack, a function giving the validation samples, made one at a time as they
    are iterated).

    The synthetic source draws ``train_samples`` scenes of ``train_seed`` and validates on
    ``val_samples`` of ``val_seed``; a source on disk trains on its training split less the
    validation keys (``model.data.sources.train_and_validation``), whose samples are kept
    at the model's input size (``pipeline.at_input_size``). A run that replays synthetic
    scenes (``cfg.replay``, a fine-tune) validates on them too, in the same share (at most
    ``val_samples``): its time points are tuned for what it must keep as well as for what
    it learns. The name's digest covers what each training sample is read from (the
    reader's ``iter_content``), so a label changed on disk names another pack. A validation
    sample with a corrupt file is skipped with a warning naming it, as the pack skips one."""
    data, size = cfg.data, cfg.model.input_size
    if data.source == sources.SYNTHETIC:
        name = folder_name("train", cfg.train_seed, cfg.train_samples, size, features_tag(cfg))
        return (name, SyntheticDataset("train", cfg.train_samples, seed=cfg.train_seed),
                lambda: SyntheticDataset("train", cfg.val_samples, seed=cfg.val_seed))
    train, val = sources.train_and_validation(data)
    folders = {k: str(Path(v).resolve()) if v and k in ("root", "annotations_root", "splits_dir") else v
               for k, v in data.to_dict().items()}
    digest = source_digest(folders, train.iter_keys(), train.iter_content())
    replayed = min(cfg.val_samples, round(len(val) * cfg.replay / (1 - cfg.replay)))

    def validation():
        for i in range(len(val)):
            try:
                sample = val[i]
            except CorruptFile as exc:  # one damaged file of a thousand must not stop the run either
                warnings.warn(f"validation sample {i} skipped: {exc}", stacklevel=2)
                continue
            yield at_input_size(sample, size)
        if replayed:
            yield from SyntheticDataset("train", replayed, seed=cfg.val_seed)

    return source_folder_name(data.source, digest, len(train), size, features_tag(cfg)), train, validation


if __name__ == "__main__":
    from .cli import run

    # run as __main__, this module's ShardError is not model.trainset's, which run() knows
    run(main, ShardError)
