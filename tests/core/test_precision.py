"""The precision rule (core.precision) on every branch, from CPU flags given as input."""

from __future__ import annotations

import pytest

from core.precision import choose, cpu_flags, instruction_set, int8_kernels

AVX2 = {"sse4_2", "avx", "avx2", "fma"}
AVX512 = AVX2 | {"avx512f", "avx512bw"}
VNNI = AVX512 | {"avx512_vnni"}
AVX_VNNI = AVX2 | {"avx_vnni"}  # Alder Lake and later without AVX-512
AMX = VNNI | {"amx_tile", "amx_int8", "amx_bf16"}
ARM = {"fp", "asimd", "asimddp", "i8mm"}


@pytest.mark.parametrize("flags,arch,expected", [
    (AVX2, "x86_64", False), (AVX512, "x86_64", False), (set(), "x86_64", False),
    (VNNI, "x86_64", True), (AVX_VNNI, "x86_64", True), (AMX, "x86_64", True), (AMX, "AMD64", True),
    (ARM, "aarch64", False), (VNNI, "aarch64", False),  # flags of another architecture mean nothing here
])
def test_int8_kernels(flags, arch, expected):
    assert int8_kernels(frozenset(flags), arch) is expected


@pytest.mark.parametrize("flags,arch,has_int8,served,check", [
    (AVX2, "x86_64", True, "float32", False),
    (AVX512, "x86_64", True, "float32", False),  # AVX-512 without VNNI
    (set(), "x86_64", True, "float32", False),  # unknown CPU
    (ARM, "aarch64", True, "float32", False),
    (VNNI, "x86_64", True, "int8", True),
    (AVX_VNNI, "x86_64", True, "int8", True),
    (AMX, "x86_64", True, "int8", True),
    (AMX, "x86_64", False, "float32", False),  # a float32-only bundle
])
def test_auto(flags, arch, has_int8, served, check):
    choice = choose("auto", "cpu", frozenset(flags), arch, has_int8)
    assert (choice.precision, choice.check) == (served, check) and choice.reason.startswith("auto")


def test_forced_precisions_and_cuda():
    assert choose("float32", "cpu", frozenset(AMX), "x86_64", True).precision == "float32"
    forced = choose("int8", "cpu", frozenset(AVX2), "x86_64", True)
    assert forced.precision == "int8" and not forced.check
    with pytest.raises(ValueError, match="no int8 graphs"):
        choose("int8", "cpu", frozenset(AMX), "x86_64", False)
    for requested in ("auto", "float32"):
        assert choose(requested, "cuda", frozenset(AMX), "x86_64", True).precision == "float32"
    with pytest.raises(ValueError, match="CUDA"):
        choose("int8", "cuda", frozenset(AMX), "x86_64", True)
    with pytest.raises(ValueError, match="choose one of"):
        choose("bf16", "cpu", frozenset(), "x86_64", True)


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nmodel name\t: Some CPU\nflags\t\t: fpu sse avx2 avx512_vnni\n\nprocessor\t: 1\nflags\t: fpu\n")
    assert cpu_flags(info) == {"fpu", "sse", "avx2", "avx512_vnni"}
    assert cpu_flags(tmp_path / "missing") == frozenset()
    arm = tmp_path / "arm"
    arm.write_text("processor\t: 0\nFeatures\t: fp asimd\n")
    assert cpu_flags(arm) == {"fp", "asimd"}
    assert instruction_set(frozenset(AMX), "x86_64") == "amx_int8" and instruction_set(frozenset(AVX2), "x86_64") == "avx2"
    assert instruction_set(frozenset(ARM), "aarch64") == "aarch64"


def test_this_machine_gets_an_answer():
    """Whatever the CPU running the tests, the rule answers (float32 on the AVX2-only EPYC)."""
    from core.precision import machine

    assert choose("auto", "cpu", cpu_flags(), machine(), True).precision in ("float32", "int8")
