"""The one sample type every data source yields."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Iterator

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

    def __getitem__(self, index: int) -> Sample:
        n = len(self._items)
        if not -n <= index < n:
            raise IndexError(f"index {index} out of range for {self!r} with {n} samples")
        return self._sample(self._items[index])

    def _sample(self, item: Any) -> Sample:
        raise NotImplementedError
