"""How far a REN training window is from what NumPy allows: calls per step, the fixed
cost of one NumPy call, and the window's floor.

* :func:`count_calls` counts the NumPy calls a function makes: with a trace function,
  every call and operator opcode (``CALL``, ``BINARY_OP``) executed in a frame of
  ``youla_ref``, less the calls of Python functions of ``youla_ref`` (counted where they
  are made, not as NumPy work) and of Python builtins (``len``, ``isinstance``, ...),
  which a profile function reports. A call of a NumPy function written in Python
  counts once, as the call of its C core would. Per step = the difference between two
  horizons over their difference, so that the work once per window cancels out.
* :func:`call_overhead` is the time of one small ufunc call with ``out=`` (32 numbers),
  the fixed cost every NumPy call pays on this machine.
* :func:`ren_floor` does what no implementation of the window in NumPy can avoid, in
  the same process and with the window's shapes: the two sequential neuron loops (two
  calls per neuron and direction, blocked, views built once: the loops of
  ``youla_ref.fast.equilibrium`` on their own work arrays), the REN's products as one
  composite product each way per step, and the parameter cotangent as one product for
  the window (the arithmetic of ``youla_ref.fast.window``). The closed loop around the
  REN (plant, observer, filters, cost) is not in the floor: the window / floor ratio
  says what the loop and the library's Python cost on top. It is timed interleaved
  with the window (:func:`interleaved`), and the ratio reported is the median of the
  rounds' own ratios: on a shared machine whose speed drifts by 2x within minutes, a
  ratio of two separate timings is not a measurement.
"""
from __future__ import annotations

import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

import youla_ref
from youla_ref import ren
from youla_ref.fast import window as fw
from youla_ref.fast.equilibrium import sigma_prime

__all__ = ["count_calls", "calls_per_step", "call_overhead", "ren_floor", "interleaved"]

_LIBRARY = str(Path(youla_ref.__file__).resolve().parent)
_OPS = {"CALL", "BINARY_OP"}


def count_calls(fn: Callable[[], Any]) -> int:
    """NumPy calls made by ``fn()`` from the library's frames (module docstring)."""
    import dis
    ops = {dis.opmap[name] for name in _OPS}
    counts = {"ops": 0, "python": 0, "builtins": 0}
    code_cache: dict = {}

    def in_library(code) -> bool:
        if code not in code_cache:
            code_cache[code] = code.co_filename.startswith(_LIBRARY)
        return code_cache[code]

    def tracer(frame, event, arg):
        if event == "call":
            if in_library(frame.f_code):
                if frame.f_back is not None and in_library(frame.f_back.f_code):
                    counts["python"] += 1
                frame.f_trace_opcodes = True
                return tracer
            return None
        if event == "opcode" and frame.f_code.co_code[frame.f_lasti] in ops:
            counts["ops"] += 1
        return tracer

    def profiler(frame, event, arg):
        if event == "c_call" and in_library(frame.f_code) \
                and getattr(arg, "__module__", None) == "builtins" \
                and getattr(arg, "__self__", None) is sys.modules["builtins"]:
            counts["builtins"] += 1

    sys.settrace(tracer)
    sys.setprofile(profiler)
    try:
        fn()
    finally:
        sys.settrace(None)
        sys.setprofile(None)
    return counts["ops"] - counts["python"] - counts["builtins"]


def calls_per_step(make: Callable[[int], Callable[[], Any]], short: int = 4,
                   long: int = 8) -> float:
    """NumPy calls per step of ``make(T)()``, from two horizons (module docstring)."""
    return (count_calls(make(long)) - count_calls(make(short))) / (long - short)


def _median_seconds(fn: Callable[[], Any], calls: int, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) / calls)
    return statistics.median(samples)


def call_overhead(repeats: int = 7, calls: int = 20000) -> float:
    """Seconds of one ``np.add(a, b, out=c)`` on 32 float64 numbers (median of repeats)."""
    a, b, c = np.ones(32), np.ones(32), np.empty(32)
    add = np.add

    def many():
        for _ in range(calls):
            add(a, b, out=c)

    many()
    return _median_seconds(many, calls, repeats)


def ren_floor(e: ren.ExplicitREN, horizon: int, batch: int) -> Callable[[], None]:
    """A function doing the REN window's unavoidable NumPy work once (module docstring):
    per step the composite products and the neuron loops, forward and backward, then the
    parameter product. Time it interleaved with the window (:func:`interleaved`)."""
    rng = np.random.default_rng(0)
    win = fw.RENWindow(e, horizon, batch)                 # its matrices and neuron loops
    Z = rng.standard_normal(win.Z.shape)                  # buffers of its own: the window
    C = rng.standard_normal(win.C.shape)                  # timed beside it takes the pool's
    Z[..., win.nx + win.nu, :, :] = 1.0
    lead, cols = win.lead, horizon * batch
    Z2, C2 = Z.reshape(lead + (Z.shape[-3], cols)), C.reshape(lead + (C.shape[-3], cols))
    nx, nu, ny = win.nx, win.nu, win.ny
    plan, work, act = win.plan, win.work, e.activation
    matmul = np.matmul
    zs = [Z[..., t, :] for t in range(horizon)]
    cs = [C[..., t, :] for t in range(horizon)]

    def one_window():
        for z in zs:
            matmul(win.K_v, z[..., :nx + nu + 1, :], out=work.w)
            plan.forward(work, act)
            matmul(win.K_xy, z)
        for z, c in zip(reversed(zs), reversed(cs)):
            matmul(win.K_w_T, c[..., :nx + ny, :], out=work.g)
            sigma_prime(act, z[..., nx + nu + 1:, :], work.J)
            plan.backward(work)
            matmul(win.K_xu_T, c)
        matmul(C2, np.swapaxes(Z2, -1, -2))                # the parameter product

    one_window()
    return one_window


def interleaved(fns: dict, repeats: int) -> dict:
    """{name: [seconds of each round]}: the functions timed one after the other, round
    after round, so that a shared machine's changing speed touches all alike."""
    out: dict = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            out[name].append(time.perf_counter() - t0)
    return out
