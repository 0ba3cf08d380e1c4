"""`retain_freed_memory`: keep memory freed by one training step in the process for the next (glibc only).

glibc serves every allocation above its mmap threshold (128 KiB to 32 MiB, adaptive) with a fresh ``mmap`` and
unmaps it on free. A Simple DP3 training step at batch 128 allocates and frees several hundred MB of activations
(the point encoder's (B·To·N, C) tensors are 34–134 MB each), so every step the kernel zero-fills those pages again
and takes one fault per 4 KiB page: ~180,000 faults a second and a third of the step in kernel time on our 2-core
VM. With mmap-backed chunks off (``M_MMAP_MAX = 0``) and heap trimming off (``M_TRIM_THRESHOLD``) the freed pages
stay in the heap and the next step reuses them: 1.04–1.13 → 0.61–0.68 s per step there, bit-identical losses
(``bench/allocator.py``; how much it saves depends on what a page fault costs on the machine). The cost: the
process keeps its peak heap until it exits, which for a trainer is its working set anyway. The same settings from
outside a process: ``GLIBC_TUNABLES=glibc.malloc.mmap_max=0:glibc.malloc.trim_threshold=2147483647``.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

#: mallopt parameters (malloc.h)
_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
#: Free memory at the top of the heap that glibc may hand back to the kernel: effectively never.
TRIM_THRESHOLD = 2**31 - 1

_applied = False


def retain_freed_memory() -> bool:
    """Stop glibc from returning freed memory to the kernel for the rest of this process; True when the settings
    took effect (False on other C libraries, where nothing changes). Idempotent."""
    global _applied
    if _applied:
        return True
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    mallopt.restype = ctypes.c_int
    _applied = bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD))
    return _applied
