"""The text-condition cache on a real bundle: a seen prompt skips text.onnx and gives the
same answer to the last bit; the cache is bounded, least recently used first out."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from service.engine import Engine
from service.text_cache import TextCache


@pytest.fixture
def jpeg() -> bytes:
    image = np.full((120, 160, 3), 90, np.uint8)
    cv2.circle(image, (80, 60), 25, (30, 200, 30), -1)
    return cv2.imencode(".jpg", image)[1].tobytes()


def answer_fields(a):
    return a.presence, a.found, [(r.grasp, r.score, r.members) for r in a.grasps], a.truncated


def test_a_seen_prompt_is_served_from_the_cache_with_the_same_answer(bundle, jpeg):
    engine = Engine(bundle, hypotheses=8, min_presence=0.0, max_pixels=10**6, text_cache_size=16)
    uncached = Engine(bundle, hypotheses=8, min_presence=0.0, max_pixels=10**6, text_cache_size=0)
    first = engine.run(jpeg, "grasp the green ball", 3, 2, 7, "consistency")
    second = engine.run(jpeg, "grasp the green ball", 3, 2, 7, "consistency")
    fresh = uncached.run(jpeg, "grasp the green ball", 3, 2, 7, "consistency")
    assert (first.text_cached, second.text_cached, fresh.text_cached) == (False, True, False)
    assert answer_fields(first) == answer_fields(second) == answer_fields(fresh)
    assert (engine.texts.hits, engine.texts.misses, len(engine.texts)) == (1, 1, 1)
    assert len(uncached.texts) == 0  # size 0: nothing kept


def test_cached_features_are_the_text_encoders_output_bit_for_bit(bundle):
    cache = TextCache(bundle.text_features, 4)
    ids, mask, _ = bundle.tokens(["pick up the red mug by its handle"])
    stored, hit = cache.features(ids, mask)
    again, hit_again = cache.features(ids, mask)
    assert not hit and hit_again and again is stored
    assert np.array_equal(stored, bundle.text_features(ids, mask))
    assert not stored.flags.writeable  # shared between requests: read-only
    # the same tokens from a differently written prompt (the tokenizer is uncased) share it
    ids2, mask2, _ = bundle.tokens(["Pick up the RED mug by its handle"])
    assert np.array_equal(ids, ids2) and cache.features(ids2, mask2)[1]


def test_the_cache_is_bounded_least_recently_used_first_out(bundle):
    cache = TextCache(bundle.text_features, 2)
    tok = {p: bundle.tokens([p])[:2] for p in ("the mug", "the ball", "the pen")}
    cache.features(*tok["the mug"])
    cache.features(*tok["the ball"])
    cache.features(*tok["the mug"])  # the mug is now the most recent
    cache.features(*tok["the pen"])  # evicts the ball
    assert len(cache) == 2
    assert cache.features(*tok["the mug"])[1] and cache.features(*tok["the pen"])[1]
    assert not cache.features(*tok["the ball"])[1]


def test_one_prompt_at_a_time(bundle):
    cache = TextCache(bundle.text_features, 2)
    ids, mask, _ = bundle.tokens(["a", "b"])
    with pytest.raises(ValueError, match="one prompt"):
        cache.features(ids, mask)
