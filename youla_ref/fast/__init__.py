"""The speed layer: optional fast paths beside the reference core, and process tuning.

Nothing here changes a number of the reference path; every fast path is tested against
it (``tests/unit/test_fast.py``). Importing this package changes nothing in the
process; :func:`configure` does, when called (the figure command, the benchmarks and the
test suite call it).

=========================== ===========================================================
name                        what it is
=========================== ===========================================================
:func:`loss_and_grad`       :func:`youla_ref.loop.loss_and_grad`, through the fused LTI
                            loop (:mod:`.fused`), the LSTM / MLP window buffers
                            (:mod:`.recurrent`) or the nonlinear example's loop
                            (:mod:`.nonlinear`) when one applies, else the generic loop
                            with a REN in window buffers (:mod:`.window`)
:func:`simulate`            :func:`youla_ref.loop.simulate`, the same way
:func:`prepare`             :func:`youla_ref.models.prepare`, with a REN stepping through
                            the blocked equilibrium loops (:mod:`.equilibrium`)
:func:`prepare_forward`     the same for forward rollouts only (tests, simulations): a
                            REN as a forward-only window (:mod:`.window`), no adjoint
:data:`TRAINING`            ``loss_and_grad`` and ``prepare_forward`` (the tests), for
                            ``train.train(..., **fast.TRAINING)``
:func:`configure`           one BLAS thread and glibc malloc tuning for this process
=========================== ===========================================================
"""
from __future__ import annotations

import ctypes
import os
import sys
from functools import partial
from typing import Any

import numpy as np

from .. import loop, ren
from . import equilibrium, fused, nonlinear, recurrent, window
from .equilibrium import FastREN, prepare
from .window import prepare_forward

__all__ = ["prepare", "prepare_forward", "loss_and_grad", "simulate", "TRAINING", "FastREN", "configure",
           "blas_threads", "loaded_openblas",
           "equilibrium", "fused", "nonlinear", "recurrent", "window"]


def loss_and_grad(task: loop.Task, policy: loop.Policy, theta: Any, state0: loop.LoopState,
                  W: np.ndarray, V: np.ndarray, loss_divisor: int | None = None, *,
                  Eta: np.ndarray | None = None):
    """:func:`youla_ref.loop.loss_and_grad` (same arguments and results), through the
    fused LTI loop when :func:`fused.supports` the task, policy and parameters, through
    the LSTM / MLP / REN window buffers of a linear loop when :func:`recurrent.supports`
    them, through the nonlinear example's own loop when :func:`nonlinear.supports` them
    (each only without a known input ``Eta``), with a REN as a :class:`window.RENWindow`
    in the generic loop otherwise; other models take the reference path itself."""
    if Eta is None and fused.supports(task, policy, theta):
        return fused.loss_and_grad(task, policy, theta, state0, W, V, loss_divisor)
    if Eta is None and recurrent.supports(task, policy, theta):
        return recurrent.loss_and_grad(task, policy, theta, state0, W, V, loss_divisor)
    if Eta is None and nonlinear.supports(task, policy, theta):
        return nonlinear.loss_and_grad(task, policy, theta, state0, W, V, loss_divisor)
    if isinstance(theta, ren.DirectREN) and isinstance(W, np.ndarray) and W.ndim >= 3:
        horizon, batch = W.shape[0], W.shape[-1]
        return loop.loss_and_grad(task, policy, theta, state0, W, V, loss_divisor, Eta=Eta,
                                  prepare=partial(window.prepare, horizon=horizon, batch=batch))
    return loop.loss_and_grad(task, policy, theta, state0, W, V, loss_divisor, Eta=Eta,
                              prepare=prepare)


def simulate(task: loop.Task, policy: loop.Policy, theta: Any, state0: loop.LoopState,
             W: np.ndarray, V: np.ndarray, prepared: bool = False, *,
             Eta: np.ndarray | None = None) -> loop.Trajectory:
    """:func:`youla_ref.loop.simulate`, through the fused LTI loop when it applies, else
    with a REN as a forward-only :class:`window.RENWindow` (:func:`prepare_forward`)."""
    if not prepared and Eta is None and fused.supports(task, policy, theta):
        return fused.simulate(task, policy, theta, state0, W, V)
    m = theta if prepared else prepare_forward(theta)[0]
    return loop.simulate(task, policy, m, state0, W, V, prepared=True, Eta=Eta)


