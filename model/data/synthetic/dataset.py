"""``SyntheticDataset``: procedural language-grasp scenes, deterministic by seed.

Sample ``i`` of a split is a pure function of (``DATASET_VERSION``, the split's seed, ``i``):
it is rendered on the fly (or read back from ``cache_dir``), at any resolution. The test
splits use the recorded seeds in ``SPLIT_SEEDS``; their content hashes (at 224 px) are in
``REFERENCE_HASHES`` and docs/data.md. Any change to the generator that changes them must
bump ``DATASET_VERSION``, so that results stay comparable across models.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from core.grasp import Grasp

from ..sample import Sample
from . import prompts
from .objects import CATALOGUE, CATEGORIES, COLOURS
from .scene import Scene, random_scene, render

DATASET_VERSION = "synthetic-v1"
_VERSION_KEY = 1  # mixed into every seed; bump with DATASET_VERSION

SPLITS = ("train", "test_seen", "test_unseen")
SPLIT_SEEDS = {"train": 0, "test_seen": 1_000_003, "test_unseen": 2_000_003}
DEFAULT_SIZES = {"train": 1_000_000, "test_seen": 1000, "test_unseen": 1000}
DEFAULT_IMAGE_SIZE = 224
ABSENT_FRACTION = 0.1
MAX_OBJECTS = 5
SHARE_PROBABILITY = 0.35  # a distractor shares the target's category, or else its colour

# test_unseen samples cycle through what they hold out (see prompts.py and docs/data.md).
HELDOUT_KINDS = ("combination", "template", "synonym")

# (size, sha256 of content_hash()) of the fixed test splits at the default size and 224 px;
# checked by the tests, printed by `python -m model.data.synthetic`.
REFERENCE_HASHES: dict[str, tuple[int, str]] = {
    "test_seen": (1000, "6a9159df4fb292e12ee2e004815b3199dc44679eda4c82df84d9399b8cd2277e"),
    "test_unseen": (1000, "9aebf5606babba0ce6e84b9f2d15f6183328b4f6bcde5a8eb8bd781ece0b88ae"),
}


def seen_combination(category: str, colour: str) -> bool:
    return (category, colour) not in prompts.HELDOUT_COMBINATIONS


def _any_combination(category: str, colour: str) -> bool:
    return True


class SyntheticDataset:
    """Indexable, iterable source of ``Sample``s.

    - ``split``: ``train``, ``test_seen`` or ``test_unseen``.
    - ``size``: number of samples (defaults: ``DEFAULT_SIZES``; train is effectively
      unbounded, since samples are made on demand).
    - ``image_size``: side of the square image in pixels; the scene is the same at any size.
    - ``seed``: defaults to the split's recorded seed; another seed gives another set.
    - ``absent_fraction``: share of prompts that name an object not in the scene.
    - ``cache_dir``: when given, rendered samples are stored there and read back.
    - ``categories``: the kinds a target is drawn from (default ``CATEGORIES``); other
      kinds, such as ``NOVEL_CATEGORIES``, make scenes of objects the default model never
      saw (distractors then come from both). Not with ``test_unseen``, whose held-out
      combinations name the default kinds.
    """

    def __init__(
        self,
        split: str = "train",
        size: int | None = None,
        *,
        image_size: int = DEFAULT_IMAGE_SIZE,
        seed: int | None = None,
        absent_fraction: float = ABSENT_FRACTION,
        cache_dir: str | Path | None = None,
        categories: tuple[str, ...] | None = None,
    ) -> None:
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
        if image_size < 16:
            raise ValueError(f"image_size must be at least 16 pixels, got {image_size}")
        if not 0.0 <= absent_fraction < 1.0:
            raise ValueError(f"absent_fraction must be in [0, 1), got {absent_fraction}")
        self.categories = CATEGORIES if categories is None else tuple(categories)
        unknown = [c for c in self.categories if c not in CATALOGUE]
        if unknown or not self.categories:
            raise ValueError(f"categories must be some of {', '.join(CATALOGUE)}; got {', '.join(categories) or 'none'}")
        if self.categories != CATEGORIES and split == "test_unseen":
            raise ValueError("test_unseen holds out combinations of the default categories: use another split with categories")
        # distractors: the default kinds and the asked-for ones (the default kinds alone by default)
        self._distractor_kinds = CATEGORIES + tuple(c for c in self.categories if c not in CATEGORIES)
        self.split = split
        self.size = DEFAULT_SIZES[split] if size is None else int(size)
        if self.size <= 0:
            raise ValueError(f"size must be positive, got {size}")
        self.image_size = int(image_size)
        self.seed = SPLIT_SEEDS[split] if seed is None else int(seed)
        self.absent_fraction = float(absent_fraction)
        self.cache_dir = None
        if cache_dir is not None:
            name = f"{DATASET_VERSION}-{split}-seed{self.seed}-absent{self.absent_fraction:g}-{self.image_size}px"
            if self.categories != CATEGORIES:
                name += "-" + "-".join(self.categories)
            self.cache_dir = Path(cache_dir) / name
            self.cache_dir.mkdir(parents=True, exist_ok=True)

    def __len__(self) -> int:
        return self.size

    def __iter__(self) -> Iterator[Sample]:
        return (self[i] for i in range(self.size))

    def __getitem__(self, index: int) -> Sample:
        index = self._check_index(index)
        if self.cache_dir is None:
            return self.sample(index)
        path = self.cache_dir / f"{index:07d}.npz"
        if path.exists():
            return _load_cached(path)
        sample = self.sample(index)
        _save_cached(sample, path)
        return sample

    def _check_index(self, index: int) -> int:
        i = int(index)
        if i < 0:
            i += self.size
        if not 0 <= i < self.size:
            raise IndexError(f"sample {index} is out of range for {self.split} of {self.size} samples")
        return i

    # --- the generator --------------------------------------------------------------

    def _rng(self, index: int, stream: int) -> np.random.Generator:
        return np.random.default_rng([_VERSION_KEY, self.seed, index, stream])

    def heldout_kind(self, index: int) -> str | None:
        return HELDOUT_KINDS[index % len(HELDOUT_KINDS)] if self.split == "test_unseen" else None

    def is_absent(self, index: int) -> bool:
        """Whether sample ``index``'s prompt names an object that is not in its scene."""
        return bool(self._rng(index, 3).random() < self.absent_fraction)

    def scene(self, index: int) -> Scene:
        """The scene of sample ``index``; object 0 is the intended target."""
        index = self._check_index(index)
        rng = self._rng(index, 0)
        heldout = self.heldout_kind(index)
        allowed = _any_combination if self.split == "test_unseen" else seen_combination
        if heldout == "combination":
            category, colour = sorted(prompts.HELDOUT_COMBINATIONS)[rng.integers(len(prompts.HELDOUT_COMBINATIONS))]
        else:
            pairs = [(c, k) for c in self.categories for k in COLOURS if seen_combination(c, k)]
            category, colour = pairs[rng.integers(len(pairs))]
        kinds = [(category, colour)]
        for _ in range(int(rng.integers(0, MAX_OBJECTS))):
            kinds.append(_distractor(kinds, category, colour, allowed, rng, self._distractor_kinds))
        return random_scene(kinds, rng)

    def sample(self, index: int, target: int | None = None) -> Sample:
        """Sample ``index``; with ``target``, the same scene with a prompt naming that object
        instead (used to check that the model reads the prompt)."""
        index = self._check_index(index)
        scene = self.scene(index)
        if target is not None and not 0 <= target < len(scene.objects):
            raise IndexError(f"{self.split} sample {index} has {len(scene.objects)} object(s), targets 0 to "
                             f"{len(scene.objects) - 1}: target={target} names none of them")
        rng = self._rng(index, 1 if target is None else 10 + target)
        heldout = self.heldout_kind(index)
        vocab = prompts.VOCABULARIES[heldout]
        named = [prompts.Named(o.id, o.category, o.colour, o.center) for o in scene.objects]
        image, labels = render(scene, self.image_size)
        objects_meta = [
            {"id": o.id, "category": o.category, "colour": o.colour,
             "center": [o.center[0] * self.image_size, o.center[1] * self.image_size]}
            for o in scene.objects
        ]
        meta = {
            "dataset": DATASET_VERSION, "split": self.split, "index": index,
            "scene_id": f"{self.split}/{self.seed}/{index}", "heldout": heldout, "objects": objects_meta,
        }

        absent = target is None and self.is_absent(index)
        if absent:
            allowed = _any_combination if self.split == "test_unseen" else seen_combination
            expression = prompts.absent_expression(named, vocab, rng, allowed)
            meta.update(object_id=None, category=None, colour=None, part=None, prompt_kind="absent", present=False)
            prompt = prompts.instruction(expression, vocab, rng)
            return Sample(image, prompt, [], np.zeros(labels.shape, bool), meta)

        obj = scene.object(0 if target is None else target)
        forced = "colour" if heldout == "combination" and target is None else None
        expression, kind = prompts.refer(named[obj.id], named, vocab, rng, kind=forced)
        part = None
        parts = prompts.nameable_parts(obj.category)
        if parts and rng.random() < prompts.PART_PROBABILITY:
            part = parts[rng.integers(len(parts))]
            expression = prompts.with_part(expression, part, vocab, rng)
        meta.update(object_id=obj.id, category=obj.category, colour=obj.colour, part=part, prompt_kind=kind, present=True)
        prompt = prompts.instruction(expression, vocab, rng)
        return Sample(image, prompt, obj.grasps(self.image_size, part), labels == obj.id + 1, meta)

    # --- fixed test sets --------------------------------------------------------------

    def content_hash(self, count: int | None = None) -> str:
        """sha256 over the first ``count`` samples (all by default): images, masks, prompts,
        grasps (to 1e-4 px) and metadata."""
        digest = hashlib.sha256(DATASET_VERSION.encode())
        for i in range(self.size if count is None else min(count, self.size)):
            s = self[i]
            digest.update(s.image.tobytes())
            digest.update(np.packbits(s.mask).tobytes())
            digest.update(s.prompt.encode())
            rows = [[g.x, g.y, g.width, g.height, g.angle] for g in s.grasps]
            digest.update(np.round(np.array(rows, dtype=np.float64), 4).tobytes())
            digest.update(json.dumps(s.meta, sort_keys=True).encode())
        return digest.hexdigest()


