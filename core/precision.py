"""Which precision a bundle is served in: a rule on the serving CPU's flags, never a timing.

A bundle exported with ``--quantize int8`` carries both precisions of the two encoder
graphs (docs/export.md). Whether int8 pays, and how close it stays to float32, depends on
ONNX Runtime's int8 kernels on the CPU that runs it: with VNNI (AVX-512 VNNI or AVX-VNNI)
or AMX they sum uint8 x int8 products in 32 bits; on AVX2 alone they go through 16-bit
sums (``vpmaddubsw``), and int8 lost points of success there (2.9 for an earlier model,
docs/export.md has the default model's) against ~0.2 with VNNI. So ``auto`` serves int8 only where those kernels exist,
and only after the bundle's own start-up check agrees (``INT8_CHECK_TOLERANCE``). The rule
takes the flags as input, so every branch is tested on any machine; export and service
read it from here (the export's int8 verdict is fatal only where this rule would serve it).
"""

from __future__ import annotations

import platform
from dataclasses import dataclass
from pathlib import Path

PRECISIONS = ("float32", "int8")
REQUESTS = ("auto", *PRECISIONS)
DEVICES = ("cpu", "cuda")
X86 = frozenset({"x86_64", "amd64", "x64"})
# /proc/cpuinfo names of the instruction sets with exact uint8 x int8 dot products
INT8_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})
# Largest deviation of int8's encoder outputs from the shipped float32 ones on the bundle's
# check inputs, relative to each output's scale (max |a - b| / (1 + max |b|)). A fixed number
# of this code, written into the manifest by the export: never measured at a build. The
# default model's int8 deviates by 0.15 (the condition; 0.11 what the networks read of it)
# on an AVX2-only EPYC (docs/export.md), where int8 loses points; with VNNI/AMX kernels
# less is expected (not measured: no such CPU was at hand). The check is there to catch an int8
# that is broken on the serving machine (a kernel, a runtime, a mismatched file): off by O(1).
INT8_CHECK_TOLERANCE = 0.25


def cpu_flags(cpuinfo: Path = Path("/proc/cpuinfo")) -> frozenset[str]:
    """The first processor's flags (Linux); empty where they cannot be read (then unknown)."""
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if sep and key.strip() in ("flags", "Features"):
            return frozenset(value.split())
    return frozenset()


def machine() -> str:
    return platform.machine().lower()


def int8_kernels(flags: frozenset[str] | set[str], arch: str) -> bool:
    """Whether ONNX Runtime's int8 kernels are exact here: x86 with VNNI or AMX."""
    return arch.lower() in X86 and bool(INT8_FLAGS & set(flags))


def instruction_set(flags: frozenset[str] | set[str], arch: str) -> str:
    """The widest SIMD set that matters to these kernels, for reports and logs."""
    if arch.lower() not in X86:
        return arch or "unknown"
    for name in ("amx_int8", "avx512_vnni", "avx_vnni", "avx512f", "avx2", "avx"):
        if name in flags:
            return name
    return "x86 (no AVX)" if flags else "x86 (flags unknown)"


@dataclass(frozen=True)
class Choice:
    precision: str  # "float32" or "int8"
    check: bool  # run the bundle's start-up int8 check before serving int8
    reason: str  # one sentence for the start-up log


def choose(requested: str, device: str, flags: frozenset[str] | set[str], arch: str, has_int8: bool) -> Choice:
    """The precision to serve. ``requested``: LLGD_PRECISION (auto, float32, int8);
    ``has_int8``: the bundle carries int8 graphs. ValueError for a request that cannot be
    served (int8 from a float32-only bundle, int8 on CUDA)."""
    if requested not in REQUESTS:
        raise ValueError(f"precision {requested!r}: choose one of {', '.join(REQUESTS)}")
    if device not in DEVICES:
        raise ValueError(f"device {device!r}: choose one of {', '.join(DEVICES)}")
    if device == "cuda":
        if requested == "int8":
            raise ValueError("int8 is served on CPUs only; on CUDA the bundle is served in float32 (LLGD_PRECISION=auto or float32)")
        return Choice("float32", False, "CUDA serves the float32 graphs")
    if requested == "float32":
        return Choice("float32", False, "LLGD_PRECISION=float32")
    if requested == "int8":
        if not has_int8:
            raise ValueError("LLGD_PRECISION=int8, but this bundle has no int8 graphs; export it with --quantize int8 (make bundle does)")
        return Choice("int8", False, "LLGD_PRECISION=int8 (no start-up check: asked for)")
    if not has_int8:
        return Choice("float32", False, "auto: the bundle has no int8 graphs")
    kind = instruction_set(flags, arch)
    if not int8_kernels(flags, arch):
        return Choice("float32", False, f"auto: this CPU ({kind}) has no VNNI or AMX, where int8 loses accuracy and does not pay")
    return Choice("int8", True, f"auto: this CPU has {kind}")
