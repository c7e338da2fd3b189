"""Reader for the Grasp-Anything (v1) and Grasp-Anything++ datasets, yielding ``Sample``.

Layouts (see ``model/data/splits/README.md`` and ``docs/grasp-anything.md``):

- ``grasp-anything``: ``image/<hash>.jpg``, ``grasp_label_positive/<hash>_<obj>.pt``,
  ``prompt/<hash>.pkl`` or ``scene_description/<hash>.pkl`` = ``(scene prompt, queries)``,
  optional ``mask/<hash>_<obj>.npy``. Split key = label stem ``<hash>_<obj>``. The prompt of
  a sample is ``"grasp the " + queries[obj]``.
- ``grasp-anything++``: ``image/<hash>.jpg``, ``grasp_label_positive/`` (as released),
  ``positive_grasp/`` (LGD's loader) or ``grasp_label/`` (an older release) holding
  ``<hash>_<obj>_<part>.pt``, ``grasp_instructions/<hash>_<obj>_<part>.pkl`` (the
  instruction sentence, which is the prompt), optional ``prompt/<hash>.pkl`` and masks in
  ``part_mask/`` or ``mask/`` (``<label stem>.npy`` only: a whole object's mask is not a
  part's). Split key = ``<hash>_<obj>``.

Splits: Grasp-Anything++ publishes ``train`` (train_seen.txt), ``test_seen`` and
``test_unseen``. Grasp-Anything publishes only ``seen`` and ``unseen``; we also offer
``train`` / ``test_seen``, a fixed division of ``seen`` by key hash (:func:`v1_is_test_key`:
a key is a test key when ``int(sha256(key).hexdigest()[:8], 16) % 10 == 0``, so about
``TEST_FRACTION`` = 10% of seen keys), and ``test_unseen`` = ``unseen``. Lists of one's own
(``splits_dir``, ``<split>.txt``) are read as written, never divided, and every key they
list must have a label file (else :class:`DatasetLayoutError`, as for the other readers).

Label rows are ``[quality, x, y, w, h, theta]`` with theta in degrees clockwise on screen;
:func:`label_rows_to_grasps` turns them into ``Grasp(x, y, w, h, angle=-theta)``.
"""

from __future__ import annotations

import hashlib
import os
import warnings
from array import array
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np

from core.grasp import Grasp
from model.data.safe_pickle import load_pickle
from model.data.common import MAX_LISTED, found, read_rgb, split_file
from model.data.sample import CorruptFile, DatasetLayoutError, Reader, Sample, stamp

V1 = "grasp-anything"
V2 = "grasp-anything++"
VERSIONS = (V1, V2)

SPLITS_DIR = Path(__file__).parent / "splits"

# v1 "seen" is divided into train / test_seen by key hash: bucket 0 of TEST_MODULUS is test.
TEST_MODULUS = 10
TEST_FRACTION = 1.0 / TEST_MODULUS

# Split name -> (list file, keep v1 test keys?) where None means "keep every key".
_SPLITS: dict[str, dict[str, tuple[str, bool | None]]] = {
    V1: {
        "seen": ("seen.txt", None),
        "unseen": ("unseen.txt", None),
        "train": ("seen.txt", False),
        "test_seen": ("seen.txt", True),
        "test_unseen": ("unseen.txt", None),
    },
    V2: {
        "train": ("train_seen.txt", None),
        "test_seen": ("test_seen.txt", None),
        "test_unseen": ("test_unseen.txt", None),
    },
}

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")


# --------------------------------------------------------------------------- splits


def v1_is_test_key(key: str) -> bool:
    """Whether a Grasp-Anything v1 ``seen`` key belongs to ``test_seen`` (else ``train``).

    ``int(sha256(key.encode()).hexdigest()[:8], 16) % TEST_MODULUS == 0``: deterministic,
    independent of the order of files or of Python's hash seed, about TEST_FRACTION of keys.
    """
    return int(hashlib.sha256(key.encode()).hexdigest()[:8], 16) % TEST_MODULUS == 0


