"""Memory checks before large allocations: refuse work this machine cannot hold, with the
number and the limit, instead of a MemoryError (or a driver's "cannot map the buffer")
minutes in.

Entry points: `available_bytes()` (the kernel's MemAvailable), `require(nbytes, what)`.
The per-person costs the callers estimate with are in their modules (`crowd.scene.people`,
`crowd.sizing.anthropometry`, `crowd.gpu.passes`).
"""

from __future__ import annotations

import os

from .errors import CrowdError


def available_bytes() -> int:
    """Bytes the kernel says can be allocated without swapping (MemAvailable), or the free
    physical pages where /proc/meminfo is not there."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def require(nbytes: int, what: str, hint: str = "") -> None:
    """Raise CrowdError when `what` (a phrase: "4,000,000 people") needs more than this
    machine has available."""
    have = available_bytes()
    if nbytes > have:
        raise CrowdError(f"{what} need about {nbytes / 1e9:.1f} GB of memory; this machine has "
                         f"{have / 1e9:.1f} GB available" + (f" ({hint})" if hint else ""))
