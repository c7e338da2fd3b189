"""Tests of core/schedule.py: the linear VP noise schedule and the consistency scalings.

The schedule: gamma_t = beta_min + (beta_max - beta_min) t / T, rho_t = -int_0^t gamma,
alpha_t = exp(rho_t), x_t = sqrt(alpha_t) x_0 + sqrt(1 - alpha_t) z; c_skip(eps) = 1 and
c_out(eps) = 0 exactly, whatever the type of t (the boundary condition f(x, eps) = x).
"""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.schedule import NoiseSchedule

PROPS = settings(max_examples=100, deadline=None, database=None)
finite = dict(allow_nan=False, allow_infinity=False)

DEFAULT = NoiseSchedule()


@st.composite
def schedules(draw) -> NoiseSchedule:
    T = draw(st.floats(10.0, 5000.0, **finite))
    eps = draw(st.floats(1e-3, 0.2, **finite)) * T
    beta_min = draw(st.floats(0.0, 1e-2, **finite))
    beta_max = beta_min + draw(st.floats(1e-3, 5e-2, **finite))
    sigma_data = draw(st.floats(0.05, 2.0, **finite))
    return NoiseSchedule(T=T, eps=eps, beta_min=beta_min, beta_max=beta_max, sigma_data=sigma_data)


def gaussian_score(schedule: NoiseSchedule, s0: float):
    """The exact score of p_t when the data are N(0, s0^2 I): p_t = N(0, alpha s0^2 + 1 - alpha)."""

    def score(x, t):
        a = schedule.alpha(t)
        return -x / (a * s0**2 + 1.0 - a)

    return score


# --------------------------------------------------------------------------- gamma, rho, alpha


class TestAlpha:
    def test_defaults(self):
        assert (DEFAULT.T, DEFAULT.eps, DEFAULT.beta_min, DEFAULT.beta_max, DEFAULT.sigma_data) == (
            1000.0, 1.0, 1e-4, 0.02, 0.5,
        )
        assert DEFAULT.type == "linear-vp"

    def test_alpha_at_zero_is_one(self):
        assert DEFAULT.alpha(0.0) == 1.0
        assert DEFAULT.rho(0.0) == 0.0

    def test_alpha_at_T_is_almost_zero(self):
        # rho_T = -(beta_min + beta_max) T / 2 = -10.05
        assert DEFAULT.rho(DEFAULT.T) == pytest.approx(-10.05, rel=1e-12)
        assert 0.0 < DEFAULT.alpha(DEFAULT.T) < 1e-4

    def test_alpha_decreases_strictly_in_0_1(self):
        a = DEFAULT.alpha(np.linspace(0.0, DEFAULT.T, 100_001))
        assert np.all(np.diff(a) < 0)
        assert a[0] == 1.0 and a.min() > 0.0

    def test_gamma_is_linear_from_beta_min_to_beta_max(self):
        assert DEFAULT.gamma(0.0) == DEFAULT.beta_min
        assert DEFAULT.gamma(DEFAULT.T) == pytest.approx(DEFAULT.beta_max, rel=1e-12)
        assert DEFAULT.gamma(DEFAULT.T / 2) == pytest.approx((DEFAULT.beta_min + DEFAULT.beta_max) / 2, rel=1e-12)

    @pytest.mark.parametrize("schedule", [DEFAULT, NoiseSchedule(T=50.0, eps=0.5, beta_min=0.0, beta_max=0.3)])
    @pytest.mark.parametrize("frac", [0.0, 1e-3, 0.1, 0.2505, 0.5, 0.999, 1.0])
    def test_rho_is_minus_the_integral_of_gamma(self, schedule, frac):
        t = frac * schedule.T
        grid = np.linspace(0.0, t, 20_001)
        integral = np.trapezoid(schedule.gamma(grid), grid)
        assert schedule.rho(t) == pytest.approx(-integral, rel=1e-9, abs=1e-15)
        assert schedule.alpha(t) == pytest.approx(math.exp(-integral), rel=1e-9)

    @PROPS
    @given(schedules(), st.floats(0.0, 1.0, **finite))
    def test_rho_derivative_is_minus_gamma(self, schedule, frac):
        t, h = frac * schedule.T, 1e-4 * schedule.T
        slope = (schedule.rho(t + h) - schedule.rho(t - h)) / (2 * h)
        assert slope == pytest.approx(-schedule.gamma(t), rel=1e-6, abs=1e-12)

    def test_works_on_arrays_and_tensors(self):
        torch = pytest.importorskip("torch")
        t = np.array([0.0, 1.0, 500.0, 1000.0])
        want = np.array([DEFAULT.alpha(float(v)) for v in t])
        np.testing.assert_allclose(DEFAULT.alpha(t), want, rtol=1e-12)
        np.testing.assert_allclose(DEFAULT.alpha(torch.tensor(t)).numpy(), want, rtol=1e-12)
        np.testing.assert_allclose(DEFAULT.alpha(torch.tensor(t, dtype=torch.float32)).numpy(), want, rtol=1e-5)


