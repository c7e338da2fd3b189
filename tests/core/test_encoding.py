"""Tests of core/encoding.py: the model's 6-vector and the original image <-> square input map."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.encoding import GRASP_VECTOR_SIZE, GraspEncoding, InputTransform
from core.grasp import Grasp

finite = dict(allow_nan=False, allow_infinity=False)
PROPS = settings(max_examples=150, deadline=None, database=None)


def angle_mod180_diff(a: float, b: float) -> float:
    d = (a - b) % 180.0
    return min(d, 180.0 - d)


def assert_same_grasp(got: Grasp, want: Grasp, tol_px: float, angle_tol: float = 1e-3):
    """x, y, w, h within ``tol_px`` pixels; the angle as a line, i.e. modulo 180 degrees."""
    assert got.x == pytest.approx(want.x, abs=tol_px)
    assert got.y == pytest.approx(want.y, abs=tol_px)
    assert got.width == pytest.approx(want.width, abs=tol_px)
    assert got.height == pytest.approx(want.height, abs=tol_px)
    assert angle_mod180_diff(got.angle, want.angle) < angle_tol


image_sizes = st.tuples(st.integers(8, 4000), st.integers(8, 4000))
non_square_sizes = image_sizes.filter(lambda wh: wh[0] != wh[1])


@st.composite
def image_and_grasp(draw, sizes=image_sizes, min_size: float = 0.0):
    w_img, h_img = draw(sizes)
    side = max(w_img, h_img)
    g = Grasp(
        draw(st.floats(0.0, float(w_img), **finite)),
        draw(st.floats(0.0, float(h_img), **finite)),
        draw(st.floats(min_size, float(side), **finite)),
        draw(st.floats(min_size, float(side), **finite)),
        draw(st.floats(-90.0, 90.0, **finite)),
    )
    return (w_img, h_img), g


# --------------------------------------------------------------------------- GraspEncoding


class TestGraspEncoding:
    enc = GraspEncoding()

    def test_vector_size(self):
        assert GRASP_VECTOR_SIZE == 6

    def test_encode_shape_and_dtype(self):
        out = self.enc.encode([Grasp(1, 2, 3, 4, 5), Grasp(6, 7, 8, 9, 10)], (100, 50))
        assert out.shape == (2, 6)
        assert out.dtype == np.float32
        assert self.enc.encode([], (100, 50)).shape == (0, 6)

    def test_encode_by_hand(self):
        # image 200 x 100, L = 200: centre -> (0, 0); w 30 -> (0.15 - 0.15)/0.1 = 0;
        # h 15 -> (0.075 - 0.15)/0.1 = -0.75; angle 45 -> (cos 90, sin 90) = (0, 1)
        out = self.enc.encode([Grasp(100, 50, 30, 15, 45)], (200, 100))
        np.testing.assert_allclose(out[0], [0, 0, 0, -0.75, 0, 1], atol=1e-6)

    def test_encode_image_edges_at_minus_and_plus_one(self):
        out = self.enc.encode([Grasp(0, 0, 1, 1, 0), Grasp(200, 100, 1, 1, 0)], (200, 100))
        np.testing.assert_allclose(out[:, :2], [[-1, -1], [1, 1]], atol=1e-6)

    def test_same_line_same_vector(self):
        out = self.enc.encode(
            [Grasp(5, 5, 10, 10, 90), Grasp(5, 5, 10, 10, -90), Grasp(5, 5, 10, 10, 30), Grasp(5, 5, 10, 10, 210)],
            (64, 64),
        )
        np.testing.assert_allclose(out[0], out[1], atol=1e-6)
        np.testing.assert_allclose(out[2], out[3], atol=1e-6)
        np.testing.assert_allclose(out[0, 4:], [-1, 0], atol=1e-6)

    def test_no_jump_across_plus_minus_90(self):
        out = self.enc.encode([Grasp(5, 5, 10, 10, 89.9), Grasp(5, 5, 10, 10, -89.9)], (64, 64))
        assert np.abs(out[0] - out[1]).max() < 0.01

    def test_decode_by_hand(self):
        (g,) = self.enc.decode(np.array([[0, 0, 0, -0.75, 0, 1]]), (200, 100))
        assert (g.x, g.y, g.width, g.height, g.angle) == pytest.approx((100, 50, 30, 15, 45))

    def test_decode_accepts_a_flat_vector_and_float32(self):
        (g,) = self.enc.decode(np.array([0, 0, 0, 0, 1, 0], dtype=np.float32), (100, 100))
        assert (g.x, g.y, g.width, g.height, g.angle) == pytest.approx((50, 50, 15, 15, 0))
        assert self.enc.decode(np.zeros((0, 6)), (10, 10)) == []

    @pytest.mark.parametrize("scale", [1e-3, 0.2, 1.0, 3.0, 1e3])
    @pytest.mark.parametrize("angle", [-89.0, -45.0, 0.0, 30.0, 89.0, 90.0])
    def test_decode_tolerates_a_non_unit_angle_vector(self, scale, angle):
        a = math.radians(2 * angle)
        (g,) = self.enc.decode(np.array([[0, 0, 0, 0, scale * math.cos(a), scale * math.sin(a)]]), (100, 100))
        assert angle_mod180_diff(g.angle, angle) < 1e-9

    def test_decode_angle_wrap_at_90(self):
        # (cos 2a, sin 2a) = (-1, +-0): both signs of zero mean the vertical line, angle 90
        for s in (0.0, -0.0, -1e-12, 1e-12):
            (g,) = self.enc.decode(np.array([[0, 0, 0, 0, -1.0, s]]), (100, 100))
            assert -90.0 < g.angle <= 90.0
            assert angle_mod180_diff(g.angle, 90.0) < 1e-9

    def test_decode_zero_angle_vector_does_not_fail(self):
        (g,) = self.enc.decode(np.array([[0, 0, 0, 0, 0, 0]]), (100, 100))
        assert -90.0 < g.angle <= 90.0

    def test_decode_clips_negative_sizes_to_zero(self):
        # (-5 * 0.1 + 0.15) < 0 -> 0
        (g,) = self.enc.decode(np.array([[0, 0, -5.0, -1.5 - 1e-6, 1, 0]]), (100, 80))
        assert g.width == 0.0
        assert g.height == 0.0

    def test_decode_custom_size_statistics(self):
        enc = GraspEncoding(size_mean=0.2, size_std=0.05)
        (g,) = enc.decode(np.array([[0, 0, 1.0, -1.0, 1, 0]]), (100, 50))
        assert (g.width, g.height) == pytest.approx((25.0, 15.0))

    @PROPS
    @given(image_and_grasp())
    def test_round_trip(self, case):
        image_size, g = case
        (back,) = self.enc.decode(self.enc.encode([g], image_size), image_size)
        assert_same_grasp(back, g, tol_px=1e-3)

    @PROPS
    @given(image_sizes, st.floats(-1e-3, 1e-3, **finite))
    def test_round_trip_near_the_wrap(self, image_size, eps):
        # angles just around +-90 come back as the same line, whichever end they land on
        g = Grasp(image_size[0] / 2, image_size[1] / 2, 10, 5, 90.0 + eps)
        (back,) = self.enc.decode(self.enc.encode([g], image_size), image_size)
        assert -90.0 < back.angle <= 90.0
        assert angle_mod180_diff(back.angle, g.angle) < 1e-3


# --------------------------------------------------------------------------- InputTransform


class TestInputTransformBasics:
    @pytest.mark.parametrize(
        "image_size, input_size, mode",
        [((0, 10), 10, "letterbox"), ((10, -1), 10, "letterbox"), ((10, 10), 0, "resize"), ((10, 10), 10, "crop")],
    )
    def test_invalid_raises(self, image_size, input_size, mode):
        with pytest.raises(ValueError):
            InputTransform(image_size, input_size, mode)

    def test_default_mode_is_letterbox(self):
        assert InputTransform((640, 480), 224).mode == "letterbox"

    def test_letterbox_by_hand(self):
        t = InputTransform((640, 480), 224, "letterbox")
        # s = min(224/640, 224/480) = 0.35; 480 * 0.35 = 168 -> pad (224 - 168)/2 = 28 top and bottom
        assert t.scale == pytest.approx((0.35, 0.35))
        assert t.offset == pytest.approx((0.0, 28.0))
        g = t.to_model(Grasp(320, 240, 100, 40, 30))
        assert (g.x, g.y, g.width, g.height, g.angle) == pytest.approx((112, 112, 35, 14, 30))
        top_left = t.to_model(Grasp(0, 0, 1, 1, 0))
        bottom_right = t.to_model(Grasp(640, 480, 1, 1, 0))
        assert (top_left.x, top_left.y) == pytest.approx((0, 28))
        assert (bottom_right.x, bottom_right.y) == pytest.approx((224, 196))

    def test_letterbox_portrait_pads_left_and_right(self):
        t = InputTransform((300, 600), 100, "letterbox")
        assert t.scale == pytest.approx((1 / 6, 1 / 6))
        assert t.offset == pytest.approx((25.0, 0.0))

    def test_resize_by_hand(self):
        t = InputTransform((640, 480), 224, "resize")
        assert t.scale == pytest.approx((0.35, 224 / 480))
        assert t.offset == (0.0, 0.0)
        whole = t.to_model(Grasp(320, 240, 640, 480, 0))
        assert (whole.x, whole.y, whole.width, whole.height, whole.angle) == pytest.approx((112, 112, 224, 224, 0))

    def test_resize_turns_a_diagonal_grasp(self):
        # image 200 x 100 -> 100 x 100: x halved; opening (1, -1) -> (0.5, -1)
        t = InputTransform((200, 100), 100, "resize")
        g = t.to_model(Grasp(100, 50, 10 * math.sqrt(2), 4, 45))
        assert (g.x, g.y) == pytest.approx((50, 50))
        assert g.angle == pytest.approx(math.degrees(math.atan2(1.0, 0.5)))
        assert g.width == pytest.approx(10 * math.hypot(0.5, 1.0))

    def test_square_image_modes_agree(self):
        g = Grasp(30, 70, 20, 10, -25)
        a = InputTransform((100, 100), 50, "letterbox").to_model(g)
        b = InputTransform((100, 100), 50, "resize").to_model(g)
        assert (a.x, a.y, a.width, a.height, a.angle) == pytest.approx((b.x, b.y, b.width, b.height, b.angle))
        assert (a.x, a.y, a.width, a.height, a.angle) == pytest.approx((15, 35, 10, 5, -25))


@st.composite
def transform_and_grasp(draw, modes=("letterbox", "resize")):
    (w_img, h_img), g = draw(image_and_grasp(non_square_sizes, min_size=0.5))
    input_size = draw(st.integers(16, 1024))
    mode = draw(st.sampled_from(modes))
    return InputTransform((w_img, h_img), input_size, mode), g


class TestInputTransformProperties:
    @PROPS
    @given(transform_and_grasp())
    def test_image_model_image_round_trip(self, case):
        t, g = case
        assert_same_grasp(t.to_image(t.to_model(g)), g, tol_px=1e-6, angle_tol=1e-7)

    @PROPS
    @given(transform_and_grasp())
    def test_model_image_model_round_trip(self, case):
        t, g = case
        # reuse g's numbers as a model-input grasp, scaled into the input square
        k = t.input_size / max(t.image_size)
        q = Grasp(g.x * k, g.y * k, g.width * k, g.height * k, g.angle)
        assert_same_grasp(t.to_model(t.to_image(q)), q, tol_px=1e-6, angle_tol=1e-7)

    @PROPS
    @given(transform_and_grasp(modes=("letterbox",)))
    def test_letterbox_keeps_the_rectangle_shape(self, case):
        t, g = case
        m = t.to_model(g)
        s = t.scale[0]
        assert t.scale[0] == t.scale[1]
        assert m.width == pytest.approx(s * g.width, rel=1e-9)
        assert m.height == pytest.approx(s * g.height, rel=1e-9)
        assert m.width / m.height == pytest.approx(g.width / g.height, rel=1e-9)
        assert angle_mod180_diff(m.angle, g.angle) < 1e-9

    @PROPS
    @given(non_square_sizes, st.integers(16, 1024))
    def test_letterbox_centres_the_image_and_fits_it(self, image_size, input_size):
        t = InputTransform(image_size, input_size, "letterbox")
        w, h = image_size
        whole = t.to_model(Grasp(w / 2, h / 2, w, h, 0))
        n = float(input_size)
        assert (whole.x, whole.y) == pytest.approx((n / 2, n / 2))
        # the long side fills the input, the short one fits inside with equal padding
        assert max(whole.width, whole.height) == pytest.approx(n)
        assert min(whole.width, whole.height) <= n * (1 + 1e-12)
        corners = whole.corners()
        assert corners.min() >= -1e-9 and corners.max() <= n + 1e-9
        ox, oy = t.offset
        assert min(ox, oy) == pytest.approx(0.0, abs=1e-9)

    @PROPS
    @given(non_square_sizes, st.integers(16, 1024))
    def test_resize_fills_the_input(self, image_size, input_size):
        t = InputTransform(image_size, input_size, "resize")
        w, h = image_size
        whole = t.to_model(Grasp(w / 2, h / 2, w, h, 0))
        n = float(input_size)
        assert (whole.x, whole.y, whole.width, whole.height) == pytest.approx((n / 2, n / 2, n, n))

    @PROPS
    @given(transform_and_grasp(modes=("resize",)))
    def test_resize_maps_the_opening_vector_and_area(self, case):
        t, g = case
        m = t.to_model(g)
        sx, sy = t.scale
        c, cm = g.corners(), m.corners()
        mapped = np.array([sx, sy]) * (c[1] - c[0])
        got = cm[1] - cm[0]
        err = min(np.abs(got - mapped).max(), np.abs(got + mapped).max())
        assert err < 1e-6 * (1.0 + m.width)
        assert m.area == pytest.approx(g.area * sx * sy, rel=1e-9)
        assert (m.x, m.y) == pytest.approx((g.x * sx, g.y * sy))

    @PROPS
    @given(non_square_sizes, st.integers(16, 1024), st.sampled_from(["letterbox", "resize"]))
    def test_pixel_matrix_agrees_with_to_model(self, image_size, input_size, mode):
        # cv2.warpAffine works on pixel-index coordinates (centres at integers): index = x - 0.5
        t = InputTransform(image_size, input_size, mode)
        mat = t.pixel_matrix()
        assert mat.shape == (2, 3)
        w, h = image_size
        # the centres of the four corner pixels, and the image's outer corners
        points = [(0.5, 0.5), (w - 0.5, 0.5), (w - 0.5, h - 0.5), (0.5, h - 0.5), (0, 0), (w, h), (w / 2, h / 2)]
        for x, y in points:
            index = np.array([x - 0.5, y - 0.5, 1.0])
            warped = mat @ index + 0.5  # back to continuous coordinates
            g = t.to_model(Grasp(x, y, 1, 1, 0))
            np.testing.assert_allclose(warped, [g.x, g.y], atol=1e-9 * max(1, input_size))

    def test_pixel_matrix_by_hand(self):
        t = InputTransform((640, 480), 224, "letterbox")
        s = 0.35
        np.testing.assert_allclose(
            t.pixel_matrix(), [[s, 0, 0 + 0.5 * (s - 1)], [0, s, 28 + 0.5 * (s - 1)]], atol=1e-12
        )
        # pixel (0, 0)'s centre lands on the same point as continuous (0.5, 0.5)
        np.testing.assert_allclose(t.pixel_matrix() @ [0, 0, 1] + 0.5, [0.5 * s, 28 + 0.5 * s], atol=1e-12)
