"""Learned models behind one interface: REN, LSTM, MLP and fixed static maps.

The closed loop (:mod:`youla_ref.closed_loop`) treats the learned part of a policy as
a model with a state q and an input r, whatever it is. Dispatch is on the type of the
parameters (``functools.singledispatch``), so adding a model kind is a few registered
functions, and the closed-loop code never branches on model kinds.

=============================================== =========================================
function                                        meaning
=============================================== =========================================
``m, cache = prepare(theta)``                   trainable parameters -> evaluable model
                                                (REN: direct -> explicit, once per window)
``theta_bar = prepare_vjp(m_bar, cache)``       its adjoint
``sizes(m) -> (n_in, n_state, n_out)``          dimensions of r, q and the output
``q_next, out, c = step(m, q, r)``              one step; q (*lead, nq, B), r (*lead, n_in, B)
``q_bar, r_bar, aux = step_vjp_signals(q_next_bar, out_bar, c)``
                                                signal cotangents of one step
``m_bar = params_vjp(m, caches, auxes, q_next_bars, out_bars)``
                                                parameter cotangents summed over a window
                                                (one matrix product per parameter)
=============================================== =========================================
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import singledispatch
from typing import Any, Callable, NamedTuple, Sequence

import numpy as np

from . import lstm, mlp, ren
from .tree import static

__all__ = ["StaticMap", "zero_map", "prepare", "prepare_vjp", "sizes", "step",
           "step_vjp_signals", "params_vjp", "zero_output", "ensemble_size"]


# ---------------------------------------------------------------------------------
# Fixed static maps (Example 1's memoryless Youla parameter, the zero policy)
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class StaticMap:
    """A fixed memoryless map out = fn(r) with its VJP r_bar = fn_vjp(r, out_bar).

    It has no trainable parameters (every field is static), so its cotangent tree is
    empty. Used for Example 1's Q(ytilde) = min(2.5 - 5 ytilde, 0) and for the zero
    policy of base-controller rollouts.
    """

    fn: Callable[[np.ndarray], np.ndarray] = static()
    fn_vjp: Callable[[np.ndarray, np.ndarray], np.ndarray] = static()
    n_in: int = static(1)
    n_out: int = static(1)


def zero_map(n_in: int = 1, n_out: int = 1) -> StaticMap:
    """The zero policy: out = 0 for every input (base controller alone)."""
    def fn(r):
        return np.zeros(r.shape[:-2] + (n_out, r.shape[-1]))

    def fn_vjp(r, out_bar):
        return np.zeros_like(r)

    return StaticMap(fn, fn_vjp, n_in, n_out)


class StaticCache(NamedTuple):
    m: StaticMap
    r: np.ndarray


# ---------------------------------------------------------------------------------
# prepare / prepare_vjp
# ---------------------------------------------------------------------------------

@singledispatch
def prepare(theta: Any):
    """Trainable parameters -> (evaluable model, cache)."""
    raise TypeError(f"no model registered for parameters of type {type(theta).__name__}")


@prepare.register
def _(theta: ren.DirectREN):
    e, cache = ren.direct_to_explicit(theta)
    return ren.prepare(e), cache              # neuron-loop slices built once per window


@prepare.register
def _(theta: StaticMap):
    return theta, None


@prepare.register
def _(theta: lstm.LSTM):
    return theta, None


@prepare.register
def _(theta: mlp.MLP):
    return theta, None


@singledispatch
def prepare_vjp(m_bar: Any, cache: Any):
    """Adjoint of :func:`prepare`: model cotangent -> parameter cotangent."""
    return m_bar       # models that are their own parameters


@prepare_vjp.register
def _(m_bar: ren.ExplicitREN, cache: ren.ExplicitCache):
    return ren.direct_to_explicit_vjp(m_bar, cache)


# ---------------------------------------------------------------------------------
# sizes, step, step_vjp_signals, params_vjp
# ---------------------------------------------------------------------------------

@singledispatch
def sizes(m: Any) -> tuple[int, int, int]:
    """(n_in, n_state, n_out) of an evaluable model."""
    raise TypeError(f"no model registered for {type(m).__name__}")


@sizes.register
def _(m: ren.ExplicitREN):
    nu, nx, nv, ny = m.sizes
    return nu, nx, ny


@sizes.register
def _(m: ren.PreparedREN):
    return sizes(m.e)


@sizes.register
def _(m: StaticMap):
    return m.n_in, 0, m.n_out


@sizes.register
def _(m: lstm.LSTM):
    return m.nu, lstm.state_size(m), m.ny


@sizes.register
def _(m: mlp.MLP):
    return m.nu, mlp.state_size(m), m.ny


@singledispatch
def step(m: Any, q: np.ndarray, r: np.ndarray):
    """One model step: (q_next, out, cache)."""
    raise TypeError(f"no model registered for {type(m).__name__}")


@step.register
def _(m: ren.ExplicitREN, q, r):
    return ren.step(m, q, r)


@step.register
def _(m: ren.PreparedREN, q, r):
    return ren.step(m.e, q, r, m.plan)


@step.register
def _(m: StaticMap, q, r):
    return q, m.fn(r), StaticCache(m, r)


@step.register
def _(m: lstm.LSTM, q, r):
    return lstm.step(m, q, r)


@step.register
def _(m: mlp.MLP, q, r):
    return mlp.step(m, q, r)


@singledispatch
def step_vjp_signals(cache: Any, q_next_bar: np.ndarray, out_bar: np.ndarray):
    """(q_bar, r_bar, aux) of one step; dispatched on the step cache's type."""
    raise TypeError(f"no model registered for cache {type(cache).__name__}")


