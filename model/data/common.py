"""What the readers of Cornell, Jacquard and folder datasets share: the default prompt,
the split rules and split lists of one's own (``splits_dir``), folder listings and image
decoding. Written once so that the three readers agree."""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Callable, Sequence, TypeVar

import cv2
import numpy as np

from model.data.sample import CorruptFile, DatasetLayoutError

# The prompt of every sample of a source without language (Cornell, Jacquard), unless the
# reader is given another one (``prompt=``). One fixed sentence: these datasets name no
# object, so there is nothing to fill in.
DEFAULT_PROMPT = "grasp the object"

# Sources without an official split: the first floor(TRAIN_FRACTION * n) of the sorted
# list are ``train``, the rest ``test`` (GR-ConvNet's ``--split 0.9`` without shuffling).
TRAIN_FRACTION = 0.9
TAIL_SPLITS = ("train", "test")

T = TypeVar("T")
MAX_LISTED = 10  # entries / examples shown in error messages


def check_prompt(prompt: object) -> str:
    """``prompt`` stripped; ValueError unless it is a non-empty string."""
    if not isinstance(prompt, str) or not prompt.strip():
        raise ValueError(f"prompt must be a non-empty string, got {prompt!r}")
    return prompt.strip()


def check_split(split: str, offered: Sequence[str], splits_dir: object, source: str) -> None:
    """ValueError unless ``split`` is one of ``offered``; with ``splits_dir`` any name is
    allowed (its list file must exist: :func:`split_file` says so when it does not)."""
    if splits_dir is None and split not in offered:
        raise ValueError(
            f"unknown split {split!r} for {source}; valid splits: {', '.join(offered)} (or pass splits_dir)"
        )


def tail_split(keys: Sequence[str], split: str) -> list[int]:
    """Indices into ``keys`` (already sorted) of ``split``: ``train`` = the first
    ``floor(0.9 * n)``, ``test`` = the rest."""
    if split not in TAIL_SPLITS:
        raise ValueError(f"unknown split {split!r}; valid splits: {', '.join(TAIL_SPLITS)} (or pass splits_dir)")
    cut = math.floor(TRAIN_FRACTION * len(keys))
    return list(range(cut)) if split == "train" else list(range(cut, len(keys)))


def select_split(entries: Sequence[T], key_of: Callable[[T], str], split: str,
                 splits_dir: str | os.PathLike[str] | None, source: str) -> list[T]:
    """The ``entries`` (sorted) of ``split``: those ``<splits_dir>/<split>.txt`` lists, in its
    order, or else the 90/10 tail split of :func:`tail_split` (Cornell and Jacquard)."""
    keys = [key_of(e) for e in entries]
    if splits_dir is not None:
        order = read_split_order(splits_dir, split, keys, source)
        return sorted((e for e in entries if key_of(e) in order), key=lambda e: order[key_of(e)])
    return [entries[i] for i in tail_split(keys, split)]


def split_file(splits_dir: str | os.PathLike[str], split: str) -> Path:
    """``<splits_dir>/<split>.txt``; DatasetLayoutError naming the path when it is missing."""
    if not split or "/" in split or "\\" in split or split.startswith("."):
        raise ValueError(f"split name {split!r} cannot name a file in splits_dir")
    path = Path(splits_dir) / f"{split}.txt"
    if not path.is_file():
        listed = sorted(p.name for p in Path(splits_dir).glob("*.txt")) if Path(splits_dir).is_dir() else []
        have = f"it holds {', '.join(listed[:MAX_LISTED])}" if listed else "it holds no .txt file"
        if not Path(splits_dir).is_dir():
            have = "that folder does not exist"
        raise DatasetLayoutError(f"split {split!r}: no split list {path} ({have})")
    return path


