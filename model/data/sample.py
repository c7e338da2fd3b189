"""The one sample type every data source yields."""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any, Iterable, Iterator

import numpy as np

from core.grasp import Grasp


@dataclass
class Sample:
    """One image, one prompt and the grasps of the prompt's target, in the image's pixels.

    - ``image``: (H, W, 3) RGB ``uint8``, as stored (resizing belongs to the model's input
      pipeline).
    - ``prompt``: the sentence that names the target.
    - ``grasps``: every valid grasp of the target (empty when the target is absent).
    - ``mask``: (H, W) ``bool`` pixel mask of the target where the source has one, else
      ``None``.
    - ``meta``: ids and labels of the source (scene and object ids, split, part, kind of
      prompt, ...); ``meta["present"]`` is False when the prompt names something that is
      not in the image.
    """

    image: np.ndarray
    prompt: str
    grasps: list[Grasp]
    mask: np.ndarray | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.image.ndim != 3 or self.image.shape[2] != 3 or self.image.dtype != np.uint8:
            raise ValueError(
                f"Sample.image must be (H, W, 3) uint8 RGB, got {self.image.shape} {self.image.dtype}"
            )
        if self.mask is not None and self.mask.shape != self.image.shape[:2]:
            raise ValueError(
                f"Sample.mask must be (H, W) = {self.image.shape[:2]}, got {self.mask.shape}"
            )

    @property
    def present(self) -> bool:
        """Whether the prompt's target is in the image."""
        return bool(self.meta.get("present", True))


class DatasetLayoutError(Exception):
    """A dataset's folder is not in its source's layout, or a split finds no usable sample."""


class CorruptFile(ValueError):
    """One sample's file cannot be read or decoded (truncated, damaged, unreadable): raised
    by the readers' file-reading functions only, so that the packer skips and counts exactly
    these samples (model/trainset.py) while any other error, a bug of ours included, still
    stops it. A ValueError, as these errors were before, naming the file (``path``)."""

    def __init__(self, path: str | os.PathLike[str], reason: str) -> None:
        self.path, self.reason = os.fspath(path), reason
        super().__init__(f"{self.path}: {reason}")

    def __reduce__(self):  # rebuilt from (path, reason) where a forked worker sends it back
        return type(self), (self.path, self.reason)


def stamp(path: str | os.PathLike[str]) -> tuple[str, int | None, int | None]:
    """(file name, st_size, st_mtime_ns) of ``path``, from one stat and no read; (name,
    None, None) where it is missing or cannot be stat'ed (its sample will not read either:
    the packer skips it as a corrupt file). The name, not the
    path: the pack's name holds the dataset's folders already, resolved, so that another
    spelling of them (a relative root) names the same pack."""
    path = os.fspath(path)
    try:
        st = os.stat(path)
    except OSError:
        return os.path.basename(path), None, None
    return os.path.basename(path), st.st_size, st.st_mtime_ns


class Reader:
    """What every dataset reader shares: ``_items``, one entry per sample with its split
    ``key``, read into a ``Sample`` by the subclass's ``_sample(item)``; the count, iteration,
    the keys in index order (what validation keys are chosen by: model/data/sources.py) and
    an index check. ``left_out`` counts, by reason, what the split had but cannot yield."""

    _items: list
    left_out: dict[str, int]

    def __len__(self) -> int:
        return len(self._items)

    def __iter__(self) -> Iterator[Sample]:
        return (self[i] for i in range(len(self)))

    @property
    def keys(self) -> list[str]:
        """The split key of each sample, in index order (repeated where a key has several samples)."""
        return [it.key for it in self._items]

    def iter_keys(self) -> Iterator[str]:
        """``keys`` one at a time (a reader with a million samples makes them as asked)."""
        return iter(self.keys)

    def iter_content(self, indices: Iterable[int] | None = None) -> Iterator[list]:
        """What each sample (``indices``, else all, in index order) is read from, as a
        JSON-able record that changes when the sample may: the labels the reader holds in
        memory (``_labels``) and a stamp (name, size, modification time: :func:`stamp`) of
        every file it reads (``_files``). What names a pack (model/trainset.source_digest),
        so that a label, prompt, mask or image changed on disk is packed again. One stat a
        file and no file read: cheap at a million samples, and streamed."""
        # a scene's samples share its image (and a v1 scene its prompt file): stat'ed once,
        # by a cache of this pass only (a file may have changed since the last)
        cached = lru_cache(maxsize=1024)(stamp)
        items = self._items if indices is None else (self._items[int(i)] for i in indices)
        return ([self._labels(item), [cached(os.fspath(f)) for f in self._files(item)]] for item in items)

    def _labels(self, item: Any) -> Any:
        """The labels of ``item`` the reader read at construction (JSON-able); None where it
        reads them with the sample (their files are in ``_files``)."""
        return None

    def _files(self, item: Any) -> Iterable[str | os.PathLike[str]]:
        """Every file ``_sample(item)`` reads."""
        raise NotImplementedError

    def __getitem__(self, index: int) -> Sample:
        n = len(self._items)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {self!r} with {n} samples")
        return self._sample(self._items[index])

    def _sample(self, item: Any) -> Sample:
        raise NotImplementedError
