"""Give back to the OS what building a MuJoCo env leaves behind (stepping needs none of it).

Measured on a one-task actor (reach-v3, BENCHMARKS.md): building its env, goal variations
included, left ~100 MB resident of which ~70 MB is not the env:

- MuJoCo keeps the *last model it loaded from XML* (the compiler's whole ``mjCModel``: meshes
  with their bounding-volume hierarchies, decoded PNG textures; ~45 MB for a Sawyer env) so that
  ``mj_saveLastXML`` can write it back, until the next load. ``mj_freeLastXML`` (public C API,
  not wrapped by the Python bindings) frees it; mintrl never saves XML.
- glibc keeps the freed heap of the compiler's temporaries and of the goal-generation env mapped;
  ``malloc_trim(0)`` returns the free pages.

:func:`release_build_memory` does both; it is a no-op where either library is not found.
"""

from __future__ import annotations

import ctypes
import glob
import os
from functools import cache
from typing import Any

from mintrl import heap


@cache
def _libmujoco() -> Any:
    try:
        import mujoco
    except ImportError:
        return None
    here = os.path.dirname(mujoco.__file__)
    for path in sorted(glob.glob(os.path.join(here, "libmujoco.so*"))
                       + glob.glob(os.path.join(here, "libmujoco*.dylib"))):
        try:  # the library the bindings already loaded: dlopen returns that same handle
            lib = ctypes.CDLL(path)
            lib.mj_freeLastXML.restype = None
            lib.mj_freeLastXML.argtypes = []
            return lib
        except (OSError, AttributeError):
            continue
    return None


def release_build_memory() -> None:
    """Free MuJoCo's copy of the last XML model and trim the C heap (a few ms)."""
    mj = _libmujoco()
    if mj is not None:
        mj.mj_freeLastXML()
    heap.trim()
