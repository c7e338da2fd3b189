"""Tests of core/metrics.py: success rates and the seen/unseen harmonic mean H."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.metrics import harmonic_mean, seen_unseen_summary, success_rate

PROPS = settings(max_examples=100, deadline=None, database=None)
rates = st.floats(0.0, 1.0, allow_nan=False)


class TestSuccessRate:
    @pytest.mark.parametrize(
        "decisions, expected",
        [([True], 1.0), ([False], 0.0), ([True, False], 0.5), ([True, True, False, True], 0.75)],
    )
    def test_examples(self, decisions, expected):
        assert success_rate(decisions) == pytest.approx(expected)

    def test_accepts_any_iterable_of_truthy_values(self):
        assert success_rate(x > 1 for x in range(4)) == pytest.approx(0.5)
        assert success_rate([1, 0, 0, 0]) == pytest.approx(0.25)

    @pytest.mark.parametrize("empty", [[], (), iter([])])
    def test_empty_raises(self, empty):
        with pytest.raises(ValueError):
            success_rate(empty)

    @PROPS
    @given(st.lists(st.booleans(), min_size=1, max_size=200))
    def test_is_the_share_of_successes(self, decisions):
        r = success_rate(decisions)
        assert 0.0 <= r <= 1.0
        assert r == pytest.approx(sum(decisions) / len(decisions))


class TestHarmonicMean:
    @pytest.mark.parametrize(
        "seen, unseen, expected",
        [
            (0.5, 0.5, 0.5),
            (1.0, 0.0, 0.0),
            (0.0, 1.0, 0.0),
            (0.0, 0.0, 0.0),
            (1.0, 1.0, 1.0),
            (0.6, 0.3, 0.4),  # 2 * 0.18 / 0.9
            (0.75, 0.25, 0.375),  # 2 * 0.1875 / 1
        ],
    )
    def test_examples(self, seen, unseen, expected):
        assert harmonic_mean(seen, unseen) == pytest.approx(expected)

    @pytest.mark.parametrize("seen, unseen", [(-0.1, 0.5), (0.5, -0.1), (-1.0, -1.0)])
    def test_negative_raises(self, seen, unseen):
        with pytest.raises(ValueError):
            harmonic_mean(seen, unseen)

    @PROPS
    @given(rates, rates)
    def test_symmetric_and_between_min_and_mean(self, s, u):
        h = harmonic_mean(s, u)
        assert h == pytest.approx(harmonic_mean(u, s))
        assert min(s, u) - 1e-12 <= h <= (s + u) / 2 + 1e-12


class TestSeenUnseenSummary:
    def test_keys_and_values(self):
        out = seen_unseen_summary([True, False, True, True], [True, False])
        assert set(out) == {"seen", "unseen", "H", "n_seen", "n_unseen"}
        assert out["seen"] == pytest.approx(0.75)
        assert out["unseen"] == pytest.approx(0.5)
        assert out["H"] == pytest.approx(2 * 0.75 * 0.5 / 1.25)
        assert out["n_seen"] == 4
        assert out["n_unseen"] == 2

    def test_accepts_generators(self):
        out = seen_unseen_summary((x % 2 == 0 for x in range(4)), iter([True]))
        assert (out["seen"], out["unseen"], out["n_seen"], out["n_unseen"]) == (0.5, 1.0, 4, 1)
        assert out["H"] == pytest.approx(2 / 3)

    def test_all_failures_gives_zero_h(self):
        out = seen_unseen_summary([False, False], [False])
        assert out["H"] == 0.0

    @pytest.mark.parametrize("seen, unseen", [([], [True]), ([True], []), ([], [])])
    def test_an_empty_split_raises(self, seen, unseen):
        with pytest.raises(ValueError):
            seen_unseen_summary(seen, unseen)


class TestAuroc:
    def test_perfect_and_reversed_and_chance(self):
        from core.metrics import auroc

        assert auroc([0.1, 0.2, 0.8, 0.9], [0, 0, 1, 1]) == 1.0
        assert auroc([0.9, 0.8, 0.2, 0.1], [0, 0, 1, 1]) == 0.0
        assert auroc([0.5, 0.5, 0.5, 0.5], [0, 1, 0, 1]) == 0.5  # ties count half

    def test_worked_example(self):
        from core.metrics import auroc

        # positives 0.35, 0.8 vs negatives 0.1, 0.4: pairs won 1 + 2 of 4
        assert auroc([0.1, 0.4, 0.35, 0.8], [0, 0, 1, 1]) == pytest.approx(0.75)

    def test_matches_pairwise_count(self):
        from core.metrics import auroc

        rng = np.random.default_rng(3)
        scores = rng.integers(0, 5, 60).astype(float)  # many ties
        labels = rng.random(60) < 0.4
        pos, neg = scores[labels], scores[~labels]
        expected = ((pos[:, None] > neg[None, :]).sum() + 0.5 * (pos[:, None] == neg[None, :]).sum()) / (len(pos) * len(neg))
        assert auroc(scores, labels) == pytest.approx(expected)

    def test_needs_both_classes(self):
        from core.metrics import auroc

        with pytest.raises(ValueError, match="both classes"):
            auroc([0.1, 0.2], [1, 1])
