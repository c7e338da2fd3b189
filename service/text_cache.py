"""The text-condition cache: the frozen text encoder's output for each prompt, kept.

The text encoder never changes for a bundle, so a prompt's token features are a pure
function of its tokens: computing them once and reusing them gives the same numbers to
the last bit (the same graph on the same input). Keyed by the token ids (after the
manifest's truncation), so prompts that tokenize alike (MiniLM is uncased) share an entry.
Bounded: least recently used first out. Thread-safe: the engine runs on several workers;
two workers missing on the same new prompt both compute it, and one result is kept.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Callable

import numpy as np

Compute = Callable[[np.ndarray, np.ndarray], np.ndarray]  # (ids, mask) -> (1, L, F) features


class TextCache:
    def __init__(self, compute: Compute, size: int) -> None:
        self.compute = compute
        self.size = size  # entries kept; 0 turns the cache off
        self.hits = 0
        self.misses = 0
        self._entries: OrderedDict[bytes, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._entries)

    def features(self, ids: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, bool]:
        """(features of one prompt's (1, L) tokens, whether they came from the cache)."""
        if ids.shape[0] != 1:
            raise ValueError(f"one prompt at a time, got a batch of {ids.shape[0]}")
        key = ids.tobytes()  # the mask of one unpadded prompt is all ones: the ids say everything
        with self._lock:
            found = self._entries.get(key)
            if found is not None:
                self._entries.move_to_end(key)
                self.hits += 1
                return found, True
            self.misses += 1
        value = self.compute(ids, mask)
        value.setflags(write=False)  # shared by every later request: nobody may change it
        if self.size:
            with self._lock:
                self._entries[key] = value
                self._entries.move_to_end(key)
                while len(self._entries) > self.size:
                    self._entries.popitem(last=False)
        return value, False
