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

    def test_defaults_and_name(self):
        assert (self.enc.log_size_mean, self.enc.log_size_std, self.enc.min_size) == (-2.5, 0.5, 1e-3)
        assert self.enc.name == "xy-logwh-cos2a-sin2a/v1"

    def test_encode_shape_and_dtype(self):
        out = self.enc.encode([Grasp(1, 2, 3, 4, 5), Grasp(6, 7, 8, 9, 10)], (100, 50))
        assert out.shape == (2, 6)
        assert out.dtype == np.float32
        assert self.enc.encode([], (100, 50)).shape == (0, 6)

    # image 200 x 100, L = 200: centre (100, 50) -> (0, 0);
    # w 30 -> (ln(30/200) + 2.5) / 0.5 = (-1.8971200 + 2.5) / 0.5 = 1.2057600;
    # h 15 -> (ln(15/200) + 2.5) / 0.5 = (-2.5902672 + 2.5) / 0.5 = -0.1805343;
    # angle 45 -> (cos 90, sin 90) = (0, 1)
    HAND_VECTOR = [0, 0, 1.2057600, -0.1805343, 0, 1]

    def test_encode_by_hand(self):
        out = self.enc.encode([Grasp(100, 50, 30, 15, 45)], (200, 100))
        np.testing.assert_allclose(out[0], self.HAND_VECTOR, atol=1e-6)

    def test_encode_by_hand_round_numbers(self):
        # w = L e^-2 -> +1, h = L e^-2.5 (the mean) -> 0, h = L e^-3.5 -> -2
        out = self.enc.encode([Grasp(0, 0, 200 * math.exp(-2.0), 200 * math.exp(-3.5), 0)], (200, 100))
        np.testing.assert_allclose(out[0, 2:4], [1.0, -2.0], atol=1e-6)
        out = self.enc.encode([Grasp(0, 0, 1, 50 * math.exp(-2.5), 0)], (50, 30))
        assert out[0, 3] == pytest.approx(0.0, abs=1e-6)

    def test_size_is_relative_to_the_long_side(self):
        # L = max(W, H): a 20 x 40 grasp in 100 x 200 codes like a 10 x 20 one in 50 x 100
        a = self.enc.encode([Grasp(10, 10, 20, 40, 0)], (100, 200))
        b = self.enc.encode([Grasp(5, 5, 10, 20, 0)], (50, 100))
        np.testing.assert_allclose(a[0, 2:4], b[0, 2:4], atol=1e-6)

    @pytest.mark.parametrize("w", [0.5, 3.0, 40.0, 700.0])
    def test_doubling_a_size_adds_the_same_step(self, w):
        # in logs: w -> 2 w adds ln 2 / std to the code, whatever w is
        out = self.enc.encode([Grasp(0, 0, w, w, 0), Grasp(0, 0, 2 * w, 4 * w, 0)], (800, 600))
        step = math.log(2.0) / self.enc.log_size_std
        np.testing.assert_allclose(out[1, 2:4] - out[0, 2:4], [step, 2 * step], atol=1e-5)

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
        # the inverse: 200 * exp(1.2057600 * 0.5 - 2.5) = 30, 200 * exp(-0.1805343 * 0.5 - 2.5) = 15
        (g,) = self.enc.decode(np.array([self.HAND_VECTOR]), (200, 100))
        assert (g.x, g.y, g.width, g.height, g.angle) == pytest.approx((100, 50, 30, 15, 45), rel=1e-6)

    def test_decode_accepts_a_flat_vector_and_float32(self):
        # size code 0 is the mean: 100 * e^-2.5 = 8.2084999
        (g,) = self.enc.decode(np.array([0, 0, 0, 0, 1, 0], dtype=np.float32), (100, 100))
        assert (g.x, g.y, g.width, g.height, g.angle) == pytest.approx((50, 50, 8.2084999, 8.2084999, 0))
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

    @PROPS
    @given(
        image_sizes,
        st.floats(**finite),
        st.floats(**finite),
        st.floats(-1e4, 1e4, **finite),
        st.floats(-1e4, 1e4, **finite),
    )
    def test_any_finite_size_output_decodes_to_a_positive_size(self, image_size, vw, vh, c, s):
        # negative codes included (the old linear code clipped those to 0): exp never gives
        # <= 0, a wild negative output is floored at min_size (no underflow to 0), a wild
        # positive one capped at 4 sides
        (g,) = self.enc.decode(np.array([[0, 0, vw, vh, c, s]]), image_size)
        cap = 4.0 * max(image_size) * (1 + 1e-12)
        for size in (g.width, g.height):
            assert math.isfinite(size)
            assert size > 0.0
            assert self.enc.min_size * (1 - 1e-9) <= size <= cap

    @pytest.mark.parametrize("v", [-5.0, -20.0, -1e3, -1e6, -1e300])
    def test_decode_negative_codes_are_small_but_positive(self, v):
        (g,) = self.enc.decode(np.array([[0, 0, v, v, 1, 0]]), (100, 80))
        assert 0.0 < g.width == g.height <= 100 * math.exp(-5.0 * 0.5 - 2.5) * (1 + 1e-12)
        assert g.width >= self.enc.min_size * (1 - 1e-9)

    @pytest.mark.parametrize("v", [8.0, 50.0, 1e6, 1e300])
    def test_decode_caps_a_huge_size_at_4_sides(self, v):
        # (ln 4 + 2.5) / 0.5 = 7.77: any code above decodes to 4 L
        (g,) = self.enc.decode(np.array([[0, 0, v, v, 1, 0]]), (100, 80))
        assert (g.width, g.height) == pytest.approx((400.0, 400.0))

    def test_decode_just_below_the_cap_is_not_capped(self):
        v = (math.log(4.0) + 2.5) / 0.5
        (g,) = self.enc.decode(np.array([[0, 0, v - 0.01, v, 1, 0]]), (100, 80))
        assert g.width == pytest.approx(400.0 * math.exp(-0.005))
        assert g.height == pytest.approx(400.0)

    @pytest.mark.parametrize("image_size", [(8, 8), (200, 100), (4000, 3000)])
    def test_zero_width_grasp_encodes_finitely_and_decodes_to_min_size(self, image_size):
        side = max(image_size)
        out = self.enc.encode([Grasp(4, 4, 0.0, 0.0, 0), Grasp(4, 4, 1e-6, 5, 0)], image_size)
        assert np.isfinite(out).all()
        want = (math.log(1e-3 / side) + 2.5) / 0.5  # zero (and anything below min_size) codes as min_size
        np.testing.assert_allclose(out[:, 2], [want, want], rtol=1e-6)
        np.testing.assert_allclose(out[0, 3], want, rtol=1e-6)
        back = self.enc.decode(out, image_size)
        for g in back:
            assert g.width == pytest.approx(1e-3, rel=1e-5)
        assert back[0].height == pytest.approx(1e-3, rel=1e-5)
        assert back[1].height == pytest.approx(5.0, rel=1e-6)

    def test_custom_min_size(self):
        enc = GraspEncoding(min_size=0.5)
        out = enc.encode([Grasp(4, 4, 0.0, 0.25, 0)], (100, 100))
        np.testing.assert_allclose(out[0, 2:4], [(math.log(0.005) + 2.5) / 0.5] * 2, rtol=1e-6)
        (g,) = enc.decode(np.array([[0, 0, -1e3, 0, 1, 0]]), (100, 100))
        assert g.width == pytest.approx(0.5)

    def test_custom_log_size_statistics(self):
        enc = GraspEncoding(log_size_mean=-2.0, log_size_std=0.25)
        # image 100 x 50, L = 100: w = 100 exp(1 * 0.25 - 2) = 17.377394, h = 100 exp(-1 * 0.25 - 2) = 10.539922
        (g,) = enc.decode(np.array([[0, 0, 1.0, -1.0, 1, 0]]), (100, 50))
        assert (g.width, g.height) == pytest.approx((17.377394, 10.539922), rel=1e-6)
        out = enc.encode([g], (100, 50))
        np.testing.assert_allclose(out[0, 2:4], [1.0, -1.0], atol=1e-5)
        # the default statistics code the same grasp differently: (ln 0.17377 + 2.5) / 0.5 = 1.5
        np.testing.assert_allclose(self.enc.encode([g], (100, 50))[0, 2:4], [1.5, 0.5], atol=1e-5)

    @PROPS
    @given(
        image_and_grasp(min_size=1e-3),
        st.floats(-4.0, -1.0, **finite),
        st.floats(0.2, 2.0, **finite),
    )
    def test_round_trip_custom_log_size_statistics(self, case, mean, std):
        image_size, g = case
        enc = GraspEncoding(log_size_mean=mean, log_size_std=std)
        (back,) = enc.decode(enc.encode([g], image_size), image_size)
        assert_same_grasp(back, g, tol_px=5e-3)
        assert (back.width, back.height) == pytest.approx((g.width, g.height), rel=1e-5)

    @PROPS
    @given(image_and_grasp(min_size=1e-3))
    def test_round_trip(self, case):
        # sizes from min_size up to L (below min_size see the zero-width test); the float32
        # vector keeps sizes to ~1e-7 relative, i.e. < 1e-3 px at L = 4000
        image_size, g = case
        (back,) = self.enc.decode(self.enc.encode([g], image_size), image_size)
        assert_same_grasp(back, g, tol_px=1e-3)
        assert (back.width, back.height) == pytest.approx((g.width, g.height), rel=2e-6)

    @PROPS
    @given(image_sizes, st.floats(-1e-3, 1e-3, **finite))
    def test_round_trip_near_the_wrap(self, image_size, eps):
        # angles just around +-90 come back as the same line, whichever end they land on
        g = Grasp(image_size[0] / 2, image_size[1] / 2, 10, 5, 90.0 + eps)
        (back,) = self.enc.decode(self.enc.encode([g], image_size), image_size)
        assert -90.0 < back.angle <= 90.0
        assert angle_mod180_diff(back.angle, g.angle) < 1e-3


