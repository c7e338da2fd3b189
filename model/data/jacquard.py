"""The Jacquard grasping dataset (source ``jacquard``), yielding ``Sample``.

Layout, as released: ``<hash>/<k>_<hash>_RGB.png`` (1024x1024 RGB) with
``<k>_<hash>_grasps.txt`` beside it, and optionally ``<k>_<hash>_mask.png`` (the object's
mask, read as the target's mask); depth images are not read. Files are found at any depth
under ``root`` (the release nests the object folders under ``Jacquard_Dataset_<n>/``), one
listing per folder.

``grasps.txt``: one grasp a line, ``x;y;theta;opening;jaws`` (pixels, theta in degrees
CLOCKWISE on screen). The reference loader (GR-ConvNet) builds
``Grasp(center=[y, x], angle=-theta/180*pi, length=opening, width=jaws)``, whose corners
are exactly those of our ``Grasp(x, y, width=opening, height=jaws, angle=-theta)``. It
reads each line as ``l[:-1]``, so a last line without a newline loses its last digit;
here lines are stripped instead, so nothing is lost. Several lines at one position and
angle differ only in jaw size: all are kept (each is a valid grasp). Lines with a
non-finite value or a size <= 0 are dropped; text that is not five numbers is an error
naming the file and line. Labels are read by ``ds[i]`` (54k files would be slow to read up
front).

Key: ``<k>_<hash>``. No official split: the grasp files sorted by ``<hash>/<k>_<hash>_grasps.txt``
(the reference's ``sorted(glob('*/*_grasps.txt'))`` order on one folder of objects,
whatever the part folders above), the first ``floor(0.9 * n)`` are ``train``, the rest
``test``: image-wise (the views of an object are adjacent, so at most one object has views
on both sides). ``splits_dir`` replaces it.

Jacquard has no language: every sample's prompt is the template ``prompt``
(``DEFAULT_PROMPT``, "grasp the object").
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

from core.grasp import Grasp
from model.data.common import (
    DEFAULT_PROMPT,
    TAIL_SPLITS,
    check_prompt,
    check_split,
    examples,
    found,
    read_png_mask,
    read_rgb,
    scan,
    select_split,
)
from model.data.sample import DatasetLayoutError, Reader, Sample

SOURCE = "jacquard"
_GRASPS = re.compile(r"^(\d+_.+)_grasps\.txt$")


@dataclass(frozen=True)
class _Item:
    key: str
    order: str  # <hash>/<k>_<hash>_grasps.txt: the sort order
    folder: Path

    def path(self, suffix: str) -> Path:
        return self.folder / f"{self.key}_{suffix}"


def jacquard_lines_to_grasps(text: str, path: str | os.PathLike[str] = "<text>") -> list[Grasp]:
    """The grasps of a Jacquard ``grasps.txt`` text: ``Grasp(x, y, opening, jaws, -theta)``
    per line ``x;y;theta;opening;jaws``; blank lines skipped; non-finite values or sizes
    <= 0 dropped; ValueError naming ``path`` and the line for anything else."""
    grasps = []
    for n, line in enumerate(text.splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        fields = line.split(";")
        try:
            if len(fields) != 5:
                raise ValueError
            x, y, theta, opening, jaws = (float(f) for f in fields)
        except ValueError:
            raise ValueError(
                f"{path}, line {n}: expected 'x;y;theta;opening;jaws' (five numbers), got {line!r}"
            ) from None
        if not all(math.isfinite(v) for v in (x, y, theta, opening, jaws)) or opening <= 0 or jaws <= 0:
            continue
        grasps.append(Grasp(x=x, y=y, width=opening, height=jaws, angle=-theta))  # theta is clockwise
    return grasps


class JacquardDataset(Reader):
    """The Jacquard samples of one split (``train`` / ``test``, or any name with a list in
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
        items = self._find()
        self._items = select_split(items, lambda it: it.key, split, splits_dir, SOURCE)
        self.left_out: dict[str, int] = {}  # labels are read lazily: nothing is skipped up front
        if not self._items:
            raise DatasetLayoutError(
                f"split {split!r} of the Jacquard dataset at {self.root} holds no image ({len(items)} in all)"
            )

    def _find(self) -> list[_Item]:
        """Every ``<k>_<hash>_grasps.txt`` with its RGB image under ``root`` (one listing
        per folder, at any depth), sorted by ``<hash>/<k>_<hash>_grasps.txt``."""
        if not self.root.is_dir():
            raise DatasetLayoutError(f"no Jacquard dataset at {self.root}: {found(self.root)}")
        items, lacking, masks, seen = [], [], set(), {}
        pending, visited = [self.root], set()
        while pending:  # a walk, one listing per folder; links to folders are followed once
            folder = pending.pop()
            real = os.path.realpath(folder)
            if real in visited:  # a link back up the tree, or two links to one folder
                continue
            visited.add(real)
            try:
                files, dirs = scan(folder)
            except OSError as exc:
                raise DatasetLayoutError(f"cannot list {folder}: {exc}") from None
            # depth-first, by name: the same messages on every file system
            pending.extend(folder / d for d in sorted(dirs, reverse=True))
            names = set(files)
            for name in sorted(files):
                m = _GRASPS.match(name)
                if m is None:
                    continue
                key = m.group(1)
                if f"{key}_RGB.png" not in names:
                    lacking.append(str(folder / f"{key}_RGB.png"))
                    continue
                if key in seen:
                    raise DatasetLayoutError(
                        f"{key} is twice under {self.root}: in {seen[key]} and {folder}; keys must be unique"
                    )
                seen[key] = folder
                if f"{key}_mask.png" in names:
                    masks.add(key)
                items.append(_Item(key, f"{folder.name}/{name}", folder))
        if lacking:
            raise DatasetLayoutError(
                f"{len(lacking)} Jacquard grasp files have no RGB image beside them (e.g. {examples(lacking)})"
            )
        if not items:
            raise DatasetLayoutError(
                f"no Jacquard dataset under {self.root}: expected <hash>/<k>_<hash>_RGB.png with "
                f"<k>_<hash>_grasps.txt (at any depth); {found(self.root)}"
            )
        self._masks = frozenset(masks)
        items.sort(key=lambda it: it.order)
        return items

    # -- access

    def _sample(self, item: _Item) -> Sample:
        # Keys (Reader.keys): the split key (``<k>_<hash>``) of each sample, in index order.
        label = item.path("grasps.txt")
        grasps = jacquard_lines_to_grasps(label.read_text(), label)
        if not grasps:
            raise ValueError(f"{label}: no valid grasp line (finite, opening > 0, jaws > 0)")
        image = read_rgb(item.path("RGB.png"))
        mask = read_png_mask(item.path("mask.png"), image.shape[:2]) if item.key in self._masks else None
        meta = {
            "dataset": SOURCE,
            "key": item.key,
            "split": self.split,
            "part": None,
            "present": True,
            "prompt_kind": "template",
            "object": item.folder.name,
        }
        return Sample(image=image, prompt=self.prompt, grasps=grasps, mask=mask, meta=meta)

    def _files(self, item: _Item) -> tuple[Path, ...]:
        """What ``_sample`` reads (``Reader.iter_content``)."""
        return (item.path("grasps.txt"), item.path("RGB.png")) + ((item.path("mask.png"),) if item.key in self._masks else ())

    def __repr__(self) -> str:
        return f"JacquardDataset({str(self.root)!r}, split={self.split!r})"
