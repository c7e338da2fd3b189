"""Aggregating success decisions: rates per split and the seen/unseen harmonic mean H."""

from __future__ import annotations

from typing import Iterable

import numpy as np


def success_rate(decisions: Iterable[bool]) -> float:
    """Share of successes; an empty list is an error, not 0, so a broken split is noticed."""
    flags = [bool(d) for d in decisions]
    if not flags:
        raise ValueError("success_rate of no decisions: the split evaluated is empty")
    return sum(flags) / len(flags)


def harmonic_mean(seen: float, unseen: float) -> float:
    """H = 2 s u / (s + u), the paper's summary of seen and unseen success; 0 if both are 0."""
    if seen < 0 or unseen < 0:
        raise ValueError(f"success rates must be >= 0, got {seen}, {unseen}")
    total = seen + unseen
    return 0.0 if total == 0 else 2.0 * seen * unseen / total


def seen_unseen_summary(seen: Iterable[bool], unseen: Iterable[bool]) -> dict[str, float]:
    """``{"seen", "unseen", "H", "n_seen", "n_unseen"}`` from per-sample success decisions."""
    seen, unseen = list(seen), list(unseen)
    s, u = success_rate(seen), success_rate(unseen)
    return {"seen": s, "unseen": u, "H": harmonic_mean(s, u), "n_seen": len(seen), "n_unseen": len(unseen)}


def auroc(scores: Iterable[float], labels: Iterable[bool]) -> float:
    """Area under the ROC curve: the chance that a random positive scores above a random
    negative (ties count half), by the rank-sum formula."""
    s = np.asarray(list(scores), dtype=np.float64)
    y = np.asarray(list(labels), dtype=bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"auroc needs both classes, got {n_pos} positives and {n_neg} negatives")
    order = np.argsort(s, kind="mergesort")
    ranks = np.empty(len(s))
    sorted_s = s[order]
    i = 0
    while i < len(s):  # average ranks over ties
        j = i
        while j + 1 < len(s) and sorted_s[j + 1] == sorted_s[i]:
            j += 1
        ranks[order[i : j + 1]] = 0.5 * (i + j) + 1
        i = j + 1
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))
