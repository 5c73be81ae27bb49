"""How the process's C allocator hands freed memory back, for training steps that allocate and
free the same large buffers every iteration.

glibc's malloc serves a request above its mmap threshold (32 MiB at most) with a fresh `mmap`
and unmaps it again on `free`. A step whose activations are larger than that therefore faults
every page of them in anew, and the kernel zeroes each page first. NeRF-RL's step on Lift (six
object fields at 512 rays x 96 points: tensors of 100 MB) took about 600 000 page faults, 2.4 GB
of fresh pages: 3.76 s a step at one thread, against 1.91 s with this module's setting and no
faults (benches/PROFILE.md, "Page faults").

`retain_freed_memory()` has malloc serve every request from its heap (`M_MMAP_MAX` = 0) and keep
up to 2 GiB of freed memory at the heap's top instead of returning it (`M_TRIM_THRESHOLD`), so
that the next step reuses pages that are already mapped. The cost is a resident size that stays
near the process's peak (NeRF-RL's step: 2.5 GB against 1.8 GB at most). It changes nothing on a
C library other than glibc (macOS, musl, Windows), where it returns False.
"""

from __future__ import annotations

import ctypes
import ctypes.util

# mallopt's parameter numbers (glibc's malloc.h).
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4
KEPT_BYTES = 2**31 - 1  # the largest trim threshold mallopt takes (an int)


def _glibc():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
    except OSError:
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "gnu_get_libc_version") else None


def retain_freed_memory() -> bool:
    """Keep freed memory in this process for reuse (module docstring), for the whole process
    from now on (a `qsgf experiment` worker keeps it for the jobs it runs after a pretraining).
    Returns whether glibc took both settings."""
    libc = _glibc()
    if libc is None:
        return False
    return bool(libc.mallopt(M_MMAP_MAX, 0)) and bool(libc.mallopt(M_TRIM_THRESHOLD, KEPT_BYTES))
