"""Merge the K hypotheses of one request into ranked grasps: the service's answer, and the
``consistency-merged`` rows of the model's evaluation.

The rule (also in docs/service.md):

1. Go through the K rectangles in sampling order. Each joins the FIRST cluster whose first
   member it agrees with, else starts a new cluster. Two rectangles agree when they would
   count as the same grasp under the success criterion: IoU > 0.25 and angle difference
   (mod 180 degrees) < 30 degrees (``core.grasp.is_success``).
2. A cluster's ``score`` is its size / K, in (0, 1]: the share of samples that agree.
3. Its representative is the member with the largest summed IoU with the members it
   agrees with (the earliest on a tie): a medoid, so the answer is a rectangle the model
   actually produced, not an average that none of them is. Weighing the votes by IoU
   picks the member nearest the cluster's densest part, not one that only just agrees
   with many. On the default model (1795 test samples, 16 draws at 3 steps) the answer's
   H rose from 0.718 to 0.722 in ``make evaluate`` (its seed), and from 0.706 to 0.720 on
   another set of draws, against a plain count of agreeing members.
4. Clusters are sorted by score, larger first (the earlier-formed first on a tie), and the
   best ``num_grasps`` are returned: fewer when there are fewer clusters.

Comparing against the first member (not every member) keeps a cluster from drifting by
chaining; with the sampling order fixed by the seed, the result is deterministic.

The agreement of every pair of hypotheses is tested at once, in numpy
(``core.grasp.success_iou_pairs``, the vectorised ``is_success`` that also gives the IoU,
checked against it), into a K x K matrix of the agreeing pairs' IoU (0 where they do not
agree); clustering and medoids then only read it. Agreement is symmetric (IoU and
angle difference are), so each pair is tested once, as ``is_success(later, [earlier])``:
the direction the cluster rule asks.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from core.grasp import Grasp, as_array, is_success, success_iou_pairs

DEFAULT_HYPOTHESES = 16  # K: the service's default (LLGD_HYPOTHESES), and what evaluation merges


@dataclass(frozen=True)
class Ranked:
    grasp: Grasp
    score: float  # share of the K hypotheses in this grasp's cluster
    members: int


def agree(a: Grasp, b: Grasp) -> bool:
    """The success criterion between two rectangles (the scalar form of what merge tests)."""
    return is_success(b, [a])


def agreement(rects: np.ndarray) -> np.ndarray:
    """(K, K) float: the IoU of rectangles i and j (rows of (K, 5) ``rects``) where they
    agree, else 0 (so nonzero means they agree); the diagonal is 0 (a rectangle casts no
    vote for itself)."""
    k = len(rects)
    i, j = np.triu_indices(k, 1)
    out = np.zeros((k, k))
    out[i, j] = success_iou_pairs(rects[j], rects[i])  # agree(rects[i], rects[j]) for i < j
    return out + out.T


def _cluster(agrees: np.ndarray) -> list[list[int]]:
    """Greedy clusters from the agreement matrix, in sampling order."""
    rows = agrees.tolist()  # plain lists: K x clusters lookups are faster in Python than numpy calls
    clusters: list[list[int]] = []
    for i in range(len(rows)):
        for c in clusters:
            if rows[c[0]][i]:
                c.append(i)
                break
        else:
            clusters.append([i])
    return clusters


def _representative(agrees: np.ndarray, members: list[int]) -> int:
    """The member with the largest summed IoU with those it agrees with (earliest on a tie)."""
    if len(members) <= 2:
        return members[0]  # with two, each has the same one IoU
    votes = agrees[np.ix_(members, members)].sum(1)
    return members[int(np.argmax(votes))]  # argmax: the first of the tied, in member order


def cluster(grasps: Sequence[Grasp]) -> list[list[int]]:
    """Indices of ``grasps`` grouped greedily by agreement with each cluster's first member."""
    return _cluster(agreement(as_array(grasps)))


def representative(grasps: Sequence[Grasp], members: list[int]) -> int:
    """The member of ``members`` with the largest summed IoU with those it agrees with
    (earliest on a tie)."""
    return _representative(agreement(as_array(grasps)), list(members))


def ranked_members(rects: np.ndarray, num_grasps: int) -> list[tuple[int, int]]:
    """(representative's row, cluster size) of the best ``num_grasps`` clusters of (K, 5)
    rectangles, best first: the rule above, on arrays."""
    k = len(rects)
    if k == 0 or num_grasps < 1:
        return []
    if k == 1:
        return [(0, 1)]  # the whole rule for one hypothesis, without numpy's overhead
    agrees = agreement(rects)
    clusters = _cluster(agrees)
    clusters.sort(key=len, reverse=True)  # stable: earlier-formed first on a tie
    return [(_representative(agrees, c), len(c)) for c in clusters[:num_grasps]]


def merge(grasps: Sequence[Grasp], num_grasps: int) -> list[Ranked]:
    """The best ``num_grasps`` merged grasps of the K = len(grasps) hypotheses."""
    k = len(grasps)
    return [Ranked(grasps[i], n / k, n) for i, n in ranked_members(as_array(grasps), num_grasps)]


def merge_rects(rects: np.ndarray, num_grasps: int) -> list[Ranked]:
    """``merge`` of (K, 5) rectangle rows (``core.grasp.as_array``): only the answers become
    ``Grasp`` objects."""
    k = len(rects)
    return [Ranked(Grasp(*rects[i].tolist()), n / k, n) for i, n in ranked_members(rects, num_grasps)]
