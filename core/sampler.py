"""The samplers, in numpy: the paper's Algorithm 1 and the teacher probability-flow ODE.

The networks are passed in as callables on numpy arrays, ``f(x_t, t, condition) -> x0``
and ``score(x_t, t, condition) -> s``, with ``x_t`` (B, G) float32, ``t`` (R,) float32 in
the schedule's units and ``condition`` (R, D), where R is the number of condition rows
given: B (one per sample) or 1 (one shared by all B samples: the networks broadcast it, and
the service's K hypotheses of one request cost one condition row). The service calls them
with ONNX Runtime sessions, evaluation with the torch model: one loop for both.
"""

from __future__ import annotations

from typing import Callable, Sequence

import numpy as np

from .schedule import NoiseSchedule

Network = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]


def check_time_points(time_points: Sequence[float], schedule: NoiseSchedule) -> list[float]:
    """Time points of the network calls: the first is T, then strictly decreasing, all > eps."""
    tp = [float(t) for t in time_points]
    if not tp:
        raise ValueError("need at least one time point")
    if tp[0] != schedule.T:
        raise ValueError(f"the first time point must be T = {schedule.T}, got {tp[0]}")
    if any(b >= a for a, b in zip(tp, tp[1:])) or tp[-1] <= schedule.eps:
        raise ValueError(f"time points must decrease strictly and stay above eps = {schedule.eps}: {tp}")
    return tp


def _shapes(condition: np.ndarray, batch: int | None) -> tuple[int, int]:
    """(samples, condition rows): ``batch`` samples from 1 shared row or one row each."""
    rows = condition.shape[0]
    batch = rows if batch is None else batch
    if rows not in (1, batch):
        raise ValueError(f"condition has {rows} rows; give 1 (shared by all {batch} samples) or {batch}")
    return batch, rows


def consistency_sample(
    f: Network,
    condition: np.ndarray,
    time_points: Sequence[float],
    schedule: NoiseSchedule,
    rng: np.random.Generator,
    grasp_size: int,
    batch: int | None = None,
) -> np.ndarray:
    """Algorithm 1 for a batch: ``batch`` samples (default: one per row of ``condition``,
    which has 1 or ``batch`` rows); returns x_0 (batch, G).

    ``time_points`` are the times of the network calls, ``[T, t_{P-1}, ..., t_2]``, so
    ``len(time_points)`` is the number of calls (the paper's P - 1; t_1 = eps is never called).
    """
    tp = check_time_points(time_points, schedule)
    batch, rows = _shapes(condition, batch)
    # Everything that depends on the time points only, once: at one hypothesis the numpy
    # around a call costs as much as a third of the call itself.
    times = [np.full((rows,), ti, dtype=np.float32) for ti in tp]
    alphas = [np.float32(schedule.alpha(ti)) for ti in tp[1:]]
    keep = [np.sqrt(a) for a in alphas]  # float32 scalars: x_t stays float32
    noise = [np.sqrt(np.float32(1.0) - a) for a in alphas]
    x = rng.standard_normal((batch, grasp_size), dtype=np.float32)  # x_T ~ N(0, I)
    x0 = f(x, times[0], condition)  # x_0 <- f(x_T, T, y)
    for t_i, k, n in zip(times[1:], keep, noise):
        z = rng.standard_normal((batch, grasp_size), dtype=np.float32)
        x0 = f(k * x0 + n * z, t_i, condition)  # re-noise x_0 to t_i, then x_0 <- f(x_{t_i}, t_i, y)
    return x0


def ode_sample(
    score: Network,
    condition: np.ndarray,
    steps: int,
    schedule: NoiseSchedule,
    rng: np.random.Generator,
    grasp_size: int,
    batch: int | None = None,
) -> np.ndarray:
    """The teacher: ``steps`` Euler steps of the PF-ODE with the score network, from T to eps
    on evenly spaced times (``steps`` score-network calls); ``batch`` as for
    ``consistency_sample``."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    batch, rows = _shapes(condition, batch)
    times = np.linspace(schedule.T, schedule.eps, steps + 1)
    x = rng.standard_normal((batch, grasp_size), dtype=np.float32)
    for t_from, t_to in zip(times[:-1], times[1:]):
        s = score(x, np.full((rows,), t_from, dtype=np.float32), condition)
        x = schedule.euler_step(x, s, float(t_from), float(t_to)).astype(np.float32)
    return x


def default_time_points(steps: int, schedule: NoiseSchedule, low: float = 0.03, high: float = 0.5) -> list[float]:
    """Untuned time points for ``steps`` calls: T, then log-spaced from ``high * T`` down to
    ``low * T``. Trained models store their tuned points (the bundle's manifest)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    if steps == 1:
        return [schedule.T]
    rest = np.geomspace(high * schedule.T, max(low * schedule.T, schedule.eps * 1.5), steps - 1)
    return [schedule.T] + [float(round(t, 3)) for t in rest]


def time_points_for(steps: int, stored: dict[int, list[float]], schedule: NoiseSchedule) -> list[float]:
    """A model's tuned time points for ``steps`` when it stores them, else the untuned
    ``default_time_points``: one rule for evaluation (torch) and the service (ONNX)."""
    return list(stored.get(steps) or default_time_points(steps, schedule))