def split_names(version: str) -> tuple[str, ...]:
    """The split names offered for ``version``."""
    return tuple(_SPLITS[_check_version(version)])


ALL = "all"  # every annotated key that is in no test list (``data.train=all``)


def split_order(version: str, split: str, splits_dir: str | os.PathLike[str] | None = None) -> "SplitOrder":
    """Key -> position of one split's list: the shipped list, or with ``splits_dir`` a list
    of one's own, taken as written (``<split>.txt``, one key a line; where the release's
    file is the whole split, such as ``train_seen.txt`` for Grasp-Anything++'s ``train``,
    that name is read too). Only the shipped ``seen`` list is divided by
    :func:`v1_is_test_key`: a list of one's own already says which keys are in the split.
    Readers keep this order, so a list written in a generator's index order is read back in
    it. Read each time, not cached, and kept as arrays: the full train list is a million
    keys (~0.3 GB as a dict, ~90 MB as arrays), which a reader needs only while it builds
    its index."""
    names = _SPLITS[_check_version(version)]
    filename, want_test = names.get(split, (f"{split}.txt", None))
    if splits_dir:
        path, want_test = _own_split_file(Path(splits_dir), split, filename if want_test is None else None), None
    elif split in names:
        path = SPLITS_DIR / version / filename
    else:
        raise ValueError(
            f"unknown split {split!r} for {version}; valid splits: {', '.join(names)}, {ALL} "
            "(or a list of your own in data.splits_dir)"
        )
    with open(path, encoding="utf-8") as f:
        keys = (k for k in (line.strip() for line in f) if k and (want_test is None or v1_is_test_key(k) == want_test))
        return SplitOrder(_bytes_array(keys), path if splits_dir else None)


def _own_split_file(splits_dir: Path, split: str, release_name: str | None) -> Path:
    """``<splits_dir>/<split>.txt``, else the release's name for that whole split where it
    has one; DatasetLayoutError naming the path and what the folder holds (as the other
    readers' :func:`~model.data.common.split_file`) when neither is there."""
    if release_name and not (splits_dir / f"{split}.txt").is_file() and (splits_dir / release_name).is_file():
        return splits_dir / release_name
    try:
        return split_file(splits_dir, split)
    except DatasetLayoutError as exc:
        if release_name and release_name != f"{split}.txt":
            raise DatasetLayoutError(f"{exc}; write it, or name it {release_name} as the release does") from None
        raise


def load_split_keys(version: str, split: str, splits_dir: str | os.PathLike[str] | None = None) -> frozenset[str]:
    """The keys (``<hash>_<obj>``) of one split (see :func:`split_order`)."""
    return frozenset(split_order(version, split, splits_dir))


def held_out_keys(version: str, splits_dir: str | os.PathLike[str] | None = None) -> frozenset[str]:
    """Every key of the release's test lists: what ``split="all"`` leaves out."""
    return frozenset().union(*(load_split_keys(version, s, splits_dir) for s in _SPLITS[version] if s.startswith("test")))


def _check_version(version: str) -> str:
    if version not in VERSIONS:
        raise ValueError(f"unknown version {version!r}; expected one of {', '.join(VERSIONS)}")
    return version


# --------------------------------------------------------------------------- labels


