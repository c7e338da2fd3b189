"""The synthetic language-grasp dataset: determinism, labels that a gripper could use,
prompts that name exactly one object, the held-out split, and the fixed test sets."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from core.grasp import Grasp
from model.data import Sample, SyntheticDataset
from model.data.synthetic import dataset as synthetic
from model.data.synthetic import prompts
from model.data.synthetic.objects import CATALOGUE, CATEGORIES, COLOURS, NOVEL_CATEGORIES

N = 300  # samples per split for the statistical checks


@pytest.fixture(scope="module")
def samples() -> dict[str, list[Sample]]:
    return {split: list(SyntheticDataset(split, N)) for split in synthetic.SPLITS}


def _words(text: str, phrase: str) -> bool:
    return re.search(r"\b" + re.escape(phrase) + r"\b", text) is not None


def test_catalogue_is_rich_enough():
    assert len(CATEGORIES) >= 8
    assert len(COLOURS) >= 6
    with_parts = [c for c in CATEGORIES if CATALOGUE[c].nameable_parts]
    assert {"mug", "knife", "spoon", "bottle"} <= set(with_parts)
    assert {"handle", "neck", "cap", "blade", "head"} <= {p for c in with_parts for p in CATALOGUE[c].nameable_parts}


def test_a_novel_kind_is_drawn_only_where_asked_for(samples):
    """Scissors: a shape of its own, kept out of the fixed splits and of the default
    training scenes, and the target of every present sample of a set asked for them."""
    assert "scissors" in NOVEL_CATEGORIES and "scissors" not in CATEGORIES
    assert all(o["category"] != "scissors" for split in samples.values() for s in split for o in s.meta["objects"])
    scissors = SyntheticDataset("train", 40, seed=5, categories=("scissors",))
    present = [s for s in scissors if s.present]
    assert len(present) >= 30 and all(s.meta["category"] == "scissors" for s in present)
    assert {s.meta["part"] for s in present} >= {None, "handle", "blade"}
    for s in present:
        assert _words(s.prompt, "scissors") or _words(s.prompt, "pair of scissors") or s.meta["prompt_kind"] != "category"
        for g in s.grasps:  # every grasp's jaws close on the scissors
            rect = np.zeros(s.mask.shape, np.uint8)
            cv2.fillPoly(rect, [np.round(g.corners()).astype(np.int32)], 1)
            assert (rect.astype(bool) & s.mask).sum() > 0.2 * rect.sum(), (s.prompt, g)
        assert s.grasps
    assert any(o["category"] != "scissors" for s in scissors for o in s.meta["objects"])  # distractors of the old kinds
    with pytest.raises(ValueError, match="test_unseen"):
        SyntheticDataset("test_unseen", 4, categories=("scissors",))
    with pytest.raises(ValueError, match="categories must be some of"):
        SyntheticDataset("train", 4, categories=("fork",))


def test_same_index_gives_the_same_sample():
    a, b = SyntheticDataset("test_seen", 10)[7], SyntheticDataset("test_seen", 10)[7]
    assert np.array_equal(a.image, b.image) and np.array_equal(a.mask, b.mask)
    assert a.prompt == b.prompt and a.grasps == b.grasps and a.meta == b.meta


def test_other_seed_gives_other_samples():
    a = SyntheticDataset("train", 5, seed=1)[0]
    b = SyntheticDataset("train", 5, seed=2)[0]
    assert not np.array_equal(a.image, b.image)


def test_one_scene_at_any_resolution():
    small, large = SyntheticDataset("test_seen", 5, image_size=112)[3], SyntheticDataset("test_seen", 5, image_size=224)[3]
    assert small.image.shape == (112, 112, 3) and large.image.shape == (224, 224, 3)
    assert small.prompt == large.prompt
    for gs, gl in zip(small.grasps, large.grasps):
        assert gl.x == pytest.approx(2 * gs.x) and gl.width == pytest.approx(2 * gs.width)
        assert gl.angle == pytest.approx(gs.angle)


def test_samples_are_well_formed(samples):
    for split, items in samples.items():
        for s in items:
            assert s.image.shape == (224, 224, 3) and s.image.dtype == np.uint8
            assert s.mask.dtype == bool and s.meta["split"] == split
            assert 1 <= len(s.meta["objects"]) <= 5
            assert s.prompt and s.prompt == s.prompt.strip()
            if s.present:
                assert s.grasps and s.mask.any()
                for g in s.grasps:
                    assert 0 <= g.x < 224 and 0 <= g.y < 224


def test_grasps_straddle_their_part(samples):
    """Every grasp is centred on the target and its two fingertips land off it: the gripper
    closes across the part (across a handle, not along it)."""
    checked = 0
    for s in samples["test_seen"] + samples["train"]:
        if not s.present:
            continue
        near = s.mask | np.roll(s.mask, 1, 0) | np.roll(s.mask, -1, 0) | np.roll(s.mask, 1, 1) | np.roll(s.mask, -1, 1)
        for g in s.grasps:
            u, _ = g.axes
            centre = np.array([g.x, g.y])
            assert near[int(g.y), int(g.x)], (s.prompt, g)
            for tip in (centre + 0.5 * g.width * u, centre - 0.5 * g.width * u):
                assert not s.mask[int(tip[1]), int(tip[0])], (s.prompt, g)
            checked += 1
    assert checked > 1000


def test_thin_parts_are_grasped_across_not_along():
    # In the object's own frame, long thin parts lie on the x axis: their grasps open along y.
    for category, part in [("knife", "handle"), ("spoon", "handle"), ("hammer", "handle"), ("pen", "barrel")]:
        for g in CATALOGUE[category].part(part).grasps:
            assert abs(g.angle) == 90.0
    for g in CATALOGUE["bottle"].part("neck").grasps:  # the bottle stands on the y axis
        assert g.angle == 0.0


def test_several_grasps_per_target(samples):
    counts = [len(s.grasps) for s in samples["test_seen"] if s.present]
    assert np.mean(counts) >= 2.5


def test_part_prompts_carry_the_part_grasps():
    ds = SyntheticDataset("train", 400)
    seen_parts = set()
    for i in range(len(ds)):
        s = ds[i]
        if s.present and s.meta["part"]:
            seen_parts.add(s.meta["part"])
            scene = ds.scene(i)
            expected = scene.object(s.meta["object_id"]).grasps(224, s.meta["part"])
            assert s.grasps == expected
    assert {"handle", "body", "neck", "cap", "blade", "head"} <= seen_parts


@pytest.mark.parametrize("split", ["train", "test_unseen"])
def test_named_part_reads_back_the_part_of_every_prompt(split):
    ds = SyntheticDataset(split, 600)
    parts = [ds[i].meta["part"] for i in range(len(ds))]
    assert [prompts.named_part(ds[i].prompt) for i in range(len(ds))] == parts
    assert sum(p is not None for p in parts) > 50


def test_prompts_name_exactly_one_object(samples):
    for items in samples.values():
        for s in items:
            if not s.present:
                continue
            objects = s.meta["objects"]
            target = next(o for o in objects if o["id"] == s.meta["object_id"])
            twins = [o for o in objects if (o["category"], o["colour"]) == (target["category"], target["colour"])]
            assert len(twins) == 1  # no scene has two objects that no words could tell apart
            kind = s.meta["prompt_kind"]
            if kind == "category":
                assert sum(o["category"] == target["category"] for o in objects) == 1
            elif kind == "colour":
                assert _words(s.prompt, target["colour"])
            elif kind == "colour_only":
                assert sum(o["colour"] == target["colour"] for o in objects) == 1
            elif kind == "spatial":
                assert any(w in s.prompt for w in ("left", "right", "top", "bottom"))
            elif kind == "relation":
                assert any(w in s.prompt for w in ("next to", "beside", "near"))
            else:
                pytest.fail(f"unknown prompt kind {kind}")


def test_prompt_vocabulary_is_varied(samples):
    prompts_seen = {s.prompt for s in samples["train"]}
    assert len(prompts_seen) > 0.8 * N
    kinds = {s.meta["prompt_kind"] for s in samples["train"]}
    assert kinds == {"category", "colour", "colour_only", "spatial", "relation", "absent"}
    verbs = {t.split()[0] for t in prompts.SEEN_TEMPLATES}
    assert {"grasp", "pick", "grab"} <= verbs


def test_absent_targets_are_marked_and_really_absent(samples):
    for split, items in samples.items():
        absent = [s for s in items if not s.present]
        assert 0.04 * N <= len(absent) <= 0.18 * N, split
        for s in absent:
            assert s.grasps == [] and not s.mask.any() and s.meta["prompt_kind"] == "absent"
            for o in s.meta["objects"]:
                nouns = prompts.SEEN_NOUNS[o["category"]] + prompts.UNSEEN_NOUNS[o["category"]]
                for noun in nouns:
                    assert not _words(s.prompt, f"{o['colour']} {noun}"), (s.prompt, o)
                    if not re.search(r"\b(" + "|".join(COLOURS) + r") " + re.escape(noun) + r"\b", s.prompt):
                        assert not _words(s.prompt, "the " + noun), (s.prompt, o)


UNSEEN_WORDS = [t.split("{}")[0].strip() for t in prompts.UNSEEN_TEMPLATES] + [
    n for names in prompts.UNSEEN_NOUNS.values() for n in names
]


def test_training_never_shows_what_test_unseen_holds_out():
    train = list(SyntheticDataset("train", 1500))
    for s in train:
        for o in s.meta["objects"]:
            assert (o["category"], o["colour"]) not in prompts.HELDOUT_COMBINATIONS, (s.meta["scene_id"], o)
        for phrase in UNSEEN_WORDS:
            assert not _words(s.prompt, phrase), (s.prompt, phrase)
        for part_noun in prompts.UNSEEN_PART_NOUNS.values():
            assert not _words(s.prompt, part_noun), s.prompt
        for form in prompts.UNSEEN_PART_PHRASES:
            for part in prompts.SEEN_PART_NOUNS.values():
                assert not _words(s.prompt, form.format(part)), s.prompt


def test_test_unseen_holds_out_one_thing_per_sample(samples):
    kinds = {}
    for s in samples["test_unseen"]:
        kind = s.meta["heldout"]
        kinds[kind] = kinds.get(kind, 0) + 1
        if not s.present:
            continue
        if kind == "combination":
            assert (s.meta["category"], s.meta["colour"]) in prompts.HELDOUT_COMBINATIONS
            assert _words(s.prompt, s.meta["colour"])
        elif kind == "template":
            assert any(s.prompt.startswith(t.split("{}")[0]) for t in prompts.UNSEEN_TEMPLATES), s.prompt
        elif kind == "synonym":
            names = prompts.UNSEEN_NOUNS[s.meta["category"]]
            assert any(_words(s.prompt, n) for n in names), s.prompt
    assert set(kinds) == set(synthetic.HELDOUT_KINDS) and min(kinds.values()) >= N // 4
    assert all(s.meta["heldout"] is None for s in samples["test_seen"])


def test_swapped_target_keeps_the_scene():
    ds = SyntheticDataset("test_seen", 50)
    index = next(i for i in range(50) if len(ds[i].meta["objects"]) >= 3 and ds[i].present)
    original = ds[index]
    swapped = ds.sample(index, target=2)
    assert np.array_equal(original.image, swapped.image)
    assert swapped.meta["object_id"] == 2 and swapped.present
    assert swapped.grasps == ds.scene(index).object(2).grasps(224, swapped.meta["part"])
    assert swapped.grasps != original.grasps


def test_cache_round_trip(tmp_path):
    fresh = SyntheticDataset("test_unseen", 6)
    cached = SyntheticDataset("test_unseen", 6, cache_dir=tmp_path)
    for i in range(6):
        first, again, expected = cached[i], cached[i], fresh[i]  # render+store, then read back
        for s in (first, again):
            assert np.array_equal(s.image, expected.image) and np.array_equal(s.mask, expected.mask)
            assert s.prompt == expected.prompt and s.meta == expected.meta
            assert s.grasps == expected.grasps
    assert len(list(tmp_path.rglob("*.npz"))) == 6


def test_indexing_and_errors():
    ds = SyntheticDataset("test_seen", 4)
    assert len(ds) == 4 and len(list(ds)) == 4
    assert ds[-1].meta["index"] == 3
    with pytest.raises(IndexError, match="out of range"):
        ds[4]
    with pytest.raises(ValueError, match="unknown split"):
        SyntheticDataset("validation")
    with pytest.raises(ValueError, match="image_size"):
        SyntheticDataset("train", image_size=8)
    with pytest.raises(ValueError, match="absent_fraction"):
        SyntheticDataset("train", absent_fraction=1.0)


def test_absent_fraction_zero_gives_only_present_targets():
    assert all(s.present for s in SyntheticDataset("train", 100, absent_fraction=0.0))


@pytest.mark.parametrize("split", ["test_seen", "test_unseen"])
def test_fixed_test_sets_match_their_recorded_hash(split):
    """The test splits are fixed: a generator change that alters them must bump
    DATASET_VERSION and record new hashes (docs/data.md), so results stay comparable."""
    count, expected = synthetic.REFERENCE_HASHES[split]
    ds = SyntheticDataset(split)
    assert len(ds) == count
    assert ds.content_hash() == expected, f"{split} changed: bump DATASET_VERSION and re-record its hash"


def test_grasp_labels_are_core_grasps(samples):
    assert all(isinstance(g, Grasp) for s in samples["train"] for g in s.grasps)


def test_a_target_the_scene_does_not_hold_is_named_in_the_error():
    """Sample 0 of test_unseen has one object: target=1 says so rather than StopIteration."""
    ds = SyntheticDataset("test_unseen")
    assert len(ds.scene(0).objects) == 1
    with pytest.raises(IndexError, match=r"test_unseen sample 0 has 1 object\(s\), targets 0 to 0: target=1"):
        ds.sample(0, target=1)
    with pytest.raises(IndexError, match="no object 3"):
        ds.scene(0).object(3)
    # docs/data.md's example: sample 1 has two objects, so target=1 is the other one
    assert len(ds.scene(1).objects) == 2 and ds.sample(1, target=1).meta["object_id"] == 1
