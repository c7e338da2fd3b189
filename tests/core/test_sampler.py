"""Tests of core/sampler.py: Algorithm 1 (consistency sampling), the PF-ODE teacher and the
time points, with hand-made networks whose right answer is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.sampler import check_time_points, consistency_sample, default_time_points, ode_sample
from core.schedule import NoiseSchedule

PROPS = settings(max_examples=100, deadline=None, database=None)

S = NoiseSchedule()  # T = 1000, eps = 1
G = 6  # the grasp vector's size
D = 4  # a small condition


def condition(batch: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).standard_normal((batch, D)).astype(np.float32)


class Recorder:
    """A network that records each call's (x_t, t, condition) and answers with ``answer``."""

    def __init__(self, answer):
        self.answer = answer
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def __call__(self, x, t, y):
        self.calls.append((x.copy(), t.copy(), y))
        return self.answer(x, t, y)


def gaussian_score(schedule: NoiseSchedule, s0: float):
    """The exact score of p_t for data N(0, s0^2 I): p_t = N(0, (alpha s0^2 + 1 - alpha) I)."""

    def score(x, t, y):
        a = schedule.alpha(t.astype(np.float64))[:, None]
        return (-x / (a * s0**2 + 1.0 - a)).astype(np.float32)

    return score


# --------------------------------------------------------------------------- check_time_points


class TestCheckTimePoints:
    @pytest.mark.parametrize(
        "tp", [[1000.0], [1000.0, 500.0, 100.0], [1000, 500], np.array([1000.0, 2.0]), [1000.0, 1.0001]]
    )
    def test_accepts(self, tp):
        got = check_time_points(tp, S)
        assert got == [float(t) for t in tp]
        assert all(type(t) is float for t in got)

    def test_accepts_float32_values(self):
        assert check_time_points(np.array([1000.0, 500.0, 20.5], dtype=np.float32), S) == [1000.0, 500.0, 20.5]

    @pytest.mark.parametrize(
        "tp",
        [
            [],  # nothing to call
            [999.0, 500.0],  # not starting at T
            [500.0],
            [1000.0, 1000.0],  # not strictly decreasing
            [1000.0, 500.0, 500.0],
            [1000.0, 100.0, 500.0],
            [1000.0, 1.0],  # reaching eps
            [1000.0, 500.0, 0.5],  # or going below it
            [1000.0, 500.0, -10.0],
        ],
    )
    def test_refuses(self, tp):
        with pytest.raises(ValueError):
            check_time_points(tp, S)

    @PROPS
    @given(st.lists(st.floats(1.0, 1000.0, exclude_min=True, exclude_max=True, allow_nan=False), max_size=20))
    def test_any_strictly_decreasing_tail_above_eps(self, rest):
        tp = [S.T] + sorted(set(rest), reverse=True)
        assert check_time_points(tp, S) == tp


# --------------------------------------------------------------------------- consistency_sample

TIME_POINTS = [[1000.0], [1000.0, 500.0, 100.0], [1000.0, 800.0, 300.0, 50.0, 2.0]]