def _distractor(kinds, category: str, colour: str, allowed, rng: np.random.Generator,
                categories: tuple[str, ...] = CATEGORIES) -> tuple[str, str]:
    """Another object; often it shares the target's category or colour, so that the prompt
    has to be read to tell them apart. Never an exact twin of an object already there."""
    for _ in range(50):
        u = rng.random()
        if u < SHARE_PROBABILITY:
            pick = (category, str(rng.choice(list(COLOURS))))
        elif u < 2 * SHARE_PROBABILITY:
            pick = (str(rng.choice(list(categories))), colour)
        else:
            pick = (str(rng.choice(list(categories))), str(rng.choice(list(COLOURS))))
        if pick not in kinds and allowed(*pick):
            return pick
    raise AssertionError("no distractor found in 50 draws")  # 72 combinations, at most 5 used


# --- cache ------------------------------------------------------------------------------


def _save_cached(sample: Sample, path: Path) -> None:
    ok, png = cv2.imencode(".png", cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR))
    assert ok
    record = {
        "prompt": sample.prompt,
        "grasps": [[g.x, g.y, g.width, g.height, g.angle] for g in sample.grasps],
        "meta": sample.meta,
    }
    buffer = io.BytesIO()
    np.savez(buffer, png=png, mask=np.packbits(sample.mask), record=np.frombuffer(json.dumps(record).encode(), np.uint8))
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(buffer.getvalue())
    tmp.replace(path)  # atomic: parallel workers never read half a file


def _load_cached(path: Path) -> Sample:
    with np.load(path) as f:
        image = cv2.cvtColor(cv2.imdecode(f["png"], cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        record = json.loads(f["record"].tobytes().decode())
        mask = np.unpackbits(f["mask"])[: image.shape[0] * image.shape[1]].reshape(image.shape[:2]).astype(bool)
    grasps = [Grasp(*row) for row in record["grasps"]]
    return Sample(image, record["prompt"], grasps, mask, record["meta"])
