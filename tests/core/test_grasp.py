"""Tests of core/grasp.py: the grasp rectangle, its exact IoU and the success metric.

Conventions under test: pixels, x right, y down; width = opening along
u = (cos a, -sin a); height = jaw size along v = (sin a, cos a); angle in degrees,
counter-clockwise on screen, kept in (-90, 90].
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.grasp import (
    ANGLE_THRESHOLD_DEG,
    IOU_THRESHOLD,
    Grasp,
    angle_difference,
    intersection_area,
    iou,
    is_success,
    normalize_angle,
)

SQRT2 = math.sqrt(2.0)


def rotation(phi_deg: float) -> np.ndarray:
    """The matrix that turns points counter-clockwise ON SCREEN (y down) by phi."""
    p = math.radians(phi_deg)
    return np.array([[math.cos(p), math.sin(p)], [-math.sin(p), math.cos(p)]])


def angle_mod180_diff(a: float, b: float) -> float:
    """Distance of two line directions in degrees, in [0, 90], computed independently."""
    d = (a - b) % 180.0
    return min(d, 180.0 - d)


def same_point_set(p: np.ndarray, q: np.ndarray, tol: float) -> bool:
    """Every point of p has a point of q within tol, and the other way round."""
    d = np.linalg.norm(p[:, None, :] - q[None, :, :], axis=-1)
    return bool(d.min(axis=1).max() <= tol and d.min(axis=0).max() <= tol)


# --------------------------------------------------------------------------- strategies

finite = dict(allow_nan=False, allow_infinity=False)
coords = st.floats(-200.0, 200.0, **finite)
sizes = st.floats(0.5, 120.0, **finite)
angles = st.floats(-360.0, 360.0, **finite)


@st.composite
def grasps(draw, min_size: float = 0.5) -> Grasp:
    return Grasp(
        draw(coords),
        draw(coords),
        draw(st.floats(min_size, 120.0, **finite)),
        draw(st.floats(min_size, 120.0, **finite)),
        draw(angles),
    )


@st.composite
def nearby_pairs(draw) -> tuple[Grasp, Grasp]:
    """Two grasps whose centres are close enough that they usually overlap."""
    a = draw(grasps())
    dx = draw(st.floats(-60.0, 60.0, **finite))
    dy = draw(st.floats(-60.0, 60.0, **finite))
    b = Grasp(a.x + dx, a.y + dy, draw(sizes), draw(sizes), draw(angles))
    return a, b


PROPS = settings(max_examples=150, deadline=None, database=None)


# --------------------------------------------------------------------------- construction


class TestConstruction:
    def test_fields_are_floats(self):
        g = Grasp(1, 2, 3, 4, 5)
        assert (g.x, g.y, g.width, g.height, g.angle) == (1.0, 2.0, 3.0, 4.0, 5.0)
        assert all(isinstance(v, float) for v in (g.x, g.y, g.width, g.height, g.angle))

    def test_default_angle_is_zero(self):
        assert Grasp(0, 0, 1, 1).angle == 0.0

    def test_zero_size_allowed(self):
        g = Grasp(0, 0, 0, 0, 0)
        assert g.area == 0.0

    def test_area(self):
        assert Grasp(5, 5, 40, 20, 33).area == 800.0

    @pytest.mark.parametrize(
        "fields",
        [
            (0, 0, -1, 1, 0),
            (0, 0, 1, -1, 0),
            (0, 0, -1e-9, 1, 0),
            (math.nan, 0, 1, 1, 0),
            (0, math.nan, 1, 1, 0),
            (0, 0, math.nan, 1, 0),
            (0, 0, 1, math.nan, 0),
            (0, 0, 1, 1, math.nan),
            (math.inf, 0, 1, 1, 0),
            (0, 0, math.inf, 1, 0),
            (0, 0, 1, 1, -math.inf),
        ],
    )
    def test_invalid_raises_value_error(self, fields):
        with pytest.raises(ValueError):
            Grasp(*fields)

    def test_frozen(self):
        g = Grasp(0, 0, 1, 1, 0)
        with pytest.raises(Exception):
            g.x = 3.0  # type: ignore[misc]


# --------------------------------------------------------------------------- angles


class TestAngleNormalisation:
    @pytest.mark.parametrize(
        "angle, expected",
        [
            (0, 0),
            (45, 45),
            (90, 90),
            (-90, 90),
            (270, 90),
            (-270, 90),
            (450, 90),
            (135, -45),
            (-135, 45),
            (180, 0),
            (-180, 0),
            (360, 0),
            (89.5, 89.5),
            (-89.5, -89.5),
            (91, -89),
            (-91, 89),
            (210, 30),
        ],
    )
    def test_examples(self, angle, expected):
        assert normalize_angle(angle) == pytest.approx(expected, abs=1e-12)
        assert Grasp(0, 0, 2, 1, angle).angle == pytest.approx(expected, abs=1e-12)

    @PROPS
    @given(st.floats(-1e4, 1e4, **finite))
    def test_range_and_same_line(self, a):
        n = normalize_angle(a)
        assert -90.0 < n <= 90.0
        k = (a - n) / 180.0
        assert k == pytest.approx(round(k), abs=1e-9)

    @PROPS
    @given(st.floats(-1e4, 1e4, **finite))
    def test_idempotent(self, a):
        n = normalize_angle(a)
        assert normalize_angle(n) == n

    def test_turned_by_180_is_the_same_grasp(self):
        g = Grasp(30, 40, 50, 20, 30)
        turned = Grasp(30, 40, 50, 20, 30 + 180)
        assert turned == g
        assert turned.angle == g.angle == 30.0
        assert iou(g, turned) == pytest.approx(1.0, abs=1e-12)
        assert is_success(turned, [g])


class TestAngleDifference:
    @pytest.mark.parametrize(
        "a, b, expected",
        [
            (89, -89, 2),
            (0, 0, 0),
            (0, 90, 90),
            (45, -45, 90),
            (10, -10, 20),
            (80, -80, 20),
            (0, 179, 1),
            (30, 210, 0),
            (90, -90, 0),
            (60, 0, 60),
            (-60, 60, 60),
        ],
    )
    def test_examples(self, a, b, expected):
        ga, gb = Grasp(0, 0, 2, 1, a), Grasp(0, 0, 2, 1, b)
        assert angle_difference(ga, gb) == pytest.approx(expected, abs=1e-9)

    @PROPS
    @given(angles, angles)
    def test_symmetric_and_bounded(self, a, b):
        ga, gb = Grasp(0, 0, 2, 1, a), Grasp(0, 0, 2, 1, b)
        d = angle_difference(ga, gb)
        assert 0.0 <= d <= 90.0
        assert d == angle_difference(gb, ga)
        assert d == pytest.approx(angle_mod180_diff(a, b), abs=1e-9)

    @PROPS
    @given(angles, angles)
    def test_invariant_to_turning_by_180(self, a, b):
        ga, gb = Grasp(0, 0, 2, 1, a), Grasp(0, 0, 2, 1, b)
        d = angle_difference(ga, gb)
        assert angle_difference(Grasp(0, 0, 2, 1, a + 180), gb) == pytest.approx(d, abs=1e-9)
        assert angle_difference(ga, Grasp(0, 0, 2, 1, b - 180)) == pytest.approx(d, abs=1e-9)


# --------------------------------------------------------------------------- corners


class TestCorners:
    def test_axis_aligned(self):
        c = Grasp(10, 20, 4, 2, 0).corners()
        np.testing.assert_allclose(c, [[8, 19], [12, 19], [12, 21], [8, 21]])

    def test_first_edge_runs_along_width_direction_u(self):
        # angle 0: opening horizontal, corners[0] -> corners[1] points to +x
        c = Grasp(0, 0, 4, 2, 0).corners()
        np.testing.assert_allclose(c[1] - c[0], [4, 0], atol=1e-12)
        np.testing.assert_allclose(c[3] - c[0], [0, 2], atol=1e-12)

    def test_angle_90_opening_is_vertical_pointing_up_on_screen(self):
        g = Grasp(0, 0, 4, 2, 90)
        u, v = g.axes
        np.testing.assert_allclose(u, [0, -1], atol=1e-12)
        np.testing.assert_allclose(v, [1, 0], atol=1e-12)
        c = g.corners()
        np.testing.assert_allclose(c[1] - c[0], [0, -4], atol=1e-12)
        np.testing.assert_allclose(c[3] - c[0], [2, 0], atol=1e-12)
        # the rectangle is 2 wide (x) and 4 tall (y) on screen
        np.testing.assert_allclose(np.ptp(c, axis=0), [2, 4], atol=1e-12)

    def test_angle_45_opening_points_up_right_on_screen(self):
        c = Grasp(0, 0, SQRT2, 1, 45).corners()
        np.testing.assert_allclose(c[1] - c[0], [1, -1], atol=1e-12)

    @PROPS
    @given(grasps())
    def test_shape_centre_edges_and_convexity(self, g):
        c = g.corners()
        assert c.shape == (4, 2)
        np.testing.assert_allclose(c.mean(axis=0), [g.x, g.y], atol=1e-9)
        u, v = g.axes
        np.testing.assert_allclose(u, [math.cos(math.radians(g.angle)), -math.sin(math.radians(g.angle))])
        np.testing.assert_allclose(v, [math.sin(math.radians(g.angle)), math.cos(math.radians(g.angle))])
        np.testing.assert_allclose(c[1] - c[0], g.width * u, atol=1e-9)
        np.testing.assert_allclose(c[2] - c[3], g.width * u, atol=1e-9)
        np.testing.assert_allclose(c[2] - c[1], g.height * v, atol=1e-9)
        np.testing.assert_allclose(c[3] - c[0], g.height * v, atol=1e-9)
        # all turns in the same direction: a convex, non self-intersecting polygon
        edges = np.roll(c, -1, axis=0) - c
        nxt = np.roll(edges, -1, axis=0)
        cross = edges[:, 0] * nxt[:, 1] - edges[:, 1] * nxt[:, 0]
        assert np.all(cross > 0) or np.all(cross < 0)


# --------------------------------------------------------------------------- IoU by hand


class TestIoUByHand:
    def test_identical(self):
        g = Grasp(50, 60, 40, 20, 17)
        assert iou(g, g) == pytest.approx(1.0, abs=1e-12)
        assert is_success(g, [g])

    def test_turned_by_90_non_square(self):
        # 40x20 vs the same turned by 90 (20 wide, 40 tall on screen), same centre:
        # intersection 20x20 = 400, union 800 + 800 - 400 = 1200 -> 1/3
        a = Grasp(50, 50, 40, 20, 0)
        b = Grasp(50, 50, 40, 20, 90)
        assert intersection_area(a, b) == pytest.approx(400.0, abs=1e-9)
        assert iou(a, b) == pytest.approx(1.0 / 3.0, abs=1e-12)
        assert angle_difference(a, b) == pytest.approx(90.0)
        assert not is_success(a, [b])

    def test_same_footprint_as_turned_but_axis_aligned_angle_is_a_success(self):
        # 20x40 at angle 0 has the footprint of 40x20 at angle 90 ... but its angle is 0
        a = Grasp(50, 50, 40, 20, 0)
        b = Grasp(50, 50, 20, 40, 0)
        assert iou(a, b) == pytest.approx(1.0 / 3.0, abs=1e-12)
        assert is_success(a, [b])

    def test_disjoint_far(self):
        assert iou(Grasp(0, 0, 10, 10, 0), Grasp(100, 0, 10, 10, 30)) == 0.0

    def test_disjoint_but_circumscribed_circles_meet(self):
        # centre distance 3 < sum of half diagonals, yet y-ranges [-1, 1] and [2, 4] are apart
        a = Grasp(0, 0, 10, 2, 0)
        b = Grasp(0, 3, 10, 2, 0)
        assert intersection_area(a, b) == pytest.approx(0.0, abs=1e-12)
        assert iou(a, b) == pytest.approx(0.0, abs=1e-12)

    def test_touching_edges(self):
        a = Grasp(0, 0, 10, 2, 0)
        b = Grasp(0, 2, 10, 2, 0)
        assert iou(a, b) == pytest.approx(0.0, abs=1e-12)

    def test_axis_aligned_partial_overlap(self):
        # a: x in [-2, 2], y in [-1, 1]; b: x in [-1, 3], y in [-0.5, 1.5]
        # intersection 3 x 1.5 = 4.5; union 8 + 8 - 4.5 = 11.5
        a = Grasp(0, 0, 4, 2, 0)
        b = Grasp(1, 0.5, 4, 2, 0)
        assert intersection_area(a, b) == pytest.approx(4.5, abs=1e-12)
        assert iou(a, b) == pytest.approx(4.5 / 11.5, abs=1e-12)

    def test_partial_overlap_unchanged_by_rigid_motion(self):
        a = Grasp(0, 0, 4, 2, 0)
        b = Grasp(1, 0.5, 4, 2, 0)
        r, t = rotation(37.0), (12.0, -5.0)
        assert iou(a.transformed(r, t), b.transformed(r, t)) == pytest.approx(4.5 / 11.5, abs=1e-12)

    def test_square_vs_same_square_turned_45_octagon(self):
        # square side 2 at the origin vs the same turned 45 degrees: the intersection is a
        # regular octagon; the square minus 4 corner triangles of legs 2 - sqrt 2:
        # 4 - 2 (2 - sqrt 2)^2 = 8 (sqrt 2 - 1); IoU = 8(s-1) / (8 - 8(s-1)) = 1 / sqrt 2
        a = Grasp(0, 0, 2, 2, 0)
        b = Grasp(0, 0, 2, 2, 45)
        octagon = 8.0 * (SQRT2 - 1.0)
        assert intersection_area(a, b) == pytest.approx(octagon, abs=1e-12)
        assert iou(a, b) == pytest.approx(octagon / (8.0 - octagon), abs=1e-12)
        assert iou(a, b) == pytest.approx(1.0 / SQRT2, abs=1e-12)

    def test_contained(self):
        # 2x2 inside 4x4: IoU = 4 / 16
        assert iou(Grasp(0, 0, 2, 2, 0), Grasp(0.5, -0.5, 4, 4, 0)) == pytest.approx(0.25, abs=1e-12)
        # turned 45 degrees, still inside (half diagonal sqrt 2 < 2)
        assert iou(Grasp(0, 0, 2, 2, 45), Grasp(0, 0, 4, 4, 0)) == pytest.approx(0.25, abs=1e-12)

    def test_degenerate_rectangles_have_zero_iou(self):
        g = Grasp(0, 0, 0, 10, 0)
        assert iou(g, g) == 0.0
        assert iou(g, Grasp(0, 0, 10, 10, 0)) == 0.0
        assert iou(Grasp(0, 0, 0, 0, 0), Grasp(0, 0, 0, 0, 0)) == 0.0


# --------------------------------------------------------------------------- IoU vs raster


def _inside_polygon(px: np.ndarray, py: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Crossing-number point-in-polygon, vectorised; independent of the orientation."""
    inside = np.zeros(px.shape, dtype=bool)
    n = len(poly)
    for i in range(n):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % n]
        crosses = (y1 > py) != (y2 > py)
        if y2 == y1:
            continue
        x_at = x1 + (py - y1) * (x2 - x1) / (y2 - y1)
        inside ^= crosses & (px < x_at)
    return inside