@step_vjp_signals.register
def _(cache: ren.StepCache, q_next_bar, out_bar):
    return ren.step_vjp_signals(q_next_bar, out_bar, cache)


@step_vjp_signals.register
def _(cache: StaticCache, q_next_bar, out_bar):
    return q_next_bar, cache.m.fn_vjp(cache.r, out_bar), None


@step_vjp_signals.register
def _(cache: lstm.StepCache, q_next_bar, out_bar):
    return lstm.step_vjp_signals(q_next_bar, out_bar, cache)


@step_vjp_signals.register
def _(cache: mlp.StepCache, q_next_bar, out_bar):
    return mlp.step_vjp_signals(q_next_bar, out_bar, cache)


@singledispatch
def params_vjp(m: Any, caches: Sequence, auxes: Sequence, q_next_bars: Sequence,
               out_bars: Sequence):
    """Parameter cotangents summed over a window of steps (same type as ``m``)."""
    raise TypeError(f"no model registered for {type(m).__name__}")


@params_vjp.register
def _(m: ren.ExplicitREN, caches, auxes, q_next_bars, out_bars):
    fold = ren.stack_time                                      # time -> columns
    return ren.step_vjp_params(
        fold(q_next_bars), fold(out_bars), fold(auxes),
        fold([c.x for c in caches]), fold([c.u for c in caches]),
        fold([c.eq.w for c in caches]), m.activation)


@params_vjp.register
def _(m: ren.PreparedREN, caches, auxes, q_next_bars, out_bars):
    return params_vjp(m.e, caches, auxes, q_next_bars, out_bars)


@params_vjp.register
def _(m: StaticMap, caches, auxes, q_next_bars, out_bars):
    return m


@params_vjp.register
def _(m: lstm.LSTM, caches, auxes, q_next_bars, out_bars):
    return lstm.step_vjp_params(caches, auxes)      # aux carries the output cotangent


@params_vjp.register
def _(m: mlp.MLP, caches, auxes, q_next_bars, out_bars):
    return mlp.step_vjp_params(caches, auxes)


# ---------------------------------------------------------------------------------
# Zero output (every policy starts as the base controller)
# ---------------------------------------------------------------------------------

@singledispatch
def zero_output(theta: Any):
    """Parameters with exactly zero output (experiments.md Sec. 0.9)."""
    raise TypeError(f"no zero-output rule for {type(theta).__name__}")


@zero_output.register
def _(theta: ren.DirectREN):
    return ren.set_zero_output(theta)


@zero_output.register
def _(theta: StaticMap):
    return zero_map(theta.n_in, theta.n_out)


@zero_output.register
def _(theta: lstm.LSTM):
    return dataclasses.replace(theta, C=np.zeros_like(theta.C), by=np.zeros_like(theta.by))


@zero_output.register
def _(theta: mlp.MLP):
    return dataclasses.replace(theta, W3=np.zeros_like(theta.W3), b3=np.zeros_like(theta.b3))


# ---------------------------------------------------------------------------------
# Ensemble size
# ---------------------------------------------------------------------------------

@singledispatch
def ensemble_size(theta: Any) -> int | None:
    """S for parameters with a leading ensemble axis, None for a single model."""
    lead = getattr(theta, "lead", ())
    return lead[0] if lead else None


@ensemble_size.register
def _(theta: ren.DirectREN):
    return theta.config.ensemble


@ensemble_size.register
def _(theta: StaticMap):
    return None