# --------------------------------------------------------------------------- c_skip, c_out


def eps_in_every_type(schedule: NoiseSchedule):
    """t = eps as a float, numpy scalars and arrays, and torch tensors, in several dtypes and shapes."""
    torch = pytest.importorskip("torch")
    e = schedule.eps
    return [
        e,
        np.float64(e),
        np.float32(e),
        np.array(e),
        np.full((7,), e),
        np.full((7,), e, dtype=np.float32),
        np.full((5, 1), e, dtype=np.float32),
        torch.tensor(e),
        torch.full((7,), e),  # float32, as in the model
        torch.full((7, 1), e),
        torch.full((7,), e, dtype=torch.float64),
    ]


def all_equal(value, target: float) -> bool:
    v = np.asarray(value.numpy() if hasattr(value, "numpy") else value)
    return bool(np.all(v == target))


class TestScalings:
    def test_boundary_is_exact_for_the_defaults(self):
        for t in eps_in_every_type(DEFAULT):
            assert all_equal(DEFAULT.c_skip(t), 1.0), (type(t), getattr(t, "dtype", None))
            assert all_equal(DEFAULT.c_out(t), 0.0), (type(t), getattr(t, "dtype", None))

    def test_boundary_is_exact_for_plain_floats(self):
        # == on floats, no tolerance
        assert DEFAULT.c_skip(DEFAULT.eps) == 1.0
        assert DEFAULT.c_out(DEFAULT.eps) == 0.0

    @PROPS
    @given(schedules())
    def test_boundary_is_exact_for_any_schedule(self, schedule):
        for t in eps_in_every_type(schedule):
            assert all_equal(schedule.c_skip(t), 1.0), (type(t), getattr(t, "dtype", None))
            assert all_equal(schedule.c_out(t), 0.0), (type(t), getattr(t, "dtype", None))

    def test_dtype_and_type_follow_t(self):
        torch = pytest.importorskip("torch")
        t32 = torch.full((3,), 10.0)
        assert DEFAULT.c_skip(t32).dtype == torch.float32 and DEFAULT.c_out(t32).dtype == torch.float32
        a32 = np.full((3,), 10.0, dtype=np.float32)
        assert DEFAULT.c_skip(a32).dtype == np.float32 and DEFAULT.c_out(a32).dtype == np.float32
        assert DEFAULT.c_skip(a32).shape == (3,)

    def test_at_T_the_skip_vanishes_and_the_output_is_sigma_data(self):
        assert 0.0 < DEFAULT.c_skip(DEFAULT.T) < 5e-3
        assert DEFAULT.c_out(DEFAULT.T) == pytest.approx(DEFAULT.sigma_data, abs=1e-4)

    def test_documented_formulas(self):
        # an independent float64 evaluation of the module docstring's formulas
        s, e, sd = DEFAULT, DEFAULT.eps, DEFAULT.sigma_data

        def alpha(t):
            return math.exp(-(s.beta_min * t + (s.beta_max - s.beta_min) * t * t / (2 * s.T)))

        for t in [1.5, 2.0, 10.0, 123.4, 500.0, 1000.0]:
            d = (1 - alpha(t)) / alpha(t) - (1 - alpha(e)) / alpha(e)
            assert s.c_skip(t) == pytest.approx(sd**2 / (d + sd**2) * math.sqrt(alpha(e) / alpha(t)), rel=1e-9)
            assert s.c_out(t) == pytest.approx(sd * math.sqrt(d) / math.sqrt(d + sd**2), rel=1e-9)

    def test_monotone_between_the_ends(self):
        t = np.linspace(DEFAULT.eps, DEFAULT.T, 100_001)
        cs, co = DEFAULT.c_skip(t), DEFAULT.c_out(t)
        assert np.all(np.diff(cs) < 0) and np.all(np.diff(co) > 0)
        assert np.all((cs > 0) & (cs <= 1)) and np.all((co >= 0) & (co < DEFAULT.sigma_data))

    def test_float32_agrees_with_float64(self):
        torch = pytest.importorskip("torch")
        t = np.concatenate([[DEFAULT.eps], np.linspace(DEFAULT.eps, DEFAULT.T, 2001)[1:]])
        cs, co = DEFAULT.c_skip(t), DEFAULT.c_out(t)
        for t32 in (t.astype(np.float32), torch.tensor(t, dtype=torch.float32)):
            cs32, co32 = DEFAULT.c_skip(t32), DEFAULT.c_out(t32)
            cs32, co32 = (np.asarray(v.numpy() if hasattr(v, "numpy") else v, dtype=np.float64) for v in (cs32, co32))
            np.testing.assert_allclose(cs32, cs, atol=1e-5)
            np.testing.assert_allclose(co32, co, atol=1e-4)

    def test_just_above_eps_is_continuous(self):
        # no jump off the boundary: c_out grows like sqrt(t - eps), c_skip stays near 1
        for dt in (1e-6, 1e-4, 1e-2):
            t = DEFAULT.eps + dt
            assert 0.0 < DEFAULT.c_out(t) < 0.01
            assert abs(DEFAULT.c_skip(t) - 1.0) < 1e-3


