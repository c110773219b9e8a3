"""The copy rate of two 256 MB arrays with and without the filter's allocator settings.

``filter._keep_freed_memory`` (glibc's mallopt: large blocks from the heap, kept when freed) puts
large arrays on the heap, at page offsets a few bytes apart; mapped afresh they start at the same
page offset. glibc's memcpy runs about three times slower on the first. A kernel that writes
through the cache (a NumPy ufunc) does not care. ``bench/dogm_filter.py`` once measured its
floor's bandwidth on such heap arrays; it now maps its own, page-aligned.

Usage: ``python docs/results/speed/copy_rate_by_allocator.py`` (both settings, a process each);
prints one JSON line per setting.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time

import numpy as np


def rates(heap: bool) -> dict:
    if heap:
        from dogmflow.dogm_filter.filter import _keep_freed_memory

        _keep_freed_memory()
    src = np.ones(32 * 1024 * 1024)
    dst = np.zeros_like(src)

    def median_s(op) -> float:
        op()
        times = []
        for _ in range(5):
            start = time.perf_counter()
            op()
            times.append(time.perf_counter() - start)
        return statistics.median(times)

    gbs = lambda seconds: round(2 * src.nbytes / seconds / 1e9, 1)  # noqa: E731
    return {
        "heap_blocks_kept": heap,
        "page_offset_gap_bytes": (dst.ctypes.data - src.ctypes.data) % 4096,
        "memcpy_gbs": gbs(median_s(lambda: np.copyto(dst, src))),
        "ufunc_copy_gbs": gbs(median_s(lambda: np.multiply(src, 1.0, out=dst))),
    }


if __name__ == "__main__":
    if len(sys.argv) > 1:
        print(json.dumps(rates(sys.argv[1] == "heap")))
    else:
        for setting in ("mapped", "heap"):
            subprocess.run([sys.executable, __file__, setting], check=True)
