"""core.grasp.grasp_from_corners: GR-ConvNet's reading of a 4-corner rectangle."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.grasp import Grasp, angle_difference, grasp_from_corners

# Written out by hand (x, y), y down. Horizontal: opening 40 along x, jaws 10 along y.
HORIZONTAL = [(10.0, 20.0), (50.0, 20.0), (50.0, 30.0), (10.0, 30.0)]
# Turned 30 degrees counter-clockwise on screen about (100, 100), opening 40, jaws 20:
# u = (cos 30, -sin 30), v = (sin 30, cos 30); p0 = c - 20u - 10v, p1 = c + 20u - 10v, ...
S3 = 10.0 * math.sqrt(3.0)  # 20 cos 30 = 17.3205..., 10 cos 30 = 8.6603...
TURNED_30 = [
    (100 - S3 - 5, 100 + 10 - S3 / 2),  # (77.68, 101.34)
    (100 + S3 - 5, 100 - 10 - S3 / 2),  # (112.32, 81.34): p0 -> p1 goes right and UP
    (100 + S3 + 5, 100 - 10 + S3 / 2),  # (122.32, 98.66)
    (100 - S3 + 5, 100 + 10 + S3 / 2),  # (87.68, 118.66)
]
# Opening along y (p0 -> p1 straight down the screen): angle 90, the (-90, 90] end.
VERTICAL = [(10.0, 10.0), (10.0, 50.0), (20.0, 50.0), (20.0, 10.0)]


def reference(corners_xy) -> tuple[float, float, float, float, float]:
    """GR-ConvNet ``GraspRectangle`` written out: points stored (row, col) = (y, x)."""
    pts = np.array([(y, x) for x, y in corners_xy], dtype=np.float64)
    dx = pts[1, 1] - pts[0, 1]
    dy = pts[1, 0] - pts[0, 0]
    angle = (np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2
    length = np.sqrt(dx**2 + dy**2)
    dy2 = pts[2, 1] - pts[1, 1]
    dx2 = pts[2, 0] - pts[1, 0]
    width = np.sqrt(dx2**2 + dy2**2)
    cy, cx = pts.mean(axis=0)  # the reference then casts to int; we keep floats
    return float(cx), float(cy), float(length), float(width), math.degrees(angle)


def same_cycle(a: np.ndarray, b) -> bool:
    """``a`` is the 4-cycle ``b``, started at any corner, run either way."""
    b = np.asarray(b, dtype=np.float64)
    for seq in (b, b[::-1]):
        for k in range(4):
            if np.allclose(a, np.roll(seq, k, axis=0), atol=1e-9):
                return True
    return False


def test_horizontal_by_eye():
    g = grasp_from_corners(HORIZONTAL)
    assert (g.x, g.y, g.width, g.height, g.angle) == (30.0, 25.0, 40.0, 10.0, 0.0)
    assert np.allclose(g.corners(), HORIZONTAL)  # the very same order


def test_turned_30_by_eye():
    written_out = [(77.6795, 101.3397), (112.3205, 81.3397), (122.3205, 98.6603), (87.6795, 118.6603)]
    assert np.allclose(TURNED_30, written_out, atol=1e-4)
    g = grasp_from_corners(TURNED_30)
    assert g.x == pytest.approx(100) and g.y == pytest.approx(100)
    assert g.width == pytest.approx(40) and g.height == pytest.approx(20)
    assert g.angle == pytest.approx(30)
    assert np.allclose(g.corners(), TURNED_30)


def test_vertical_by_eye():
    g = grasp_from_corners(VERTICAL)
    assert (g.x, g.y, g.width, g.height) == (15.0, 30.0, 40.0, 10.0)
    assert g.angle == pytest.approx(90.0)
    assert same_cycle(g.corners(), VERTICAL)


@pytest.mark.parametrize("corners", [HORIZONTAL, TURNED_30, VERTICAL,
                                     # hand-drawn, not exact: a Cornell-like rounded quad
                                     [(253.0, 319.7), (309.0, 324.0), (307.0, 350.0), (251.0, 345.0)]])
def test_matches_reference_formula(corners):
    cx, cy, length, width, angle = reference(corners)
    g = grasp_from_corners(corners)
    assert (g.x, g.y) == pytest.approx((cx, cy))
    assert g.width == pytest.approx(length) and g.height == pytest.approx(width)
    assert angle_difference(g, Grasp(0, 0, 1, 1, angle)) == pytest.approx(0, abs=1e-9)


def test_exact_rectangles_give_their_corners_back():
    rng = np.random.default_rng(0)
    for _ in range(200):
        g0 = Grasp(*rng.uniform(0, 500, 2), *rng.uniform(0.5, 100, 2), rng.uniform(-180, 180))
        corners = g0.corners()
        g = grasp_from_corners(corners)
        assert np.allclose([g.x, g.y, g.width, g.height], [g0.x, g0.y, g0.width, g0.height])
        assert angle_difference(g, g0) < 1e-9
        assert np.allclose(g.corners(), corners, atol=1e-9)
        # any other start or direction is the same rectangle (the first edge is the opening)
        k = int(rng.integers(4))
        other = np.roll(corners[:: int(rng.choice([-1, 1]))], k, axis=0)
        assert same_cycle(grasp_from_corners(other).corners(), corners)
        cx, cy, length, width, angle = reference(other)
        h = grasp_from_corners(other)
        assert np.allclose([h.x, h.y, h.width, h.height], [cx, cy, length, width])
        assert angle_difference(h, Grasp(0, 0, 1, 1, angle)) < 1e-9


@pytest.mark.parametrize("bad", [[(0, 0), (1, 0), (1, 1)], [(0, 0), (1, 0), (1, 1), (0, float("nan"))],
                                 np.zeros((4, 3))])
def test_bad_corners(bad):
    with pytest.raises(ValueError, match="corners"):
        grasp_from_corners(bad)
