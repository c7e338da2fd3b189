"""The noise schedule and the consistency-model parameterisation, written once.

The paper leaves the schedule open; LLGD uses the linear variance-preserving schedule:

- forward SDE  dx = -1/2 gamma_t x dt + sqrt(gamma_t) dw              (paper, eq. SDE)
- gamma_t = beta_min + (beta_max - beta_min) t / T                     (DDPM's linear betas)
- rho_t = -int_0^t gamma_s ds = -(beta_min t + (beta_max - beta_min) t^2 / (2 T))
- alpha_t = exp(rho_t);  x_t = sqrt(alpha_t) x_0 + sqrt(1 - alpha_t) z   (paper, mu_t, Sigma_t)

and the consistency function f = c_skip(t) x_t + c_out(t) F(x_t, t, y) with Karras et
al.'s (EDM) skip and output scalings, carried over to this schedule through the
noise-to-signal ratio s2(t) = (1 - alpha_t) / alpha_t and taken relative to the boundary
eps, so that c_skip(eps) = 1 and c_out(eps) = 0 (the boundary condition f(x_eps, eps) =
x_eps; at t <= eps the two are set to 1 and 0, so it holds exactly in every dtype):

- d(t) = s2(t) - s2(eps)
- c_skip(t) = sigma_data^2 / (d + sigma_data^2) * sqrt(alpha_eps / alpha_t)
- c_out(t)  = sigma_data sqrt(d) / sqrt(d + sigma_data^2)

Every function takes floats, numpy arrays or torch tensors (anything with ``.exp()`` and
``.sqrt()`` methods), so the trainer, the exporter and the numpy service share this one
definition.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np


def _exp(v: Any) -> Any:
    return v.exp() if hasattr(v, "exp") else np.exp(v)


def _sqrt(v: Any) -> Any:
    return v.sqrt() if hasattr(v, "sqrt") else np.sqrt(v)


def _relu(v: Any) -> Any:
    return v.clamp(min=0.0) if hasattr(v, "clamp") else np.maximum(v, 0.0)


def _where(condition: Any, a: float, b: Any) -> Any:
    """``a`` where ``condition`` holds, else ``b``, in ``b``'s type and dtype."""
    if hasattr(b, "masked_fill"):  # torch
        return b.masked_fill(condition, a)
    if isinstance(b, np.ndarray):
        return np.where(condition, b.dtype.type(a), b)
    return type(b)(a) if condition else b


@dataclass(frozen=True)
class NoiseSchedule:
    """Linear VP schedule on t in [eps, T] (the paper's defaults: T = 1000, eps = 1)."""

    T: float = 1000.0
    eps: float = 1.0
    beta_min: float = 1e-4
    beta_max: float = 0.02
    sigma_data: float = 0.5
    type: str = field(default="linear-vp", init=False)

    def __post_init__(self) -> None:
        if not 0 < self.eps < self.T:
            raise ValueError(f"need 0 < eps < T, got eps={self.eps}, T={self.T}")
        if not 0 <= self.beta_min < self.beta_max:
            raise ValueError(f"need 0 <= beta_min < beta_max, got {self.beta_min}, {self.beta_max}")
        if not self.sigma_data > 0:  # 0 makes c_skip(eps) = 0/0; a negative one flips c_out
            raise ValueError(f"need sigma_data > 0, got {self.sigma_data}")

    def gamma(self, t: Any) -> Any:
        """gamma_t, the SDE's noise rate at time t."""
        return self.beta_min + (self.beta_max - self.beta_min) * t / self.T

    def rho(self, t: Any) -> Any:
        """rho_t = -int_0^t gamma_s ds."""
        return -(self.beta_min * t + (self.beta_max - self.beta_min) * t * t / (2.0 * self.T))

    def alpha(self, t: Any) -> Any:
        """alpha_t = exp(rho_t): x_t = sqrt(alpha_t) x_0 + sqrt(1 - alpha_t) z."""
        return _exp(self.rho(t))

    def add_noise(self, x0: Any, z: Any, t: Any) -> Any:
        """x_t given x_0 and standard normal z (the paper's p(x_t | x_0)); t broadcasts."""
        a = self.alpha(t)
        return _sqrt(a) * x0 + _sqrt(1.0 - a) * z

    def _scalings(self, t: Any) -> tuple[Any, Any, Any]:
        """(d(t), alpha_eps / alpha_t, whether t <= eps), from d = exp(-rho_t) - exp(-rho_eps)
        (s2 = 1 / alpha - 1) with eps's terms as constants: the fewest operations, since an
        exported graph runs each one on every call."""
        eps_term = -self.rho(self.eps)  # a Python float
        minus_rho = t * (self.beta_min + (self.beta_max - self.beta_min) / (2.0 * self.T) * t)  # -rho_t, factored
        d = _relu(_exp(minus_rho) - math.exp(eps_term))  # >= 0: rounding just above eps
        return d, _exp(minus_rho - eps_term), t <= self.eps

    def c_skip(self, t: Any) -> Any:
        d, ratio, at_eps = self._scalings(t)
        sd2 = self.sigma_data**2
        # exactly 1 at eps (the boundary condition) whatever the rounding of the formula
        return _where(at_eps, 1.0, sd2 / (d + sd2) * _sqrt(ratio))

    def c_out(self, t: Any) -> Any:
        d, _, at_eps = self._scalings(t)
        return _where(at_eps, 0.0, self.sigma_data * _sqrt(d / (d + self.sigma_data**2)))

    def euler_step(self, x: Any, score: Any, t_from: Any, t_to: Any) -> Any:
        """One Euler step of the probability-flow ODE dx/dt = -1/2 gamma_t [x + s(x, t, y)]
        from t_from to t_to (the paper's discretisation, x_hat_{t_i} from x_{t_{i+1}})."""
        return x - 0.5 * self.gamma(t_from) * (t_to - t_from) * (x + score)

    def boundaries(self, n: int) -> np.ndarray:
        """t_1 = eps < t_2 < ... < t_N = T, evenly spaced (the paper's N boundaries)."""
        if n < 2:
            raise ValueError(f"need at least 2 boundaries, got {n}")
        return np.linspace(self.eps, self.T, n)

    def as_dict(self) -> dict[str, Any]:
        return {
            "type": self.type, "T": self.T, "eps": self.eps, "beta_min": self.beta_min,
            "beta_max": self.beta_max, "sigma_data": self.sigma_data,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "NoiseSchedule":
        if d.get("type", "linear-vp") != "linear-vp":
            raise ValueError(f"unknown noise schedule type {d.get('type')!r}; this version knows 'linear-vp'")
        return cls(**{k: float(v) for k, v in d.items() if k != "type"})