def label_rows_to_grasps(rows: Any) -> list[Grasp]:
    """Grasp-Anything label rows ``[quality, x, y, w, h, theta_deg]`` -> our ``Grasp``s.

    The stored theta is clockwise on screen: the reference loader builds GR-ConvNet's
    ``Grasp(center=[y, x], angle=-theta/180*pi, length=w, width=h)``, whose corners are
    exactly those of ``Grasp(x, y, width=w, height=h, angle=-theta)`` in our convention
    (angles counter-clockwise on screen). Accepts a tensor, array or nested list, (N, 6)
    or a single (6,) row. Rows with non-finite values or non-positive w/h are dropped.
    """
    if hasattr(rows, "detach"):  # a torch tensor, without importing torch here
        rows = rows.detach().cpu().numpy()
    arr = np.asarray(rows, dtype=np.float64)
    if arr.ndim == 1 and arr.size == 6:
        arr = arr.reshape(1, 6)
    if arr.size == 0:
        return []
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"label rows must be (N, 6) [quality, x, y, w, h, theta], got {arr.shape}")
    keep = np.isfinite(arr).all(axis=1) & (arr[:, 3] > 0) & (arr[:, 4] > 0)
    return [Grasp(x=x, y=y, width=w, height=h, angle=-t) for _, x, y, w, h, t in arr[keep]]


def load_label_file(path: str | os.PathLike[str]) -> list[Grasp]:
    """The valid grasps of a ``.pt`` label file; an error naming the file if it has none
    (``CorruptFile`` where torch cannot load it: truncated, damaged, not a tensor file)."""
    try:
        import torch  # lazy: only label reading needs torch, ``import model.data`` does not
    except ImportError as exc:
        raise ImportError(
            f"reading Grasp-Anything label files ({path}) needs PyTorch; install torch"
        ) from exc
    try:
        rows = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # weights_only: a file that is no plain tensor fails here, unrun
        first_line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__  # torch's run to pages
        raise CorruptFile(path, f"could not read label tensor: {first_line}") from exc
    try:
        grasps = label_rows_to_grasps(rows)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from exc
    if not grasps:
        raise ValueError(f"{path}: no valid grasp row (finite, w > 0, h > 0)")
    return grasps


# --------------------------------------------------------------------------- layouts


@dataclass(frozen=True)
class _Layout:
    version: str
    labels: tuple[str, ...]  # alternative names of the label folder; the first present wins
    text: tuple[str, ...]  # prompt (v1) or instruction (v2) folder
    masks: tuple[str, ...]  # optional

    def describe(self) -> str:
        labels, text = _alternatives(self.labels), _alternatives(self.text)
        return (f"{self.version}: needs image/ (under root), {labels}, {text}; "
                f"optional {_alternatives(self.masks)}")


def _alternatives(names: Sequence[str]) -> str:
    text = " or ".join(f"{n}/" for n in names)
    return f"({text})" if len(names) > 1 else text


_LAYOUTS = {
    V1: _Layout(V1, ("grasp_label_positive",), ("prompt", "scene_description"), ("mask",)),
    # ``grasp_label_positive/`` is the name in the Grasp-Anything++ download as released;
    # ``positive_grasp/`` is LGD's loader's and ``grasp_label/`` an older release's.
    V2: _Layout(V2, ("grasp_label_positive", "positive_grasp", "grasp_label"), ("grasp_instructions",), ("part_mask", "mask")),
}


CHUNK = 1 << 13  # names made into an array at a time: what a listing holds as Python strings


def _bytes_array(names) -> np.ndarray:
    """Strings, in order, as one fixed-width bytes array (the longest's width; UTF-8). Built
    a chunk at a time, so that a million names never live as a million Python strings:
    ~70 bytes a name, where a list or set of them takes ~150."""
    chunks, chunk = [], []
    for name in names:
        chunk.append(name.encode())
        if len(chunk) == CHUNK:
            chunks.append(np.array(chunk, dtype=bytes))
            chunk = []
    chunks.append(np.array(chunk, dtype=bytes) if chunk else np.zeros(0, "S1"))
    return np.concatenate(chunks)


def _hashes(names) -> np.ndarray:
    """Each string's 64-bit BLAKE2b hash, in order (8 bytes a name): what membership needs
    of a listing. Two of a million names share a hash with odds of about 1e-8."""
    return np.fromiter((int.from_bytes(hashlib.blake2b(n.encode(), digest_size=8).digest(), "little") for n in names),
                       np.uint64)


