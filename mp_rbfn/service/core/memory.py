"""The server process's heap policy (glibc): large blocks go back to the system as soon as they are freed.

glibc serves blocks under its mmap threshold from the heap and arenas, and raises that threshold to the size
of each mmapped block freed, up to 32 MB: after one 100 000-query request most of the request's buffers
(numpy temporaries of a chunk, onnxruntime arena regions, answer pieces) came from the heap, and the freed
pages stayed mapped (+60 MB after four such requests, growing). A fixed threshold of 1 MiB keeps every large
buffer mmapped (freed = unmapped; +12 MB after the same four); small requests allocate nothing that large.
``trim_heap`` returns the free pages of the heap and arenas below the threshold.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
from collections.abc import Callable

log = logging.getLogger(__name__)

MMAP_THRESHOLD_BYTES = 1 << 20
_M_MMAP_THRESHOLD = -3  # glibc malloc.h


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    try:
        return ctypes.CDLL(name) if name else None
    except OSError:
        return None


def bound_heap() -> bool:
    """Fix glibc's mmap threshold (see the module docstring); False where the C library is not glibc."""
    libc = _libc()
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None or not mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES):
        log.debug("mallopt unavailable: large buffers may stay mapped after large requests")
        return False
    return True


def heap_trimmer() -> Callable[[int], int] | None:
    """glibc's ``malloc_trim`` (pad bytes -> whether memory was released), or None without glibc."""
    trim: Callable[[int], int] | None = getattr(_libc(), "malloc_trim", None)
    return trim
