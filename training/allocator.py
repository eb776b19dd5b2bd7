"""The memory allocator of the training processes.

A training step allocates and frees tensors of 20–60 MB many times over, and every page the
kernel hands out afresh is faulted in and zeroed again (on this VM ~0.6 ms a MB: a 49 MB output
costs 30 ms more than writing it in place). glibc's defaults give blocks back at once; the
settings the first model trained with (``tune_glibc_malloc``) keep the heap, but glibc still
maps every block above 32 MB on its own and unmaps it when freed. jemalloc (Debian:
``libjemalloc2``; PyTorch's CPU tuning guide recommends the swap) keeps those too. It is chosen
when a process starts, so it reaches the data-parallel processes ``training.train`` spawns
(they inherit the environment), not the process that spawns them.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import functools
import logging
import os

log = logging.getLogger("surfr.train")

_M_TRIM_THRESHOLD, _M_TOP_PAD, _M_MMAP_THRESHOLD = -1, -2, -3  # glibc's mallopt parameters
GLIBC_MALLOC_SETTINGS = {_M_MMAP_THRESHOLD: 32 << 20, _M_TRIM_THRESHOLD: (1 << 31) - 1,
                         _M_TOP_PAD: 1 << 30}
"""The environment settings the first model trained with, ``MALLOC_MMAP_THRESHOLD_=33554432
MALLOC_TRIM_THRESHOLD_=68719476736 MALLOC_TOP_PAD_=1073741824``, as ``mallopt`` takes them (an
int: the trim threshold at 2 GB)."""


def tune_glibc_malloc() -> bool:
    """Apply ``GLIBC_MALLOC_SETTINGS`` to this process (the first model trained with them);
    False where the C library has no ``mallopt`` (not glibc)."""
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    return all(mallopt(parameter, value) == 1 for parameter, value in
               GLIBC_MALLOC_SETTINGS.items())


JEMALLOC_CONF = "dirty_decay_ms:-1,muzzy_decay_ms:-1"
"""Freed pages are never handed back: each step reuses the last one's (a process holds its
peak). jemalloc's default purges them gradually, and with a 30 s decay a step still faulted
650k pages and took 1.9× as long (docs/design.md, *Training*)."""


@functools.cache
def find_jemalloc() -> str | None:
    """The jemalloc library's name as the dynamic linker finds it (``LD_PRELOAD`` takes it),
    or None."""
    return ctypes.util.find_library("jemalloc")


def child_environment(env: dict[str, str] | None = None) -> dict[str, str]:
    """``env`` (default: this process's) with jemalloc preloaded for processes started from it;
    unchanged (and a log line) where the library is missing or something is preloaded already."""
    env = dict(os.environ if env is None else env)
    if env.get("LD_PRELOAD"):
        return env
    library = find_jemalloc()
    if library is None:
        log.info("jemalloc not found (apt-get install libjemalloc2): training processes use "
                 "glibc's malloc, 5-7 percent slower a step")
        return env
    env["LD_PRELOAD"] = library
    env.setdefault("MALLOC_CONF", JEMALLOC_CONF)
    return env


def use_jemalloc_in_children() -> bool:
    """Preload jemalloc into the processes this one starts from now on; True when it does."""
    env = child_environment()
    os.environ.update(env)
    return "jemalloc" in os.environ.get("LD_PRELOAD", "")