class NameSet:
    """A set of names as their sorted hashes: membership by binary search."""

    def __init__(self, names) -> None:
        self.hashes = np.unique(_hashes(names))

    def __len__(self) -> int:
        return len(self.hashes)

    def index(self, name: str) -> int:
        """Where ``name``'s hash is in the sorted hashes, or -1."""
        h = _hashes([name])[0]
        i = int(np.searchsorted(self.hashes, h))
        return i if i < len(self.hashes) and self.hashes[i] == h else -1

    def __contains__(self, name: str) -> bool:
        return self.index(name) >= 0


class SplitOrder(NameSet):
    """A split list's keys (their hashes), each with its first place in the list, what a
    reader sorts its samples by; iterated, the keys in the list's order. ``path`` is the
    list of one's own it was read from (None for a shipped list): its keys must all be in
    the dataset, where a shipped list may name keys of files a user does not have."""

    def __init__(self, keys: np.ndarray, path: Path | None = None) -> None:
        self.keys, self.path = keys, path  # keys: bytes, in the list's order
        self.hashes, first = np.unique(_hashes(k.decode() for k in keys), return_index=True)
        self.first = first.astype(np.int64)

    def __getitem__(self, key: str) -> int:
        i = self.index(key)
        if i < 0:
            raise KeyError(key)
        return int(self.first[i])

    def __iter__(self):
        return (self.keys[i].decode() for i in np.sort(self.first))

    def listed(self, where: np.ndarray, n: int) -> list[str]:
        """The first ``n`` keys, in the list's order, of those whose hash is at ``where``
        (a mask over the sorted hashes)."""
        return [self.keys[i].decode() for i in np.sort(self.first[where])[:n]]


def _names(folder: Path | None):
    """Entry names of ``folder`` (one scandir, yielded as read); none when it does not exist."""
    if folder is None:
        return
    try:
        with os.scandir(folder) as it:
            yield from (e.name for e in it)
    except (FileNotFoundError, NotADirectoryError):
        return


def _subdirs(folder: Path) -> set[str]:
    try:
        with os.scandir(folder) as it:
            return {e.name for e in it if e.is_dir()}
    except (FileNotFoundError, NotADirectoryError):
        return set()


def _first(names: Sequence[str], present: set[str]) -> str | None:
    return next((n for n in names if n in present), None)


@dataclass(frozen=True)
class _Item:
    key: str
    image_id: str
    object_id: int
    part: str | None
    label: str
    image: str
    text: str  # v1: scene prompt pickle; v2: instruction pickle
    mask: str | None


class _Index:
    """The samples of a split as three arrays: each label file's stem, its image's suffix
    (into IMAGE_SUFFIXES) and whether it has a mask; an ``_Item`` with its paths is rebuilt
    on access. ~100 bytes a sample, where a list of ``_Item``s took ~2 KB (six path strings
    and an object): at a million samples 0.1 GB, not 2. Arrays also stay shared with the
    packer's forked workers, where Python objects are copied page by page as their reference
    counts are written."""

    def __init__(self, version: str, folders: dict[str, Path | None], image_dir: Path,
                 stems: np.ndarray, suffixes: np.ndarray, masked: np.ndarray) -> None:
        self.version, self.image_dir = version, image_dir
        self.label_dir, self.text_dir, self.mask_dir = folders["labels"], folders["text"], folders["masks"]
        self.stems = np.asarray(stems, dtype=bytes)  # fixed width: the longest stem
        self.suffixes = np.asarray(suffixes, np.uint8)
        self.masked = np.asarray(masked, bool)

    def __len__(self) -> int:
        return len(self.stems)

    def __getitem__(self, i: int) -> _Item:
        stem = self.stems[i].decode()
        image_id, object_id, part = _parse_stem(stem, self.version)
        return _Item(
            key=_key(image_id, object_id),
            image_id=image_id,
            object_id=object_id,
            part=part,
            label=str(self.label_dir / f"{stem}.pt"),
            image=str(self.image_dir / (image_id + IMAGE_SUFFIXES[self.suffixes[i]])),
            text=str(self.text_dir / _text_file(stem, image_id, self.version)),
            mask=str(self.mask_dir / f"{stem}.npy") if self.masked[i] else None,
        )

    def __iter__(self):
        return (self[i] for i in range(len(self)))

    def keys(self) -> list[str]:
        """Each sample's split key, without building its paths."""
        return list(self.iter_keys())

    def iter_keys(self):
        for stem in self.stems:
            image_id, object_id, _ = _parse_stem(stem.decode(), self.version)
            yield _key(image_id, object_id)


