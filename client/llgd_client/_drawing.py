"""Pictures of grasps, drawn as grasp papers draw them (Cornell, Jacquard, GR-ConvNet):
the two jaw edges in red, the two opening edges in blue, the rank at the centre, and the
prompt as a caption under the image. Needs the ``draw`` extra (numpy, OpenCV)."""

from __future__ import annotations

from typing import Any, Iterable

from ._images import DRAW_EXTRA_HINT, ImageInput, decode_rgb
from ._results import Grasp, GraspResult

JAW_RGB = (230, 40, 40)  # edges 1-2 and 3-0: where the gripper's fingers close
OPENING_RGB = (40, 120, 255)  # edges 0-1 and 2-3: the gripper's opening
OUTLINE_RGB = (0, 0, 0)  # under every line, so both colours read on any background
CAPTION_BG_RGB = (32, 32, 32)
CAPTION_RGB = (255, 255, 255)
MIN_SIDE = 480  # smaller pictures are enlarged (nearest neighbour) so labels stay legible


def draw(image: ImageInput, grasps: GraspResult | Grasp | Iterable[Grasp], prompt: str | None = None, *,
         scale: int | None = None) -> Any:
    """``image`` (a path, bytes, or an RGB array) with ``grasps`` drawn on it -> an RGB
    uint8 array. ``grasps`` may be a ``GraspResult`` (its prompt is the caption unless
    ``prompt`` is given), one ``Grasp`` or several, best first (labelled 1, 2, ...).
    ``scale``: an integer enlargement; by default the smallest that makes the shorter side
    at least 480 px (1 for larger images). Write it with ``cv2.imwrite(path,
    cv2.cvtColor(picture, cv2.COLOR_RGB2BGR))``."""
    try:
        import cv2
        import numpy as np
    except ImportError:
        raise ImportError(f"drawing needs numpy and OpenCV: {DRAW_EXTRA_HINT}") from None
    if isinstance(grasps, GraspResult):
        prompt = grasps.prompt if prompt is None else prompt
        items = list(grasps.grasps)
    elif isinstance(grasps, Grasp):
        items = [grasps]
    else:
        items = list(grasps)
    rgb = decode_rgb(image)
    h, w = rgb.shape[:2]
    k = scale if scale is not None else max(1, -(-MIN_SIDE // max(1, min(h, w))))
    if k < 1:
        raise ValueError(f"scale must be a positive integer, got {scale}")
    canvas = cv2.resize(rgb, (w * k, h * k), interpolation=cv2.INTER_NEAREST) if k > 1 else rgb.copy()
    line = max(2, round(min(canvas.shape[:2]) / 240))
    font = max(0.5, min(canvas.shape[:2]) / 700)
    # Worst first, so the best grasp is drawn on top where rectangles overlap.
    for rank in range(len(items), 0, -1):
        g = items[rank - 1]
        # Pixel centres: a corner at x maps to (x + 0.5) * k - 0.5 in the enlarged picture.
        pts = [(int(round((x + 0.5) * k - 0.5)), int(round((y + 0.5) * k - 0.5))) for x, y in g.corners]
        for (a, b), colour in (((1, 2), JAW_RGB), ((3, 0), JAW_RGB), ((0, 1), OPENING_RGB), ((2, 3), OPENING_RGB)):
            cv2.line(canvas, pts[a], pts[b], OUTLINE_RGB, line + 2, cv2.LINE_AA)
            cv2.line(canvas, pts[a], pts[b], colour, line, cv2.LINE_AA)
        top = min(pts, key=lambda p: p[1])  # the label sits above the top corner, off the rectangle
        _label(canvas, str(rank), (top[0], top[1] - 4 * line), font, line)
    if prompt:
        canvas = _caption(canvas, prompt, font)
    return np.ascontiguousarray(canvas)


def _label(canvas: Any, text: str, centre: tuple[int, int], font: float, line: int) -> None:
    import cv2

    (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, line)
    x, y = min(max(0, centre[0] - tw // 2), canvas.shape[1] - tw), max(th, centre[1] + th // 2)  # kept inside
    org = (x, y)
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, OUTLINE_RGB, line + 2, cv2.LINE_AA)
    cv2.putText(canvas, text, org, cv2.FONT_HERSHEY_SIMPLEX, font, (255, 255, 255), line, cv2.LINE_AA)


def _caption(canvas: Any, prompt: str, font: float) -> Any:
    """The prompt in a band under the picture; OpenCV's fonts are ASCII, others become '?'."""
    import cv2
    import numpy as np

    text = prompt.encode("ascii", "replace").decode()
    thick = max(1, round(font * 1.5))
    width = canvas.shape[1] - 16
    while text and cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, font, thick)[0][0] > width:
        text = text[:-4] + "..." if len(text) > 4 else ""
    (_, th), base = cv2.getTextSize(text or " ", cv2.FONT_HERSHEY_SIMPLEX, font, thick)
    band = np.full((th + base + 16, canvas.shape[1], 3), CAPTION_BG_RGB, np.uint8)
    cv2.putText(band, text, (8, 8 + th), cv2.FONT_HERSHEY_SIMPLEX, font, CAPTION_RGB, thick, cv2.LINE_AA)
    return np.vstack([canvas, band])
