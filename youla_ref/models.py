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
``q_bar, r_bar, aux = step_vjp_signals(c, q_next_bar, out_bar)``
                                                signal cotangents of one step (dispatched
                                                on the step cache c)
``m_bar = params_vjp(m, caches, auxes, q_next_bars, out_bars)``
                                                parameter cotangents summed over a window
                                                (one matrix product per parameter)
``Q, OUT, cache = rollout(m, q0, R)``           T steps of ``step``, one loop for every
                                                model kind
``m_bar, q0_bar, R_bar = rollout_vjp(Q_bar, OUT_bar, cache)``
                                                its BPTT: ``step_vjp_signals`` backwards
                                                in time, then one ``params_vjp``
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
           "step_vjp_signals", "params_vjp", "RolloutCache", "rollout", "rollout_vjp",
           "zero_output", "ensemble_size"]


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
# Rollout / rollout_vjp, written once for every model
# ---------------------------------------------------------------------------------

class RolloutCache(NamedTuple):
    """What :func:`rollout_vjp` reads."""

    m: Any              # the evaluable model
    steps: list         # step caches cache_0 .. cache_{T-1}, from :func:`step`
    q_shape: tuple      # (*lead, nq, batch), the shape of every state q_t


def rollout(m: Any, q0: np.ndarray, R: np.ndarray):
    """Run a model over an input sequence: q_{t+1}, out_t = step(m, q_t, r_t).

    Built only on :func:`sizes` and :func:`step`, so one loop serves the REN
    (ExplicitREN or ren.PreparedREN), the LSTM, the MLP and static maps. Each step
    validates the parameters and the signal shapes of its model (as in the closed loop).

    Parameters
    ----------
    m : evaluable model (from :func:`prepare`), leading ensemble axes ``lead``
    q0 : (*lead, nq, batch) initial state, nq = sizes(m)[1]
    R : (T, *lead, n_in, batch) inputs r_0 .. r_{T-1}

    Returns
    -------
    Q : (T + 1, *lead, nq, batch) states q_0 .. q_T
    OUT : (T, *lead, n_out, batch) outputs out_0 .. out_{T-1}
    cache : RolloutCache
    """
    n_in, nq, n_out = sizes(m)
    if not isinstance(q0, np.ndarray) or q0.ndim < 2 or q0.shape[-2] != nq:
        raise ValueError(f"q0 must have shape (*lead, {nq}, batch), got "
                         f"{getattr(q0, 'shape', type(q0).__name__)}")
    lead, batch = q0.shape[:-2], q0.shape[-1]
    if not isinstance(R, np.ndarray) or R.ndim != q0.ndim + 1 \
            or R.shape[1:] != lead + (n_in, batch):
        raise ValueError(f"R must have shape (T, *{lead}, {n_in}, {batch}), got "
                         f"{getattr(R, 'shape', type(R).__name__)}")
    horizon = R.shape[0]
    Q = np.empty((horizon + 1,) + q0.shape)
    OUT = np.empty((horizon,) + lead + (n_out, batch))
    Q[0] = q0
    steps = []
    for t in range(horizon):
        Q[t + 1], OUT[t], c = step(m, Q[t], R[t])
        steps.append(c)
    return Q, OUT, RolloutCache(m, steps, q0.shape)


def rollout_vjp(Q_bar: np.ndarray | None, OUT_bar: np.ndarray | None, cache: RolloutCache):
    """Backpropagation through time for :func:`rollout`.

    Adjoint recursion, with lambda_t the cotangent of q_t and the signal part of the
    step adjoint (:func:`step_vjp_signals`):

        lambda_T = Q_bar_T,
        (lambda_t', R_bar_t, aux_t) = step_vjp_signals(cache_t, lambda_{t+1}, OUT_bar_t),
        lambda_t = lambda_t' + Q_bar_t,                      t = T-1, ..., 0,

    then the parameter cotangents, summed over the window in one product per parameter:
    m_bar = params_vjp(m, cache_{0..T-1}, aux_{0..T-1}, lambda_{1..T}, OUT_bar_{0..T-1}).
    Either cotangent may be None (zero).

    Parameters
    ----------
    Q_bar : (T + 1, *lead, nq, batch) or None
    OUT_bar : (T, *lead, n_out, batch) or None
    cache : RolloutCache

    Returns
    -------
    m_bar : cotangent of m, same type as m (an ExplicitREN for a ren.PreparedREN)
    q0_bar : (*lead, nq, batch)
    R_bar : (T, *lead, n_in, batch)
    """
    m, steps, q_shape = cache
    horizon = len(steps)
    if horizon == 0:
        raise ValueError("rollout_vjp needs a rollout of at least one step")
    n_in, _, n_out = sizes(m)
    lead, batch = q_shape[:-2], q_shape[-1]
    lam = np.zeros(q_shape)                                            # lambda_T
    if Q_bar is not None:
        lam = lam + Q_bar[horizon]
    R_bar = np.empty((horizon,) + lead + (n_in, batch))
    auxes: list = [None] * horizon
    q_next_bars: list = [None] * horizon    # lambda_{t+1}: what step t's adjoint received
    out_bars: list = [None] * horizon
    for t in reversed(range(horizon)):
        q_next_bars[t] = lam
        out_bars[t] = np.zeros(lead + (n_out, batch)) if OUT_bar is None else OUT_bar[t]
        lam, R_bar[t], auxes[t] = step_vjp_signals(steps[t], lam, out_bars[t])
        if Q_bar is not None:
            # q_t is a rollout output and feeds step t: its cotangents add. Not in
            # place: a step may return q_next_bar itself as q_bar (a static map does),
            # and that array is kept in q_next_bars.
            lam = lam + Q_bar[t]
    m_bar = params_vjp(m, steps, auxes, q_next_bars, out_bars)
    return m_bar, lam, R_bar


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