# The speed layer's training functions: ``train.train(..., **fast.TRAINING)`` (its
# ``prepare`` serves the tests only, which are forward rollouts).
TRAINING = dict(loss_and_grad=loss_and_grad, prepare=prepare_forward)


_BLAS_ENV = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
_OPENBLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads")


def loaded_openblas() -> list[str]:
    """Paths of the OpenBLAS libraries mapped into this process (Linux only)."""
    try:
        with open("/proc/self/maps") as f:
            return sorted({line.split()[-1] for line in f if "openblas" in line.lower()
                           and line.split()[-1].startswith("/")})
    except OSError:
        return []


_OPENBLAS_GETTERS = ("scipy_openblas_get_num_threads64_", "scipy_openblas_get_num_threads",
                     "openblas_get_num_threads64_", "openblas_get_num_threads")


def _openblas_functions(names: tuple[str, ...]):
    """(library name, function) of every loaded OpenBLAS, with its first function of
    ``names`` (the symbol differs between NumPy's bundled build and a system build)."""
    for path in loaded_openblas():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in names:
            if hasattr(lib, name):
                yield f"{os.path.basename(path)}:{name}()", getattr(lib, name)
                break


def blas_threads() -> tuple[int | None, str]:
    """(threads, where from) of the first loaded OpenBLAS that reports its thread count,
    or (None, why not)."""
    for where, get in _openblas_functions(_OPENBLAS_GETTERS):
        return int(get()), where
    return None, "not queried (OpenBLAS not found in /proc/self/maps)"


def _set_blas_threads(n: int) -> list[str]:
    """Set the thread count of every loaded OpenBLAS; the libraries it reached."""
    reached = []
    for where, set_threads in _openblas_functions(_OPENBLAS_SETTERS):
        set_threads(int(n))
        reached.append(where.split(":")[0])
    return reached


def _keep_freed_memory() -> bool:
    """Keep freed memory in the process for reuse (glibc only; False elsewhere)."""
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version                # present in glibc only
    except (OSError, AttributeError):           # not glibc (macOS, Windows, musl)
        return False
    M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
    return bool(mallopt(M_MMAP_THRESHOLD, 32 * 2 ** 20)) and bool(mallopt(M_TRIM_THRESHOLD, 2 ** 30))


def configure(blas_threads: int | None = 1, keep_freed_memory: bool = True) -> dict:
    """Tune this process for the paper's workloads; returns what was done.

    blas_threads : threads of the BLAS library (None: leave it). The REN workloads are
        chains of small dependent products (one per neuron); on a 2-core machine one
        thread gives the same step times as two when idle, and while another process
        kept the second core busy a 128-neuron step_vjp took 3.6 ms with two threads
        against 0.5 ms with one (threaded BLAS spins waiting for a busy core). The count
        is set in every OpenBLAS already loaded (NumPy's and SciPy's) and in the
        environment, so that processes started later inherit it.
    keep_freed_memory : on glibc, raise malloc's mmap threshold to 32 MiB and its trim
        threshold to 1 GiB, so that a BPTT window reuses the memory of the previous
        window's step caches instead of page-faulting fresh pages in (the black-box LSTM
        of Fig. 13 caches about 0.8 GB per window). ``benchmarks/bench_training.py``
        measured epochs 7% (LSTM) and 2% (MLP) faster alone, 16% and 6% with two runs side
        by side. It changes no numbers; the process keeps its peak heap. Skipped when the
        user set ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_`` (glibc's own
        start-up settings).

    Returns
    -------
    {"blas_threads": n or None, "blas_libraries": [names reached], "malloc_tuned": bool}
    """
    done: dict[str, Any] = {"blas_threads": None, "blas_libraries": [], "malloc_tuned": False}
    if blas_threads is not None:
        if isinstance(blas_threads, bool) or not isinstance(blas_threads, int) or blas_threads < 1:
            raise ValueError(f"blas_threads must be an integer >= 1 or None, got {blas_threads!r}")
        for var in _BLAS_ENV:
            os.environ[var] = str(blas_threads)
        done["blas_threads"] = blas_threads
        done["blas_libraries"] = _set_blas_threads(blas_threads) if sys.platform.startswith(
            "linux") else []
    if keep_freed_memory and not any(v in os.environ for v in ("MALLOC_MMAP_THRESHOLD_",
                                                               "MALLOC_TRIM_THRESHOLD_")):
        done["malloc_tuned"] = _keep_freed_memory()
    return done