# --------------------------------------------------------------------------- dataset


class GraspAnythingDataset(Reader):
    """Grasp-Anything / Grasp-Anything++ samples of one split, as ``Sample`` objects.

    ``root`` holds ``image/`` (and the annotation folders unless ``annotations_root`` is
    given). ``version`` is None (detect from the folders), ``"grasp-anything"`` or
    ``"grasp-anything++"``. ``split``: v2 ``train`` / ``test_seen`` / ``test_unseen``;
    v1 ``seen`` / ``unseen`` / ``train`` / ``test_seen`` / ``test_unseen`` (train and
    test_seen divide the shipped seen list by :func:`v1_is_test_key`; ``splits_dir`` lists
    are read as written). ``on_missing="skip"`` skips, with one
    warning, label files whose image or prompt/instruction file is missing; ``"error"``
    raises :class:`DatasetLayoutError`.
    """

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "test_seen",
        *,
        annotations_root: str | os.PathLike[str] | None = None,
        version: str | None = None,
        on_missing: str = "error",
        splits_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        if on_missing not in ("error", "skip"):
            raise ValueError(f"on_missing must be 'error' or 'skip', got {on_missing!r}")
        self.root = Path(root)
        self.annotations_root = Path(annotations_root) if annotations_root is not None else self.root
        layout, folders = self._detect(version)
        self.version = layout.version
        self.split = split
        if split == ALL:
            order, excluded = None, held_out_keys(self.version, splits_dir)
        else:  # ValueError listing the valid splits
            order, excluded = split_order(self.version, split, splits_dir), frozenset()
        self.left_out: dict[str, int] = {}  # why label files of the split were skipped: count
        self._items = self._index(layout, folders, order, excluded, on_missing)

    # -- construction

    def _detect(self, version: str | None) -> tuple[_Layout, dict[str, Path | None]]:
        """The layout present (and its chosen folders), or an error naming all tried.

        Labels and instructions come from ``annotations_root`` only: the images root is
        usually the base Grasp-Anything release, whose own ``grasp_label_positive/`` holds
        whole-object labels. The images root supplies ``image/``, and LGD's ``prompt/`` and
        ``mask/`` only where the annotations root lacks them."""
        candidates = [_LAYOUTS[_check_version(version)]] if version else list(_LAYOUTS.values())
        ann_dirs = _subdirs(self.annotations_root)
        root_dirs = _subdirs(self.root) if self.annotations_root != self.root else ann_dirs

        def find(names: Sequence[str], beside_images: str | None) -> Path | None:
            name = _first(names, ann_dirs)
            if name is not None:
                return self.annotations_root / name
            return self.root / beside_images if beside_images in names and beside_images in root_dirs else None

        matches, tried = [], []
        for lay in candidates:
            folders = {
                "labels": find(lay.labels, None),
                "text": find(lay.text, "prompt"),
                "masks": find(lay.masks, "mask"),
            }
            lacking = [] if "image" in root_dirs else ["image/"]
            lacking += [_alternatives(lay.labels)] if folders["labels"] is None else []
            lacking += [_alternatives(lay.text)] if folders["text"] is None else []
            if lacking:
                tried.append(f"  - {lay.describe()}; missing {', '.join(lacking)}\n")
            else:
                matches.append((lay, folders))
        if len(matches) > 1:
            raise DatasetLayoutError(
                f"{self.annotations_root} matches several layouts "
                f"({', '.join(m[0].version for m in matches)}); pass version=..."
            )
        if matches:
            return matches[0]
        where = str(self.root)
        listings = [found(self.root)]
        if self.annotations_root != self.root:
            where += f" (annotations in {self.annotations_root})"
            listings.append(found(self.annotations_root))
        raise DatasetLayoutError(
            f"no Grasp-Anything layout found at {where}. Layouts tried:\n"
            + "".join(tried)
            + "\n".join(listings)
        )

    def _index(
        self, layout: _Layout, folders: dict[str, Path | None], order: SplitOrder | None,
        excluded: frozenset[str], on_missing: str,
    ) -> _Index:
        label_dir, text_dir, mask_dir = folders["labels"], folders["text"], folders["masks"]
        # One listing per folder; membership tests on sorted hashes replace per-file stat
        # calls. Nothing here holds a Python object a sample: at a million samples the label
        # stems and the split list's keys are ~70 MB each, the other listings 8 MB each.
        label_stems = np.sort(_bytes_array(n[:-3] for n in _names(label_dir) if n.endswith(".pt")))  # by name
        images, texts, masks = NameSet(_names(self.root / "image")), NameSet(_names(text_dir)), NameSet(_names(mask_dir))

        kept = array("q")  # each kept label file's row in label_stems
        suffixes = array("B")
        masked = array("B")
        positions = array("q")  # each kept stem's place in the split list
        text_kind = "prompt" if layout.version == V1 else "instruction"
        missing: dict[str, list[str]] = {"image": [], text_kind: []}
        n_lacking = 0  # label files lacking a needed file (one lacking both counts once)
        # which of the list's keys (by their sorted hashes) have a label file: one without is
        # unknown, where one whose label files lack an instruction is left out, not unknown
        labelled = np.zeros(len(order) if order is not None else 0, bool)
        for row, stem in enumerate(label_stems):
            stem = stem.decode()
            parsed = _parse_stem(stem, layout.version)
            if parsed is None:
                continue  # not <hash>_<obj>[_<part>]: cannot be in any split
            image_id, object_id, part = parsed
            key = _key(image_id, object_id)
            if order is None:
                if key in excluded:
                    continue
            else:
                listed = order.index(key)  # where its hash is; -1: not in the split
                if listed < 0:
                    continue
                labelled[listed] = True
            suffix = next((k for k, s in enumerate(IMAGE_SUFFIXES) if image_id + s in images), None)
            text = _text_file(stem, image_id, layout.version)
            if suffix is None:
                missing["image"].append(str(self.root / "image" / f"{image_id}.jpg"))
            if text not in texts:
                missing[text_kind].append(str(text_dir / text))
            if suffix is None or text not in texts:
                n_lacking += 1
                continue
            kept.append(row)
            suffixes.append(suffix)
            # a Grasp-Anything++ part mask matches its full stem only: the base release's
            # ``<hash>_<obj>.npy`` beside it is the whole object's
            masked.append(f"{stem}.npy" in masks)
            positions.append(int(order.first[listed]) if order is not None else 0)

        if order is not None and order.path is not None and not len(order):
            raise DatasetLayoutError(f"{order.path}: lists no key (one <hash>_<obj> a line)")
        if order is not None and order.path is not None and not labelled.all():
            # as the other readers' own lists (model.data.common.read_split_order): a key the
            # dataset lacks is a mistake in the list, not a sample to do without
            n_unknown = int((~labelled).sum())
            shown = ", ".join(order.listed(~labelled, MAX_LISTED)) + (", ..." if n_unknown > MAX_LISTED else "")
            have = [n.decode() for n in label_stems[:3]]
            raise DatasetLayoutError(
                f"{order.path}: {n_unknown} of its {len(order)} keys are not in this {layout.version} dataset "
                f"(no label file in {label_dir}; e.g. {shown}); its label files look like "
                + (", ".join(f"{n}.pt" for n in have) if have else "nothing (there is none)")
            )
        selected = len(kept) + n_lacking
        if selected == 0:
            examples = ", ".join(f"{n.decode()}.pt" for n in label_stems[:MAX_LISTED]) or "none"
            raise DatasetLayoutError(
                f"split {self.split!r} of {layout.version} ({len(order) if order is not None else 'all'} keys) selects none of "
                f"the {len(label_stems)} label files in {label_dir} (e.g. {examples}); "
                "check the split name, the version and that these are the dataset's files"
            )
        if n_lacking:
            detail = "; ".join(
                f"{len(paths)} without {kind} file (e.g. {', '.join(paths[:3])})"
                for kind, paths in missing.items()
                if paths
            )
            message = (
                f"{n_lacking} of {selected} label files of split {self.split!r} lack a file "
                f"they need: {detail}"
            )
            if on_missing == "error":
                raise DatasetLayoutError(message + "; pass on_missing='skip' to skip them")
            self.left_out = {f"no {kind} file": len(paths) for kind, paths in missing.items() if paths}
            warnings.warn(message + "; skipping them", stacklevel=3)
            if not kept:
                raise DatasetLayoutError(message + "; no sample is left")
        # the split list's order (stable: parts of one key by name, as listed)
        by_order = np.argsort(np.frombuffer(positions, np.int64), kind="stable")
        return _Index(layout.version, folders, self.root / "image", label_stems[np.frombuffer(kept, np.int64)[by_order]],
                      np.frombuffer(suffixes, np.uint8)[by_order], np.frombuffer(masked, np.uint8)[by_order].astype(bool))

    # -- access

    @property
    def keys(self) -> list[str]:
        return self._items.keys()

    def iter_keys(self):
        return self._items.iter_keys()

    def _sample(self, item: _Item) -> Sample:
        # Keys (Reader.keys): the split key of each sample, in index order (repeated for v2 parts).
        image = _read_image(item.image)
        if self.version == V1:
            prompt = "grasp the " + _object_name(load_pickle(item.text), item.object_id, item.text)
        else:
            prompt = _instruction_text(load_pickle(item.text), item.text)
        mask = _read_mask(item.mask, image.shape[:2]) if item.mask else None
        meta = {
            "dataset": self.version,
            "key": item.key,
            "image_id": item.image_id,
            "object_id": item.object_id,
            "part": item.part,
            "split": self.split,
            "label_file": item.label,
            "prompt_kind": "object" if self.version == V1 else "instruction",
            "present": True,
        }
        return Sample(image=image, prompt=prompt, grasps=load_label_file(item.label), mask=mask, meta=meta)

    def _files(self, item: _Item) -> tuple[str, ...]:
        """What ``_sample`` reads (``Reader.iter_content``: the pack's name stamps them)."""
        return (item.label, item.image, item.text) + ((item.mask,) if item.mask else ())

    def iter_content(self, indices=None):
        """``Reader.iter_content``'s records, made from the index's arrays without an
        ``_Item`` a sample: its Path joins took 23 of the 60 µs a sample cost, a minute at a
        million (a test holds the two equal)."""
        index, version = self._items, self.version
        label_dir, image_dir, text_dir = str(index.label_dir), str(index.image_dir), str(index.text_dir)
        mask_dir = str(index.mask_dir) if index.mask_dir is not None else ""
        cached = lru_cache(maxsize=1024)(stamp)  # a scene's image (and a v1 scene's prompt) once
        for i in range(len(index)) if indices is None else indices:
            stem = index.stems[i].decode()
            image_id = _parse_stem(stem, version)[0]
            files = [f"{label_dir}/{stem}.pt", f"{image_dir}/{image_id}{IMAGE_SUFFIXES[index.suffixes[i]]}",
                     f"{text_dir}/{_text_file(stem, image_id, version)}"] + ([f"{mask_dir}/{stem}.npy"] if index.masked[i] else [])
            yield [None, [cached(f) for f in files]]

    def __repr__(self) -> str:
        return f"GraspAnythingDataset({str(self.root)!r}, split={self.split!r}, version={self.version!r})"