def raster_iou(a: Grasp, b: Grasp, n: int = 900) -> float:
    pts = np.vstack([a.corners(), b.corners()])
    (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
    xs = x0 + (np.arange(n) + 0.5) * (x1 - x0) / n
    ys = y0 + (np.arange(n) + 0.5) * (y1 - y0) / n
    px, py = np.meshgrid(xs, ys)
    ia = _inside_polygon(px, py, a.corners())
    ib = _inside_polygon(px, py, b.corners())
    union = np.count_nonzero(ia | ib)
    return np.count_nonzero(ia & ib) / union if union else 0.0


def _random_pairs(count: int, seed: int = 1234):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        a = Grasp(*rng.uniform(-20, 20, 2), *rng.uniform(8, 40, 2), rng.uniform(-90, 90))
        b = Grasp(a.x + rng.uniform(-20, 20), a.y + rng.uniform(-20, 20), *rng.uniform(8, 40, 2), rng.uniform(-90, 90))
        yield a, b


@pytest.mark.parametrize("a, b", list(_random_pairs(25)))
def test_exact_iou_matches_raster_estimate(a, b):
    assert iou(a, b) == pytest.approx(raster_iou(a, b), abs=0.01)


def test_raster_estimate_checks_itself_on_hand_cases():
    # guards the reference: the raster must agree with the paper results above
    assert raster_iou(Grasp(0, 0, 2, 2, 0), Grasp(0, 0, 2, 2, 45)) == pytest.approx(1 / SQRT2, abs=0.01)
    assert raster_iou(Grasp(0, 0, 4, 2, 0), Grasp(1, 0.5, 4, 2, 0)) == pytest.approx(4.5 / 11.5, abs=0.01)


# --------------------------------------------------------------------------- IoU properties


class TestIoUProperties:
    @PROPS
    @given(nearby_pairs())
    def test_symmetric_and_bounded(self, pair):
        a, b = pair
        v = iou(a, b)
        assert 0.0 <= v <= 1.0
        assert v == pytest.approx(iou(b, a), abs=1e-9)

    @PROPS
    @given(nearby_pairs())
    def test_intersection_bounded_by_smaller_area(self, pair):
        a, b = pair
        inter = intersection_area(a, b)
        assert -1e-9 <= inter <= min(a.area, b.area) * (1 + 1e-9) + 1e-9
        assert iou(a, b) <= min(a.area, b.area) / max(a.area, b.area) + 1e-9

    @PROPS
    @given(grasps())
    def test_self_iou_is_one(self, g):
        assert iou(g, g) == pytest.approx(1.0, abs=1e-9)

    @PROPS
    @given(nearby_pairs())
    def test_invariant_to_turning_by_180(self, pair):
        a, b = pair
        a180 = Grasp(a.x, a.y, a.width, a.height, a.angle + 180.0)
        b180 = Grasp(b.x, b.y, b.width, b.height, b.angle - 180.0)
        v = iou(a, b)
        assert iou(a180, b) == pytest.approx(v, abs=1e-9)
        assert iou(a, b180) == pytest.approx(v, abs=1e-9)

    @PROPS
    @given(nearby_pairs(), st.floats(-180, 180, **finite), coords, coords, st.floats(0.1, 10.0, **finite))
    def test_invariant_to_similarity_transforms(self, pair, phi, tx, ty, s):
        a, b = pair
        m = s * rotation(phi)
        assert iou(a.transformed(m, (tx, ty)), b.transformed(m, (tx, ty))) == pytest.approx(iou(a, b), abs=1e-7)

    @PROPS
    @given(nearby_pairs())
    def test_invariant_to_mirroring(self, pair):
        a, b = pair
        flip = np.diag([-1.0, 1.0])
        assert iou(a.transformed(flip), b.transformed(flip)) == pytest.approx(iou(a, b), abs=1e-9)


# --------------------------------------------------------------------------- success


class TestIsSuccess:
    pred = Grasp(50, 50, 40, 20, 0)

    def test_thresholds_are_the_papers(self):
        assert IOU_THRESHOLD == 0.25
        assert ANGLE_THRESHOLD_DEG == 30.0

    def test_close_grasp_succeeds(self):
        assert is_success(self.pred, [Grasp(52, 49, 38, 22, 10)])

    def test_no_ground_truth_is_a_failure(self):
        assert not is_success(self.pred, [])

    def test_accepts_any_iterable(self):
        assert is_success(self.pred, (g for g in [Grasp(500, 500, 1, 1, 0), self.pred]))

    def test_both_tests_must_hold_on_the_same_ground_truth(self):
        good_iou_wrong_angle = Grasp(50, 50, 40, 20, 90)  # IoU 1/3, angle diff 90
        right_angle_no_overlap = Grasp(500, 500, 40, 20, 0)  # angle diff 0, IoU 0
        assert iou(self.pred, good_iou_wrong_angle) > IOU_THRESHOLD
        assert angle_difference(self.pred, right_angle_no_overlap) < ANGLE_THRESHOLD_DEG
        assert not is_success(self.pred, [good_iou_wrong_angle])
        assert not is_success(self.pred, [right_angle_no_overlap])
        assert not is_success(self.pred, [good_iou_wrong_angle, right_angle_no_overlap])
        # one ground truth that passes both is enough
        assert is_success(self.pred, [good_iou_wrong_angle, right_angle_no_overlap, Grasp(50, 50, 40, 20, 5)])

    def test_iou_threshold_is_strict(self):
        # 2x2 inside 4x4, both at angle 0: IoU exactly 4 / 16 = 0.25
        small, big = Grasp(0, 0, 2, 2, 0), Grasp(0, 0, 4, 4, 0)
        assert iou(small, big) == 0.25
        assert not is_success(small, [big])
        assert is_success(small, [Grasp(0, 0, 3.9, 4, 0)])

    def test_angle_threshold_is_strict(self):
        a, b = Grasp(0, 0, 10, 10, 10), Grasp(0, 0, 10, 10, 40)
        assert angle_difference(a, b) == 30.0
        assert iou(a, b) > 0.5
        assert not is_success(a, [b])
        assert is_success(a, [Grasp(0, 0, 10, 10, 39.9)])

    def test_angle_wraps_at_90(self):
        # 85 and -85 are 10 degrees apart as lines
        assert is_success(Grasp(0, 0, 40, 20, 85), [Grasp(0, 0, 40, 20, -85)])

    def test_custom_thresholds(self):
        b = Grasp(50, 50, 20, 40, 0)  # IoU 1/3, angle diff 0
        assert is_success(self.pred, [b])
        assert not is_success(self.pred, [b], iou_threshold=0.5)
        c = Grasp(50, 50, 40, 20, 20)
        assert is_success(self.pred, [c])
        assert not is_success(self.pred, [c], angle_threshold=15.0)


# --------------------------------------------------------------------------- transformed


class TestTransformed:
    @PROPS
    @given(grasps(), st.floats(-360, 360, **finite))
    def test_pure_rotation_adds_to_the_angle_and_keeps_sizes(self, g, phi):
        r = rotation(phi)
        t = g.transformed(r)
        assert angle_mod180_diff(t.angle, g.angle + phi) == pytest.approx(0.0, abs=1e-7)
        assert t.width == pytest.approx(g.width, rel=1e-9)
        assert t.height == pytest.approx(g.height, rel=1e-9)
        np.testing.assert_allclose([t.x, t.y], r @ [g.x, g.y], atol=1e-9)
        # the corners are the rotated corners (up to the start corner: a 180 turn may swap u)
        assert same_point_set(t.corners(), g.corners() @ r.T, tol=1e-7)

    def test_rotation_example(self):
        t = Grasp(10, 0, 4, 2, 20).transformed(rotation(90))
        # (10, 0) turned 90 degrees CCW on screen goes up: (0, -10)
        np.testing.assert_allclose([t.x, t.y], [0, -10], atol=1e-12)
        assert t.angle == pytest.approx(-70.0)  # 110 -> -70
        assert (t.width, t.height) == pytest.approx((4, 2))

    def test_offset(self):
        t = Grasp(1, 2, 3, 4, 5).transformed(np.eye(2), (10, 20))
        assert t == Grasp(11, 22, 3, 4, 5)

    def test_horizontal_flip_negates_the_angle(self):
        t = Grasp(5, 6, 4, 2, 30).transformed(np.diag([-1.0, 1.0]), (100, 0))
        assert (t.x, t.y) == pytest.approx((95, 6))
        assert t.angle == pytest.approx(-30.0)
        assert (t.width, t.height) == pytest.approx((4, 2))

    def test_uniform_scale(self):
        t = Grasp(5, 6, 4, 2, 30).transformed(3.0 * np.eye(2))
        assert (t.x, t.y, t.width, t.height, t.angle) == pytest.approx((15, 18, 12, 6, 30))

    def test_singular_matrix_raises(self):
        with pytest.raises(ValueError):
            Grasp(0, 0, 1, 1, 0).transformed(np.zeros((2, 2)))
        with pytest.raises(ValueError):
            Grasp(0, 0, 1, 1, 0).transformed(np.array([[1.0, 2.0], [2.0, 4.0]]))

    def test_non_uniform_scale_example(self):
        # x halved: opening (1, -1)/sqrt2 * w -> (0.5, -1)/sqrt2 * w: angle atan2(1, 0.5)
        g = Grasp(100, 50, 10, 4, 45)
        t = g.transformed(np.diag([0.5, 1.0]))
        assert t.angle == pytest.approx(math.degrees(math.atan2(1.0, 0.5)))
        assert t.width == pytest.approx(10 * math.sqrt(1.25 / 2))
        assert t.width * t.height == pytest.approx(0.5 * g.area)

    @PROPS
    @given(grasps(), st.floats(0.05, 20, **finite), st.floats(0.05, 20, **finite), coords, coords)
    def test_non_uniform_scale_maps_the_opening_exactly_and_inverts(self, g, sx, sy, ox, oy):
        m = np.diag([sx, sy])
        t = g.transformed(m, (ox, oy))
        c, ct = g.corners(), t.corners()
        opening, opening_t = c[1] - c[0], ct[1] - ct[0]
        # the mapped opening vector, up to the sign a 180 degree turn brings
        mapped = m @ opening
        err = min(np.abs(opening_t - mapped).max(), np.abs(opening_t + mapped).max())
        assert err < 1e-6 * (1 + g.width * max(sx, sy))
        assert t.area == pytest.approx(g.area * sx * sy, rel=1e-9, abs=1e-9)
        back = t.transformed(np.diag([1 / sx, 1 / sy]), (-ox / sx, -oy / sy))
        assert (back.x, back.y) == pytest.approx((g.x, g.y), abs=1e-6)
        assert (back.width, back.height) == pytest.approx((g.width, g.height), rel=1e-9)
        assert angle_mod180_diff(back.angle, g.angle) < 1e-7
