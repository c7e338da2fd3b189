"""The service's settings: one validated object read from ``LLGD_*`` environment variables.

A wrong value stops the start: ``load_settings`` turns pydantic's error into one line that
names the variable, what it got and what it takes (``python -m service`` prints it and
exits 2).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, ValidationError, field_validator, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from core.merge import DEFAULT_HYPOTHESES

ENV_PREFIX = "LLGD_"
MIB = 1024 * 1024


class SettingsError(Exception):
    """A setting that cannot be used; the message names the environment variable."""


def available_cores() -> int:
    """Cores this process may run on (the affinity mask, which containers and taskset narrow)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # not on Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=ENV_PREFIX, case_sensitive=False, extra="ignore", frozen=True)

    bundle_dir: Path = Path("bundles/default")  # what `make bundle` writes
    host: str = Field("127.0.0.1", min_length=1)
    port: int = Field(8000, ge=1, le=65535)
    max_upload_bytes: int = Field(10 * MIB, ge=1024)
    max_pixels: int = Field(25_000_000, ge=1)
    threads: int = Field(0, ge=0, le=256)  # ONNX Runtime intra-op threads per session; 0 = auto
    max_concurrency: int = Field(2, ge=1, le=256)  # requests computing at once
    max_queue: int = Field(16, ge=0, le=100_000)  # requests waiting for a computing slot
    api_key: SecretStr | None = None
    hypotheses: int = Field(DEFAULT_HYPOTHESES, ge=1, le=1024)  # noise draws per request, denoised in one batch
    # Prompts whose text-encoder output is kept (LRU); 0 = off. An entry is 1.5 KB per token
    # (at most 40 tokens: 61 KB), so 1024 entries stay under 63 MB.
    text_cache_size: int = Field(1024, ge=0, le=1_000_000)
    # Presence is a calibrated probability from the encoder's head; 0.5 is the decision
    # threshold it was trained with (binary cross-entropy), so it is the default here.
    min_presence: float = Field(0.5, ge=0.0, le=1.0)
    default_steps: int = Field(3, ge=1, le=20)
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL"] = "INFO"
    # On SIGTERM: seconds /readyz answers 503 while requests are still served, so a load
    # balancer stops sending before the listener closes; then in-flight requests finish
    # within grace_seconds.
    drain_seconds: float = Field(1.0, ge=0.0, le=300.0)
    grace_seconds: float = Field(30.0, gt=0.0, le=3600.0)
    # The precision served (core/precision.py): auto = int8 where the CPU has VNNI or AMX and
    # the bundle's start-up check passes, float32 everywhere else; never chosen by a timing.
    precision: Literal["auto", "float32", "int8"] = "auto"
    # cuda: ONNX Runtime's CUDA provider (the serve-gpu extra), float32; refused at start where absent
    device: Literal["cpu", "cuda"] = "cpu"
    # Slow and idle clients (service/server.py): a request's headers and body must all have
    # arrived within read_timeout seconds of its first byte (a deadline, not an idle timer,
    # which a trickle of a byte a second would keep alive), else 408 or closed; a connection
    # with no request under way is closed after idle_timeout seconds of silence.
    read_timeout: float = Field(30.0, gt=0.0, le=3600.0)
    idle_timeout: float = Field(5.0, gt=0.0, le=3600.0)

    @field_validator("precision", "device", mode="before")
    @classmethod
    def _lower(cls, v: object) -> object:
        return v.lower() if isinstance(v, str) else v

    @model_validator(mode="after")
    def _cuda_is_float32(self) -> "Settings":
        if self.device == "cuda" and self.precision == "int8":
            raise ValueError("LLGD_PRECISION=int8 with LLGD_DEVICE=cuda: CUDA serves the float32 graphs; set LLGD_PRECISION=auto or float32")
        return self

    @field_validator("log_level", mode="before")
    @classmethod
    def _upper(cls, v: object) -> object:
        return v.upper() if isinstance(v, str) else v

    @field_validator("api_key", mode="before")
    @classmethod
    def _no_empty_key(cls, v: object) -> object:
        # An empty LLGD_API_KEY would be a key nobody can send (or everyone can guess):
        # treat it as unset only when it is absent, refuse it when present but blank.
        if isinstance(v, str) and not v.strip():
            raise ValueError("is empty; unset it to run without a key, or give a non-empty key")
        return v

    @property
    def onnx_threads(self) -> int:
        """Intra-op threads for each ONNX Runtime session: with ``threads = 0``, the cores
        shared out among the requests that may compute at once, so that
        ``max_concurrency * threads <= cores`` and no core is oversubscribed."""
        return self.threads or max(1, available_cores() // self.max_concurrency)


def _describe(error: ValidationError) -> str:
    parts = []
    for e in error.errors():
        if not e["loc"]:  # a rule across settings: its message names the variables
            parts.append(str(e["msg"]).removeprefix("Value error, "))
            continue
        field = str(e["loc"][0])
        got = e.get("input")
        shown = "(hidden)" if field == "api_key" else repr(got)
        parts.append(f"{ENV_PREFIX}{field.upper()}={shown}: {e['msg']}")
    return "; ".join(parts)


# llgd-client's own variables (docs/client.md), which a shell may export for both: not
# settings of the service, not typos either. (LLGD_API_KEY is both a setting and the client's.)
CLIENT_VARIABLES = frozenset({"LLGD_URL"})


def unknown_variables() -> list[str]:
    """``LLGD_*`` variables that are no setting (a typo such as LLGD_MAX_CONCURENCY); the
    start warns about them rather than failing, since other tools may share the prefix."""
    known = {ENV_PREFIX + name.upper() for name in Settings.model_fields} | CLIENT_VARIABLES
    return sorted(n for n in os.environ if n.upper().startswith(ENV_PREFIX) and n.upper() not in known)


def load_settings(**overrides: object) -> Settings:
    """Settings from the environment (``overrides`` win), or ``SettingsError`` naming the bad one."""
    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as exc:
        raise SettingsError("invalid setting: " + _describe(exc)) from None
