"""Training batches streamed from a pack's shards (``model.trainset``) through DataLoader
workers, each torchrun rank and each of its workers drawing from its own part of the pack.

The parts interleave: of P = ranks × workers parts, part p holds the samples p, p + P,
p + 2P, ... of the pack, so every part is a fair sample of the whole even where a source
lists its images grouped by object, and together the parts hold every sample once. Within
its part a reader draws with replacement, each sample with weight frequency(its named
part)^-part_balance over the whole pack (``Shards.draw_weights``): today's recipe, not a
per-epoch shuffle. Only the part's draw weights live in memory (8 bytes a sample); images,
grasps and text features are read from the memory-mapped shards as each batch is drawn.

With a replay pack (a fine-tune's ``replay``), round(replay × batch_size) samples of every
batch come from that pack, drawn the same way from the reader's part of it, after the
main pack's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import numpy as np
import torch
from torch.utils.data import DataLoader, IterableDataset, get_worker_info

from .losses import Batch
from .pipeline import normalise
from .text import pad_features
from .trainset import Samples, Shards


def part_indices(size: int, part: int, parts: int) -> np.ndarray:
    """The global sample indices of part ``part`` of ``parts`` (interleaved)."""
    if parts > size:
        raise ValueError(f"the pack has {size} samples, fewer than its {parts} readers (ranks × loader_workers): "
                         "use fewer loader workers or processes")
    return np.arange(part, size, parts, dtype=np.int64)


def pad_grasps(grasps: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(B, K, 6) grasps zero-padded to the most any sample has, and their (B, K) mask."""
    width = max(1, max(len(g) for g in grasps))
    out = np.zeros((len(grasps), width, 6), np.float32)
    mask = np.zeros((len(grasps), width), bool)
    for i, g in enumerate(grasps):
        out[i, : len(g)] = g
        mask[i, : len(g)] = True
    return out, mask


def batch_of(samples: Samples) -> dict[str, torch.Tensor]:
    """A training batch as tensors (a dict, so DataLoader can pin it): all of each target's
    grasps, padded, for the losses to draw among; ``image`` is the normalised images, or the
    pack's image tokens where it stores them."""
    if samples.images.dtype == np.uint8:
        images = torch.from_numpy(normalise(samples.images)).contiguous(memory_format=torch.channels_last)
    else:  # a frozen tower's patch tokens (B, N, D'), read from the pack: TowerEncoder takes them as they are
        images = torch.from_numpy(samples.images.astype(np.float32))
    text, mask = pad_features(samples.text)
    grasps, grasp_mask = pad_grasps(samples.grasps)
    return {"image": images, "text": text, "text_mask": mask,
            "present": torch.from_numpy(samples.present & grasp_mask.any(1)),
            "grasps": torch.from_numpy(grasps), "grasp_mask": torch.from_numpy(grasp_mask),
            "anchor": torch.from_numpy(samples.anchors)}


def to_batch(tensors: dict[str, torch.Tensor], device: torch.device) -> Batch:
    """The losses' Batch on ``device`` (without the stream's ``index``)."""
    return Batch(**{k: v for k, v in tensors.items() if k != "index"}).to(device)


class ShardStream(IterableDataset):
    """Endless batches (``batch_of`` and the drawn samples' ``index``) of ``batch_size``
    from this rank's part of the pack; with DataLoader
    workers, each worker draws from its own part. ``seed`` (a list of ints) and the
    worker's id seed its draws, so a resumed run that passes its step in ``seed`` draws
    afresh rather than repeating its first batches."""

    def __init__(self, folder: Path, batch_size: int, balance: float, seed: list[int], rank: int = 0, world: int = 1,
                 replay: Path | None = None, replay_share: float = 0.0) -> None:
        self.folder, self.batch_size, self.balance = Path(folder), batch_size, balance
        self.seed, self.rank, self.world = list(seed), rank, world
        self.replay = Path(replay) if replay is not None and replay_share > 0 else None
        self.replayed = round(replay_share * batch_size) if self.replay else 0
        if self.replay and not 0 < self.replayed < batch_size:
            raise ValueError(f"replay {replay_share} of a batch of {batch_size} leaves no sample of one of the two packs")

    def part(self) -> tuple[int, int]:
        """(this reader's part, the number of parts)."""
        info = get_worker_info()
        workers, worker = (info.num_workers, info.id) if info else (1, 0)
        return self.rank * workers + worker, self.world * workers

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        part, parts = self.part()
        rng = np.random.default_rng(self.seed + [part])
        main = _Draws(Shards(self.folder), part, parts, self.balance)
        replay = _Draws(Shards(self.replay), part, parts, self.balance) if self.replay else None
        while True:
            samples, drawn = main.draw(rng, self.batch_size - self.replayed)
            if replay is not None:
                more, replayed = replay.draw(rng, self.replayed)
                samples, drawn = samples + more, np.concatenate([drawn, len(main.pack) + replayed])
            # "index": which samples (the replay pack's after the main pack's), for the tests
            yield batch_of(samples) | {"index": torch.from_numpy(drawn)}


class WeightedDraws:
    """Draws with replacement of indices 0..N-1 with probabilities ``p`` (summing to 1), at
    O(n log N) a draw of n: the cumulative distribution is made once. ``rng.choice(N, n,
    p=p)`` rebuilds and checks it over all N every call (bench/draws_scale.py measures both
    at 1M); this is numpy's own computation done once, so it draws exactly the indices that
    ``rng.choice`` draws from the same generator state (tests/model/test_shards.py)."""

    def __init__(self, p: np.ndarray) -> None:
        self.cdf = np.cumsum(p, dtype=np.float64)
        self.cdf /= self.cdf[-1]

    def __call__(self, rng: np.random.Generator, n: int) -> np.ndarray:
        return self.cdf.searchsorted(rng.random(n), side="right")


class _Draws:
    """Weighted draws with replacement from one reader's part of one pack."""

    def __init__(self, pack: Shards, part: int, parts: int, balance: float) -> None:
        self.pack = pack
        self.idx = part_indices(len(pack), part, parts)
        weights = pack.draw_weights(self.idx, balance)
        self.positions = WeightedDraws(weights / weights.sum())

    def draw(self, rng: np.random.Generator, n: int) -> tuple[Samples, np.ndarray]:
        drawn = self.idx[self.positions(rng, n)]
        return self.pack.read(drawn), drawn


def loader(stream: ShardStream, workers: int, pin_memory: bool) -> DataLoader:
    """Batches from ``workers`` processes (0: drawn in this process), two in flight each.
    The workers are spawned, not forked: a forked worker would keep the trainer's memory at
    the fork (its source's index of every sample among it) and grow with the dataset; a
    spawned one holds only its part's draw weights and the batches it makes."""
    return DataLoader(stream, batch_size=None, num_workers=workers, pin_memory=pin_memory,
                      prefetch_factor=2 if workers else None, persistent_workers=False,
                      multiprocessing_context="spawn" if workers else None)
