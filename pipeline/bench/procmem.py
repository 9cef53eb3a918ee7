"""This process's memory, for the benchmarks: ``/proc/self/status`` fields and a resettable peak (Linux)."""
from __future__ import annotations

import resource
from pathlib import Path


def vm_mb(key: str) -> float:
    """A ``/proc/self/status`` memory field (``VmRSS``, ``VmHWM``, ...) in MiB (0 where unavailable)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def reset_peak() -> bool:
    """Reset the peak (``VmHWM``) to the current resident size (Linux >= 4.0); False where unavailable."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_mb(since_reset: bool) -> float:
    """The peak resident size in MiB: ``VmHWM`` (since ``reset_peak`` when it returned True), else ``ru_maxrss``."""
    return vm_mb("VmHWM") if since_reset else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