# --------------------------------------------------------------------------- add_noise


class TestAddNoise:
    def test_is_the_formula(self):
        x0 = np.array([[0.5, -1.0, 2.0]])
        z = np.array([[1.0, 0.3, -2.0]])
        for t in (1.0, 250.0, 1000.0):
            a = DEFAULT.alpha(t)
            np.testing.assert_allclose(DEFAULT.add_noise(x0, z, t), math.sqrt(a) * x0 + math.sqrt(1 - a) * z)

    @pytest.mark.parametrize("t", [1.0, 100.0, 300.0, 600.0, 1000.0])
    def test_mean_and_variance(self, t):
        n = 200_000
        rng = np.random.default_rng(1234)
        x0 = np.array([0.5, -1.0, 2.0])
        xt = DEFAULT.add_noise(x0, rng.standard_normal((n, 3)), t)
        a = DEFAULT.alpha(t)
        se = math.sqrt((1 - a) / n)
        np.testing.assert_allclose(xt.mean(axis=0), math.sqrt(a) * x0, atol=5 * se + 1e-12)
        np.testing.assert_allclose(xt.var(axis=0), 1 - a, rtol=0.02, atol=1e-12)

    def test_t_broadcasts_per_row(self):
        x0 = np.ones((4, 6))
        z = np.zeros((4, 6))
        t = np.array([1.0, 10.0, 100.0, 1000.0])
        out = DEFAULT.add_noise(x0, z, t[:, None])
        np.testing.assert_allclose(out, np.sqrt(DEFAULT.alpha(t))[:, None] * x0)

    def test_torch(self):
        torch = pytest.importorskip("torch")
        x0, z = torch.ones(3, 2), torch.full((3, 2), -1.0)
        t = torch.tensor([[1.0], [500.0], [1000.0]])
        want = DEFAULT.add_noise(x0.numpy().astype(float), z.numpy().astype(float), t.numpy().astype(float))
        np.testing.assert_allclose(DEFAULT.add_noise(x0, z, t).numpy(), want, rtol=1e-5, atol=1e-6)


# --------------------------------------------------------------------------- euler_step


