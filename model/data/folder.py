"""A folder of one's own labelled photos (source ``folder``): ``labels.jsonl`` and images.

One line of ``labels.jsonl`` per (image, prompt), in exactly the API's conventions, so that
a ``/grasp`` answer corrected by hand is a training label::

    {"image": "photos/a.jpg", "prompt": "grasp the red mug by its handle",
     "grasps": [{"x": 212.5, "y": 140.0, "width": 60.0, "height": 20.0, "angle": 30.0}],
     "split": "train", "part": "handle", "mask": "masks/a_handle.png"}

- ``image``: a path relative to the folder (``/`` separated; never absolute, never
  escaping the folder through ``..``). The sample's key is this path, normalised
  (``./a.jpg`` and ``a.jpg`` are one key), so splits divide images, not lines.
- ``prompt``: the sentence naming the target.
- ``grasps``: each ``x``, ``y`` (pixels of that image), ``width`` (the gripper opening),
  ``height`` (the jaw size), ``angle`` (degrees counter-clockwise on screen), as
  ``core.grasp.Grasp``; other fields of a grasp (``corners``, ``score`` of an API answer)
  are ignored. ``[]`` marks an absent target (``meta["present"]`` False).
- optional ``split`` (``train`` or ``test``), ``part`` (a name, for the by-part rows) and
  ``mask`` (a PNG path like ``image``; nonzero pixels are the target, same size as the
  image). Other fields are ignored.

Splits: an image's split is the ``split`` its lines give (they must agree; its lines
without one follow it); an image none of whose lines gives one is ``test`` when
``int(sha256(key).hexdigest()[:8], 16) % 10 == 0`` (``grasp_anything.v1_is_test_key``,
about 10% of the images), else ``train``. ``splits_dir`` replaces all of that: the split
is exactly the images listed in ``<splits_dir>/<split>.txt``, in that list's order.

A malformed line stops with a DatasetLayoutError naming the file, the line number and what
is wrong; blank lines are skipped. Construction reads ``labels.jsonl`` once and lists each
folder that holds an image or mask once; images are decoded only by ``ds[i]``.

:func:`write_folder` writes ``Sample``s in this format (what the training run stores for
export, and the synthetic copy).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import posixpath
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import cv2
import numpy as np

from core.grasp import Grasp
from model.data.common import (
    MAX_LISTED,
    check_split,
    examples,
    found,
    read_png_mask,
    read_rgb,
    read_split_order,
    scan,
)
from model.data.grasp_anything import v1_is_test_key
from model.data.sample import CorruptFile, DatasetLayoutError, Reader, Sample

SOURCE = "folder"
LABELS_FILE = "labels.jsonl"
SPLITS = ("train", "test")
GRASP_FIELDS = ("x", "y", "width", "height", "angle")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".webp", ".tif", ".tiff")
_IMAGE_FORMATS = {"jpg": ".jpg", "jpeg": ".jpg", "png": ".png"}


@dataclass(frozen=True)
class _Line:
    key: str  # the image path, normalised
    line: int  # 1-based line number in labels.jsonl
    prompt: str
    grasps: tuple[tuple[float, float, float, float, float], ...]
    part: str | None
    mask: str | None  # normalised path
    split: str | None  # as the line gives it


class FolderDataset(Reader):
    """The samples of one split of a ``labels.jsonl`` folder, as ``Sample`` objects.

    ``split``: ``train`` or ``test`` (any name with a list file when ``splits_dir`` is
    given). Prompts come from the labels, so there is no prompt template.
    """

    SPLITS = SPLITS

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "test",
        *,
        splits_dir: str | os.PathLike[str] | None = None,
    ) -> None:
        self.root = Path(root)
        self.split = split
        check_split(split, SPLITS, splits_dir, SOURCE)
        self.left_out: dict[str, int] = {}  # nothing is skipped: a bad line is an error
        self.labels_path = self.root / LABELS_FILE
        if not self.labels_path.is_file():
            raise DatasetLayoutError(
                f"no {LABELS_FILE} at {self.root}: a folder dataset needs {LABELS_FILE} (one JSON line per "
                f"image and prompt) beside its images; {found(self.root)}"
            )
        lines = _read_labels(self.labels_path)
        if not lines:
            raise DatasetLayoutError(f"{self.labels_path}: holds no label line")
        self._check_files(lines)
        image_split = _image_splits(lines, self.labels_path)
        if splits_dir is not None:
            order = read_split_order(splits_dir, split, list(dict.fromkeys(l.key for l in lines)), SOURCE)
            # the list's order; the lines of one image in file order (a stable sort)
            self._items = sorted((l for l in lines if l.key in order), key=lambda l: order[l.key])
        else:
            self._items = [l for l in lines if image_split[l.key] == split]
        if not self._items:
            n_images = len(image_split)
            raise DatasetLayoutError(
                f"split {split!r} of {self.labels_path} holds no line ({len(lines)} lines, {n_images} images); "
                "give lines a \"split\" field or pass splits_dir"
            )

    def _check_files(self, lines: list[_Line]) -> None:
        """Every image and mask named exists: one listing per folder, not a stat per file."""
        listings: dict[str, set[str]] = {}

        def exists(rel: str) -> bool:
            folder, name = posixpath.split(rel)
            if folder not in listings:
                try:
                    listings[folder] = set(scan(self.root / folder)[0])
                except OSError:
                    listings[folder] = set()
            return name in listings[folder]

        missing = [
            f"line {l.line}: {rel}" for l in lines for rel in (l.key, l.mask) if rel is not None and not exists(rel)
        ]
        if missing:
            raise DatasetLayoutError(
                f"{self.labels_path}: {len(missing)} image or mask files it names are not in {self.root} "
                f"({examples(missing, MAX_LISTED)})"
            )

    # -- access

    def _sample(self, item: _Line) -> Sample:
        # Keys (Reader.keys): the split key (image path) of each sample, in index order (one per line).
        image = read_rgb(self.root / item.key)
        mask = None
        if item.mask is not None:
            try:
                mask = read_png_mask(self.root / item.mask, image.shape[:2])
            except CorruptFile as exc:  # a damaged file, which the packer skips: kept a CorruptFile
                raise CorruptFile(exc.path, f"{exc.reason} ({self.labels_path}, line {item.line})") from None
            except ValueError as exc:
                raise ValueError(f"{self.labels_path}, line {item.line}: {exc}") from None
        meta = {
            "dataset": SOURCE,
            "key": item.key,
            "split": self.split,
            "part": item.part,
            "present": bool(item.grasps),
            "prompt_kind": "label",
            "line": item.line,
        }
        grasps = [Grasp(*g) for g in item.grasps]
        return Sample(image=image, prompt=item.prompt, grasps=grasps, mask=mask, meta=meta)

    def _labels(self, item: _Line) -> list:
        """The line's labels as read (``Reader.iter_content``): a grasp or prompt corrected in
        labels.jsonl names another pack."""
        return [item.prompt, item.grasps, item.part, item.mask]

    def _files(self, item: _Line) -> tuple[Path, ...]:
        return (self.root / item.key,) + ((self.root / item.mask,) if item.mask is not None else ())

    def __repr__(self) -> str:
        return f"FolderDataset({str(self.root)!r}, split={self.split!r})"


# --------------------------------------------------------------------------- reading


class _BadLine(ValueError):
    pass


def _read_labels(path: Path) -> list[_Line]:
    lines = []
    with open(path, encoding="utf-8") as f:
        for number, text in enumerate(f, start=1):
            if not text.strip():
                continue
            try:
                lines.append(_parse_line(text, number))
            except _BadLine as exc:
                raise DatasetLayoutError(f"{path}, line {number}: {exc}") from None
    return lines


def _parse_line(text: str, number: int) -> _Line:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise _BadLine(f"not valid JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(obj, dict):
        raise _BadLine(
            f"expected a JSON object {{\"image\": ..., \"prompt\": ..., \"grasps\": [...]}}, got {type(obj).__name__}"
        )
    for name in ("image", "prompt", "grasps"):
        if name not in obj:
            raise _BadLine(f"missing field {name!r} (a line needs image, prompt and grasps)")
    key = _relative_path(obj["image"], "image")
    if not key.lower().endswith(IMAGE_SUFFIXES):
        raise _BadLine(
            f"image {obj['image']!r} is not an image file name (expected one of {', '.join(IMAGE_SUFFIXES)})"
        )
    prompt = obj["prompt"]
    if not isinstance(prompt, str) or not prompt.strip():
        raise _BadLine(f"prompt must be a non-empty string, got {prompt!r}")
    grasps = obj["grasps"]
    if not isinstance(grasps, list):
        raise _BadLine(f"grasps must be a list ([] for an absent target), got {type(grasps).__name__}")
    parsed = tuple(_grasp(g, i) for i, g in enumerate(grasps))
    split = obj.get("split")
    if split is not None and split not in SPLITS:
        raise _BadLine(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    part = obj.get("part")
    if part is not None and (not isinstance(part, str) or not part.strip()):
        raise _BadLine(f"part must be a non-empty string, got {part!r}")
    mask = obj.get("mask")
    if mask is not None:
        mask = _relative_path(mask, "mask")
        if not mask.lower().endswith(".png"):
            raise _BadLine(f"mask must be a PNG file, got {obj['mask']!r}")
    return _Line(key, number, prompt.strip(), parsed, part.strip() if part else None, mask, split)


def _relative_path(value: Any, field: str) -> str:
    """``value`` as a normalised path inside the folder, or _BadLine saying why not."""
    if not isinstance(value, str) or not value.strip():
        raise _BadLine(f"{field} must be a non-empty path string, got {value!r}")
    if value.startswith(("/", "\\")) or (len(value) > 1 and value[1] == ":"):
        raise _BadLine(f"{field} path {value!r} is absolute; it must be relative to the folder")
    norm = posixpath.normpath(value)
    if norm == ".." or norm.startswith("../") or norm == ".":
        raise _BadLine(f"{field} path {value!r} escapes the folder")
    return norm


def _number(value: Any, what: str) -> float:
    # exact types: bool is an int subclass, and true/false is not a coordinate
    if type(value) is float:
        number = value
    elif type(value) is int:
        number = float(value) if abs(value) < 2**1023 else math.inf  # a huge int cannot become a float
    else:
        raise _BadLine(f"{what} must be a number, got {json.dumps(value)}")
    if not math.isfinite(number):
        raise _BadLine(f"{what} must be finite, got {value}")
    return number


def _grasp(g: Any, i: int) -> tuple[float, float, float, float, float]:
    if not isinstance(g, dict):
        raise _BadLine(f"grasps[{i}] must be an object with {', '.join(GRASP_FIELDS)}, got {json.dumps(g)}")
    try:
        x, y, w, h, a = [_number(g[f], f"grasps[{i}].{f}") for f in GRASP_FIELDS]
    except KeyError:
        lacking = [f for f in GRASP_FIELDS if f not in g]
        raise _BadLine(f"grasps[{i}] lacks {', '.join(lacking)} (a grasp needs {', '.join(GRASP_FIELDS)})") from None
    if w <= 0 or h <= 0:
        raise _BadLine(f"grasps[{i}]: width and height must be > 0, got width {w}, height {h}")
    return x, y, w, h, a


def _image_splits(lines: list[_Line], path: Path) -> dict[str, str]:
    """Each image's split: the one its lines give (agreeing), else by key hash."""
    given: dict[str, tuple[str, int]] = {}
    for l in lines:
        if l.split is None:
            continue
        earlier = given.setdefault(l.key, (l.split, l.line))
        if earlier[0] != l.split:
            raise DatasetLayoutError(
                f"{path}, line {l.line}: split {l.split!r} for {l.key}, but line {earlier[1]} gives it "
                f"{earlier[0]!r}; the lines of one image share one split"
            )
    keys = dict.fromkeys(l.key for l in lines)  # each image once, in order
    return {k: given[k][0] if k in given else ("test" if v1_is_test_key(k) else "train") for k in keys}