# --------------------------------------------------------------------------- helpers


def _parse_stem(stem: str, version: str) -> tuple[str, int, str | None] | None:
    """``<hash>_<obj>`` (v1) or ``<hash>_<obj>_<part>`` (v2) -> (hash, obj, part)."""
    parts = stem.rsplit("_", 1) if version == V1 else stem.split("_", 2)
    if len(parts) != (2 if version == V1 else 3) or not parts[1].isdigit():
        return None
    return parts[0], int(parts[1]), (parts[2] if version == V2 else None)


def _key(image_id: str, object_id: int) -> str:
    """The split key of a label file: ``<hash>_<obj>`` (a v2 key's parts share it)."""
    return f"{image_id}_{object_id}"


def _text_file(stem: str, image_id: str, version: str) -> str:
    """The prompt (v1: one a scene) or instruction (v2: one a label file) pickle's name."""
    return (image_id if version == V1 else stem) + ".pkl"


def _read_image(path: str) -> np.ndarray:
    return read_rgb(path)  # CorruptFile where it cannot be decoded or is a JPEG cut short


def _read_mask(path: str, shape: tuple[int, int]) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)  # no pickle: a mask file cannot run code
    except Exception as exc:  # truncated or damaged: skipped by the packer, as an image would be
        raise CorruptFile(path, f"could not read mask: {exc}") from exc
    arr = np.squeeze(arr)
    if arr.ndim != 2:
        raise ValueError(f"{path}: mask must be 2-D, got shape {arr.shape}")
    mask = arr != 0
    if mask.shape != shape:  # nearest: keeps the mask binary
        mask = cv2.resize(mask.astype(np.uint8), (shape[1], shape[0]), interpolation=cv2.INTER_NEAREST) > 0
    return mask


