"""Scenes: where the objects are, and how they are painted.

A scene is described in fractions of the image side, so one scene renders at any
resolution; everything random in it comes from the generator it was made with, so a
scene is a pure function of its seed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from core.grasp import Grasp

from .objects import CATALOGUE, COLOURS, Part

SUBPIXEL_BITS = 4  # cv2 drawing with 1/16 pixel precision
SCALE_RANGE = (0.085, 0.13)  # object unit / image side: the longest extent is 17-26% of it
PLACEMENT_GAP = 0.02
PLACEMENT_TRIES = 40


@dataclass(frozen=True)
class SceneObject:
    id: int
    category: str
    colour: str
    center: tuple[float, float]  # fraction of the image side, (x, y)
    rotation: float  # degrees, counter-clockwise on screen
    scale: float  # object unit as a fraction of the image side
    mirror: bool
    rgb: tuple[int, int, int]  # the colour as painted (jittered around COLOURS[colour])

    def matrix(self, image_size: int) -> np.ndarray:
        """Object units -> pixels: scale, then mirror (y -> -y), then rotate CCW on screen."""
        r = np.radians(self.rotation)
        rot = np.array([[np.cos(r), np.sin(r)], [-np.sin(r), np.cos(r)]])
        flip = np.diag([1.0, -1.0 if self.mirror else 1.0])
        return self.scale * image_size * rot @ flip

    def offset(self, image_size: int) -> np.ndarray:
        return np.asarray(self.center) * image_size

    def to_pixels(self, points: np.ndarray, image_size: int) -> np.ndarray:
        return points @ self.matrix(image_size).T + self.offset(image_size)

    def grasps(self, image_size: int, part: str | None = None) -> list[Grasp]:
        """The object's (or one part's) valid grasps in pixels of an ``image_size`` image."""
        m, o = self.matrix(image_size), self.offset(image_size)
        return [g.transformed(m, o) for g in CATALOGUE[self.category].grasps(part)]

    @property
    def radius(self) -> float:
        return CATALOGUE[self.category].radius * self.scale


@dataclass(frozen=True)
class Background:
    pattern: str  # "blotches", "stripes", "tiles" or "plain"
    base: tuple[float, float, float]
    contrast: float
    frequency: float
    direction: float  # radians
    grid: np.ndarray = field(repr=False)  # (8, 8, 3) low-resolution variation in [-1, 1]


@dataclass(frozen=True)
class Scene:
    objects: tuple[SceneObject, ...]
    background: Background
    light_direction: float  # radians
    light_gradient: float  # brightness change across the image
    brightness: float
    shadow: tuple[float, float, float]  # dx, dy (fraction of the side), darkness
    noise_sigma: float  # grey levels
    noise_seed: int

    def object(self, object_id: int) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise IndexError(f"the scene has {len(self.objects)} object(s), ids 0 to {len(self.objects) - 1}: "
                         f"no object {object_id}")


def random_background(rng: np.random.Generator) -> Background:
    # Muted, mostly low-saturation table tops, so that object colours remain nameable.
    grey = rng.uniform(70, 190)
    tint = rng.normal(0, 12, size=3)
    return Background(
        pattern=str(rng.choice(["blotches", "stripes", "tiles", "plain"], p=[0.35, 0.3, 0.2, 0.15])),
        base=tuple(float(v) for v in np.clip(grey + tint, 30, 225)),
        contrast=float(rng.uniform(8, 30)),
        frequency=float(rng.uniform(6, 20)),
        direction=float(rng.uniform(0, np.pi)),
        # Mostly brightness variation, a little colour: blotches, not rainbows.
        grid=(rng.uniform(-1, 1, size=(8, 8, 1)) + 0.3 * rng.uniform(-1, 1, size=(8, 8, 3))).astype(np.float32),
    )


def jitter_colour(colour: str, rng: np.random.Generator) -> tuple[int, int, int]:
    rgb = np.array(COLOURS[colour], dtype=float) * rng.uniform(0.85, 1.1) + rng.normal(0, 8, size=3)
    return tuple(int(v) for v in np.clip(rgb, 0, 255))


def place_objects(
    kinds: list[tuple[str, str]], rng: np.random.Generator
) -> list[SceneObject]:
    """Put (category, colour) objects in the image without overlap; the first is always placed
    (it is the intended target), later ones are dropped when there is no room."""
    placed: list[SceneObject] = []
    for category, colour in kinds:
        model = CATALOGUE[category]
        for _ in range(PLACEMENT_TRIES):
            scale = rng.uniform(*SCALE_RANGE)
            r = model.radius * scale
            lo, hi = r + PLACEMENT_GAP, 1.0 - r - PLACEMENT_GAP
            center = (float(rng.uniform(lo, hi)), float(rng.uniform(lo, hi)))
            if all(np.hypot(center[0] - o.center[0], center[1] - o.center[1]) >= r + o.radius + PLACEMENT_GAP for o in placed):
                placed.append(
                    SceneObject(
                        id=len(placed),
                        category=category,
                        colour=colour,
                        center=center,
                        rotation=float(rng.uniform(-180, 180)),
                        scale=float(scale),
                        mirror=bool(rng.random() < 0.5),
                        rgb=jitter_colour(colour, rng),
                    )
                )
                break
    return placed


def random_scene(kinds: list[tuple[str, str]], rng: np.random.Generator) -> Scene:
    objects = place_objects(kinds, rng)
    return Scene(
        objects=tuple(objects),
        background=random_background(rng),
        light_direction=float(rng.uniform(0, 2 * np.pi)),
        light_gradient=float(rng.uniform(0.0, 0.35)),
        brightness=float(rng.uniform(0.85, 1.12)),
        shadow=(float(rng.uniform(-0.015, 0.015)), float(rng.uniform(0.004, 0.018)), float(rng.uniform(0.2, 0.45))),
        noise_sigma=float(rng.uniform(1.0, 7.0)),
        noise_seed=int(rng.integers(2**31)),
    )


# --- rendering --------------------------------------------------------------------------


def _coordinates(size: int) -> tuple[np.ndarray, np.ndarray]:
    c = (np.arange(size, dtype=np.float32) + 0.5) / size
    return c[None, :], c[:, None]  # x (1, S), y (S, 1)


def _background(bg: Background, size: int) -> np.ndarray:
    base = np.array(bg.base, dtype=np.float32)
    variation = cv2.resize(bg.grid, (size, size), interpolation=cv2.INTER_CUBIC)
    img = base + 0.6 * bg.contrast * variation
    x, y = _coordinates(size)
    along = x * np.cos(bg.direction) + y * np.sin(bg.direction)
    if bg.pattern == "stripes":  # wood-like grain: wobbly parallel bands
        wobble = 0.15 * variation[..., 0]
        img += (bg.contrast * np.sin(2 * np.pi * bg.frequency * (along + 0.03 * wobble)))[..., None]
    elif bg.pattern == "tiles":
        across = -x * np.sin(bg.direction) + y * np.cos(bg.direction)
        parity = (np.floor(along * bg.frequency / 2) + np.floor(across * bg.frequency / 2)) % 2
        img += (bg.contrast * (parity - 0.5))[..., None]
    return img


def _fixed_point(points: np.ndarray) -> np.ndarray:
    # Continuous pixel coordinates (pixel i covers [i, i+1)) -> cv2's index coordinates.
    return np.round((points - 0.5) * (1 << SUBPIXEL_BITS)).astype(np.int32)


def _draw_shape(canvas: np.ndarray, pts: np.ndarray, thickness_px: float, value, antialias: bool) -> None:
    line = cv2.LINE_AA if antialias else cv2.LINE_8
    fixed = _fixed_point(pts)
    if thickness_px > 0:
        cv2.polylines(canvas, [fixed], False, value, max(1, int(round(thickness_px))), line, SUBPIXEL_BITS)
    else:
        cv2.fillPoly(canvas, [fixed], value, line, SUBPIXEL_BITS)


def _part_colour(part: Part, obj: SceneObject) -> tuple[int, int, int]:
    if part.colour == "primary":
        return obj.rgb
    if part.colour == "darker":
        return tuple(int(v * 0.6) for v in obj.rgb)
    return part.colour


def render(scene: Scene, size: int) -> tuple[np.ndarray, np.ndarray]:
    """(image (S, S, 3) uint8 RGB, labels (S, S) uint8 with object id + 1, 0 = background)."""
    img = _background(scene.background, size)

    # Soft drop shadows, painted into the table before the objects.
    dx, dy, darkness = scene.shadow
    shadow = np.zeros((size, size), np.uint8)
    shift = np.array([dx, dy]) * size
    for obj in scene.objects:
        for part in CATALOGUE[obj.category].parts:
            for shape in part.shapes:
                pts = obj.to_pixels(shape.points, size) + shift
                _draw_shape(shadow, pts, shape.thickness * obj.scale * size, 255, antialias=False)
    k = max(3, size // 40) | 1
    shadow_f = cv2.blur(shadow, (k, k)).astype(np.float32) * (darkness / 255.0)
    img *= (1.0 - shadow_f)[..., None]

    canvas = np.clip(img, 0, 255).astype(np.uint8)
    labels = np.zeros((size, size), np.uint8)
    for obj in scene.objects:
        for part in CATALOGUE[obj.category].parts:
            colour = _part_colour(part, obj)
            for shape in part.shapes:
                pts = obj.to_pixels(shape.points, size)
                thickness = shape.thickness * obj.scale * size
                _draw_shape(canvas, pts, thickness, colour, antialias=True)
                _draw_shape(labels, pts, thickness, obj.id + 1, antialias=False)

    # Light: a brightness gradient across the table, then sensor noise.
    x, y = _coordinates(size)
    along = (x - 0.5) * np.cos(scene.light_direction) + (y - 0.5) * np.sin(scene.light_direction)
    light = scene.brightness * (1.0 + scene.light_gradient * along)
    noise = np.random.default_rng(scene.noise_seed).standard_normal((size, size, 3), dtype=np.float32)
    out = canvas.astype(np.float32) * light[..., None] + scene.noise_sigma * noise
    return np.clip(out, 0, 255).astype(np.uint8), labels
