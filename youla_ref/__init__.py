"""youla-ref: a plain NumPy/SciPy reference implementation of the Youla-REN.

Barbara, Wang, Megretski & Manchester, *React to Surprises: Stable-by-Design Neural
Feedback Control and the Youla-REN*. Data flows one way,

    direct parameters -> explicit model -> blocks -> closed-loop step -> rollout -> loss

and cotangents flow back along the same path (hand-written VJPs, no autodiff).

Modules: :mod:`~youla_ref.ren` (REN maps, equilibrium layer, step, certificates),
:mod:`~youla_ref.tree` (parameter trees), :mod:`~youla_ref.optim` (Adam, clipping,
learning-rate drops), :mod:`~youla_ref.gradcheck` (central-difference checks),
:mod:`~youla_ref.closed_loop` and :mod:`~youla_ref.systems` (the paper's loops).
"""
import os as _os

# The REN workloads are chains of small, dependent BLAS calls (one per neuron). On an
# idle 2-core machine one or two OpenBLAS threads give the same step times, but while
# another process kept the second core busy a 128-neuron step_vjp took 3.6 ms with two
# threads against 0.5 ms with one (threaded BLAS spins waiting for a busy core). One
# thread loses nothing on these sizes and avoids that. This default only takes effect
# if NumPy has not been imported yet, and an explicit user setting always wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")


def _keep_freed_memory() -> bool:
    """Keep freed memory in the process for reuse (glibc only; a no-op elsewhere).

    Back-propagation through time keeps every step's cache until the backward pass,
    then frees it all, once per window. glibc's malloc serves arrays above its mmap
    threshold (128 KiB at first, raised only as big blocks are freed) with fresh pages
    from the kernel and hands them back on free, so a window page-faults much of its
    cache in again (the black-box LSTM of Fig 13, ensemble 6 and batch 64: 0.5 MB per
    cached array, about 0.8 GB per window). ``benchmarks/bench_training.py`` on the
    paper-scale black-box runs (README, cart-pole runs): without this setting an epoch
    took 7% (LSTM) and 2% (MLP) longer alone, 16% and 6% longer with two runs side by
    side. Raising the mmap threshold to glibc's maximum (32 MiB) and the trim threshold
    to 1 GiB makes the next window reuse the same memory. It changes no numbers, only
    where arrays live; the cost is that the process keeps its peak heap. Skipped if the
    user set either MALLOC_*_ variable (glibc reads them at start-up) or
    YOULA_REF_MALLOC=system.
    """
    if _os.environ.get("YOULA_REF_MALLOC") == "system" or any(
            v in _os.environ for v in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")):
        return False
    try:
        import ctypes
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version                # present in glibc only
    except (OSError, AttributeError):           # not glibc (macOS, Windows, musl)
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 32 * 2 ** 20)) and bool(mallopt(M_TRIM_THRESHOLD, 2 ** 30))


MALLOC_TUNED = _keep_freed_memory()

__version__ = "0.1.0"
