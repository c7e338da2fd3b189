"""Typed answers of the service, built from its JSON (the shapes of ``POST /grasp``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

Point = tuple[float, float]


@dataclass(frozen=True)
class Grasp:
    """A grasp rectangle in pixels of the image that was sent (x right, y down).

    ``width`` is the gripper's opening, along the direction ``angle`` (degrees,
    counter-clockwise on screen from +x, in (-90, 90]); ``height`` is the jaw size.
    ``corners``: 4 (x, y) points; edges 0-1 and 2-3 are the opening edges, 1-2 and 3-0 the
    jaws. ``score``: the share of the sampled hypotheses that agree with this grasp.
    """

    x: float
    y: float
    width: float
    height: float
    angle: float
    corners: tuple[Point, Point, Point, Point]
    score: float

    @classmethod
    def from_json(cls, g: dict[str, Any]) -> "Grasp":
        corners = tuple((float(p[0]), float(p[1])) for p in g["corners"])
        if len(corners) != 4:
            raise ValueError(f"a grasp has 4 corners, the server sent {len(corners)}")
        return cls(float(g["x"]), float(g["y"]), float(g["width"]), float(g["height"]), float(g["angle"]),
                   corners, float(g["score"]))  # type: ignore[arg-type]


@dataclass(frozen=True)
class GraspResult:
    """The answer of ``grasp()``: ``grasps`` best first (empty when ``found`` is false)."""

    found: bool
    presence: float  # probability that the prompt's target is in the image
    grasps: tuple[Grasp, ...]
    image_size: tuple[int, int]  # (width, height) of the image as the server decoded it
    prompt: str  # as the server used it (trimmed)
    truncated: bool  # the prompt had more tokens than the model reads and was cut
    steps: int
    sampler: str
    seed: int  # send it back to get the same answer
    model: tuple[str, str]  # (name, version)
    timing_ms: dict[str, float]  # decode, preprocess, encode, denoise, total (server side)
    request_id: str
    raw: dict[str, Any] = field(repr=False, compare=False)  # the JSON as received

    @property
    def best(self) -> Grasp | None:
        """The top-ranked grasp, or None when the target was not found."""
        return self.grasps[0] if self.grasps else None

    @classmethod
    def from_json(cls, body: dict[str, Any], request_id: str) -> "GraspResult":
        return cls(
            found=bool(body["found"]),
            presence=float(body["presence"]),
            grasps=tuple(Grasp.from_json(g) for g in body["grasps"]),
            image_size=(int(body["image"]["width"]), int(body["image"]["height"])),
            prompt=str(body["prompt"]),
            truncated=bool(body.get("truncated", False)),
            steps=int(body["steps"]),
            sampler=str(body["sampler"]),
            seed=int(body["seed"]),
            model=(str(body["model"]["name"]), str(body["model"]["version"])),
            timing_ms={k: float(v) for k, v in body["timing_ms"].items()},
            request_id=request_id,
            raw=body,
        )
