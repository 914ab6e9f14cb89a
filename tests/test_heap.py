"""mintrl.heap: the learner keeps freed memory in its C heap (an actor gives it back with
``heap.trim``, tested in test_envs through ``release_build_memory``)."""

import subprocess
import sys
from pathlib import Path

import pytest

from mintrl import heap

ROOT = Path(__file__).resolve().parents[1]
PROBE = """
import sys
from bench.common import rss_mb
from mintrl import heap

if sys.argv[1] == "keep":
    assert heap.keep_freed()
before = rss_mb()["rss_mb"]
block = bytearray(96 << 20)  # malloc'd and zeroed: every page touched
del block
print(rss_mb()["rss_mb"] - before)
"""


def _kept_mb(mode):
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                         check=True, timeout=60, cwd=ROOT)
    return float(out.stdout)


@pytest.mark.skipif(heap.libc() is None, reason="not glibc")
def test_keep_freed_keeps_a_freed_block_and_the_default_gives_it_back():
    assert _kept_mb("keep") > 80  # 96 MiB freed, still resident: the next update reuses it
    assert _kept_mb("default") < 16  # glibc's default: mapped for itself, unmapped on free