class TestEulerStep:
    @PROPS
    @given(
        schedules(),
        st.lists(st.floats(-10.0, 10.0, **finite), min_size=6, max_size=6),
        st.lists(st.floats(-10.0, 10.0, **finite), min_size=6, max_size=6),
        st.floats(0.0, 1.0, **finite),
        st.floats(0.0, 1.0, **finite),
    )
    def test_is_the_formula(self, schedule, x, s, a, b):
        x, s = np.array(x), np.array(s)
        t_from, t_to = a * schedule.T, b * schedule.T
        gamma = schedule.beta_min + (schedule.beta_max - schedule.beta_min) * t_from / schedule.T
        want = x - 0.5 * gamma * (t_to - t_from) * (x + s)
        np.testing.assert_allclose(schedule.euler_step(x, s, t_from, t_to), want, rtol=1e-12, atol=1e-12)

    def test_a_standard_normal_is_a_fixed_point(self):
        # data N(0, 1) give p_t = N(0, 1) for all t: score -x, so the ODE does not move x
        x = np.random.default_rng(0).standard_normal(100)
        np.testing.assert_array_equal(DEFAULT.euler_step(x, -x, 1000.0, 999.0), x)

    @pytest.mark.parametrize("s0", [0.3, 0.5, 2.0])
    def test_the_pf_ode_with_the_exact_gaussian_score_maps_noise_to_the_data(self, s0):
        steps, n = 1000, 20_000
        score = gaussian_score(DEFAULT, s0)
        x = np.random.default_rng(7).standard_normal(n)
        x_T = x.copy()
        times = np.linspace(DEFAULT.T, DEFAULT.eps, steps + 1)
        for t_from, t_to in zip(times[:-1], times[1:]):
            x = DEFAULT.euler_step(x, score(x, t_from), t_from, t_to)
        assert x.std() == pytest.approx(s0, rel=0.05)
        assert abs(x.mean()) < 5 * s0 / math.sqrt(n)
        # the flow is linear here: x_eps = k x_T with k -> sqrt(var_eps / var_T) as steps grow
        var = lambda t: DEFAULT.alpha(t) * s0**2 + 1 - DEFAULT.alpha(t)  # noqa: E731
        k = np.median(x / x_T)
        assert k == pytest.approx(math.sqrt(var(DEFAULT.eps) / var(DEFAULT.T)), rel=5e-3)
        np.testing.assert_allclose(x, k * x_T, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- boundaries


class TestBoundaries:
    @pytest.mark.parametrize("n", [2, 3, 18, 1000])
    def test_endpoints_and_order(self, n):
        b = DEFAULT.boundaries(n)
        assert b.shape == (n,)
        assert b[0] == DEFAULT.eps and b[-1] == DEFAULT.T
        assert np.all(np.diff(b) > 0)
        np.testing.assert_allclose(np.diff(b), (DEFAULT.T - DEFAULT.eps) / (n - 1), rtol=1e-9)

    @PROPS
    @given(schedules(), st.integers(2, 5000))
    def test_any_schedule(self, schedule, n):
        b = schedule.boundaries(n)
        assert len(b) == n and b[0] == schedule.eps and b[-1] == schedule.T
        assert np.all(np.diff(b) > 0)

    @pytest.mark.parametrize("n", [1, 0, -3])
    def test_too_few_raise(self, n):
        with pytest.raises(ValueError):
            DEFAULT.boundaries(n)


# --------------------------------------------------------------------------- serialisation, validation


class TestDictAndValidation:
    @pytest.mark.parametrize(
        "schedule", [DEFAULT, NoiseSchedule(T=500.0, eps=0.25, beta_min=0.0, beta_max=0.05, sigma_data=1.0)]
    )
    def test_round_trip(self, schedule):
        d = schedule.as_dict()
        assert d["type"] == "linear-vp"
        assert set(d) == {"type", "T", "eps", "beta_min", "beta_max", "sigma_data"}
        assert NoiseSchedule.from_dict(d) == schedule
        assert NoiseSchedule.from_dict(json.loads(json.dumps(d))) == schedule

    @PROPS
    @given(schedules())
    def test_round_trip_any(self, schedule):
        assert NoiseSchedule.from_dict(json.loads(json.dumps(schedule.as_dict()))) == schedule

    def test_missing_type_means_linear_vp_and_numbers_are_coerced(self):
        assert NoiseSchedule.from_dict({"T": "1000", "eps": 1}) == DEFAULT

    @pytest.mark.parametrize("kind", ["cosine", "linear-ve", "", None])
    def test_unknown_type_is_rejected(self, kind):
        d = DEFAULT.as_dict() | {"type": kind}
        with pytest.raises(ValueError, match="type"):
            NoiseSchedule.from_dict(d)

    def test_from_dict_validates(self):
        with pytest.raises(ValueError):
            NoiseSchedule.from_dict(DEFAULT.as_dict() | {"eps": 2000.0})

    def test_type_is_not_a_constructor_argument_and_instances_are_frozen(self):
        with pytest.raises(TypeError):
            NoiseSchedule(type="cosine")  # type: ignore[call-arg]
        with pytest.raises(dataclasses.FrozenInstanceError):
            DEFAULT.T = 10.0  # type: ignore[misc]

    @pytest.mark.parametrize(
        "kwargs",
        [
            {"eps": 0.0},
            {"eps": -1.0},
            {"eps": 1000.0},
            {"eps": 1500.0},
            {"T": 0.5},
            {"eps": math.nan},
            {"T": math.nan},
            {"beta_min": -1e-4},
            {"beta_min": 0.02},
            {"beta_min": 0.03},
            {"beta_max": math.nan},
            {"sigma_data": 0.0},
            {"sigma_data": -0.5},
            {"sigma_data": math.nan},
        ],
    )
    def test_invalid_parameters_raise(self, kwargs):
        with pytest.raises(ValueError):
            NoiseSchedule(**kwargs)
