"""The model bundle's manifest: the one schema that export writes and the service reads.

A bundle is a folder with ``manifest.json`` and the files it lists (ONNX graphs, the
tokenizer), each with its sha256. ``load_manifest`` refuses a bundle from a newer or an
older format, a file that is missing, or one whose bytes do not match their hash, naming
the file.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, field_validator

from .encoding import GRASP_VECTOR_SIZE, GraspEncoding
from .schedule import NoiseSchedule

# 4: one bundle holds both precisions: ``int8`` names the int8 files of the text and
#    encoder graphs and the start-up check (fixed inputs with their float32 outputs, and the
#    tolerance); measurements (parity, timings, int8 success) left the manifest for the
#    export's report beside the bundle, so two exports of a checkpoint are the same bytes.
# 3: ``encoder`` also gives what each network reads of the condition
#    (``consistency_condition``, ``score_condition``), computed once per condition, and
#    ``consistency`` and ``score`` take those and ``t`` with R = 1 row or the batch of
#    ``x_t``, so the K hypotheses of a request share one row.
# 2: the text encoder is its own graph (``text``: tokens -> token features) and ``encoder``
#    takes those features, so a service can cache them per prompt; 1 had one encoder graph
#    from tokens. Older formats are refused with the command that rebuilds the bundle.
FORMAT_VERSION = 4
OLDEST_FORMAT_VERSION = 3  # a format-3 bundle is float32 only, its graphs the same
MANIFEST = "manifest.json"


class BundleError(Exception):
    """A bundle that cannot be served: missing, altered, or from a newer format."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Preprocess(_Strict):
    input_size: int = Field(gt=0)
    resize: str = Field(pattern="^(letterbox|resize)$")
    pad_value: int = Field(ge=0, le=255)
    mean: tuple[float, float, float]
    std: tuple[float, float, float]
    channel_order: str = "RGB"


class Text(_Strict):
    tokenizer: str = "tokenizer.json"
    max_tokens: int = Field(gt=2)
    encoder: str  # which frozen text encoder the graph embeds
    # the encoder's kind (model/towers.py), token feature width and the special tokens its
    # tokenizer adds; a bundle from before these fields was MiniLM's
    kind: str = "minilm"
    dim: int = Field(default=384, gt=0)
    special_tokens: dict[str, dict[str, Any] | None] | None = None


class ImageEncoder(_Strict):
    """What encoder.onnx embeds of the image side: one of our own encoders trained from
    scratch (``cnn``, ``vit``), or a pretrained tower (``clip``, ``hf``) named by its
    identity (kind, folder name, sha256 of its weights), with its token width, resolution
    and patch, and its own mean and std, which the graph applies after ``Preprocess``'s (so
    that the service's preprocessing is one for every encoder). A bundle from before this
    field has none."""

    kind: str
    name: str | None = None
    dim: int | None = None
    resolution: int | None = None
    patch: int | None = None
    mean: tuple[float, float, float] | None = None
    std: tuple[float, float, float] | None = None


class Encoding(_Strict):
    name: str
    size: int = GRASP_VECTOR_SIZE
    log_size_mean: float
    log_size_std: float
    min_size: float

    def build(self) -> GraspEncoding:
        return GraspEncoding(log_size_mean=self.log_size_mean, log_size_std=self.log_size_std, min_size=self.min_size, name=self.name)


class Schedule(_Strict):
    type: str
    T: float
    eps: float
    beta_min: float
    beta_max: float
    sigma_data: float

    def build(self) -> NoiseSchedule:
        return NoiseSchedule.from_dict(self.model_dump())


class Graph(_Strict):
    file: str
    inputs: list[str]
    outputs: list[str]


class Check(_Strict):
    """The start-up check of int8 against float32: ``file`` (an .npz) holds encoder inputs
    (``image``, ``input_ids``, ``attention_mask``) of a few fixed samples and the float32
    graphs' ``outputs`` for them; int8 passes where every output deviates by at most
    ``tolerance`` relative to its scale (max |int8 - float32| / (1 + max |float32|))."""

    file: str
    outputs: list[str]
    tolerance: float = Field(gt=0)


class Int8(_Strict):
    """The int8 variant: graph name -> file for the graphs it replaces (text, encoder)."""

    graphs: dict[str, str]
    method: dict[str, str]  # how each file was quantized
    check: Check


class Manifest(_Strict):
    format_version: int
    name: str
    version: str
    preprocess: Preprocess
    text: Text
    image_encoder: ImageEncoder | None = None
    encoding: Encoding
    schedule: Schedule
    time_points: dict[int, list[float]]  # step count -> network-call times, T first
    opset: int
    graphs: dict[str, Graph]  # "text" (format >= 2), "encoder", "consistency", "score"
    condition_size: int
    files: dict[str, str]  # file name -> sha256
    training: dict[str, Any] = {}
    evaluation: dict[str, Any] = {}
    int8: Int8 | None = None  # format 4: the int8 graphs, when exported with --quantize int8
    parity: dict[str, Any] = {}  # format 3 only; format 4 keeps measurements in the export's report

    @field_validator("time_points")
    @classmethod
    def _first_is_T(cls, v: dict[int, list[float]]) -> dict[int, list[float]]:
        for steps, points in v.items():
            if len(points) != steps:
                raise ValueError(f"time_points[{steps}] has {len(points)} points")
        return v

    def public(self) -> dict[str, Any]:
        """What a client may see (GET /v1/model): everything but the file hashes."""
        return self.model_dump(exclude={"files"})


def sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_manifest(folder: Path, manifest: Manifest) -> Path:
    path = Path(folder) / MANIFEST
    path.write_text(json.dumps(manifest.model_dump(mode="json"), indent=2) + "\n")
    return path


def load_manifest(folder: str | Path, verify: bool = True) -> Manifest:
    """The bundle's manifest, checked: format version, then every file against its hash."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not path.is_file():
        raise BundleError(f"no {MANIFEST} in {folder}: is this a model bundle? (build one with `make bundle`)")
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"{path} is not valid JSON: {exc}") from exc
    version = raw.get("format_version") if isinstance(raw, dict) else None
    if not isinstance(version, int):
        raise BundleError(f"{path} has no integer format_version")
    if version > FORMAT_VERSION:
        raise BundleError(
            f"{path} is bundle format {version}, newer than this software reads ({FORMAT_VERSION}); "
            "upgrade llgd or export the bundle with this version"
        )
    if version < OLDEST_FORMAT_VERSION:
        raise BundleError(
            f"{path} is bundle format {version}, older than this software reads ({OLDEST_FORMAT_VERSION}-{FORMAT_VERSION}); "
            "export it again: make bundle (or python -m export --checkpoint ... --out ...)"
        )
    try:
        manifest = Manifest.model_validate(raw)
    except ValueError as exc:
        raise BundleError(f"{path} does not match the manifest schema: {exc}") from exc
    if verify:
        for name, digest in manifest.files.items():
            file = folder / name
            if not file.is_file():
                raise BundleError(f"bundle file {name} is missing from {folder}")
            actual = sha256_of(file)
            if actual != digest:
                raise BundleError(f"bundle file {name} does not match its sha256 in {MANIFEST} (altered or truncated): expected {digest[:12]}..., got {actual[:12]}...")
    return manifest