def _object_name(data: Any, object_id: int, path: str) -> str:
    """``queries[object_id]`` from a v1 prompt pickle ``(scene prompt, queries)``."""
    queries = data.get("queries") if isinstance(data, dict) else (
        data[1] if isinstance(data, (list, tuple)) and len(data) >= 2 else None
    )
    try:
        if isinstance(queries, dict):
            name = queries[object_id] if object_id in queries else queries[str(object_id)]
        else:
            name = queries[object_id]
    except (KeyError, IndexError, TypeError):
        raise ValueError(f"{path}: no query for object {object_id} in (scene prompt, queries)") from None
    text = _first_text(name)
    if text is None:
        raise ValueError(f"{path}: query for object {object_id} is not text: {name!r}")
    return text


def _instruction_text(data: Any, path: str) -> str:
    text = _first_text(data)
    if text is None:
        raise ValueError(f"{path}: no instruction sentence found in {type(data).__name__}")
    return text


def _first_text(obj: Any, depth: int = 0) -> str | None:
    """The first non-empty string in ``obj``: a str, or a list/tuple/dict holding one."""
    if isinstance(obj, bytes):
        obj = obj.decode("utf-8", "replace")
    if isinstance(obj, str):
        return obj.strip() or None
    if isinstance(obj, dict):
        obj = list(obj.values())
    if isinstance(obj, (list, tuple)) and depth < 3:
        for item in obj:
            text = _first_text(item, depth + 1)
            if text:
                return text
    return None
