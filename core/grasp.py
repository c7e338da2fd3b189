"""Grasp rectangles and the success metric: the one definition every part of LLGD uses.

Conventions (the API's too: docs/service.md, docs/client.md):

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
        then by its inverse gives the original grasp back. (``transform_rects`` on one row.)
        """
        return Grasp(*transform_rects(as_array([self]), matrix, offset)[0])


def grasp_from_corners(corners: Sequence[Sequence[float]] | np.ndarray) -> Grasp:
    """The grasp of a rectangle given by its 4 corners p0..p3, as (x, y) image pixels.

    GR-ConvNet's reading of Cornell's ``cpos`` rectangles (``GraspRectangle``): centre =
    mean of the 4 points, opening (``width``) = |p1 - p0|, jaw size (``height``) =
    |p2 - p1|, angle = direction of the edge p0 -> p1, counter-clockwise on screen
    (``atan2(-dy, dx)``: y points down). For an exact rectangle the result's ``corners()``
    are the same 4 points (the same cycle, possibly started at another corner or run the
    other way). For a hand-drawn near-rectangle it is that reference's reading, edge p0->p1
    and p1->p2 measured as drawn. Coordinates are kept as floats (the reference rounds
    them to integers first). ValueError unless ``corners`` is 4x2 and finite.
    """
    p = np.asarray(corners, dtype=np.float64)
    if p.shape != (4, 2):
        raise ValueError(f"corners must be 4 (x, y) points, got shape {p.shape}")
    if not np.isfinite(p).all():
        raise ValueError(f"corners must be finite numbers, got {p.tolist()}")
    (x0, y0), (x1, y1), (x2, y2) = p[0], p[1], p[2]
    cx, cy = p.mean(axis=0)
    return Grasp(
        x=float(cx),
        y=float(cy),
        width=math.hypot(x1 - x0, y1 - y0),
        height=math.hypot(x2 - x1, y2 - y1),
        angle=math.degrees(math.atan2(-(y1 - y0), x1 - x0)),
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


# --- the same metric on arrays ------------------------------------------------------------
# For many pairs at once (the service compares every pair of K hypotheses): the same
# definitions, vectorised with numpy. The intersection is the convex polygon whose vertices
# are the corners of each rectangle inside the other and the crossings of their edges;
# sorted by angle around their mean, its area is exact up to float rounding (tests check it
# against the scalar ``iou`` and ``is_success`` on many random pairs).

_INSIDE_TOLERANCE = 1e-9  # pixels: a corner on the other's border counts as inside
_NEXT_CORNER = np.array([1, 2, 3, 0])
_U_SIGN, _V_SIGN = np.array([-1.0, 1.0, 1.0, -1.0]), np.array([-1.0, -1.0, 1.0, 1.0])  # corner k = c + U_k u + V_k v


def as_array(grasps: Sequence[Grasp]) -> np.ndarray:
    """(N, 5) float64 rows ``x, y, width, height, angle`` of ``grasps``."""
    return np.array([(g.x, g.y, g.width, g.height, g.angle) for g in grasps], dtype=np.float64).reshape(-1, 5)


def grasps_of(rects: np.ndarray) -> list[Grasp]:
    """``Grasp``s of (N, 5) rows: ``as_array``'s inverse."""
    return [Grasp(*row) for row in np.asarray(rects, np.float64).reshape(-1, 5).tolist()]


def normalize_angles(angles: np.ndarray) -> np.ndarray:
    """``normalize_angle`` of an array of degrees: folded into (-90, 90]."""
    a = np.fmod(np.asarray(angles, np.float64), 180.0)
    return np.where(a <= -90.0, a + 180.0, np.where(a > 90.0, a - 180.0, a))


def transform_rects(rects: np.ndarray, matrix: np.ndarray, offset: Sequence[float] = (0.0, 0.0)) -> np.ndarray:
    """(N, 5) rectangles under the affine map p -> matrix @ p + offset, by
    ``Grasp.transformed``'s rule (written here once, for arrays)."""
    (a, b), (c, d) = np.asarray(matrix, dtype=np.float64).reshape(2, 2).tolist()
    det = abs(a * d - b * c)
    if det == 0.0:
        raise ValueError("cannot map a grasp through a singular matrix")
    rects = np.asarray(rects, np.float64).reshape(-1, 5)
    x, y, w, h, angle = rects.T
    r = np.radians(angle)
    cos, msin = np.cos(r), -np.sin(r)  # u = (cos, -sin), the opening direction
    mu_x, mu_y = a * cos + b * msin, c * cos + d * msin  # u, mapped
    stretch = np.hypot(mu_x, mu_y)
    ox, oy = (float(v) for v in offset)
    out = np.empty_like(rects)
    out[:, 0] = a * x + b * y + ox
    out[:, 1] = c * x + d * y + oy
    out[:, 2] = w * stretch
    out[:, 3] = h * det / stretch
    out[:, 4] = normalize_angles(np.degrees(np.arctan2(-mu_y, mu_x)))  # minus: y points down
    return out


def corners_array(rects: np.ndarray) -> np.ndarray:
    """(N, 4, 2) corners of (N, 5) rectangles, in ``Grasp.corners``' order."""
    x, y, w, h, a = (rects[:, i, None] for i in range(5))
    r = np.radians(a)
    cos, sin = np.cos(r), np.sin(r)
    ux, uy, vx, vy = 0.5 * w * cos, -0.5 * w * sin, 0.5 * h * sin, 0.5 * h * cos  # half opening u, half jaw v
    out = np.empty((len(rects), 4, 2))
    out[..., 0] = x + _U_SIGN * ux + _V_SIGN * vx  # c - u - v, c + u - v, c + u + v, c - u + v
    out[..., 1] = y + _U_SIGN * uy + _V_SIGN * vy
    return out


def _inside(points: np.ndarray, rects: np.ndarray) -> np.ndarray:
    """(N, P) whether each of the (N, P, 2) points lies in its row's rectangle (N, 5)."""
    r = np.radians(rects[:, 4, None])
    cos, sin = np.cos(r), np.sin(r)
    dx, dy = points[..., 0] - rects[:, 0, None], points[..., 1] - rects[:, 1, None]
    return ((np.abs(dx * cos - dy * sin) <= 0.5 * rects[:, 2:3] + _INSIDE_TOLERANCE)  # along u = (cos, -sin)
            & (np.abs(dx * sin + dy * cos) <= 0.5 * rects[:, 3:4] + _INSIDE_TOLERANCE))  # along v = (sin, cos)


def intersection_area_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) exact intersection areas of the paired rows of (N, 5) rectangles ``a`` and ``b``.

    Worked in each ``b``'s own frame, where it is the box |x| <= w/2, |y| <= h/2: each edge
    of ``a`` is clipped to the box (Liang-Barsky), its clipped ends being the corners of
    ``a`` inside ``b`` and the edge crossings; with the corners of ``b`` inside ``a`` they
    are the vertices of the intersection, a convex polygon, summed by the shoelace formula
    in angular order around their mean. Repeated vertices add no area."""
    n = len(a)
    if n == 0:
        return np.zeros(0)
    # a in b's frame (x along b's u = (cos, -sin), y along its v = (sin, cos)): a rectangle
    # centred at (c_a - c_b) . (u, v), turned by a's angle less b's
    r = np.radians(b[:, 4])
    cos, sin = np.cos(r), np.sin(r)
    dx, dy = a[:, 0] - b[:, 0], a[:, 1] - b[:, 1]
    a_in_b = np.stack([dx * cos - dy * sin, dx * sin + dy * cos, a[:, 2], a[:, 3], a[:, 4] - b[:, 4]], 1)
    p = corners_array(a_in_b)  # (N, 4, 2) a's corners
    half = 0.5 * b[:, None, 2:4]  # (N, 1, 2) half width, half height of b
    e = p[:, _NEXT_CORNER] - p  # (N, 4, 2) edges of a, corner k to corner k+1
    with np.errstate(divide="ignore", invalid="ignore"):
        lo, hi = (-half - p) / e, (half - p) / e  # where each edge meets each slab's two lines
    flat = e == 0.0  # an edge parallel to a slab: all in it, or none
    within = np.abs(p) <= half + _INSIDE_TOLERANCE
    enter = np.where(flat, np.where(within, -np.inf, np.inf), np.minimum(lo, hi))
    leave = np.where(flat, np.where(within, np.inf, -np.inf), np.maximum(lo, hi))
    t0 = np.maximum(enter.max(-1), 0.0)  # (N, 4)
    t1 = np.minimum(leave.min(-1), 1.0)
    clipped = t0 <= t1
    t0, t1 = np.where(clipped, t0, 0.0), np.where(clipped, t1, 0.0)  # finite everywhere
    ends = np.concatenate([p + t0[..., None] * e, p + t1[..., None] * e], 1)  # (N, 8, 2)
    box = half * np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])  # (N, 4, 2): b's corners
    points = np.concatenate([ends, box], 1)  # (N, 12, 2)
    valid = np.concatenate([clipped, clipped, _inside(box, a_in_b)], 1)
    count = valid.sum(1)
    centre = (valid[:, None, :].astype(np.float64) @ points)[:, 0] / np.maximum(count, 1)[:, None]  # mean of the valid points
    q = points - centre[:, None, :]
    order = np.argsort(np.where(valid, np.arctan2(q[..., 1], q[..., 0]), np.inf), axis=1)
    rows = np.arange(n)[:, None]
    ring, kept = q[rows, order], valid[rows, order]
    ring = np.where(kept[..., None], ring, ring[:, :1, :])  # unused slots (sorted last) repeat the first vertex
    nxt = np.concatenate([ring[:, 1:], ring[:, :1]], 1)  # each vertex's successor (np.roll is ~10x slower)
    area = 0.5 * np.abs((ring[..., 0] * nxt[..., 1] - ring[..., 1] * nxt[..., 0]).sum(1))
    empty = (count < 3) | (a[:, 2] * a[:, 3] == 0.0) | (b[:, 2] * b[:, 3] == 0.0)
    return np.where(empty, 0.0, area)


def iou_pairs(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N,) IoU of the paired rows of (N, 5) rectangles: ``iou`` on arrays."""
    inter = intersection_area_pairs(a, b)
    union = a[:, 2] * a[:, 3] + b[:, 2] * b[:, 3] - inter
    return np.where(union > 0.0, np.clip(inter / np.where(union > 0.0, union, 1.0), 0.0, 1.0), 0.0)


