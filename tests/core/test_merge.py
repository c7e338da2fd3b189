"""The merge rule on rectangles whose agreement can be checked by eye."""

from __future__ import annotations

import numpy as np

from bench.denoise import pairwise_merge as reference_merge  # the rule written out pair by pair, scalar tests
from core.grasp import Grasp, iou
from core.merge import agree, cluster, merge, representative


def g(x: float, y: float = 50.0, angle: float = 0.0, w: float = 20.0, h: float = 10.0) -> Grasp:
    return Grasp(x, y, w, h, angle)


def test_agreement_is_the_success_criterion():
    assert agree(g(50), g(52))  # IoU 0.82
    assert not agree(g(50), g(65))  # IoU 0.14
    assert agree(g(50, angle=0), g(50, angle=29))
    assert not agree(g(50, angle=0), g(50, angle=31))
    assert agree(g(50, angle=89), g(50, angle=-89))  # 2 degrees apart modulo 180


def test_clusters_are_greedy_against_the_first_member():
    # 0 and 1 agree; 2 agrees with 1 (IoU 0.38) but not with 0 (IoU 0.11): it starts its own
    grasps = [g(50), g(57), g(66)]
    assert agree(grasps[1], grasps[2]) and not agree(grasps[0], grasps[2])
    assert cluster(grasps) == [[0, 1], [2]]


def test_scores_are_shares_and_clusters_are_ranked_by_size():
    grasps = [g(10), g(200), g(201), g(11), g(202), g(400)]
    ranked = merge(grasps, num_grasps=10)
    assert [r.members for r in ranked] == [3, 2, 1]
    assert [r.score for r in ranked] == [3 / 6, 2 / 6, 1 / 6]
    assert ranked[0].grasp.x in (200, 201, 202) and ranked[1].grasp.x in (10, 11)
    assert abs(sum(r.score for r in ranked) - 1.0) < 1e-12


def test_num_grasps_cuts_and_ties_keep_the_earlier_cluster():
    grasps = [g(10), g(200), g(400), g(11), g(201)]
    assert [r.grasp.x for r in merge(grasps, 2)] == [10, 200]
    assert [r.grasp.x for r in merge(grasps, 1)] == [10]
    assert merge([], 3) == []


def test_the_representative_has_the_largest_summed_iou_with_those_it_agrees_with():
    # Same place, angles -20, 0, 20, -5, 5: 20 is 40 degrees from the first, -20
    members = [g(50, angle=-20), g(50, angle=0), g(50, angle=20), g(51, angle=-5), g(49, angle=5)]
    assert cluster(members) == [[0, 1, 3, 4], [2]]
    assert representative(members, [0, 1, 2, 3, 4]) == 1  # the only one within 30 degrees of all others
    # All three agree with each other, so a count of votes ties (and took the earliest, 0);
    # by IoU 51 wins: 0.905 with 50 and 0.54 with 57, against 0.905 + 0.48 for 50.
    trio = [g(50), g(51), g(57)]
    assert all(agree(a, b) for a in trio for b in trio)
    expected = [sum(iou(trio[i], trio[j]) for j in range(3) if j != i) for i in range(3)]
    assert representative(trio, [0, 1, 2]) == 1 == expected.index(max(expected))
    assert representative(trio, [0, 2]) == 0  # two: the earliest


def test_the_rule_is_deterministic():
    grasps = [g(10 + 3 * i, angle=7 * i) for i in range(16)]
    assert merge(grasps, 16) == merge(list(grasps), 16)


def test_the_vectorised_merge_equals_the_rule_on_random_hypotheses():
    rng = np.random.default_rng(0)
    sizes = []
    for _ in range(150):
        k, spread = int(rng.integers(1, 40)), rng.uniform(1, 30)
        grasps = [Grasp(100 + rng.normal() * spread, 100 + rng.normal() * spread, rng.uniform(10, 30),
                        rng.uniform(5, 12), rng.normal() * spread) for _ in range(k)]
        n = int(rng.integers(1, 8))
        got = [(r.grasp, r.score, r.members) for r in merge(grasps, n)]
        assert got == reference_merge(grasps, n)
        sizes.append(len(got))
    assert min(sizes) == 1 and max(sizes) > 3  # both one big cluster and many small ones occurred
