"""Closed loop of a plant and the nonlinear Youla controller (forward only).

Implements the interconnection of the plant, eq. (eqn:system) of the paper,

    x_{t+1} = f(x_t, eta_t, u_t) + w_t,        y_t = h(x_t) + v_t,

with the Youla controller K_Q, eq. (eqn:youla-ctrl),

    s_{t+1}    = f_b(s_t, eta_t, u_t, y_t)                 base controller (eqn:base-controller)
    xhat_{t+1} = f_o(xhat_t, eta_t, u_t, y_t)              observer (eqn:observer)
    q_{t+1}    = f_q(q_t, eta_t, y_t - h_o(xhat_t))        Youla parameter (eqn:youla-param)
    u_t        = k(s_t, eta_t, y_t) + h_q(q_t, eta_t, y_t - h_o(xhat_t)),

where ytilde_t = y_t - yhat_t = y_t - h_o(xhat_t) are the innovations, eq.
(eqn:innovations). (The paper writes the observer output map as h; it is called
h_o here to keep it apart from the plant's h.)

Every update uses the *old* values of all signals at step t: first all outputs
at step t are formed (y, yhat, ytilde, uhat, utilde, u), then all four states
are updated from them. Since the states of the four blocks never feed each other
within a step, the order of the updates does not matter.

This module is forward only and keeps no caches: it is the plain reference the
differentiable (step, step_vjp) pairs are checked against.

Symbols
-------
======== ============== ==================================== ======================
symbol   shape          meaning                              paper equation
======== ============== ==================================== ======================
x        (nx, batch)    plant state                          (eqn:system)
w        (nx, batch)    process disturbance                  (eqn:system)
v        (ny, batch)    measurement noise                    (eqn:system)
eta      (neta, batch)  known exogenous input                (eqn:system)
y        (ny, batch)    measurement h(x) + v                 (eqn:system)
xhat     (nxhat, batch) observer state (state estimate)      (eqn:observer)
yhat     (ny, batch)    predicted measurement h_o(xhat)      (eqn:observer)
ytilde   (ny, batch)    innovations y - yhat ("surprises")   (eqn:innovations)
s        (ns, batch)    base-controller state                (eqn:base-controller)
uhat     (nu, batch)    base control k(s, eta, y)            (eqn:base-controller)
q        (nq, batch)    Youla-parameter state                (eqn:youla-param)
utilde   (nu, batch)    Youla augmentation h_q(q, eta, ytilde) (eqn:youla-param)
u        (nu, batch)    total control uhat + utilde          (eqn:youla-ctrl)
======== ============== ==================================== ======================

Memoryless or stateless blocks use a state of size zero (shape ``(0, batch)``).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

__all__ = [
    "Plant", "Observer", "BaseController", "YoulaParameter",
    "zero_base_controller", "memoryless_youla",
    "YoulaState", "YoulaSignals", "YoulaTrajectory",
    "youla_step", "simulate_youla",
]

Array = np.ndarray


# --------------------------------------------------------------------------- blocks
# Each block is a frozen record of plain callables plus its sizes. The sizes are
# needed to build zero signals (eta = 0, v = 0, empty states): an array of shape
# (0, batch) would broadcast silently against (1, batch), so we never guess them.

@dataclass(frozen=True)
class Plant:
    """Plant G of eq. (eqn:system): x+ = f(x, eta, u) + w, y = h(x) + v.

    Attributes
    ----------
    f : callable ``(x (nx, B), eta (neta, B), u (nu, B)) -> (nx, B)``
        Noise-free state update; the disturbance ``w`` is added by the loop.
    h : callable ``(x (nx, B)) -> (ny, B)``
        Noise-free output map; the measurement noise ``v`` is added by the loop.
    nx, nu, ny, neta : int
        Sizes of state, input, output and known exogenous input.
    """

    f: Callable[[Array, Array, Array], Array]
    h: Callable[[Array], Array]
    nx: int
    nu: int
    ny: int
    neta: int = 0


@dataclass(frozen=True)
class Observer:
    """Observer O of eq. (eqn:observer): xhat+ = f_o(xhat, eta, u, y), yhat = h_o(xhat).

    Attributes
    ----------
    f_o : callable ``(xhat (nxhat, B), eta (neta, B), u (nu, B), y (ny, B)) -> (nxhat, B)``
    h_o : callable ``(xhat (nxhat, B)) -> (ny, B)``
    nxhat : int
        Size of the observer state (often, but not necessarily, ``nx``).
    """

    f_o: Callable[[Array, Array, Array, Array], Array]
    h_o: Callable[[Array], Array]
    nxhat: int


@dataclass(frozen=True)
class BaseController:
    """Base controller K_b of eq. (eqn:base-controller).

    s+ = f_b(s, eta, u, y), uhat = k(s, eta, y). Note that f_b sees the *total*
    control u (it may contain its own observer), while k sees only (s, eta, y).

    Attributes
    ----------
    f_b : callable ``(s (ns, B), eta (neta, B), u (nu, B), y (ny, B)) -> (ns, B)``
    k : callable ``(s (ns, B), eta (neta, B), y (ny, B)) -> (nu, B)``
    ns : int
    """

    f_b: Callable[[Array, Array, Array, Array], Array]
    k: Callable[[Array, Array, Array], Array]
    ns: int


@dataclass(frozen=True)
class YoulaParameter:
    """Youla parameter Q of eq. (eqn:youla-param).

    q+ = f_q(q, eta, ytilde), utilde = h_q(q, eta, ytilde).

    Attributes
    ----------
    f_q : callable ``(q (nq, B), eta (neta, B), ytilde (ny, B)) -> (nq, B)``
    h_q : callable ``(q (nq, B), eta (neta, B), ytilde (ny, B)) -> (nu, B)``
    nq : int
    """

    f_q: Callable[[Array, Array, Array], Array]
    h_q: Callable[[Array, Array, Array], Array]
    nq: int


def _empty_next(state: Array, *_: Array) -> Array:
    """State update of a stateless block: keeps the (0, batch) state."""
    return state


def zero_base_controller(nu: int) -> BaseController:
    """The base controller K_b = 0 (no state, uhat = 0 of shape (nu, batch))."""
    def k(s: Array, eta: Array, y: Array) -> Array:
        return np.zeros((nu, y.shape[-1]))
    return BaseController(f_b=_empty_next, k=k, ns=0)


def memoryless_youla(fn: Callable[[Array], Array]) -> YoulaParameter:
    """A memoryless Youla parameter utilde = fn(ytilde) (nq = 0, eta ignored).

    Parameters
    ----------
    fn : callable ``(ytilde (ny, B)) -> (nu, B)``
    """
    def h_q(q: Array, eta: Array, ytilde: Array) -> Array:
        return fn(ytilde)
    return YoulaParameter(f_q=_empty_next, h_q=h_q, nq=0)


# --------------------------------------------------------------------------- records

class YoulaState(NamedTuple):
    """Closed-loop state at one time step: plant and controller (s, xhat, q)."""

    x: Array     # (nx, batch)
    xhat: Array  # (nxhat, batch)
    s: Array     # (ns, batch)
    q: Array     # (nq, batch)


class YoulaSignals(NamedTuple):
    """Signals formed at step t from the state at step t (before the update)."""

    y: Array       # (ny, batch)
    yhat: Array    # (ny, batch)
    ytilde: Array  # (ny, batch)
    uhat: Array    # (nu, batch)
    utilde: Array  # (nu, batch)
    u: Array       # (nu, batch)


class YoulaTrajectory(NamedTuple):
    """Time-first trajectories of a closed-loop rollout of T steps.

    States have T + 1 entries (index 0 is the initial condition); signals formed
    during a step have T entries, entry t computed from state entry t.
    """

    x: Array       # (T+1, nx, batch)
    xhat: Array    # (T+1, nxhat, batch)
    s: Array       # (T+1, ns, batch)
    q: Array       # (T+1, nq, batch)
    y: Array       # (T, ny, batch)
    yhat: Array    # (T, ny, batch)
    ytilde: Array  # (T, ny, batch)
    uhat: Array    # (T, nu, batch)
    utilde: Array  # (T, nu, batch)
    u: Array       # (T, nu, batch)


# --------------------------------------------------------------------------- step

def youla_step(
    plant: Plant,
    observer: Observer,
    base: BaseController,
    youla: YoulaParameter,
    state: YoulaState,
    w: Array,
    eta: Array | None = None,
    v: Array | None = None,
) -> tuple[YoulaState, YoulaSignals]:
    """One step of the plant in closed loop with the Youla controller.

    Implements eqs. (eqn:system), (eqn:innovations) and (eqn:youla-ctrl) of the
    paper: all signals at step t come from the state at step t, then every state
    is updated with these old values.

    Parameters
    ----------
    plant, observer, base, youla : Plant, Observer, BaseController, YoulaParameter
    state : YoulaState
        ``x (nx, B)``, ``xhat (nxhat, B)``, ``s (ns, B)``, ``q (nq, B)`` at step t.
    w : ndarray, shape (nx, B)
        Process disturbance at step t.
    eta : ndarray, shape (neta, B), optional
        Known exogenous input at step t; zero if omitted.
    v : ndarray, shape (ny, B), optional
        Measurement noise at step t; zero if omitted.

    Returns
    -------
    state_next : YoulaState
        The state at step t + 1.
    signals : YoulaSignals
        ``y, yhat, ytilde (ny, B)`` and ``uhat, utilde, u (nu, B)`` at step t.
    """
    x, xhat, s, q = state
    batch = x.shape[-1]
    if eta is None:
        eta = np.zeros((plant.neta, batch))
    if v is None:
        v = np.zeros((plant.ny, batch))

    y = plant.h(x) + v                      # (ny, B)
    yhat = observer.h_o(xhat)               # (ny, B)
    ytilde = y - yhat                       # (ny, B) the "surprise"
    uhat = base.k(s, eta, y)                # (nu, B)
    utilde = youla.h_q(q, eta, ytilde)      # (nu, B)
    u = uhat + utilde                       # (nu, B)

    # All four updates read the step-t values above, never each other's new state.
    x_next = plant.f(x, eta, u) + w         # (nx, B)
    xhat_next = observer.f_o(xhat, eta, u, y)
    s_next = base.f_b(s, eta, u, y)
    q_next = youla.f_q(q, eta, ytilde)

    return (YoulaState(x_next, xhat_next, s_next, q_next),
            YoulaSignals(y, yhat, ytilde, uhat, utilde, u))


# --------------------------------------------------------------------------- rollout

def simulate_youla(
    plant: Plant,
    observer: Observer,
    base: BaseController,
    youla: YoulaParameter,
    x0: Array,
    xhat0: Array,
    W: Array,
    eta: Array | None = None,
    V: Array | None = None,
    s0: Array | None = None,
    q0: Array | None = None,
) -> YoulaTrajectory:
    """Roll the closed loop forward for T = ``W.shape[0]`` steps.

    Parameters
    ----------
    plant, observer, base, youla : Plant, Observer, BaseController, YoulaParameter
    x0 : ndarray, shape (nx, B)
        Initial plant state.
    xhat0 : ndarray, shape (nxhat, B)
        Initial observer state.
    W : ndarray, shape (T, nx, B)
        Process disturbances, time-first.
    eta : ndarray, shape (T, neta, B), optional
        Known exogenous inputs; zero if omitted.
    V : ndarray, shape (T, ny, B), optional
        Measurement noise; zero if omitted.
    s0 : ndarray, shape (ns, B), optional
        Initial base-controller state; zero if omitted.
    q0 : ndarray, shape (nq, B), optional
        Initial Youla-parameter state; zero if omitted.

    Returns
    -------
    YoulaTrajectory
        States of shape ``(T+1, n, B)`` and step signals of shape ``(T, n, B)``.
    """
    x0 = np.asarray(x0, dtype=float)
    xhat0 = np.asarray(xhat0, dtype=float)
    W = np.asarray(W, dtype=float)
    horizon, _, batch = W.shape
    if s0 is None:
        s0 = np.zeros((base.ns, batch))
    if q0 is None:
        q0 = np.zeros((youla.nq, batch))

    state = YoulaState(x0, xhat0, np.asarray(s0, dtype=float), np.asarray(q0, dtype=float))
    states = [state]
    signals = []
    for t in range(horizon):
        eta_t = None if eta is None else eta[t]
        v_t = None if V is None else V[t]
        state, sig = youla_step(plant, observer, base, youla, state, W[t], eta_t, v_t)
        states.append(state)
        signals.append(sig)

    # Stack lists of per-step records field by field into time-first arrays.
    stacked_states = YoulaState(*(np.stack(f) for f in zip(*states)))
    if signals:
        stacked_signals = YoulaSignals(*(np.stack(f) for f in zip(*signals)))
    else:  # T = 0: empty signal arrays with the right trailing shapes
        sig0 = youla_step(plant, observer, base, youla, state,
                          np.zeros_like(x0))[1]
        stacked_signals = YoulaSignals(*(np.zeros((0,) + a.shape) for a in sig0))
    return YoulaTrajectory(*stacked_states, *stacked_signals)
