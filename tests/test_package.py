"""What importing youla_ref does to the process: BLAS threads and glibc's malloc."""
from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

# Allocates a 2 MiB array, frees it, and prints where glibc kept it (mallinfo2, glibc
# >= 2.33): bytes in mmapped blocks while it lives, free bytes in the heap after.
PROBE = """
import ctypes, youla_ref, numpy as np
class Info(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks", "hblkhd",
                                                 "usmblks", "fsmblks", "uordblks", "fordblks",
                                                 "keepcost")]
libc = ctypes.CDLL(None)
libc.mallinfo2.restype = Info
mapped_before = libc.mallinfo2().hblkhd
a = np.ones(2 ** 18)
mapped_during = libc.mallinfo2().hblkhd - mapped_before
del a
print(youla_ref.MALLOC_TUNED, mapped_during, libc.mallinfo2().fordblks)
"""


def _probe(**env: str) -> tuple[bool, int, int]:
    clean = {k: v for k, v in os.environ.items()
             if k not in ("YOULA_REF_MALLOC", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")}
    out = subprocess.run([sys.executable, "-c", PROBE], env=clean | env, capture_output=True,
                         text=True, check=True).stdout.split()
    return out[0] == "True", int(out[1]), int(out[2])


def _has_mallinfo2() -> bool:
    if platform.system() != "Linux":
        return False
    try:
        import ctypes
        return hasattr(ctypes.CDLL(None), "mallinfo2")
    except OSError:
        return False


@pytest.mark.skipif(not _has_mallinfo2(), reason="glibc >= 2.33 (mallinfo2) only")
def test_freed_arrays_stay_in_the_heap_for_reuse():
    tuned, mapped, free_after = _probe()
    assert tuned
    assert mapped == 0                      # served from the heap, not a fresh mmap
    assert free_after >= 2 ** 21            # and kept there after the free
    tuned, mapped, free_after = _probe(YOULA_REF_MALLOC="system")
    assert not tuned
    assert mapped >= 2 ** 21                # glibc's own default: a fresh mmap, unmapped on free
    assert free_after < 2 ** 21


def test_a_user_malloc_setting_wins():
    tuned, _, _ = _probe(MALLOC_MMAP_THRESHOLD_="65536")
    assert not tuned


def test_blas_threads_default_to_one_unless_set():
    code = "import youla_ref, os; print(os.environ['OPENBLAS_NUM_THREADS'])"
    clean = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    run = lambda env: subprocess.run([sys.executable, "-c", code], env=env,  # noqa: E731
                                     capture_output=True, text=True, check=True).stdout.strip()
    assert run(clean) == "1"
    assert run(clean | {"OPENBLAS_NUM_THREADS": "2"}) == "2"
