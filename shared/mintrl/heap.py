"""The C heap of a mintrl process: glibc's malloc through ctypes (no-ops where it is not glibc).

- :func:`trim` returns the free pages at the top of the heap to the OS (``malloc_trim(0)``): an
  actor calls it after building its envs (:mod:`mintrl.envs.memory`).
- :func:`keep_freed` does the opposite for the learner: allocations of up to 256 MiB come from
  the heap, and freed memory stays there (no trim below 1 GiB free, 64 MiB padding per grow).
  Each update allocates and frees the same few hundred MB of activations and gradients; with
  glibc's defaults part of that goes back to the OS at every free and is faulted in, zeroed,
  at the next update. Measured on the compiled Mint MT50 update (BENCHMARKS.md, 2026-12-13):
  utilisation 0.75-0.76 with glibc's defaults against 0.78-0.82 with the heap kept. The learner's
  resident memory then stays at its peak (it does anyway, within a few percent).
"""

from __future__ import annotations

import ctypes
from functools import cache
from typing import Any

# mallopt parameters (malloc.h)
M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3


@cache
def libc() -> Any:
    """glibc, with ``malloc_trim`` and ``mallopt`` declared; None where it is not found."""
    try:
        lib = ctypes.CDLL("libc.so.6")
        lib.malloc_trim.restype = ctypes.c_int
        lib.malloc_trim.argtypes = [ctypes.c_size_t]
        lib.mallopt.restype = ctypes.c_int
        lib.mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
        return lib
    except (OSError, AttributeError):  # not glibc
        return None


def trim() -> None:
    """Give the heap's free pages back to the OS."""
    lib = libc()
    if lib is not None:
        lib.malloc_trim(0)


def keep_freed(mmap_threshold: int = 256 << 20, trim_threshold: int = 1 << 30,
               top_pad: int = 64 << 20) -> bool:
    """Keep freed memory in this process's heap (see the module docstring). True when glibc
    took every setting."""
    lib = libc()
    if lib is None:
        return False
    done = [lib.mallopt(M_MMAP_THRESHOLD, mmap_threshold), lib.mallopt(M_TRIM_THRESHOLD,
                                                                          trim_threshold),
            lib.mallopt(M_TOP_PAD, top_pad)]
    return all(r == 1 for r in done)
