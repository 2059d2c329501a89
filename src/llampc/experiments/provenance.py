"""Provenance of results: what shapes the numbers of a race beyond llampc's own code.

A closed-loop race is sensitive to the last bit of floating-point arithmetic (the NMPC's QP
iterates, the bank's float32 argmin): the same code on another CPU or with another patch release
of numpy, CasADi or OSQP gives other numbers at the level of floating-point noise, amplified by
the closed loop (``tests/experiments/test_committed_results.py`` measures how much). The
:func:`fingerprint` names every such ingredient, so a reader can tell whether a rerun should be
bit-identical (same fingerprint) or only statistically equal (another one).
"""

from __future__ import annotations

import platform
import sys
from importlib import metadata

FINGERPRINT_PACKAGES = ("numpy", "scipy", "casadi", "osqp")
"""Libraries whose arithmetic enters the race results (the MPC, the planner's QP, the plant)."""


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _cpu() -> tuple[str, list[str]]:
    """CPU model name and its flags (Linux ``/proc/cpuinfo``; empty elsewhere)."""
    try:
        with open("/proc/cpuinfo") as f:
            text = f.read()
    except OSError:
        return platform.processor(), []
    model, flags = "", []
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name" and not model:
            model = value.strip()
        elif key.strip() == "flags" and not flags:
            flags = value.split()
    return model, flags


def isa_level(flags) -> str:
    """The x86-64 micro-architecture level the bank kernel's clones dispatch to for ``flags``:
    ``x86-64-v4`` (AVX-512), ``x86-64-v3`` (AVX2 + FMA) or ``baseline``."""
    f = set(flags)
    if {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"} <= f:
        return "x86-64-v4"
    if {"avx2", "fma", "bmi2"} <= f:
        return "x86-64-v3"
    return "baseline"


def fingerprint() -> dict:
    """Everything outside llampc's own code that shapes the numbers of a race: Python, the
    versions of :data:`FINGERPRINT_PACKAGES`, the machine, the CPU model and the ISA level its
    bank kernel runs, and how that kernel was built (OpenMP, clones, fast math, compiler)."""
    from ..adaptation.kernels import c_available, c_build_info

    model, flags = _cpu()
    return {
        "python": sys.version.split()[0],
        "packages": {p: _version(p) for p in FINGERPRINT_PACKAGES},
        "machine": platform.machine(),
        "cpu": model,
        "isa": isa_level(flags) if platform.machine() in ("x86_64", "AMD64") else platform.machine(),
        "bank_kernel": {"compiled": bool(c_available()), **c_build_info()},
    }
