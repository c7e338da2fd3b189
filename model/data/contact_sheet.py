"""Render a contact sheet (PNG) of dataset samples with their prompts and grasp rectangles.

    python -m model.data.contact_sheet --split test_unseen --count 24 --out docs/contact_sheet.png

Rectangles are drawn the way grasp papers draw them: the jaw edges (where the fingers
are) in one colour, the opening edges in another.
"""

from __future__ import annotations

import argparse
import textwrap
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from core.grasp import Grasp

from .sample import Sample

JAW_RGB = (255, 40, 40)
OPENING_RGB = (40, 120, 255)
PREDICTED_JAW_RGB = (255, 230, 0)  # a model's grasp, drawn over the ground truth
PREDICTED_OPENING_RGB = (0, 230, 90)
CAPTION_LINES = 3


def draw_grasps(
    image: np.ndarray, grasps: Sequence[Grasp], thickness: int = 1, colours: tuple = (OPENING_RGB, JAW_RGB)
) -> np.ndarray:
    """A copy of the RGB ``image`` with ``grasps`` drawn on it: opening edges in
    ``colours[0]``, jaw edges (where the fingers are) in ``colours[1]``."""
    out = np.ascontiguousarray(image.copy())
    for g in grasps:
        c = g.corners() - 0.5  # continuous pixel coordinates -> cv2 index coordinates
        pts = np.round(c * 16).astype(np.int32)
        for i in range(4):
            colour = colours[0] if i % 2 == 0 else colours[1]  # 0-1, 2-3 along the opening
            cv2.line(out, tuple(pts[i]), tuple(pts[(i + 1) % 4]), colour, thickness, cv2.LINE_AA, 4)
    return out


def _tile(sample: Sample, size: int, prediction: tuple[Grasp, bool] | None = None) -> np.ndarray:
    scale = size / max(sample.image.shape[:2])
    image = cv2.resize(sample.image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    grasps = [g.transformed(np.eye(2) * scale) for g in sample.grasps]
    canvas = np.full((size, size, 3), 255, np.uint8)
    drawn = draw_grasps(image, grasps, thickness=1 if prediction or size < 200 else 2)
    if prediction is not None:
        colours = (PREDICTED_OPENING_RGB, PREDICTED_JAW_RGB)
        drawn = draw_grasps(drawn, [prediction[0].transformed(np.eye(2) * scale)], thickness=2, colours=colours)
    canvas[: image.shape[0], : image.shape[1]] = drawn
    if sample.mask is not None and sample.present:
        contour_mask = cv2.resize(sample.mask.astype(np.uint8), image.shape[1::-1], interpolation=cv2.INTER_NEAREST)
        contours, _ = cv2.findContours(contour_mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(canvas, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
    caption_height = 14 * CAPTION_LINES + 6
    caption = np.full((caption_height, size, 3), 255, np.uint8)
    tag = "" if sample.present else " [absent]"
    if prediction is not None:
        tag += "  [success]" if prediction[1] else "  [MISS]"
    lines = textwrap.wrap(sample.prompt + tag, width=max(10, size // 7))[:CAPTION_LINES]
    for k, line in enumerate(lines):
        cv2.putText(caption, line, (3, 14 * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([canvas, caption], axis=0)


def contact_sheet(
    samples: Sequence[Sample], columns: int = 6, tile_size: int = 224,
    predictions: Sequence[tuple[Grasp, bool]] | None = None,
) -> np.ndarray:
    """One RGB image with the samples in a grid, captioned with their prompts; with
    ``predictions`` ((grasp, success) per sample), the model's grasp drawn over the truth."""
    if not samples:
        raise ValueError("contact_sheet needs at least one sample")
    preds = predictions if predictions is not None else [None] * len(samples)
    tiles = [_tile(s, tile_size, p) for s, p in zip(samples, preds)]
    blank = np.full_like(tiles[0], 255)
    rows = []
    for r in range(0, len(tiles), columns):
        row = tiles[r : r + columns]
        row += [blank] * (columns - len(row))
        rows.append(np.concatenate([np.pad(t, ((2, 2), (2, 2), (0, 0)), constant_values=200) for t in row], axis=1))
    return np.concatenate(rows, axis=0)


def main(argv: Sequence[str] | None = None) -> None:
    from .synthetic import SPLITS, SyntheticDataset

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", default="test_unseen", choices=SPLITS)
    parser.add_argument("--count", type=int, default=24)
    parser.add_argument("--start", type=int, default=0, help="index of the first sample")
    parser.add_argument("--columns", type=int, default=6)
    parser.add_argument("--image-size", type=int, default=224)
    parser.add_argument("--out", type=Path, default=Path("docs/contact_sheet.png"))
    args = parser.parse_args(argv)
    if args.count < 1 or args.columns < 1:
        parser.error("--count and --columns must be at least 1")

    ds = SyntheticDataset(args.split, image_size=args.image_size)
    samples = [ds[i] for i in range(args.start, min(args.start + args.count, len(ds)))]
    sheet = contact_sheet(samples, columns=args.columns, tile_size=args.image_size)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise SystemExit(f"could not write {args.out}")
    print(f"wrote {args.out} ({len(samples)} samples of {args.split}, {sheet.shape[1]}x{sheet.shape[0]} px)")


if __name__ == "__main__":
    main()