class TestConsistencySample:
    @pytest.mark.parametrize("tp", TIME_POINTS)
    def test_a_constant_network_gives_its_constant(self, tp):
        c = np.linspace(-1, 1, G).astype(np.float32)
        out = consistency_sample(
            lambda x, t, y: np.broadcast_to(c, x.shape).copy(), condition(5), tp, S, np.random.default_rng(0), G
        )
        assert out.shape == (5, G)
        np.testing.assert_array_equal(out, np.broadcast_to(c, (5, G)))

    @pytest.mark.parametrize("tp", TIME_POINTS)
    def test_the_exact_denoiser_of_a_point_mass_gives_the_point(self, tp):
        # data = a point mass at x0*: E[x0 | x_t] = x0* whatever x_t, t and the condition
        x_star = np.array([0.3, -0.2, 0.5, 0.1, 1.0, 0.0], dtype=np.float32)

        def denoiser(x, t, y):
            assert x.shape == (len(y), G) and np.isfinite(x).all()
            return np.tile(x_star, (len(x), 1))

        out = consistency_sample(denoiser, condition(8), tp, S, np.random.default_rng(3), G)
        np.testing.assert_array_equal(out, np.tile(x_star, (8, 1)))

    @staticmethod
    def _x_dependent(x, t, y):
        return (0.5 * x + 0.1 * y[:, :1] + 1e-4 * t[:, None]).astype(np.float32)

    @pytest.mark.parametrize("tp", TIME_POINTS)
    def test_deterministic_for_a_seed(self, tp):
        y = condition(16)
        a = consistency_sample(self._x_dependent, y, tp, S, np.random.default_rng(42), G)
        b = consistency_sample(self._x_dependent, y, tp, S, np.random.default_rng(42), G)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes()  # bitwise
        c = consistency_sample(self._x_dependent, y, tp, S, np.random.default_rng(43), G)
        assert not np.array_equal(a, c)

    @pytest.mark.parametrize("tp", TIME_POINTS + [default_time_points(4, S)])
    def test_calls_f_once_per_time_point_in_order(self, tp):
        batch = 7
        y = condition(batch)
        f = Recorder(self._x_dependent)
        consistency_sample(f, y, tp, S, np.random.default_rng(0), G)
        assert len(f.calls) == len(tp)
        for (x, t, yy), ti in zip(f.calls, tp):
            assert x.shape == (batch, G) and x.dtype == np.float32
            assert t.shape == (batch,) and t.dtype == np.float32
            assert np.all(t == np.float32(ti))
            np.testing.assert_array_equal(yy, y)

    def test_the_first_call_sees_standard_normal_noise(self):
        f = Recorder(lambda x, t, y: np.zeros_like(x))
        consistency_sample(f, condition(20_000), [S.T], S, np.random.default_rng(5), G)
        x_T = f.calls[0][0]
        assert abs(x_T.mean()) < 0.01 and x_T.std() == pytest.approx(1.0, rel=0.01)

    def test_renoising_uses_alpha_of_each_time_point(self):
        # f always answers x0; at t_i the sampler must feed sqrt(alpha_i) x0 + sqrt(1 - alpha_i) z
        n = 50_000
        tp = [1000.0, 500.0, 100.0, 10.0]
        x0 = np.array([1.0, -0.5, 2.0, 0.0, 0.7, -1.5], dtype=np.float32)
        f = Recorder(lambda x, t, y: np.tile(x0, (len(x), 1)))
        consistency_sample(f, condition(n), tp, S, np.random.default_rng(11), G)
        recorded = [c[0].astype(np.float64) for c in f.calls]
        for x_t, ti in zip(recorded[1:], tp[1:]):
            a = S.alpha(ti)
            se = math.sqrt((1 - a) / n)
            np.testing.assert_allclose(x_t.mean(axis=0), math.sqrt(a) * x0, atol=5 * se + 1e-6)
            np.testing.assert_allclose(x_t.var(axis=0), np.full(G, 1 - a), rtol=0.03, atol=1e-7)
        # fresh noise at each point: the noises at 500 and at 100 are uncorrelated
        z = [(x - math.sqrt(S.alpha(t)) * x0) / math.sqrt(1 - S.alpha(t)) for x, t in zip(recorded[1:], tp[1:])]
        corr = np.mean(z[0] * z[1], axis=0)
        assert np.abs(corr).max() < 5 / math.sqrt(n)

    @pytest.mark.parametrize("tp", TIME_POINTS)
    def test_one_shared_condition_row_is_the_same_as_it_repeated(self, tp):
        # the service passes (1, D) for its K hypotheses; the networks broadcast it
        y = condition(1)
        f = Recorder(self._x_dependent)
        shared = consistency_sample(f, y, tp, S, np.random.default_rng(4), G, batch=9)
        repeated = consistency_sample(self._x_dependent, np.repeat(y, 9, 0), tp, S, np.random.default_rng(4), G)
        assert shared.shape == (9, G) and shared.tobytes() == repeated.tobytes()
        for x, t, yy in f.calls:
            assert x.shape == (9, G) and t.shape == (1,) and yy.shape == (1, D)

    def test_a_condition_of_neither_one_nor_batch_rows_is_refused(self):
        f = Recorder(lambda x, t, y: x)
        with pytest.raises(ValueError, match="condition has 3 rows; give 1"):
            consistency_sample(f, condition(3), [S.T], S, np.random.default_rng(0), G, batch=5)
        with pytest.raises(ValueError, match="condition has 3 rows; give 1"):
            ode_sample(f, condition(3), 2, S, np.random.default_rng(0), G, batch=5)
        assert f.calls == []

    def test_invalid_time_points_are_refused_before_any_call(self):
        f = Recorder(lambda x, t, y: x)
        with pytest.raises(ValueError):
            consistency_sample(f, condition(2), [1000.0, 1.0], S, np.random.default_rng(0), G)
        assert f.calls == []


