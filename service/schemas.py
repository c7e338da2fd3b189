"""The API's data: the fields of POST /grasp (validated the same way from multipart and
JSON), the answer, and the error body; the OpenAPI document is built from these."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, StrictInt, StrictStr, model_validator

MAX_PROMPT_CHARS = 1000
MAX_STEPS = {"consistency": 20, "ode": 1000}  # network calls per request
ODE_DEFAULT_STEPS = 100  # Euler steps of the teacher ODE when none are asked (it needs many)
MAX_NUM_GRASPS = 64
SEED_LIMIT = 2**63  # seeds are 0 <= seed < 2^63: they fit a signed 64-bit integer in any client

Sampler = Literal["consistency", "ode"]
# In the OpenAPI document: at least one non-whitespace character (the check is made after
# trimming, which JSON Schema cannot say; the length bound is on the trimmed text).
PROMPT_SCHEMA = {"minLength": 1, "maxLength": MAX_PROMPT_CHARS, "pattern": r"\S"}


def _whole_float(v: object) -> object:
    """JSON Schema's ``integer`` is any number whose fraction is zero (``3.0`` is one): such a
    float becomes its int; ``3.5`` stays a float, which StrictInt refuses (a 422)."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


# What the OpenAPI document calls an integer: 3 and 3.0 yes; 3.5, "3" and true no (strict).
Whole = Annotated[StrictInt, BeforeValidator(_whole_float)]


def _steps_by_sampler(schema: dict) -> None:
    """In the OpenAPI view: the bound on ``steps`` depends on the sampler (20 for consistency,
    the default; 1000 for ode), said with JSON Schema's if/then/else so that clients and
    fuzzers generated from the document know it (``_check`` enforces it)."""
    schema["if"] = {"properties": {"sampler": {"const": "ode"}}, "required": ["sampler"]}
    schema["then"] = {"properties": {"steps": {"maximum": MAX_STEPS["ode"]}}}
    schema["else"] = {"properties": {"steps": {"maximum": MAX_STEPS["consistency"]}}}


class GraspFields(BaseModel):
    """The fields beside the image. Strict types, as JSON Schema reads them: an integer field
    takes 3 or 3.0, never 3.5, "3" or true (multipart fields are parsed first, see ``bodies``)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=_steps_by_sampler)

    prompt: StrictStr = Field(description="What to grasp, 1-1000 characters after trimming whitespace",
                              examples=["grasp the red mug by its handle"], json_schema_extra=PROMPT_SCHEMA)
    steps: Whole | None = Field(None, ge=1, le=MAX_STEPS["ode"], description="Network calls: 1-20 for consistency (default 3), 1-1000 for ode (default 100)")
    num_grasps: Whole = Field(1, ge=1, le=MAX_NUM_GRASPS, description="How many merged grasps to return, best first")
    seed: Whole | None = Field(None, ge=0, lt=SEED_LIMIT, description="Noise seed; drawn and returned when absent")
    sampler: Sampler = Field("consistency", description="consistency (Algorithm 1) or ode (the teacher, for comparison)")

    @model_validator(mode="after")
    def _check(self) -> "GraspFields":
        self.prompt = self.prompt.strip()
        try:
            self.prompt.encode("utf-8")  # JSON may carry lone surrogates ("\ud800"); the tokenizer cannot
        except UnicodeEncodeError:
            raise ValueError("prompt is not valid Unicode text (it holds a lone surrogate); send UTF-8 text") from None
        if not 1 <= len(self.prompt) <= MAX_PROMPT_CHARS:
            raise ValueError(f"prompt must be 1-{MAX_PROMPT_CHARS} characters after trimming whitespace; "
                             f"it has {len(self.prompt)}")
        top = MAX_STEPS[self.sampler]
        if self.steps is not None and not 1 <= self.steps <= top:
            raise ValueError(f"steps must be 1-{top} for sampler={self.sampler}; got {self.steps}")
        return self


class GraspJSON(GraspFields):
    """POST /grasp as ``application/json``."""

    image: StrictStr = Field(description="The image file's bytes in base64 (a data: URL prefix is allowed)",
                             json_schema_extra={"format": "byte", "contentEncoding": "base64"})


def _multipart_schema(schema: dict) -> None:
    """A form field is there or not; it cannot be null (only the OpenAPI view needs this)."""
    for prop in schema.get("properties", {}).values():
        if prop.get("default", 0) is None:
            del prop["default"]
    _steps_by_sampler(schema)


class GraspMultipart(BaseModel):
    """POST /grasp as ``multipart/form-data`` (OpenAPI only; parsed by ``bodies``)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra=_multipart_schema)  # unknown parts are a 422

    image: bytes = Field(description="The image file (JPEG, PNG, WebP, BMP or GIF)", json_schema_extra={"format": "binary"})
    prompt: str = Field(json_schema_extra=PROMPT_SCHEMA)
    steps: int = Field(None, ge=1, le=MAX_STEPS["ode"], description="1-20 for consistency (default 3), 1-1000 for ode (default 100)")  # type: ignore[assignment]
    num_grasps: int = Field(1, ge=1, le=MAX_NUM_GRASPS)
    seed: int = Field(None, ge=0, lt=SEED_LIMIT, description="drawn and returned when absent")  # type: ignore[assignment]
    sampler: Sampler = "consistency"


class GraspOut(BaseModel):
    x: float = Field(description="centre, pixels of the original image, x right")
    y: float = Field(description="centre, y down")
    width: float = Field(description="gripper opening, along the angle direction")
    height: float = Field(description="jaw size, perpendicular to it")
    angle: float = Field(description="degrees counter-clockwise on screen from +x, in (-90, 90]")
    corners: list[list[float]] = Field(description="4 [x, y] corners; 0->1 runs along the width")
    score: float = Field(ge=0.0, le=1.0, description="share of the sampled hypotheses that agree with this grasp")


class ImageSize(BaseModel):
    width: int
    height: int


class ModelInfo(BaseModel):
    name: str
    version: str
    precision: Literal["float32", "int8"] = Field(description="the precision of the encoder graphs served (LLGD_PRECISION)")


class Timing(BaseModel):
    decode: float
    preprocess: float
    encode: float
    denoise: float
    total: float


class GraspAnswer(BaseModel):
    found: bool = Field(description="presence >= LLGD_MIN_PRESENCE; when false, grasps is empty")
    presence: float = Field(ge=0.0, le=1.0, description="probability that the prompt's target is in the image")
    grasps: list[GraspOut]
    image: ImageSize
    prompt: str = Field(description="the prompt as used (trimmed)")
    truncated: bool = Field(description="the prompt had more tokens than the model reads and was cut")
    steps: int
    sampler: Sampler
    seed: int
    model: ModelInfo
    timing_ms: Timing


class ErrorDetail(BaseModel):
    code: Literal["invalid_image", "unauthorized", "not_found", "method_not_allowed", "request_timeout", "image_too_large",
                  "payload_too_large", "unsupported_media_type", "invalid_field", "internal", "overloaded", "not_ready"]
    message: str = Field(description="what went wrong and what to change")
    request_id: str


class ErrorBody(BaseModel):
    error: ErrorDetail


class Health(BaseModel):
    status: Literal["ok"]


class Ready(BaseModel):
    status: Literal["ready"]
    model: ModelInfo
