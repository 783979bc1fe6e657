"""May this process compile machine code at run time (numba's JIT), and does the user want it to?

numba's kernels (``wmr_hil.vision.dots_kernel``) are an accelerator, never a requirement: every one
has a Python implementation giving the same output. They are skipped where the environment variable
``WMR_HIL_NUMBA`` is ``0``, and where the process may not make memory executable: systemd's
``MemoryDenyWriteExecute=yes``, SELinux without ``execmem``, a kernel's PR_SET_MDWE. numba finds the
latter out too, but only inside its import (~0.3 s here, seconds from a slow disk: on the frame that
first needs the kernel, past a unit's 2 s watchdog); ``jit_allowed`` makes the same test as llvmlite's
(a page mapped read-write, then made executable) in microseconds.
"""

from __future__ import annotations

import ctypes
import functools
import mmap
import os


def numba_wanted() -> bool:
    """False when ``WMR_HIL_NUMBA=0``: the Python implementations only (read once per process)."""
    return os.environ.get("WMR_HIL_NUMBA", "1").strip() != "0"


@functools.cache
def jit_allowed() -> bool:
    """False where this process may not turn a page it wrote into code (see the module docstring)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.mmap.restype = ctypes.c_void_p
        libc.mmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_long)
        libc.mprotect.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
        libc.munmap.argtypes = (ctypes.c_void_p, ctypes.c_size_t)
        page = mmap.PAGESIZE
        flags = mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS
    except (OSError, AttributeError):  # no libc, or mmap flags unlike Linux's: numba's own check decides
        return True
    address = libc.mmap(None, page, mmap.PROT_READ | mmap.PROT_WRITE, flags, -1, 0)
    if address is None or address == ctypes.c_void_p(-1).value:
        return True
    try:
        return libc.mprotect(address, page, mmap.PROT_READ | mmap.PROT_EXEC) == 0
    finally:
        libc.munmap(address, page)
