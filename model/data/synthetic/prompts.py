"""Prompts: the words, what the unseen split holds out, and referring expressions that name
exactly one object of a scene.

What ``test_unseen`` holds out (training never shows any of it; see docs/data.md):

- colour-category combinations ``HELDOUT_COMBINATIONS`` (no training object, target or
  distractor, has one of them);
- the instruction templates ``UNSEEN_TEMPLATES``;
- the object synonyms ``UNSEEN_NOUNS`` and part synonyms ``UNSEEN_PART_NOUNS`` / phrases
  ``UNSEEN_PART_PHRASES``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .objects import CATALOGUE, CATEGORIES, COLOURS

HELDOUT_COMBINATIONS: frozenset[tuple[str, str]] = frozenset(
    {
        ("mug", "green"),
        ("knife", "blue"),
        ("spoon", "red"),
        ("bottle", "yellow"),
        ("ball", "purple"),
        ("box", "orange"),
        ("banana", "pink"),
        ("hammer", "white"),
        ("pen", "yellow"),
    }
)

SEEN_TEMPLATES = (
    "grasp {}",
    "pick up {}",
    "grab {}",
    "take {}",
    "get {}",
    "lift {}",
    "please grasp {}",
    "can you pick up {}?",
    "i want {}",
    "grasp {} please",
    "the robot should pick up {}",
)
UNSEEN_TEMPLATES = ("hand me {}", "fetch {}", "could you reach for {}", "give me {}", "hold {}")

SEEN_NOUNS: dict[str, tuple[str, ...]] = {
    "mug": ("mug", "coffee mug"),
    "knife": ("knife",),
    "spoon": ("spoon",),
    "bottle": ("bottle",),
    "ball": ("ball",),
    "box": ("box", "block"),
    "banana": ("banana",),
    "hammer": ("hammer",),
    "pen": ("pen",),
    "scissors": ("scissors", "pair of scissors"),
}
UNSEEN_NOUNS: dict[str, tuple[str, ...]] = {
    "mug": ("cup",),
    "knife": ("kitchen knife",),
    "spoon": ("teaspoon",),
    "bottle": ("flask",),
    "ball": ("sphere",),
    "box": ("carton",),
    "banana": ("fruit",),
    "hammer": ("mallet",),
    "pen": ("marker",),
    "scissors": ("shears",),
}
SEEN_PART_NOUNS = {"handle": "handle", "body": "body", "blade": "blade", "head": "head", "neck": "neck", "cap": "cap"}
UNSEEN_PART_NOUNS = {"handle": "grip", "cap": "lid"}
SEEN_PART_PHRASES = ("by its {}", "by the {}")
UNSEEN_PART_PHRASES = ("at the {}", "on the {}")
THINGS = ("object", "thing", "item")

# Where an object is, relative to the others: (word forms, axis, sign). The target must lead
# the others of its group along that axis by SPATIAL_MARGIN (a fraction of the image side).
SPATIAL = (
    (("the leftmost {}", "the {} on the left"), 0, -1),
    (("the rightmost {}", "the {} on the right"), 0, 1),
    (("the topmost {}", "the {} at the top"), 1, -1),
    (("the bottom {}", "the {} at the bottom"), 1, 1),
)
SPATIAL_MARGIN = 0.08
RELATION_FORMS = ("the {} next to the {}", "the {} beside the {}", "the {} near the {}")
RELATION_RATIO = 1.4  # the nearest of the target's group to the reference by this factor

# How often each kind of referring expression is tried first (all are tried if need be).
KIND_WEIGHTS = {"category": 0.25, "colour": 0.3, "colour_only": 0.1, "spatial": 0.2, "relation": 0.15}
PART_PROBABILITY = 0.4


@dataclass(frozen=True)
class Vocabulary:
    """The words one sample may use: the seen ones, or with one group swapped for unseen."""

    templates: tuple[str, ...] = SEEN_TEMPLATES
    nouns: dict[str, tuple[str, ...]] | None = None  # None: SEEN_NOUNS
    part_nouns: dict[str, str] | None = None  # None: SEEN_PART_NOUNS
    part_phrases: tuple[str, ...] = SEEN_PART_PHRASES
    need_noun: bool = False  # the expression must contain the target's noun (synonym tests)

    def noun(self, category: str, rng: np.random.Generator) -> str:
        choices = (self.nouns or SEEN_NOUNS)[category]
        return choices[rng.integers(len(choices))]

    def part_noun(self, part: str) -> str:
        return (self.part_nouns or SEEN_PART_NOUNS).get(part, SEEN_PART_NOUNS[part])


SEEN_VOCABULARY = Vocabulary()
VOCABULARIES = {
    None: SEEN_VOCABULARY,
    "combination": SEEN_VOCABULARY,
    "template": Vocabulary(templates=UNSEEN_TEMPLATES),
    "synonym": Vocabulary(
        nouns=UNSEEN_NOUNS, part_nouns=UNSEEN_PART_NOUNS, part_phrases=UNSEEN_PART_PHRASES, need_noun=True
    ),
}


@dataclass(frozen=True)
class Named:
    """What a referring expression needs to know of a scene object."""

    id: int
    category: str
    colour: str
    center: tuple[float, float]  # fraction of the image side, (x, y)


def _pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    return options[rng.integers(len(options))]


def _spatial(target: Named, group: list[Named], rng: np.random.Generator) -> str | None:
    """A spatial word that singles out ``target`` within ``group`` (which contains it)."""
    if len(group) < 2:
        return None
    order = rng.permutation(len(SPATIAL))
    for k in order:
        forms, axis, sign = SPATIAL[k]
        lead = min(sign * (target.center[axis] - o.center[axis]) for o in group if o.id != target.id)
        if lead >= SPATIAL_MARGIN:
            return _pick(rng, forms)
    return None


def _relation(target: Named, objects: list[Named], vocab: Vocabulary, rng: np.random.Generator) -> str | None:
    """'the mug next to the ball': the target is clearly the nearest of its category to a
    reference object whose category is unique in the scene."""
    group = [o for o in objects if o.category == target.category]
    if len(group) < 2:
        return None
    refs = [o for o in objects if o.category != target.category and sum(p.category == o.category for p in objects) == 1]
    for ref in (refs[i] for i in rng.permutation(len(refs))):
        dist = {o.id: np.hypot(o.center[0] - ref.center[0], o.center[1] - ref.center[1]) for o in group}
        others = [d for oid, d in dist.items() if oid != target.id]
        if min(others) >= RELATION_RATIO * dist[target.id]:
            return _pick(rng, RELATION_FORMS).format(vocab.noun(target.category, rng), vocab.noun(ref.category, rng))
    return None


def refer(target: Named, objects: list[Named], vocab: Vocabulary, rng: np.random.Generator, kind: str | None = None) -> tuple[str, str]:
    """(expression, kind) naming ``target`` and no other object of ``objects``.

    ``kind`` forces one kind of expression; otherwise kinds are tried in a random order
    drawn with ``KIND_WEIGHTS``. Scenes never hold two objects of the same colour and
    category, so "colour" always succeeds.
    """
    same_cat = [o for o in objects if o.category == target.category]
    same_colour = [o for o in objects if o.colour == target.colour]
    kinds = list(KIND_WEIGHTS)
    if kind is not None:
        order = [kind]
    else:
        p = np.array([KIND_WEIGHTS[k] for k in kinds])
        order = [kinds[i] for i in rng.choice(len(kinds), size=len(kinds), replace=False, p=p / p.sum())]
    for k in order:
        if k == "category" and len(same_cat) == 1:
            return "the " + vocab.noun(target.category, rng), k
        if k == "colour":
            return f"the {target.colour} {vocab.noun(target.category, rng)}", k
        if k == "colour_only" and len(same_colour) == 1 and not vocab.need_noun:
            return f"the {target.colour} {_pick(rng, THINGS)}", k
        if k == "spatial":
            use_noun = len(same_cat) > 1 or vocab.need_noun or rng.random() < 0.5
            group = same_cat if use_noun else objects
            word = _spatial(target, group, rng)
            if word is not None:
                return word.format(vocab.noun(target.category, rng) if use_noun else _pick(rng, THINGS)), k
        if k == "relation":
            phrase = _relation(target, objects, vocab, rng)
            if phrase is not None:
                return phrase, k
    if kind is not None:
        raise ValueError(f"cannot refer to object {target.id} with kind {kind!r}")
    raise AssertionError("unreachable: 'colour' always names a unique object")


def with_part(expression: str, part: str, vocab: Vocabulary, rng: np.random.Generator) -> str:
    return f"{expression} {_pick(rng, vocab.part_phrases).format(vocab.part_noun(part))}"


def named_part(prompt: str) -> str | None:
    """The part a prompt names ("... by its cap?" -> "cap"), seen or unseen words, or None
    when it names a whole object. The inverse of ``with_part``, for balancing training."""
    words = re.findall(r"[a-z]+", prompt.lower())
    text = " ".join(words)
    for vocab in (SEEN_VOCABULARY, VOCABULARIES["synonym"]):
        for part in SEEN_PART_NOUNS:
            noun = vocab.part_noun(part)
            if any(re.search(rf"\b{phrase.format(noun)}\b", text) for phrase in vocab.part_phrases):
                return part
    return None


def instruction(expression: str, vocab: Vocabulary, rng: np.random.Generator) -> str:
    """The whole sentence: a template around the expression, sometimes with a full stop."""
    text = _pick(rng, vocab.templates).format(expression)
    if not text.endswith("?") and rng.random() < 0.3:
        text += "."
    return text


def absent_expression(objects: list[Named], vocab: Vocabulary, rng: np.random.Generator, allowed) -> str:
    """An expression naming a colour-category that no object of the scene has: either a
    category that is not there, or one that is there in another colour only."""
    present_cats = {o.category for o in objects}
    present = {(o.category, o.colour) for o in objects}
    missing = [c for c in CATEGORIES if c not in present_cats]
    if missing and rng.random() < 0.5:
        category = _pick(rng, missing)
        if rng.random() < 0.5:
            return "the " + vocab.noun(category, rng)
        colours = [c for c in COLOURS if allowed(category, c)]
        return f"the {_pick(rng, colours)} {vocab.noun(category, rng)}"
    category = _pick(rng, sorted(present_cats))
    colours = [c for c in COLOURS if (category, c) not in present and allowed(category, c)]
    return f"the {_pick(rng, colours)} {vocab.noun(category, rng)}"


def nameable_parts(category: str) -> tuple[str, ...]:
    return CATALOGUE[category].nameable_parts
