"""The Cornell grasping dataset (source ``cornell``), yielding ``Sample``.

Layout, as released: ``<root>/<dd>/pcdXXXXr.png`` (640x480 RGB) with ``pcdXXXXcpos.txt``
beside it (the positive rectangles; ``cneg``, point clouds and depth files are not read).
Files directly in ``root`` are found too. A ``cpos`` file holds 4 lines ``x y`` per
rectangle, corners p0..p3 in image pixels; a rectangle with a ``NaN`` in any of its 4
lines is skipped whole (the release has some), as are rectangles of zero size.

Conversion (GR-ConvNet's ``GraspRectangle``, :func:`core.grasp.grasp_from_corners`):
centre = mean of the 4 corners, opening (``width``) = |p1 - p0|, jaw size (``height``) =
|p2 - p1|, angle = the direction of p0 -> p1, counter-clockwise on screen. Coordinates
are kept as floats: GR-ConvNet rounds them to integers first, we do not.

Key: ``pcdXXXX`` (unique over the release). Split, image-wise as GR-ConvNet's
(``--split 0.9``, ``--ds-rotate 0``, no shuffle): the ``cpos`` files sorted by their path
``<dd>/pcdXXXXcpos.txt``; the first ``floor(0.9 * n)`` are ``train``, the rest ``test``.
``splits_dir`` replaces it. Images whose every rectangle is skipped are left out of their
split (counted in ``left_out``) after the division, so the division matches the reference's.

Cornell has no language: every sample's prompt is the template ``prompt``
(``DEFAULT_PROMPT``, "grasp the object").
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from core.grasp import Grasp, grasp_from_corners
from model.data.common import (
    DEFAULT_PROMPT,
    MAX_LISTED,
    TAIL_SPLITS,
    check_prompt,
    check_split,
    examples,
    found,
    read_rgb,
    scan,
    select_split,
)
from model.data.sample import DatasetLayoutError, Reader, Sample

SOURCE = "cornell"
_CPOS = re.compile(r"^(pcd\d+)cpos\.txt$")


@dataclass(frozen=True)
class _Item:
    key: str
    rel: str  # <dd>/pcdXXXX, the sort order
    image: Path
    grasps: tuple[Grasp, ...]
    skipped: int  # rectangles skipped (NaN or zero size)


def read_cpos(path: str | os.PathLike[str]) -> tuple[list[Grasp], int]:
    """(grasps, number of rectangles skipped) of a ``cpos`` file: groups of 4 ``x y``
    lines; a group with a non-finite value or of zero size is skipped whole. ValueError
    naming the file (and line) for text that is not 4*k lines of two numbers."""
    lines = [(n, t.split()) for n, t in enumerate(Path(path).read_text().splitlines(), start=1) if t.strip()]
    if len(lines) % 4:
        raise ValueError(f"{path}: {len(lines)} non-blank lines, expected 4 (x y corner lines) per rectangle")
    points = []
    for n, fields in lines:
        try:
            if len(fields) != 2:
                raise ValueError
            points.append((float(fields[0]), float(fields[1])))
        except ValueError:
            raise ValueError(f"{path}, line {n}: expected two numbers 'x y', got {' '.join(fields)!r}") from None
    grasps, skipped = [], 0
    for i in range(0, len(points), 4):
        corners = points[i : i + 4]
        if not all(math.isfinite(v) for p in corners for v in p):
            skipped += 1  # NaN lines: the release's unusable rectangles
            continue
        g = grasp_from_corners(corners)
        if g.width <= 0 or g.height <= 0:
            skipped += 1
            continue
        grasps.append(g)
    return grasps, skipped


class CornellDataset(Reader):
    """The Cornell samples of one split (``train`` / ``test``, or any name with a list in
    ``splits_dir``), as ``Sample`` objects with the prompt template ``prompt``."""

    SPLITS = TAIL_SPLITS

    def __init__(
        self,
        root: str | os.PathLike[str],
        split: str = "test",
        *,
        splits_dir: str | os.PathLike[str] | None = None,
        prompt: str = DEFAULT_PROMPT,
    ) -> None:
        self.root = Path(root)
        self.split = split
        self.prompt = check_prompt(prompt)
        check_split(split, TAIL_SPLITS, splits_dir, SOURCE)
        entries = self._find()  # sorted (rel, key, image path, cpos path)
        chosen = select_split(entries, lambda e: e[1], split, splits_dir, SOURCE)
        self.left_out: dict[str, int] = {}
        self._items: list[_Item] = []
        empty = []
        for rel, key, image, cpos in chosen:
            grasps, skipped = read_cpos(cpos)
            if not grasps:
                empty.append(str(cpos))
                continue
            self._items.append(_Item(key, rel, image, tuple(grasps), skipped))
        if empty:
            self.left_out["no usable rectangle (all NaN or zero size)"] = len(empty)
        if not self._items:
            raise DatasetLayoutError(
                f"split {split!r} of the Cornell dataset at {self.root} has no image with a usable rectangle "
                f"({len(chosen)} selected; e.g. {examples(empty)})"
            )

    def _find(self) -> list[tuple[str, str, Path, Path]]:
        """Every ``pcdXXXXcpos.txt`` with its image, in ``root`` and its sub-folders (one
        listing each), sorted by ``<dd>/pcdXXXXcpos.txt``."""
        try:
            root_files, subdirs = scan(self.root)
        except OSError:
            raise DatasetLayoutError(f"no Cornell dataset at {self.root}: {found(self.root)}") from None
        entries, lacking, seen = [], [], {}
        for folder in ["", *sorted(subdirs)]:
            files = root_files if folder == "" else scan(self.root / folder)[0]
            names = set(files)
            for name in sorted(files):  # by name: the same messages on every file system
                m = _CPOS.match(name)
                if m is None:
                    continue
                stem = m.group(1)
                rel = f"{folder}/{name}" if folder else name
                image = f"{stem}r.png"
                if image not in names:
                    lacking.append(str(self.root / folder / image))
                    continue
                if stem in seen:
                    raise DatasetLayoutError(
                        f"{stem} is twice in {self.root}: {seen[stem]} and {rel}; keys must be unique"
                    )
                seen[stem] = rel
                entries.append((rel, stem, self.root / folder / image, self.root / folder / name))
        if lacking:
            raise DatasetLayoutError(
                f"{len(lacking)} Cornell cpos files have no image beside them (e.g. {examples(lacking)})"
            )
        if not entries:
            raise DatasetLayoutError(
                f"no Cornell dataset at {self.root}: expected <dd>/pcdXXXXr.png with pcdXXXXcpos.txt "
                f"(in root or its sub-folders); {found(self.root)}"
                + (f"; sub-folders: {', '.join(sorted(subdirs)[:MAX_LISTED])}" if subdirs else "")
            )
        entries.sort(key=lambda e: e[0])  # GR-ConvNet: sorted(glob('*/pcd*cpos.txt'))
        return [(rel[: -len("cpos.txt")], key, image, cpos) for rel, key, image, cpos in entries]

    # -- access

    def _sample(self, item: _Item) -> Sample:
        # Keys (Reader.keys): the split key (``pcdXXXX``) of each sample, in index order.
        meta = {
            "dataset": SOURCE,
            "key": item.key,
            "split": self.split,
            "part": None,
            "present": True,
            "prompt_kind": "template",
            "file": item.rel,
            "skipped_rectangles": item.skipped,
        }
        return Sample(image=read_rgb(item.image), prompt=self.prompt, grasps=list(item.grasps), mask=None, meta=meta)

    def _files(self, item: _Item) -> tuple[Path, ...]:
        """The cpos file (read at construction) and the image (``Reader.iter_content``)."""
        return self.root / f"{item.rel}cpos.txt", item.image

    def __repr__(self) -> str:
        return f"CornellDataset({str(self.root)!r}, split={self.split!r})"
