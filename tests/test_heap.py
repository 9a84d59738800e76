"""btfcompress.heap: freed row-block-sized buffers leave the process (glibc)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

_PROBE = """
import json, sys
import numpy as np
from pathlib import Path

def rss():
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024

if sys.argv[1] == "on":
    from btfcompress.heap import return_large_blocks
    assert return_large_blocks()
base = rss()
grown = []
for _ in range(4):  # a row block's size, allocated, filled and freed again and again
    block = np.ones(30 * 2**20 // 8)
    del block
    grown.append(rss() - base)
print(json.dumps(grown))
"""


def _grown(mode: str) -> list[int]:
    out = subprocess.run(
        [sys.executable, "-c", _PROBE, mode], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout)


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt (Linux)")
def test_freed_blocks_leave_the_process():
    off, on = _grown("off"), _grown("on")
    # glibc by default: after the first free the threshold rises, the next block comes
    # from the heap and stays resident when freed
    assert max(off) > 20 * 2**20, off
    assert max(on) < 8 * 2**20, on


def test_repeat_calls_are_harmless():
    from btfcompress.heap import return_large_blocks

    assert return_large_blocks() == return_large_blocks()
