"""Give freed heap memory back to the operating system after large requests.

glibc keeps freed small-block arenas (and the top of the main heap) mapped for reuse, so a
process that once parsed and encoded a 500k-point cloud keeps its peak resident size long after.
``malloc_trim(0)`` returns those pages (docs/results.md, "Memory"). Elsewhere than
glibc (musl, macOS) it does nothing.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging

log = logging.getLogger("surfr.memory")


def _load_malloc_trim():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_MALLOC_TRIM = _load_malloc_trim()


def release_memory() -> bool:
    """Ask glibc to return free heap pages to the system; True when it released some."""
    return bool(_MALLOC_TRIM(0)) if _MALLOC_TRIM is not None else False


def collect_cycles() -> None:
    """Free what reference cycles hold now: a ``trimesh.Trimesh`` refers to itself through its
    caches, so the arrays of a multi-million-face mesh made for one step would otherwise wait
    for the cyclic collector, and a scene's steps would pile them up."""
    gc.collect()


def peak_memory_mib() -> float:
    """This process's peak resident memory (MiB): the kernel's VmHWM where there is one (not
    ``ru_maxrss``, which on Linux keeps the peak of the process that started this one from
    before its exec), else ``ru_maxrss``."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
