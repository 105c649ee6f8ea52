"""How much memory this process may still use: one function for every up-front size check (``soak``'s copies,
``evaluate``'s and ``robustness``'s episodes).

Standard library only, and nothing Unix-only at import (``resource`` is not on Windows): every source is tried
where it exists and skipped where it does not, down to an assumed :data:`FALLBACK_AVAILABLE_BYTES`.
"""

from __future__ import annotations

import os

__all__ = ["CGROUP_FILES", "FALLBACK_AVAILABLE_BYTES", "MEMINFO", "available_memory"]

#: Memory assumed available where the system does not say (neither /proc/meminfo nor os.sysconf answers, e.g.
#: Windows or macOS): 2 GiB, less than any machine the project's CI or a laptop runs on.
FALLBACK_AVAILABLE_BYTES = 2 * 2**30
#: Linux's memory report (its MemAvailable line: what can be allocated without swapping).
MEMINFO = "/proc/meminfo"
#: cgroup (container) memory limit and usage files, v2 then v1, read when present.
CGROUP_FILES = (
    ("/sys/fs/cgroup/memory.max", "/sys/fs/cgroup/memory.current"),
    ("/sys/fs/cgroup/memory/memory.limit_in_bytes", "/sys/fs/cgroup/memory/memory.usage_in_bytes"),
)


def available_memory() -> tuple[int, str]:
    """Bytes of memory available to this process now, and where the number comes from: MEMINFO's
    MemAvailable (Linux), lowered to a cgroup's limit less its usage where one is set; else os.sysconf's
    available pages; else FALLBACK_AVAILABLE_BYTES (assumed)."""
    found = None
    try:
        with open(MEMINFO) as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    found = (int(line.split()[1]) * 1024, f"MemAvailable in {MEMINFO}")  # (kB)
                    break
    except (OSError, ValueError, IndexError):
        pass
    if found is None:
        try:
            found = (os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"), "os.sysconf's available pages")
        except (AttributeError, OSError, ValueError):  # (Windows has no os.sysconf; macOS no SC_AVPHYS_PAGES)
            return FALLBACK_AVAILABLE_BYTES, "assumed: the system does not say (FALLBACK_AVAILABLE_BYTES)"
    for limit_file, usage_file in CGROUP_FILES:
        try:
            with open(limit_file) as lf, open(usage_file) as uf:
                limit, usage = lf.read().strip(), int(uf.read().strip())
        except (OSError, ValueError):
            continue
        if limit.isdigit() and int(limit) - usage < found[0]:  # ("max": no limit)
            found = (max(int(limit) - usage, 0), f"the cgroup's limit less its usage ({limit_file})")
        break
    return found