# --------------------------------------------------------------------------- InputTransform
#
# The rule under test: letterbox scales by s = min(S / W, S / H), resizes the image to the
# WHOLE-pixel size (rw, rh) = (round(W s), round(H s)) (at least 1 pixel) and pastes it at
# the integer offset ((S - rw) // 2, (S - rh) // 2); the rectangles follow through the
# per-axis scale (rw / W, rh / H), which may differ from s by rounding.


def letterbox_s(image_size: tuple[int, int], input_size: int) -> float:
    w, h = image_size
    return min(input_size / w, input_size / h)


def max_angle_change_deg(sx: float, sy: float) -> float:
    """The most a direction turns under diag(sx, sy): atan(|r - 1| / (2 sqrt r)), r = sy / sx."""
    r = sy / sx
    return math.degrees(math.atan(abs(r - 1.0) / (2.0 * math.sqrt(r))))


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
        assert t.resized_size == (224, 168)
        assert t.offset == (0.0, 28.0)
        assert t.scale == pytest.approx((0.35, 0.35))
        g = t.to_model(Grasp(320, 240, 100, 40, 30))
        assert (g.x, g.y, g.width, g.height, g.angle) == pytest.approx((112, 112, 35, 14, 30))
        top_left = t.to_model(Grasp(0, 0, 1, 1, 0))
        bottom_right = t.to_model(Grasp(640, 480, 1, 1, 0))
        assert (top_left.x, top_left.y) == pytest.approx((0, 28))
        assert (bottom_right.x, bottom_right.y) == pytest.approx((224, 196))

    @pytest.mark.parametrize(
        "image_size, input_size, resized, offset",
        [
            # 479 * 224/641 = 167.39 -> 167; (224 - 167) // 2 = 28 (one more pixel of padding below)
            ((641, 479), 224, (224, 167), (0.0, 28.0)),
            # 333 * 0.448 = 149.18 -> 149; (224 - 149) // 2 = 37
            ((500, 333), 224, (224, 149), (0.0, 37.0)),
            ((333, 500), 224, (149, 224), (37.0, 0.0)),
            # enlarging: 89 * 224/121 = 164.76 -> 165
            ((121, 89), 224, (224, 165), (0.0, 29.0)),
            # a sliver is kept at one pixel: 16/1000 rounds to 0 -> 1, (16 - 1) // 2 = 7
            ((1000, 1), 16, (16, 1), (0.0, 7.0)),
            ((64, 64), 32, (32, 32), (0.0, 0.0)),
        ],
    )
    def test_letterbox_rounds_to_whole_pixels_by_hand(self, image_size, input_size, resized, offset):
        t = InputTransform(image_size, input_size, "letterbox")
        assert t.resized_size == resized
        assert all(isinstance(v, int) for v in t.resized_size)
        assert t.offset == offset
        assert t.scale == (resized[0] / image_size[0], resized[1] / image_size[1])

    def test_letterbox_rounding_shows_in_the_scale(self):
        t = InputTransform((641, 479), 224, "letterbox")
        sx, sy = t.scale
        assert sx == 224 / 641 and sy == 167 / 479 and sx != sy
        # the image's bottom-right corner lands on the pasted region's corner, a whole pixel
        br = t.to_model(Grasp(641, 479, 1, 1, 0))
        assert (br.x, br.y) == pytest.approx((224.0, 28.0 + 167.0), abs=1e-9)

    def test_letterbox_portrait_pads_left_and_right(self):
        t = InputTransform((300, 600), 100, "letterbox")
        assert t.resized_size == (50, 100)
        assert t.scale == pytest.approx((1 / 6, 1 / 6))
        assert t.offset == (25.0, 0.0)

    def test_resize_by_hand(self):
        t = InputTransform((640, 480), 224, "resize")
        assert t.resized_size == (224, 224)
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
    @given(non_square_sizes, st.integers(16, 1024))
    def test_letterbox_resized_size_and_offset_rule(self, image_size, input_size):
        t = InputTransform(image_size, input_size, "letterbox")
        s = letterbox_s(image_size, input_size)
        (w, h), (rw, rh) = image_size, t.resized_size
        assert isinstance(rw, int) and isinstance(rh, int)
        assert 1 <= rw <= input_size and 1 <= rh <= input_size
        assert max(rw, rh) == input_size  # the long side fills the input
        for n, r in ((w, rw), (h, rh)):
            if n * s >= 0.5:
                assert abs(r - n * s) <= 0.5 + 1e-9  # rounded to the nearest whole pixel
            else:
                assert r == 1  # a sliver keeps one pixel
        assert t.scale == (rw / w, rh / h)
        ox, oy = t.offset
        assert (ox, oy) == ((input_size - rw) // 2, (input_size - rh) // 2)
        assert ox == int(ox) and oy == int(oy)
        # the padding is split equally, the odd pixel (if any) after the image
        for o, r in ((ox, rw), (oy, rh)):
            assert 0 <= (input_size - r - o) - o <= 1

    @PROPS
    @given(transform_and_grasp(modes=("letterbox",)))
    def test_letterbox_keeps_the_rectangle_shape_up_to_rounding(self, case):
        t, g = case
        (w, h), s = t.image_size, letterbox_s(t.image_size, t.input_size)
        sx, sy = t.scale
        # each axis's scale is s up to half a pixel over the side (unless a sliver was padded to 1 px)
        if w * s >= 0.5:
            assert abs(sx - s) <= 0.5 / w + 1e-12
        if h * s >= 0.5:
            assert abs(sy - s) <= 0.5 / h + 1e-12
        lo, hi = min(sx, sy) * (1 - 1e-9), max(sx, sy) * (1 + 1e-9)
        m = t.to_model(g)
        assert lo * g.width <= m.width <= hi * g.width
        assert lo * g.height <= m.height <= hi * g.height
        assert m.area == pytest.approx(g.area * sx * sy, rel=1e-9)
        assert (m.x, m.y) == pytest.approx((g.x * sx + t.offset[0], g.y * sy + t.offset[1]), rel=1e-12, abs=1e-9)
        assert angle_mod180_diff(m.angle, g.angle) <= max_angle_change_deg(sx, sy) + 1e-7

    @pytest.mark.parametrize("image_size, input_size", [((640, 480), 224), ((300, 600), 100), ((1280, 720), 256)])
    @pytest.mark.parametrize("angle", [-60.0, 0.0, 33.0, 90.0])
    def test_letterbox_keeps_the_shape_exactly_when_no_rounding(self, image_size, input_size, angle):
        t = InputTransform(image_size, input_size, "letterbox")
        s = letterbox_s(image_size, input_size)
        assert t.scale == pytest.approx((s, s), rel=1e-12)
        g = Grasp(image_size[0] / 3, image_size[1] / 4, 50, 20, angle)
        m = t.to_model(g)
        assert m.width == pytest.approx(s * g.width, rel=1e-9)
        assert m.height == pytest.approx(s * g.height, rel=1e-9)
        assert angle_mod180_diff(m.angle, g.angle) < 1e-7

    @PROPS
    @given(non_square_sizes, st.integers(16, 1024))
    def test_letterbox_centres_the_image_and_fits_it(self, image_size, input_size):
        t = InputTransform(image_size, input_size, "letterbox")
        w, h = image_size
        (rw, rh), (ox, oy) = t.resized_size, t.offset
        whole = t.to_model(Grasp(w / 2, h / 2, w, h, 0))
        n = float(input_size)
        # the whole image becomes the pasted rectangle, centred up to half a pixel
        assert (whole.x, whole.y) == pytest.approx((ox + rw / 2, oy + rh / 2))
        assert abs(whole.x - n / 2) <= 0.5 + 1e-9 and abs(whole.y - n / 2) <= 0.5 + 1e-9
        assert (whole.width, whole.height) == pytest.approx((rw, rh))
        assert max(whole.width, whole.height) == pytest.approx(n)
        corners = whole.corners()
        assert corners.min() >= -1e-9 and corners.max() <= n + 1e-9
        assert min(ox, oy) == 0.0

    @PROPS
    @given(non_square_sizes, st.integers(16, 1024))
    def test_resize_fills_the_input(self, image_size, input_size):
        t = InputTransform(image_size, input_size, "resize")
        w, h = image_size
        assert t.resized_size == (input_size, input_size)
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

    def test_pixel_matrix_uses_the_rounded_scales(self):
        t = InputTransform((641, 479), 224, "letterbox")
        sx, sy = 224 / 641, 167 / 479
        np.testing.assert_allclose(
            t.pixel_matrix(), [[sx, 0, 0.5 * (sx - 1)], [0, sy, 28 + 0.5 * (sy - 1)]], atol=1e-12
        )


# --------------------------------------------------------------------------- InputTransform.apply

cv2 = pytest.importorskip("cv2", reason="InputTransform.apply resizes with OpenCV, which comes with the serve extra; core itself does not need it")

# (image_size, input_size, mode): shrinking, enlarging, rounding that makes sx != sy,
# portrait, and a stretch that shrinks one axis and enlarges the other
APPLY_CASES = [
    ((640, 480), 224, "letterbox"),
    ((641, 479), 224, "letterbox"),
    ((333, 500), 128, "letterbox"),
    ((121, 89), 224, "letterbox"),
    ((640, 480), 224, "resize"),
    # one axis shrinks, the other grows: OpenCV's INTER_AREA would shift x by ~0.17 px here
    # (~0.4 px for 1920 x 100), so apply must use INTER_LINEAR for it
    ((300, 100), 128, "resize"),
    ((1920, 100), 224, "resize"),
]


def random_image(image_size, channels=3, seed=0) -> np.ndarray:
    w, h = image_size
    shape = (h, w) if channels is None else (h, w, channels)
    return np.random.default_rng(seed).integers(0, 256, size=shape, dtype=np.uint8)


def expected_resize(t: InputTransform, image: np.ndarray) -> np.ndarray:
    """What the pasted region must hold: cv2.resize to resized_size, area averaging when no
    axis grows, else linear (see test_a_spot_lands_where_to_model_maps_it for why)."""
    (w, h), (rw, rh) = t.image_size, t.resized_size
    interp = cv2.INTER_AREA if (rw <= w and rh <= h) else cv2.INTER_LINEAR
    return cv2.resize(image, (rw, rh), interpolation=interp).reshape((rh, rw) + image.shape[2:])


def blob(image_size, cx: float, cy: float, sigma: float, sigma_y: float | None = None) -> np.ndarray:
    """A Gaussian spot centred at the continuous point (cx, cy), sampled at pixel centres."""
    w, h = image_size
    sigma_y = sigma if sigma_y is None else sigma_y
    x = np.arange(w) + 0.5
    y = np.arange(h)[:, None] + 0.5
    v = 255.0 * np.exp(-((x - cx) ** 2) / (2.0 * sigma**2) - (y - cy) ** 2 / (2.0 * sigma_y**2))
    return np.round(v).astype(np.uint8)


def centroid(img: np.ndarray) -> tuple[float, float]:
    """Intensity centroid in continuous coordinates (pixel i covers [i, i + 1))."""
    m = img.astype(np.float64)
    if m.ndim == 3:
        m = m.sum(axis=2)
    total = m.sum()
    x = (m.sum(axis=0) * (np.arange(m.shape[1]) + 0.5)).sum() / total
    y = (m.sum(axis=1) * (np.arange(m.shape[0]) + 0.5)).sum() / total
    return x, y


class TestApply:
    @pytest.mark.parametrize("image_size, input_size, mode", APPLY_CASES + [((64, 64), 32, "letterbox")])
    @pytest.mark.parametrize("channels", [None, 1, 3])
    def test_shape_and_dtype(self, image_size, input_size, mode, channels):
        t = InputTransform(image_size, input_size, mode)
        out = t.apply(random_image(image_size, channels))
        extra = () if channels is None else (channels,)
        assert out.shape == (input_size, input_size) + extra
        assert out.dtype == np.uint8

    @pytest.mark.parametrize("image_size, input_size, mode", APPLY_CASES)
    def test_pasted_region_is_the_cv2_resize(self, image_size, input_size, mode):
        t = InputTransform(image_size, input_size, mode)
        image = random_image(image_size)
        out = t.apply(image)
        (rw, rh), (ox, oy) = t.resized_size, (int(v) for v in t.offset)
        np.testing.assert_array_equal(out[oy : oy + rh, ox : ox + rw], expected_resize(t, image))

    @pytest.mark.parametrize("image_size, input_size, mode", APPLY_CASES)
    @pytest.mark.parametrize("fill", [None, 0, 255])
    def test_padding_is_fill(self, image_size, input_size, mode, fill):
        t = InputTransform(image_size, input_size, mode)
        out = t.apply(random_image(image_size)) if fill is None else t.apply(random_image(image_size), fill=fill)
        (rw, rh), (ox, oy) = t.resized_size, (int(v) for v in t.offset)
        pad = np.ones(out.shape[:2], dtype=bool)
        pad[oy : oy + rh, ox : ox + rw] = False
        assert pad.sum() == input_size**2 - rw * rh
        assert (out[pad] == (128 if fill is None else fill)).all()

    def test_area_average_by_hand(self):
        # 4 x 2 -> 2: s = 0.5, resized 2 x 1, pasted at (0, 0) ((2 - 1) // 2 = 0), one row of fill below
        image = np.array([[0, 4, 8, 12], [16, 20, 24, 28]], dtype=np.uint8)
        out = InputTransform((4, 2), 2).apply(image, fill=7)
        np.testing.assert_array_equal(out, [[10, 18], [7, 7]])

    @pytest.mark.parametrize("image_size, input_size, mode", APPLY_CASES)
    def test_the_whole_image_lands_on_to_model_of_its_rectangle(self, image_size, input_size, mode):
        # a white image on a black background: the lit pixels are exactly to_model's rectangle
        t = InputTransform(image_size, input_size, mode)
        w, h = image_size
        out = t.apply(np.full((h, w), 255, dtype=np.uint8), fill=0)
        ys, xs = np.nonzero(out)
        whole = t.to_model(Grasp(w / 2, h / 2, w, h, 0))
        (x0, y0), (x1, y1) = whole.corners().min(axis=0), whole.corners().max(axis=0)
        assert (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1) == pytest.approx((x0, y0, x1, y1), abs=1e-9)
        assert (out[ys, xs] == 255).all()

    @pytest.mark.parametrize("image_size, input_size, mode", APPLY_CASES)
    @pytest.mark.parametrize("where", [(0.27, 0.61), (0.5, 0.5), (0.71, 0.33)])
    def test_a_spot_lands_where_to_model_maps_it(self, image_size, input_size, mode, where):
        t = InputTransform(image_size, input_size, mode)
        w, h = image_size
        sx, sy = (max(2.5, 2.5 / k) for k in t.scale)  # at least 2.5 px wide in both images
        cx, cy = where[0] * w + 0.37, where[1] * h - 0.21  # off the pixel grid
        assert 4 * sx < min(cx, w - cx) and 4 * sy < min(cy, h - cy)  # well inside the image
        image = blob(image_size, cx, cy, sx, sy)
        assert centroid(image) == pytest.approx((cx, cy), abs=0.05)
        out = t.apply(image, fill=0)
        g = t.to_model(Grasp(cx, cy, 1, 1, 0))
        # measured error is below 0.02 px; 0.1 catches a half-pixel slip (0.5 (1 - s)) or the
        # INTER_AREA shift of a mixed stretch
        assert centroid(out) == pytest.approx((g.x, g.y), abs=0.1)
        back = t.to_image(g)
        assert (back.x, back.y) == pytest.approx((cx, cy), abs=1e-9)

    def test_a_spot_in_colour_moves_with_all_channels(self):
        t = InputTransform((641, 479), 224)
        spot = blob((641, 479), 400.3, 120.8, 8.0)
        image = np.stack([spot, spot // 2, spot // 4], axis=-1)
        out = t.apply(image, fill=0)
        g = t.to_model(Grasp(400.3, 120.8, 1, 1, 0))
        for c in range(3):
            assert centroid(out[..., c]) == pytest.approx((g.x, g.y), abs=0.5)

    def test_wrong_image_size_raises(self):
        t = InputTransform((640, 480), 224)
        with pytest.raises(ValueError):
            t.apply(np.zeros((640, 480, 3), dtype=np.uint8))  # (W, H) swapped


def test_normalise_images_is_the_formula_in_nchw():
    from core.encoding import normalise_images

    images = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    got = normalise_images(images, mean, std)
    want = ((images / 255.0 - np.array(mean)) / np.array(std)).transpose(0, 3, 1, 2)
    assert got.dtype == np.float32 and got.shape == (2, 3, 5, 7) and got.flags["C_CONTIGUOUS"]
    assert np.abs(got - want).max() < 1e-5
