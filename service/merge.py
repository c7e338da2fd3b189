"""Merge the K hypotheses of one request into ranked grasps.

The rule (also in docs/service.md):

1. Go through the K rectangles in sampling order. Each joins the FIRST cluster whose first
   member it agrees with, else starts a new cluster. Two rectangles agree when they would
   count as the same grasp under the success criterion: IoU > 0.25 and angle difference
   (mod 180 degrees) < 30 degrees (``core.grasp.is_success``).
2. A cluster's ``score`` is its size / K, in (0, 1]: the share of samples that agree.
3. Its representative is the member that agrees with the most other members of the
   cluster (the earliest on a tie): a medoid, so the answer is a rectangle the model
   actually produced, not an average that none of them is.
4. Clusters are sorted by score, larger first (the earlier-formed first on a tie), and the
   best ``num_grasps`` are returned: fewer when there are fewer clusters.

Comparing against the first member (not every member) keeps a cluster from drifting by
chaining and makes the cost O(K x clusters) IoUs; with the sampling order fixed by the
seed, the result is deterministic.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from core.grasp import Grasp, is_success


@dataclass(frozen=True)
class Ranked:
    grasp: Grasp
    score: float  # share of the K hypotheses in this grasp's cluster
    members: int


def agree(a: Grasp, b: Grasp) -> bool:
    """The success criterion between two rectangles."""
    return is_success(b, [a])


def cluster(grasps: Sequence[Grasp]) -> list[list[int]]:
    """Indices of ``grasps`` grouped greedily by agreement with each cluster's first member."""
    clusters: list[list[int]] = []
    for i, g in enumerate(grasps):
        for c in clusters:
            if agree(grasps[c[0]], g):
                c.append(i)
                break
        else:
            clusters.append([i])
    return clusters


def representative(grasps: Sequence[Grasp], members: list[int]) -> int:
    """The member agreeing with the most others (earliest on a tie)."""
    if len(members) <= 2:
        return members[0]  # with two, both agree with the other one
    best, best_votes = members[0], -1
    for i in members:
        votes = sum(1 for j in members if j != i and agree(grasps[i], grasps[j]))
        if votes > best_votes:
            best, best_votes = i, votes
    return best


def merge(grasps: Sequence[Grasp], num_grasps: int) -> list[Ranked]:
    """The best ``num_grasps`` merged grasps of the K = len(grasps) hypotheses."""
    k = len(grasps)
    if k == 0 or num_grasps < 1:
        return []
    clusters = cluster(grasps)
    clusters.sort(key=len, reverse=True)  # stable: earlier-formed first on a tie
    return [Ranked(grasps[representative(grasps, c)], len(c) / k, len(c)) for c in clusters[:num_grasps]]