def read_split_order(
    splits_dir: str | os.PathLike[str], split: str, available: Sequence[str], source: str
) -> dict[str, int]:
    """Key -> position in ``<splits_dir>/<split>.txt`` (one key a line, blank lines and
    repeats skipped): readers give the split in this order, so a list written in a
    generator's index order reads back in it. DatasetLayoutError when the file is missing
    or empty, or lists keys that ``available`` lacks (a few are named)."""
    path = split_file(splits_dir, split)
    order: dict[str, int] = {}
    for line in path.read_text().splitlines():
        key = line.strip()
        if key and key not in order:
            order[key] = len(order)
    have = set(available)
    unknown = [k for k in order if k not in have]
    if unknown:
        shown = ", ".join(unknown[:MAX_LISTED]) + (", ..." if len(unknown) > MAX_LISTED else "")
        raise DatasetLayoutError(
            f"{path}: {len(unknown)} of its {len(order)} keys are not in this {source} dataset "
            f"(e.g. {shown}); its keys look like {', '.join(list(available)[:3]) or 'nothing (empty)'}"
        )
    if not order:
        raise DatasetLayoutError(f"{path}: lists no key")
    return order


def scan(folder: Path) -> tuple[list[str], list[str]]:
    """(file names, folder names) in ``folder``: one listing, no stat per file (the kinds
    come from the directory entries). Symbolic links count as what they point to."""
    files, dirs = [], []
    with os.scandir(folder) as it:
        for e in it:
            (dirs if e.is_dir() else files).append(e.name)
    return files, dirs


def found(folder: Path) -> str:
    """What ``folder`` holds (first entries, folders marked with /), for error messages."""
    try:
        with os.scandir(folder) as it:
            names = sorted(e.name + ("/" if e.is_dir() else "") for e in it)
    except OSError:
        return f"{folder} does not exist or is not a folder"
    if not names:
        return f"{folder} is empty"
    shown = ", ".join(names[:MAX_LISTED]) + (", ..." if len(names) > MAX_LISTED else "")
    return f"found in {folder} ({len(names)} entries): {shown}"


def examples(items: Sequence[str], n: int = 3) -> str:
    return ", ".join(items[:n]) + (", ..." if len(items) > n else "")


def read_rgb(path: str | os.PathLike[str]) -> np.ndarray:
    """The image at ``path`` as (H, W, 3) RGB uint8; ``CorruptFile`` (a ValueError) naming
    it if it cannot be read or decoded, or is a JPEG cut short: libjpeg decodes one with a
    warning and grey where the data ends, so cv2 gives it as an image. Read once, decoded
    from the bytes (cv2.imdecode: the pixels of cv2.imread, EXIF orientation included)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError as exc:  # gone or unreadable since the reader listed it (an I/O error, permissions)
        raise CorruptFile(path, f"could not read image: {exc.strerror or exc}") from exc
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) if data else None
    if bgr is None:
        raise CorruptFile(path, "could not read or decode image")
    if _jpeg_cut_short(data):
        raise CorruptFile(path, "the JPEG ends before its end-of-image marker (a truncated file: "
                                "its lower part would be grey)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _jpeg_cut_short(data: bytes) -> bool:
    """Whether ``data`` is a JPEG with no end-of-image marker (FF D9) after its first scan:
    the header's segments are walked by their lengths to the start of scan, after which FF
    appears unescaped only as a marker. Not the file's last bytes: a phone's motion photo
    appends a video after the marker. Anything else (another format, a header it cannot
    walk) is left to the decoder."""
    if data[:2] != b"\xff\xd8":
        return False
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return False
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
        elif marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            pos += 2
        elif marker == 0xDA:  # start of scan: the entropy-coded data follows its header
            return data.find(b"\xff\xd9", pos + 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")) < 0
        else:
            pos += 2 + int.from_bytes(data[pos + 2 : pos + 4], "big")
    return False


def read_png_mask(path: str | os.PathLike[str], shape: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: nonzero pixels of the mask image at ``path`` (any channel); CorruptFile
    naming it if it will not decode (the packer skips and counts such a sample), ValueError if
    it is not ``shape`` (masks are never resized: a mask of another size is a labelling
    mistake, not something to guess)."""
    arr = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise CorruptFile(path, "could not read or decode mask image")
    if arr.ndim == 3:
        arr = arr[..., :3]  # an alpha channel is not the mask (it is often 255 everywhere)
    mask = arr != 0 if arr.ndim == 2 else (arr != 0).any(axis=2)
    if mask.shape != tuple(shape):
        raise ValueError(f"{path}: mask is {mask.shape[1]}x{mask.shape[0]} (WxH), its image {shape[1]}x{shape[0]}")
    return mask
