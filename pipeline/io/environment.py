"""What machine and libraries a stage ran on: recorded in every cache entry's ``manifest.json``, never hashed.

Floating-point results depend on more than a stage's inputs and settings: OpenCV, NumPy and oneDNN pick their
kernels by the CPU's instruction sets (AVX2, AVX-512, AVX512-BF16, AMX), and a library release can change a
kernel or, as PyAV does, the version string it writes into every file. The same commit on another CPU or
with other library versions gives results that differ in their last bits, which a long optimisation (training,
adaptation) can grow into visibly different figures. The cache key deliberately leaves this out (a key is what
the user asked for, DVC-style); ``environment()`` is written beside it so that a figure can be traced to the
machine that made it and two runs that disagree can be told apart.
"""
from __future__ import annotations

import copy
import functools
import os
import platform
import sys
from importlib import metadata

#: the distributions whose versions can change a stage's numbers or bytes (as pip names them).
PACKAGES = ("torch", "numpy", "opencv-python-headless", "av", "scikit-image", "pyelas")
#: the CPU flags (as /proc/cpuinfo spells them) that choose the numeric kernels.
CPU_FLAGS = ("avx2", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16")


def package_versions(names=PACKAGES) -> dict[str, str | None]:
    """``{distribution: version}`` of the installed ``names``; None for one that is not installed."""
    out = {}
    for name in names:
        try:
            out[name] = metadata.version(name)
        except Exception:  # not installed (PackageNotFoundError), or broken metadata: unknown, never fatal
            out[name] = None
    return out


def parse_cpuinfo(text: str) -> tuple[str | None, list[str]]:
    """The first processor's model name and which of ``CPU_FLAGS`` it has, from ``/proc/cpuinfo`` text."""
    model, flags = None, set()
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip()
        if key == "model name" and model is None:
            model = value.strip() or None
        elif key == "flags" and not flags:
            flags = set(value.split())
    return model, [f for f in CPU_FLAGS if f in flags]


@functools.lru_cache(maxsize=1)
def cpu() -> dict:
    """``{"model", "flags", "cores"}`` of this machine's CPU (model from /proc/cpuinfo where there is one,
    else ``platform.processor()``; flags: the ones of ``CPU_FLAGS`` it has, [] where unknown)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            model, flags = parse_cpuinfo(fh.read())
    except OSError:
        model, flags = None, []
    return {"model": model or platform.processor() or platform.machine(), "flags": flags,
            "cores": os.cpu_count()}


def cpu_label() -> str:
    """One line for tables: the CPU model and its bf16 kind, e.g. ``"AMD EPYC, AVX512-BF16"``."""
    c = cpu()
    kind = "AMX" if "amx_bf16" in c["flags"] else "AVX512-BF16" if "avx512_bf16" in c["flags"] else None
    return c["model"] if kind is None else f"{c['model']}, {kind}"


@functools.lru_cache(maxsize=1)
def _environment() -> dict:
    try:
        return {"python": platform.python_version(), "implementation": sys.implementation.name,
                "os": f"{platform.system()} {platform.release()}", "machine": platform.machine(),
                "cpu": cpu(), "packages": package_versions()}
    except Exception as e:  # a record, never a reason to lose the work it is written after
        return {"error": f"{type(e).__name__}: {e}"}


def environment() -> dict:
    """What a manifest records of the machine: Python, the ``PACKAGES`` versions, the OS and the CPU (a copy:
    computed once per process, never raises)."""
    return copy.deepcopy(_environment())


__all__ = ["environment", "cpu", "cpu_label", "package_versions", "parse_cpuinfo", "PACKAGES", "CPU_FLAGS"]
