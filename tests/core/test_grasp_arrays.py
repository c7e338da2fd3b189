"""The array forms of the metric (``iou_pairs``, ``success_pairs``, ``success_iou_pairs``, ``success_matrix``)
against the scalar definitions they must equal: one metric, two speeds."""

from __future__ import annotations

import numpy as np
import pytest

from core.grasp import (
    Grasp,
    as_array,
    corners_array,
    intersection_area,
    intersection_area_pairs,
    iou,
    iou_pairs,
    is_success,
    success_iou_pairs,
    success_matrix,
    success_pairs,
)


def random_grasps(rng: np.random.Generator, n: int, spread: float) -> list[Grasp]:
    return [Grasp(rng.uniform(0, spread), rng.uniform(0, spread), rng.uniform(0.5, 40), rng.uniform(0.5, 40),
                  rng.uniform(-360, 360)) for _ in range(n)]


def test_corners_match_the_scalar_corners():
    gs = random_grasps(np.random.default_rng(0), 50, 100)
    expected = np.stack([g.corners() for g in gs])
    assert np.allclose(corners_array(as_array(gs)), expected, atol=1e-12)


@pytest.mark.parametrize("spread", [5.0, 30.0, 80.0])  # mostly overlapping .. mostly apart
def test_iou_and_success_equal_the_scalar_ones_on_random_pairs(spread):
    rng = np.random.default_rng(int(spread))
    a, b = random_grasps(rng, 3000, spread), random_grasps(rng, 3000, spread)
    ra, rb = as_array(a), as_array(b)
    scalar_iou = np.array([iou(x, y) for x, y in zip(a, b)])
    assert (scalar_iou > 0).mean() > 0.2  # the test really compares overlaps
    assert np.max(np.abs(iou_pairs(ra, rb) - scalar_iou)) < 1e-9
    inter = np.array([intersection_area(x, y) for x, y in zip(a, b)])
    assert np.allclose(intersection_area_pairs(ra, rb), inter, rtol=1e-9, atol=1e-9)
    scalar_success = np.array([is_success(x, [y]) for x, y in zip(a, b)])
    assert scalar_success.any() and not scalar_success.all()
    assert np.array_equal(success_pairs(ra, rb), scalar_success)
    # the IoU where a success (what merge weighs its votes by), 0 elsewhere
    assert np.max(np.abs(success_iou_pairs(ra, rb) - np.where(scalar_success, scalar_iou, 0.0))) < 1e-9


def test_success_matrix_is_is_success_of_every_pair():
    rng = np.random.default_rng(3)
    preds, gts = random_grasps(rng, 40, 25), random_grasps(rng, 30, 25)
    expected = np.array([[is_success(p, [g]) for g in gts] for p in preds])
    assert expected.any()
    assert np.array_equal(success_matrix(as_array(preds), as_array(gts)), expected)


@pytest.mark.parametrize("a, b", [
    (Grasp(50, 50, 20, 10, 0), Grasp(50, 50, 20, 10, 0)),  # identical: every edge coincides
    (Grasp(50, 50, 20, 10, 0), Grasp(50, 50, 20, 10, 180)),  # the same grasp turned by 180
    (Grasp(50, 50, 20, 10, 0), Grasp(60, 50, 20, 10, 0)),  # collinear edges, half overlap
    (Grasp(50, 50, 20, 10, 0), Grasp(50, 50, 10, 4, 0)),  # nested
    (Grasp(50, 50, 20, 10, 0), Grasp(50, 50, 20, 10, 90)),  # a cross
    (Grasp(50, 50, 20, 10, 30), Grasp(50, 50, 20, 10, 45)),  # turned about the same centre
    (Grasp(50, 50, 20, 10, 0), Grasp(70, 50, 20, 10, 0)),  # touching along an edge
    (Grasp(50, 50, 20, 10, 0), Grasp(90, 50, 20, 10, 0)),  # apart
    (Grasp(50, 50, 0, 10, 0), Grasp(50, 50, 20, 10, 0)),  # zero area
])
def test_special_cases_equal_the_scalar_ones(a, b):
    got = iou_pairs(as_array([a]), as_array([b]))[0]
    assert got == pytest.approx(iou(a, b), abs=1e-12)
    assert bool(success_pairs(as_array([a]), as_array([b]))[0]) == is_success(a, [b])


def test_empty_inputs():
    empty = as_array([])
    assert empty.shape == (0, 5)
    assert iou_pairs(empty, empty).shape == (0,) and success_pairs(empty, empty).shape == (0,)
    assert success_matrix(empty, as_array([Grasp(1, 1, 1, 1)])).shape == (0, 1)