def angle_difference_array(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``angle_difference`` of angle arrays (degrees, broadcast), in [0, 90]."""
    d = np.abs(a - b) % 180.0
    return np.minimum(d, 180.0 - d)


def success_iou_pairs(
    preds: np.ndarray,
    ground_truths: np.ndarray,
    iou_threshold: float = IOU_THRESHOLD,
    angle_threshold: float = ANGLE_THRESHOLD_DEG,
) -> np.ndarray:
    """(N,) float: the IoU of ``preds[i]`` and ``ground_truths[i]`` where the pair is a success
    (``is_success(preds[i], [ground_truths[i]])``), else 0, for paired (N, 5) rectangle arrays
    (``as_array``). The IoU is computed only for the pairs that pass the angle test and whose
    circumscribed circles meet (the others cannot succeed)."""
    preds = np.asarray(preds, np.float64).reshape(-1, 5)
    ground_truths = np.asarray(ground_truths, np.float64).reshape(-1, 5)
    maybe = angle_difference_array(preds[:, 4], ground_truths[:, 4]) < angle_threshold
    reach = 0.5 * (np.hypot(preds[:, 2], preds[:, 3]) + np.hypot(ground_truths[:, 2], ground_truths[:, 3]))
    maybe &= np.hypot(preds[:, 0] - ground_truths[:, 0], preds[:, 1] - ground_truths[:, 1]) < reach
    (close,) = np.nonzero(maybe)
    out = np.zeros(len(preds))
    overlap = iou_pairs(preds[close], ground_truths[close])
    out[close] = np.where(overlap > iou_threshold, overlap, 0.0)
    return out


def success_pairs(preds: np.ndarray, ground_truths: np.ndarray, **thresholds: float) -> np.ndarray:
    """(N,) bool: entry i is ``is_success(preds[i], [ground_truths[i]])`` (``success_iou_pairs``
    is not 0: a success has IoU above the threshold, which is at least 0)."""
    return success_iou_pairs(preds, ground_truths, **thresholds) > 0.0


def success_matrix(preds: np.ndarray, ground_truths: np.ndarray, **thresholds: float) -> np.ndarray:
    """(N, M) bool: entry (i, j) is ``is_success(preds[i], [ground_truths[j]])``."""
    preds = np.asarray(preds, np.float64).reshape(-1, 5)
    ground_truths = np.asarray(ground_truths, np.float64).reshape(-1, 5)
    i, j = np.divmod(np.arange(len(preds) * len(ground_truths)), len(ground_truths))
    return success_pairs(preds[i], ground_truths[j], **thresholds).reshape(len(preds), len(ground_truths))
