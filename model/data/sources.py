"""Every data source behind one interface: ``data.source`` names a reader, and training,
evaluation and export ask this module, never which source they have.

A reader (one module per source under ``model/data/``) is an indexable of ``Sample``s of
one split with a ``keys`` list (the split key of each sample, in index order). Adding a
source is one new module and one line in ``SOURCES``.

    data.source           synthetic (default), grasp-anything, grasp-anything++, cornell, jacquard, folder
    data.root             the dataset's folder (Grasp-Anything: the one holding image/)
    data.annotations_root annotations kept apart from the images (Grasp-Anything++ as released)
    data.splits_dir       split lists of one's own (<split>.txt, one key a line) instead of the shipped ones
    data.train            official (the source's train split) or all (every key in no test list)
    data.val_split        "" (validation_count of the training keys by key hash,
                          taken out of training) or the name of a split list in data.splits_dir
    data.prompt           the prompt of every sample of a source without language (cornell, jacquard;
                          not given: DEFAULT_PROMPT); refused for the others, whose samples have their own

The synthetic source keeps its own keys (``train_samples``, ``train_seed``, ``val_samples``,
``val_seed`` in the training config): its scenes are drawn, not read.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..cli import ConfigError
from .common import DEFAULT_PROMPT
from .sample import DatasetLayoutError, Sample

SYNTHETIC = "synthetic"
VAL_MAX = 1000  # validation keys at most ...
VAL_FRACTION = 0.05  # ... and this share of the training keys, ...
# ... but a small set keeps min(VAL_FLOOR, a VAL_FLOOR_SHARE of them): 5 % of 300 photos is 15
# scenes, too few to choose time points on (one scene is 6.7 points); 50 of them is 2 points
VAL_FLOOR = 50
VAL_FLOOR_SHARE = 0.2


# The sources without language, whose readers give every sample one prompt (data.prompt).
PROMPT_SOURCES = ("cornell", "jacquard")


@dataclass
class DataConfig:
    source: str = SYNTHETIC
    root: str = ""
    annotations_root: str = ""
    splits_dir: str = ""
    train: str = "official"
    val_split: str = ""
    prompt: str = ""  # "": not given (PROMPT_SOURCES then use DEFAULT_PROMPT); refused for other sources

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "DataConfig":
        """A recorded ``data`` section. Records written while ``prompt`` defaulted to
        DEFAULT_PROMPT hold it for every source: there it was never given, so it reads as
        not given (a value the user set, refused by :meth:`checked`, was never recorded:
        it is refused before a run starts)."""
        d = dict(d)
        if d.get("prompt") == DEFAULT_PROMPT and d.get("source", SYNTHETIC) not in PROMPT_SOURCES:
            d["prompt"] = ""
        return cls(**d)

    def checked(self) -> "DataConfig":
        if self.source not in SOURCES:
            raise ConfigError(f"data.source must be one of {', '.join(SOURCES)}, got {self.source!r}")
        if self.train not in ("official", "all"):
            raise ConfigError(f"data.train must be 'official' or 'all', got {self.train!r}")
        if self.source != SYNTHETIC and not self.root:
            raise ConfigError(f"data.source={self.source} needs data.root, the dataset's folder")
        if self.train == "all" and self.source not in ("grasp-anything", "grasp-anything++"):
            raise ConfigError("data.train=all applies to grasp-anything and grasp-anything++ only")
        if self.prompt and self.source not in PROMPT_SOURCES:
            # silently ignored, it would leave the user believing the prompts were theirs
            raise ConfigError(f"data.prompt applies to {' and '.join(PROMPT_SOURCES)} only (sources without language); "
                             f"data.source={self.source} gives each sample its own prompt: drop data.prompt")
        if self.prompt and not self.prompt.strip():
            raise ConfigError(f"data.prompt must be a sentence, got {self.prompt!r}; "
                             f"leave it out for {DEFAULT_PROMPT!r}")
        return self


@dataclass(frozen=True)
class Source:
    open: Callable[[DataConfig, str], Any]  # (config, split) -> reader
    test_splits: tuple[str, ...]
    train_split: str = "train"


def _grasp_anything(version: str) -> Callable[[DataConfig, str], Any]:
    def open_split(data: DataConfig, split: str):
        from .grasp_anything import GraspAnythingDataset

        # part of the public test release lacks its instruction files: skipped and counted
        return GraspAnythingDataset(data.root, split, annotations_root=data.annotations_root or None, version=version,
                                    on_missing="skip", splits_dir=data.splits_dir or None)
    return open_split


def _cornell(data: DataConfig, split: str):
    from .cornell import CornellDataset

    return CornellDataset(data.root, split, splits_dir=data.splits_dir or None, prompt=data.prompt or DEFAULT_PROMPT)


def _jacquard(data: DataConfig, split: str):
    from .jacquard import JacquardDataset

    return JacquardDataset(data.root, split, splits_dir=data.splits_dir or None, prompt=data.prompt or DEFAULT_PROMPT)


def _folder(data: DataConfig, split: str):
    from .folder import FolderDataset

    return FolderDataset(data.root, split, splits_dir=data.splits_dir or None)


def _synthetic(data: DataConfig, split: str):
    from .synthetic import SyntheticDataset

    return SyntheticDataset(split)


SOURCES: dict[str, Source] = {
    SYNTHETIC: Source(_synthetic, ("test_seen", "test_unseen")),
    "grasp-anything": Source(_grasp_anything("grasp-anything"), ("test_seen", "test_unseen")),
    "grasp-anything++": Source(_grasp_anything("grasp-anything++"), ("test_seen", "test_unseen")),
    "cornell": Source(_cornell, ("test",)),
    "jacquard": Source(_jacquard, ("test",)),
    "folder": Source(_folder, ("test",)),
}


def evaluation_splits(data: DataConfig) -> tuple[str, ...]:
    return SOURCES[data.source].test_splits


def located(data: DataConfig) -> DataConfig:
    """``data``, checked, with its folders there (a record's config is not checked for them:
    the export of a run needs no dataset)."""
    for key in ("root", "annotations_root", "splits_dir"):
        path = getattr(data.checked(), key)
        if path and not Path(path).is_dir():
            raise ConfigError(f"data.{key}: {path} is not a folder")
    return data


def open_split(data: DataConfig, split: str):
    """The reader of one split of the configured source."""
    return SOURCES[located(data).source].open(data, split)


class Subset:
    """Some samples of a reader, by index (an array: a million Python ints would be 28 MB,
    copied into every forked packer worker as their reference counts are written)."""

    def __init__(self, reader, indices: Sequence[int]) -> None:
        self.reader, self.indices = reader, np.asarray(indices, np.int64)

    @property
    def keys(self) -> list[str]:
        keys = self.reader.keys
        return [keys[i] for i in self.indices]

    def iter_keys(self):
        """The keys in order, one at a time (the indices ascend, as train_and_validation
        makes them): no list of them."""
        want = np.zeros(len(self.reader), bool)
        want[self.indices] = True
        return (k for k, w in zip(self.reader.iter_keys(), want) if w)

    def iter_content(self):
        """The reader's content records (``Reader.iter_content``: what names the pack) of the
        kept samples only, in order: a changed validation sample does not rename the pack."""
        return self.reader.iter_content(self.indices)

    @property
    def left_out(self) -> dict[str, int]:
        """The reader's: what its split had but cannot yield (the pack records it)."""
        return self.reader.left_out

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> Sample:
        return self.reader[int(self.indices[i])]


