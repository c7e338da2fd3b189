"""Grasp rectangles and the success metric: the one definition every part of LLGD uses.

Conventions (see DESIGN.md, "Grasp conventions"):

- pixels of an image, ``x`` to the right, ``y`` down;
- ``width`` is the gripper opening, measured along the angle direction ``u``;
  ``height`` is the jaw size, along ``v`` (perpendicular to ``u``);
- ``angle`` in degrees, counter-clockwise as seen on screen from the +x axis, kept in
  (-90, 90]: a rectangle turned by 180 degrees is the same grasp;
- ``u = (cos a, -sin a)`` and ``v = (sin a, cos a)`` in (x, y) image coordinates (the minus
  sign because y points down), corners = center +- (w/2) u +- (h/2) v.

Success follows Grasp-Anything / GR-ConvNet: IoU > 0.25 with at least one ground-truth
rectangle AND an angle difference (mod 180) below 30 degrees. The IoU here is exact
(convex polygon clipping), not the raster approximation of the reference code.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Iterable, Sequence

import numpy as np

IOU_THRESHOLD = 0.25
ANGLE_THRESHOLD_DEG = 30.0


def normalize_angle(angle: float) -> float:
    """The same line direction, in degrees, folded into (-90, 90]."""
    a = math.fmod(float(angle), 180.0)  # (-180, 180)
    if a <= -90.0:
        a += 180.0
    elif a > 90.0:
        a -= 180.0
    return a


@dataclass(frozen=True)
class Grasp:
    """A grasp rectangle in image pixels; ``angle`` is normalised to (-90, 90] on creation."""

    x: float
    y: float
    width: float
    height: float
    angle: float = 0.0

    def __post_init__(self) -> None:
        values = (self.x, self.y, self.width, self.height, self.angle)
        if not all(math.isfinite(float(v)) for v in values):
            raise ValueError(f"Grasp fields must be finite numbers, got {values}")
        if self.width < 0 or self.height < 0:
            raise ValueError(f"Grasp width and height must be >= 0, got {self.width}, {self.height}")
        for name in ("x", "y", "width", "height"):
            object.__setattr__(self, name, float(getattr(self, name)))
        object.__setattr__(self, "angle", normalize_angle(self.angle))

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit vectors (u along the opening, v along the jaws) in (x, y) image coordinates."""
        a = math.radians(self.angle)
        u = np.array([math.cos(a), -math.sin(a)])
        v = np.array([math.sin(a), math.cos(a)])
        return u, v

    def corners(self) -> np.ndarray:
        """The 4x2 array of (x, y) corners; corners[0] -> corners[1] runs along the width.

        The order is the same turning direction for every rectangle, so the polygon is
        convex and never self-intersecting; edges 0-1 and 2-3 are the opening edges, edges
        1-2 and 3-0 are the jaws.
        """
        u, v = self.axes
        c = np.array([self.x, self.y])
        hu, hv = 0.5 * self.width * u, 0.5 * self.height * v
        return np.stack([c - hu - hv, c + hu - hv, c + hu + hv, c - hu + hv])

    @property
    def area(self) -> float:
        return self.width * self.height

    def transformed(self, matrix: np.ndarray, offset: Sequence[float] = (0.0, 0.0)) -> "Grasp":
        """This grasp under the affine map p -> matrix @ p + offset, in (x, y) coordinates.

        Rotations, flips and uniform scales map rectangles to rectangles exactly. A
        non-uniform scale maps them to parallelograms; then the opening vector ``width * u``
        is mapped exactly (so the angle and opening follow the image) and the height keeps
        the parallelogram's area. That rule is its own inverse: mapping by ``matrix`` and
        then by its inverse gives the original grasp back.
        """
        m = np.asarray(matrix, dtype=float).reshape(2, 2)
        det = abs(float(np.linalg.det(m)))
        if det == 0.0:
            raise ValueError("cannot map a grasp through a singular matrix")
        u, _ = self.axes
        center = m @ np.array([self.x, self.y]) + np.asarray(offset, dtype=float)
        mu = m @ u
        stretch = float(np.hypot(mu[0], mu[1]))
        angle = math.degrees(math.atan2(-mu[1], mu[0]))  # minus: y points down
        return Grasp(
            x=center[0],
            y=center[1],
            width=self.width * stretch,
            height=self.height * det / stretch,
            angle=angle,
        )


def _polygon_area(poly: np.ndarray) -> float:
    """Signed area by the shoelace formula (positive for counter-clockwise in x-right/y-up)."""
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _clip_convex(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: the part of convex polygon ``subject`` inside convex ``clip``.

    Both polygons must have the same orientation (positive signed area); points are
    kept on the left of each directed clip edge.
    """
    output = list(subject)
    n = len(clip)
    for i in range(n):
        if not output:
            break
        a, b = clip[i], clip[(i + 1) % n]
        edge = b - a

        def side(p: np.ndarray) -> float:
            return edge[0] * (p[1] - a[1]) - edge[1] * (p[0] - a[0])

        points, output = output, []
        for j, current in enumerate(points):
            previous = points[j - 1]
            s_cur, s_prev = side(current), side(previous)
            if s_cur >= 0:
                if s_prev < 0:
                    output.append(previous + (current - previous) * (s_prev / (s_prev - s_cur)))
                output.append(current)
            elif s_prev >= 0:
                output.append(previous + (current - previous) * (s_prev / (s_prev - s_cur)))
    return np.array(output) if output else np.zeros((0, 2))


def _oriented(poly: np.ndarray) -> np.ndarray:
    return poly if _polygon_area(poly) >= 0 else poly[::-1]


def intersection_area(a: Grasp, b: Grasp) -> float:
    """Exact area of the intersection of two grasp rectangles, in square pixels."""
    if a.area == 0.0 or b.area == 0.0:
        return 0.0
    # Cheap rejection: the circumscribed circles do not meet.
    reach = 0.5 * (math.hypot(a.width, a.height) + math.hypot(b.width, b.height))
    if math.hypot(a.x - b.x, a.y - b.y) >= reach:
        return 0.0
    pa, pb = _oriented(a.corners()), _oriented(b.corners())
    return abs(_polygon_area(_clip_convex(pa, pb)))


def iou(a: Grasp, b: Grasp) -> float:
    """Intersection over union of two rotated rectangles, exact, in [0, 1]."""
    inter = intersection_area(a, b)
    union = a.area + b.area - inter
    if union <= 0.0:
        return 0.0
    return min(1.0, max(0.0, inter / union))


def angle_difference(a: Grasp, b: Grasp) -> float:
    """Difference of the two grasps' angles in degrees, modulo 180, in [0, 90]."""
    d = abs(a.angle - b.angle) % 180.0
    return min(d, 180.0 - d)


def is_success(
    pred: Grasp,
    ground_truths: Iterable[Grasp],
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold: float = ANGLE_THRESHOLD_DEG,
) -> bool:
    """True when ONE ground-truth rectangle has IoU > iou_threshold with ``pred`` and an
    angle difference < angle_threshold (both tests on the same rectangle)."""
    return any(
        angle_difference(pred, gt) < angle_threshold and iou(pred, gt) > iou_threshold
        for gt in ground_truths
    )
