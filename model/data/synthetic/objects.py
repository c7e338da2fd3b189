"""The synthetic object catalogue: shapes, named parts and the grasps a gripper could take.

A grasp's width (the opening) clears the part with a margin; its height (the jaw size) is
about half the opening for thin parts, like the rectangles of Cornell and Grasp-Anything.

Every object is drawn in its own frame, in units where its longest extent is about 2
(x right, y down, like the image). A part is a set of shapes plus the grasps that take
that part; a grasp always closes ACROSS a thin part (across a handle, not along it).
``scene.py`` places objects with a rotation, a scale and an optional mirror, and maps the
shapes and grasps with the same matrix (``core.grasp.Grasp.transformed``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.grasp import Grasp

# Named colours: RGB and the shade jitter a scene may add.
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (205, 35, 35),
    "green": (40, 160, 60),
    "blue": (40, 80, 210),
    "yellow": (235, 205, 40),
    "orange": (245, 130, 25),
    "purple": (130, 55, 175),
    "pink": (240, 125, 185),
    "white": (238, 238, 232),
}
METAL = (160, 165, 172)  # knife blades and hammer heads are metal whatever the colour
DARK_METAL = (75, 78, 85)


@dataclass(frozen=True)
class Shape:
    """A filled polygon (``thickness == 0``) or a stroked polyline of that thickness (units)."""

    points: np.ndarray  # (K, 2) in object units
    thickness: float = 0.0


@dataclass(frozen=True)
class Part:
    name: str
    shapes: tuple[Shape, ...]
    grasps: tuple[Grasp, ...]  # in object units
    colour: str | tuple[int, int, int] = "primary"  # "primary", "darker", or a fixed RGB


@dataclass(frozen=True)
class ObjectModel:
    category: str
    parts: tuple[Part, ...]
    # Parts a prompt may name ("by its handle"); objects with none are named whole.
    nameable_parts: tuple[str, ...] = ()

    @property
    def radius(self) -> float:
        """Radius of a circle around every shape point, in units (for placement)."""
        pts = np.concatenate([s.points for p in self.parts for s in p.shapes])
        extra = max(s.thickness for p in self.parts for s in p.shapes) / 2
        return float(np.max(np.hypot(pts[:, 0], pts[:, 1]))) + extra

    def part(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(f"{self.category} has no part {name!r}")

    def grasps(self, part: str | None = None) -> tuple[Grasp, ...]:
        """The grasps of one part, or of the whole object."""
        if part is not None:
            return self.part(part).grasps
        return tuple(g for p in self.parts for g in p.grasps)


def _rect(x0: float, y0: float, x1: float, y1: float) -> Shape:
    return Shape(np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float))


def _ellipse(cx: float, cy: float, rx: float, ry: float, n: int = 24) -> Shape:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return Shape(np.stack([cx + rx * np.cos(t), cy + ry * np.sin(t)], axis=1))


def _across_x(xs, y: float, width: float, height: float) -> tuple[Grasp, ...]:
    """Grasps along a part lying on the x axis, closing across it (opening vertical)."""
    return tuple(Grasp(x, y, width, height, 90.0) for x in xs)


def _across_y(ys, x: float, width: float, height: float) -> tuple[Grasp, ...]:
    """Grasps along a part standing on the y axis, closing across it (opening horizontal)."""
    return tuple(Grasp(x, y, width, height, 0.0) for y in ys)


def _mug() -> ObjectModel:
    t = np.linspace(-np.pi / 2, np.pi / 2, 13)
    handle = np.stack([0.4 + 0.5 * np.cos(t), 0.35 * np.sin(t)], axis=1)
    return ObjectModel(
        "mug",
        (
            Part("body", (_rect(-0.7, -0.7, 0.4, 0.7),), _across_y((-0.55, 0.0, 0.55), -0.15, 1.4, 0.32)),
            Part("handle", (Shape(handle, thickness=0.16),), _across_y((-0.1, 0.0, 0.1), 0.9, 0.45, 0.22)),
        ),
        ("body", "handle"),
    )


def _knife() -> ObjectModel:
    blade = np.array([[-0.25, -0.14], [0.7, -0.14], [1.0, 0.1], [-0.25, 0.1]])
    return ObjectModel(
        "knife",
        (
            Part("handle", (_rect(-1.0, -0.12, -0.25, 0.12),), _across_x((-0.8, -0.6, -0.4), 0.0, 0.5, 0.24)),
            Part("blade", (Shape(blade),), _across_x((0.0, 0.3), -0.02, 0.5, 0.24), METAL),
        ),
        ("handle", "blade"),
    )


def _spoon() -> ObjectModel:
    return ObjectModel(
        "spoon",
        (
            Part("handle", (_rect(-1.0, -0.08, 0.3, 0.08),), _across_x((-0.7, -0.4, -0.1), 0.0, 0.4, 0.22)),
            Part("head", (_ellipse(0.6, 0.0, 0.4, 0.27),), _across_x((0.55, 0.7), 0.0, 0.75, 0.26)),
        ),
        ("handle", "head"),
    )


def _bottle() -> ObjectModel:
    shoulder = np.array([[-0.4, -0.2], [-0.15, -0.42], [0.15, -0.42], [0.4, -0.2]])
    return ObjectModel(
        "bottle",
        (
            Part(
                "body",
                (_rect(-0.4, -0.2, 0.4, 1.0), Shape(shoulder)),
                _across_y((0.1, 0.4, 0.7), 0.0, 1.1, 0.36),
            ),
            Part("neck", (_rect(-0.15, -0.8, 0.15, -0.4),), _across_y((-0.65, -0.52), 0.0, 0.5, 0.2)),
            Part("cap", (_rect(-0.19, -1.0, 0.19, -0.8),), _across_y((-0.9,), 0.0, 0.56, 0.18), "darker"),
        ),
        ("body", "neck", "cap"),
    )


def _ball() -> ObjectModel:
    grasps = tuple(Grasp(0.0, 0.0, 1.4, 0.36, a) for a in (0.0, 45.0, 90.0, 135.0))
    return ObjectModel("ball", (Part("ball", (_ellipse(0.0, 0.0, 0.55, 0.55, 32),), grasps),))


def _box() -> ObjectModel:
    return ObjectModel(
        "box", (Part("box", (_rect(-0.9, -0.5, 0.9, 0.5),), _across_x((-0.5, 0.0, 0.5), 0.0, 1.3, 0.36)),)
    )


def _banana() -> ObjectModel:
    # A thick arc; grasps close along the arc's radius, i.e. across the band.
    centre, radius = np.array([0.0, -1.15]), 1.3
    t = np.radians(np.linspace(130, 50, 15))
    arc = centre + radius * np.stack([np.cos(t), np.sin(t)], axis=1)
    grasps = []
    for deg in (110.0, 90.0, 70.0):
        p = centre + radius * np.array([np.cos(np.radians(deg)), np.sin(np.radians(deg))])
        # The radius points (cos, sin) in (x, y-down); as a screen angle that is -deg.
        grasps.append(Grasp(p[0], p[1], 0.6, 0.28, -deg))
    return ObjectModel("banana", (Part("banana", (Shape(arc, thickness=0.3),), tuple(grasps)),))


def _hammer() -> ObjectModel:
    return ObjectModel(
        "hammer",
        (
            Part("handle", (_rect(-1.0, -0.09, 0.55, 0.09),), _across_x((-0.7, -0.4, -0.1), 0.0, 0.45, 0.24)),
            Part("head", (_rect(0.55, -0.45, 0.95, 0.45),), _across_y((-0.25, 0.25), 0.75, 0.65, 0.26), DARK_METAL),
        ),
        ("handle", "head"),
    )


def _pen() -> ObjectModel:
    return ObjectModel(
        "pen",
        (
            Part("barrel", (_rect(-1.0, -0.1, 0.6, 0.1),), _across_x((-0.6, -0.3, 0.0, 0.3), 0.0, 0.45, 0.22)),
            Part("cap", (_rect(0.6, -0.12, 1.0, 0.12),), (), "darker"),
        ),
    )


def _scissors() -> ObjectModel:
    # Two finger loops on the left, two closed blades crossing at a pivot on the right: a
    # shape none of the kinds above has. Taken by the handle, the jaws close on both loops
    # at once (across the pair); by the blade, across the closed blades.
    shank = np.array([[-0.35, -0.22], [-0.05, -0.04]])
    upper = np.array([[-0.1, -0.12], [1.0, -0.01], [-0.1, 0.03]])
    return ObjectModel(
        "scissors",
        (
            Part("handle", (Shape(_ellipse(-0.6, -0.3, 0.3, 0.22).points, 0.1), Shape(_ellipse(-0.6, 0.3, 0.3, 0.22).points, 0.1),
                            Shape(shank, 0.1), Shape(shank * [1, -1], 0.1)),
                 _across_x((-0.65, -0.5), 0.0, 1.3, 0.3)),
            Part("blade", (Shape(upper), Shape(upper * [1, -1])), _across_x((0.3, 0.55), 0.0, 0.45, 0.22), METAL),
            Part("pivot", (_ellipse(0.0, 0.0, 0.07, 0.07, 12),), (), DARK_METAL),
        ),
        ("handle", "blade"),
    )


CATALOGUE: dict[str, ObjectModel] = {
    m.category: m
    for m in (_mug(), _knife(), _spoon(), _bottle(), _ball(), _box(), _banana(), _hammer(), _pen(), _scissors())
}
# The kinds the fixed splits and the default model's training draw from. NOVEL_CATEGORIES
# are drawn only where asked for (``SyntheticDataset(categories=...)``): kinds the default
# model never saw, to fine-tune it on (docs/real-data.md, "Fine-tuning").
NOVEL_CATEGORIES: tuple[str, ...] = ("scissors",)
CATEGORIES: tuple[str, ...] = tuple(c for c in CATALOGUE if c not in NOVEL_CATEGORIES)