# --------------------------------------------------------------------------- writing


def write_folder(
    out_dir: str | os.PathLike[str],
    samples: Iterable[Sample],
    *,
    image_format: str = "jpg",
    quality: int = 95,
    split_of: Callable[[Sample], str | None] | None = None,
) -> Path:
    """Write ``samples`` as a folder dataset in ``out_dir`` and return its path.

    Images go to ``images/<sha256 of the pixels, 16 hex>.jpg`` (or ``.png`` with
    ``image_format="png"``, lossless; ``quality`` is the JPEG quality), so samples of one
    image (several prompts) share one file; masks to ``masks/<sha256>.png`` (0/255).
    Each sample's line holds its prompt, its grasps (floats printed to round-trip exactly),
    ``meta["part"]`` when not None and ``split_of(sample)`` (``train``, ``test`` or None:
    then the reader's hash rule decides) when given. An absent target
    (``meta["present"]`` False) is written as ``"grasps": []``; a present target without a
    grasp, or an absent one with grasps, cannot be written (ValueError).

    Streams: one sample in memory at a time (plus one short entry per image written).
    ``labels.jsonl`` is written to a temporary file and renamed when complete, so a reader
    never sees a half-written folder; files of an earlier write in ``out_dir`` are left.
    """
    ext = _IMAGE_FORMATS.get(str(image_format).lower())
    if ext is None:
        raise ValueError(f"image_format must be one of {', '.join(_IMAGE_FORMATS)}, got {image_format!r}")
    if not 0 <= int(quality) <= 100:
        raise ValueError(f"quality must be in [0, 100], got {quality}")
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 3]
    out = Path(out_dir)
    (out / "images").mkdir(parents=True, exist_ok=True)
    image_split: dict[str, str | None] = {}  # image file -> its split, for the one-split-per-image rule
    masks_written: set[str] = set()
    # a name of its own ("x": never an existing file), with the umask's permissions (mkstemp
    # would make it private to this user, and the run folder is read by others, e.g. a build)
    tmp = out / f".{LABELS_FILE}.{os.getpid()}.{uuid.uuid4().hex}.tmp"
    try:
        with open(tmp, "x", encoding="utf-8") as f:
            for n, sample in enumerate(samples):
                record = _record(sample, n, out, ext, params, image_split, masks_written, split_of)
                f.write(json.dumps(record, ensure_ascii=False) + "\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out / LABELS_FILE)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return out


def _digest(array: np.ndarray) -> str:
    h = hashlib.sha256(repr((array.shape, str(array.dtype))).encode())
    h.update(np.ascontiguousarray(array).tobytes())
    return h.hexdigest()[:16]


def _record(
    sample: Sample,
    n: int,
    out: Path,
    ext: str,
    params: list[int],
    image_split: dict[str, str | None],
    masks_written: set[str],
    split_of: Callable[[Sample], str | None] | None,
) -> dict[str, Any]:
    what = f"sample {n} ({sample.meta.get('key', 'no key')})"
    if sample.present and not sample.grasps:
        raise ValueError(f"{what}: a present target without a grasp cannot be written (\"grasps\": [] means absent)")
    if not sample.present and sample.grasps:
        raise ValueError(f"{what}: an absent target with {len(sample.grasps)} grasps cannot be written")
    image = f"images/{_digest(sample.image)}{ext}"
    split = split_of(sample) if split_of is not None else None
    if split is not None and split not in SPLITS:
        raise ValueError(f"{what}: split_of gave {split!r}; expected one of {', '.join(SPLITS)} or None")
    if image in image_split:
        if image_split[image] != split:
            raise ValueError(
                f"{what}: split {split!r}, but an earlier sample of the same image has {image_split[image]!r}"
            )
    else:
        if not cv2.imwrite(str(out / image), cv2.cvtColor(sample.image, cv2.COLOR_RGB2BGR), params):
            raise OSError(f"could not write {out / image}")
        image_split[image] = split
    record: dict[str, Any] = {
        "image": image,
        "prompt": sample.prompt,
        "grasps": [{"x": g.x, "y": g.y, "width": g.width, "height": g.height, "angle": g.angle} for g in sample.grasps],
    }
    if split is not None:
        record["split"] = split
    part = sample.meta.get("part")
    if part is not None:
        record["part"] = str(part)
    if sample.mask is not None:
        mask = f"masks/{_digest(sample.mask.astype(bool))}.png"
        if mask not in masks_written:
            (out / "masks").mkdir(exist_ok=True)
            if not cv2.imwrite(str(out / mask), sample.mask.astype(np.uint8) * 255):
                raise OSError(f"could not write {out / mask}")
            masks_written.add(mask)
        record["mask"] = mask
    return record


# --------------------------------------------------------------------------- checking a folder


def main(argv: list[str] | None = None) -> int:
    """``python -m model.data.folder ROOT [--splits-dir DIR]``: check a folder's labels (every
    line, every file named) and print what each split holds; exit status 1 on an error."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m model.data.folder", description=main.__doc__)
    parser.add_argument("root", help="the folder holding labels.jsonl")
    parser.add_argument("--splits-dir", default=None, help="split lists of your own (<split>.txt)")
    args = parser.parse_args(argv)
    splits = SPLITS
    if args.splits_dir is not None:
        splits = tuple(sorted(p.stem for p in Path(args.splits_dir).glob("*.txt")))
    for split in splits:
        try:
            ds = FolderDataset(args.root, split, splits_dir=args.splits_dir)
        except DatasetLayoutError as exc:
            if "holds no line" not in str(exc):
                print(f"error: {exc}")
                return 1
            print(f"{split}: no line")
            continue
        absent = sum(not l.grasps for l in ds._items)
        parts = sum(l.part is not None for l in ds._items)
        print(f"{split}: {len(ds)} lines, {len(set(ds.keys))} images, {absent} absent targets, "
              f"{sum(len(l.grasps) for l in ds._items)} grasps, {parts} lines with a part")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
