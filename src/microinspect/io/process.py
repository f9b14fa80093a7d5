"""The process's own figures and housekeeping for loops that run inspection after inspection in one process
(``fly``, the soak): its resident memory, descriptors and threads, and handing freed heap memory back.

A long-lived process's RSS otherwise climbs to the allocator's high-water mark: an inspection frees its images,
renders and arrays, but glibc keeps the freed pages mapped.
"""

from __future__ import annotations

import functools
import gc
import os
import threading


def _status_fields() -> dict:
    out = {}
    try:
        with open("/proc/self/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in ("VmRSS", "VmHWM", "Threads"):
                    out[key] = int(value.split()[0])
    except OSError:
        pass
    return out


def release_freed_memory() -> bool:
    """Hand the heap's freed pages back to the system (glibc ``malloc_trim(0)``); False where there is no glibc.

    Without it a long-lived process's RSS climbs to the allocator's high-water mark: an inspection frees its
    images, renders and arrays, but glibc keeps the freed pages mapped (a soak without it went 451 -> 599 MiB in
    six inspections while the memory in use after a trim stayed at 275-282 MiB). A loop that runs inspection after
    inspection calls this between them."""
    trim = _malloc_trim()
    if trim is None:
        return False
    trim(0)
    return True


@functools.cache
def _malloc_trim():
    """glibc's ``malloc_trim``, looked up once (``find_library`` runs a subprocess), or None without glibc."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        trim = ctypes.CDLL(name or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes = [ctypes.c_size_t]
    return trim


def sample_process() -> dict:
    """Resident memory (kB, ``VmRSS`` and its peak ``VmHWM``), open file descriptors and threads (Python's and the
    kernel's count) of this process now, after a garbage collection."""
    gc.collect()
    st = _status_fields()
    try:
        fds = len(os.listdir("/proc/self/fd"))
    except OSError:
        fds = None
    return {"rss_kb": st.get("VmRSS"), "hwm_kb": st.get("VmHWM"), "fds": fds,
            "threads": threading.active_count(), "os_threads": st.get("Threads")}
