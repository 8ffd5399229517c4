"""Process-wide settings for torch on a CPU.

:func:`retain_freed_memory`: glibc's ``malloc`` serves every block above a threshold (128 kB, rising to
at most 32 MB as large blocks are freed) with its own ``mmap``, returns it to the kernel with ``munmap``
when it is freed, and gives back the top of its heap beyond another threshold. A training step
allocates and frees activations of several MB, so each step can map fresh pages, which the kernel
zero-fills on first touch. The tip refiner's training (``perception.train.fit_refiner``) calls it: its
epoch runs 6 % faster at the default 128 px window, 1.8x at 160 px; the main network's training and the
detector gain nothing from it (``docs/decisions/0020-retain-freed-memory.md``).
"""

from __future__ import annotations

import ctypes
import platform

#: glibc's ``mallopt`` parameters (``malloc.h``)
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
#: blocks below this come from the heap, and the heap keeps this much freed memory at its top
_RETAIN_BYTES = 1 << 30


def retain_freed_memory() -> bool:
    """Have glibc's allocator keep freed memory for reuse (blocks up to 1 GiB from the heap, no trimming)
    instead of mapping and unmapping large blocks on every allocation. Process-wide and idempotent; the
    process holds on to its peak memory until it exits, and that peak can grow somewhat (1.81 -> 1.82 GB
    for the default refiner's training, 2.19 -> 2.62 GB with 160 px windows). Does nothing (returns
    False) where the C library is not glibc."""
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(_M_MMAP_THRESHOLD, _RETAIN_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, _RETAIN_BYTES))