def validation_count(n: int) -> int:
    """How many of ``n`` distinct training keys validate: VAL_FRACTION of them, at least
    min(VAL_FLOOR, VAL_FLOOR_SHARE of them) and at most VAL_MAX, and at least 1."""
    return max(1, min(VAL_MAX, max(int(VAL_FRACTION * n), min(VAL_FLOOR, int(VAL_FLOOR_SHARE * n)))))


def validation_keys(keys: Sequence[str]) -> set[str]:
    """``validation_count`` of the distinct ``keys``, those whose sha256 sorts first: fixed
    by the keys alone, not by their order or Python's hash seed."""
    distinct = sorted(set(keys), key=lambda k: hashlib.sha256(k.encode()).hexdigest())
    if len(distinct) < 2:
        raise DatasetLayoutError(f"the training split has {len(distinct)} key(s): at least 2 are needed, one to validate on")
    return set(distinct[: validation_count(len(distinct))])


def train_and_validation(data: DataConfig) -> tuple[Subset, Subset]:
    """The training samples and the validation samples of a real source: the validation keys
    are ``data.val_split``'s list, or else chosen from the training keys by
    :func:`validation_keys`; either way they are left out of training."""
    source = SOURCES[located(data).source]
    reader = source.open(data, "all" if data.train == "all" else source.train_split)
    if data.val_split:
        val_reader = source.open(data, data.val_split)
        held = set(val_reader.keys)
        val = Subset(val_reader, range(len(val_reader)))
        train = Subset(reader, np.flatnonzero(np.fromiter((k not in held for k in reader.iter_keys()), bool, len(reader))))
    else:
        keys = reader.keys
        held = validation_keys(keys)
        val = Subset(reader, [i for i, k in enumerate(keys) if k in held])
        train = Subset(reader, [i for i, k in enumerate(keys) if k not in held])
    if not len(train):
        raise DatasetLayoutError(f"{data.source} at {data.root}: no training sample is left once the validation keys are out")
    return train, val


def describe(data: DataConfig) -> str:
    """One line naming the data, for the manifest and the logs."""
    if data.source == SYNTHETIC:
        return "synthetic-v1 (model/data/synthetic)"
    where = Path(data.root).name + (f" + {Path(data.annotations_root).name}" if data.annotations_root else "")
    return f"{data.source} ({where}, train={data.train}{', own splits' if data.splits_dir else ''})"