# --------------------------------------------------------------------------- ode_sample


class TestOdeSample:
    @pytest.mark.parametrize("steps", [1, 2, 10, 37])
    def test_calls_score_steps_times_from_T_down_to_before_eps(self, steps):
        batch = 3
        score = Recorder(lambda x, t, y: np.zeros_like(x))
        out = ode_sample(score, condition(batch), steps, S, np.random.default_rng(0), G)
        assert out.shape == (batch, G) and out.dtype == np.float32
        assert len(score.calls) == steps
        times = [float(c[1][0]) for c in score.calls]
        for x, t, _ in score.calls:
            assert x.shape == (batch, G) and x.dtype == np.float32
            assert t.shape == (batch,) and t.dtype == np.float32 and np.all(t == t[0])
        assert times[0] == S.T
        assert all(b < a for a, b in zip(times, times[1:]))
        assert times[-1] > S.eps
        np.testing.assert_allclose(times, np.linspace(S.T, S.eps, steps + 1)[:-1], rtol=1e-6)

    def test_one_shared_condition_row_is_the_same_as_it_repeated(self):
        score = Recorder(lambda x, t, y: (-x + 0.1 * y[:, :1]).astype(np.float32))
        y = condition(1)
        shared = ode_sample(score, y, 5, S, np.random.default_rng(2), G, batch=4)
        repeated = ode_sample(score, np.repeat(y, 4, 0), 5, S, np.random.default_rng(2), G)
        assert shared.tobytes() == repeated.tobytes()
        assert all(t.shape == (1,) for _, t, _ in score.calls[:5])

    @pytest.mark.parametrize("s0", [0.3, 2.0])
    def test_the_exact_gaussian_score_maps_noise_to_the_data(self, s0):
        n = 4_000  # x (n, 6): 24k numbers
        out = ode_sample(gaussian_score(S, s0), condition(n), 1000, S, np.random.default_rng(9), G)
        assert out.std() == pytest.approx(s0, rel=0.05)
        assert abs(out.mean()) < 5 * s0 / math.sqrt(out.size)

    def test_deterministic_for_a_seed(self):
        score = gaussian_score(S, 0.5)
        y = condition(32)
        a = ode_sample(score, y, 20, S, np.random.default_rng(1), G)
        b = ode_sample(score, y, 20, S, np.random.default_rng(1), G)
        assert a.tobytes() == b.tobytes()
        assert not np.array_equal(a, ode_sample(score, y, 20, S, np.random.default_rng(2), G))

    @pytest.mark.parametrize("steps", [0, -1])
    def test_steps_below_one_raise(self, steps):
        with pytest.raises(ValueError):
            ode_sample(lambda x, t, y: x, condition(2), steps, S, np.random.default_rng(0), G)


# --------------------------------------------------------------------------- default_time_points


class TestDefaultTimePoints:
    def test_one_step_is_T(self):
        assert default_time_points(1, S) == [S.T]

    def test_three_steps(self):
        tp = default_time_points(3, S)
        assert len(tp) == 3 and tp[0] == S.T
        assert all(b < a for a, b in zip(tp, tp[1:]))
        assert all(t > S.eps for t in tp)
        assert tp == [1000.0, 500.0, 30.0]  # T, high T, low T

    @PROPS
    @given(st.integers(1, 500))
    def test_any_number_of_steps_is_valid(self, steps):
        tp = default_time_points(steps, S)
        assert len(tp) == steps
        assert check_time_points(tp, S) == tp

    def test_stays_above_eps_for_a_large_eps(self):
        s = NoiseSchedule(T=1000.0, eps=25.0)  # low T = 30 < 1.5 eps = 37.5
        tp = default_time_points(4, s)
        assert check_time_points(tp, s) == tp and tp[-1] == pytest.approx(37.5)

    @pytest.mark.parametrize("steps", [0, -2])
    def test_steps_below_one_raise(self, steps):
        with pytest.raises(ValueError):
            default_time_points(steps, S)
