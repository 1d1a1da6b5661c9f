"""The nonlinear example's training window (Fig 7) as one loop over window buffers.

The generic closed loop (:func:`youla_ref.loop.loss_and_grad`) steps the plant, the
observer, the base controller and the cost of :mod:`youla_ref.systems.nonlinear` through
their blocks, each step and each adjoint returning fresh arrays and caches: about 80
NumPy calls and as many Python calls per step around the REN. Here the same window is
written out for this one loop, with the models of an ensemble side by side (column
l B + b, :func:`.recurrent.columns`) and the REN as a
:class:`youla_ref.fast.window.LoopWindow`:

* the plant state and the observer state are one buffer ``S`` (T + 1, 2, 3, L B), so
  that the vector field f of eq. (37), which the observer copies noise-free, is
  evaluated for both at once (``S[t, 0]`` = x_t, ``S[t, 1]`` = xhat_t); the observer's
  correction L (y - C xhat) = (ytilde2 - ytilde1) e3 reuses the innovation ytilde that
  the REN reads;
* the economic cost (39) and its cotangent are evaluated for the whole window at once
  after the forward loop;
* the adjoint is the same recursion transposed: the two copies of f's Jacobian
  transposed at once, then the observer's correction, the base controller, the REN's
  step adjoint and the measurement.

About 20 NumPy calls per step forward and 30 backward besides the REN. Measured with
``python benchmarks/compare_trees.py`` (2-core Intel Xeon @ 2.00GHz, T = 200, batch 32),
a one-seed window takes 0.55-0.84x the time of the generic loop with a
:class:`~youla_ref.fast.window.RENWindow` and a 10-seed window 0.99-1.01x (bound by the
REN itself), about 1.28x and 1.25x the REN's floor (``benchmarks/bench_rollout.py``).
Equal to the reference to rounding (``tests/unit/test_fast.py``: loss, every gradient array and the
final state, 1e-12, one model and an ensemble); :func:`youla_ref.fast.loss_and_grad`
takes this path whenever :func:`supports` says so.
"""
from __future__ import annotations

from typing import Any

import numpy as np

from .. import blocks, loop, ren
from ..systems import nonlinear as nl
from .recurrent import check_inputs, columns, per_model
from .window import LoopWindow

__all__ = ["supports", "loss_and_grad"]


def supports(task: Any, policy: Any, theta: Any) -> bool:
    """True for the nonlinear example's plant, observer and economic cost with a static
    base controller, a Youla policy without filters or the known input eta, and REN
    parameters (one model or one ensemble axis)."""
    return (isinstance(theta, ren.DirectREN)                 # one ensemble axis at most
            and policy.architecture == "youla" and policy.W1 is None and policy.W2 is None
            and not task.n_eta and not policy.eta_to_model
            and isinstance(task.plant, nl.NonlinearPlant)
            and isinstance(task.observer, nl.NonlinearObserver)
            and isinstance(task.base, blocks.BaseController)
            and isinstance(task.cost, nl.EconomicCost)
            and task.plant.dt == task.observer.dt)


def _field(S: np.ndarray, u: np.ndarray, F: np.ndarray, tmp: np.ndarray) -> None:
    """F = f(S, u) of eq. (37) for both copies, S and F (2, 3, n), u (1, n), tmp (2, n):
    [-x1 + x3;  x1^2 - x2 - 2 x1 x3 + x3;  -x2 + u] (the reference's order of operations)."""
    x1, x2, x3 = S[:, 0], S[:, 1], S[:, 2]
    np.subtract(x3, x1, out=F[:, 0])
    f1 = F[:, 1]
    np.multiply(x1, x1, out=f1)
    np.subtract(f1, x2, out=f1)
    np.multiply(x1, 2.0, out=tmp)
    np.multiply(tmp, x3, out=tmp)
    np.subtract(f1, tmp, out=f1)
    np.add(f1, x3, out=f1)
    np.subtract(u, x2, out=F[:, 2])


def _field_vjp(J1: np.ndarray, J3: np.ndarray, D: np.ndarray, out: np.ndarray,
               tmp: np.ndarray) -> None:
    """out += (df/dx)^T D for both copies (f_vjp of the reference), D and out (2, 3, n),
    tmp (2, n), with the Jacobian's entries J1 = 2 x1 - 2 x3 and J3 = 1 - 2 x1 (2, n):
    with a = D, [-a1 + J1 a2;  -a2 - a3;  a1 + J3 a2]."""
    a1, a2, a3 = D[:, 0], D[:, 1], D[:, 2]
    np.multiply(J1, a2, out=tmp)
    np.subtract(tmp, a1, out=tmp)
    np.add(out[:, 0], tmp, out=out[:, 0])
    np.add(a2, a3, out=tmp)
    np.subtract(out[:, 1], tmp, out=out[:, 1])
    np.multiply(J3, a2, out=tmp)
    np.add(tmp, a1, out=tmp)
    np.add(out[:, 2], tmp, out=out[:, 2])


def loss_and_grad(task: Any, policy: Any, theta: ren.DirectREN, state0: loop.LoopState,
                  W: np.ndarray, V: np.ndarray, loss_divisor: int | None = None):
    """:func:`youla_ref.loop.loss_and_grad` (same contract and results to rounding) for
    the nonlinear example's Youla-REN window (module docstring).

    theta : DirectREN, one model or an ensemble (L,);  state0 : loop.LoopState with x,
    xhat (*lead, 3, B), q (*lead, nx, B), empty s2, s1;  W (T, *lead, 3, B), V (T, *lead,
    2, B). Returns (loss () or (L,), theta_bar, state_T)."""
    e, prep_cache = ren.direct_to_explicit(theta)
    check_inputs(task, e, {"x": 3, "xhat": 3, "s2": 0, "s1": 0}, state0, W, V)
    single = e.lead == ()
    if single:                      # one model: lead () throughout, its columns are its own
        W, V = W[:, None], V[:, None]
    horizon, L, B = W.shape[0], W.shape[1], W.shape[-1]
    models_of = (lambda A: A) if single else (lambda A: per_model(A, L))   # (L, ., B) views
    n, dt = L * B, task.plant.dt
    Kx, Ky = task.base.Kx, task.base.Ky
    KyT, KxT = np.ascontiguousarray(Ky.T), np.ascontiguousarray(Kx.T)
    use_kx = bool(np.any(Kx))                         # the example's Kx is 0
    window = LoopWindow(e, state0.q, horizon)
    Wc, Vc = columns(W), columns(V)                   # (T, 3, n), (T, 2, n)
    S = np.empty((horizon + 1, 2, 3, n))              # [x_t; xhat_t]
    S[0, 0], S[0, 1] = ((state0.x, state0.xhat) if single
                        else (columns(state0.x), columns(state0.xhat)))
    U = np.empty((horizon, 1, n))
    y, yt, ut = np.empty((2, n)), np.empty((2, n)), np.empty((1, n))
    yt_models, ut_models = models_of(yt), models_of(ut)
    F, tmp, corr, kx = np.empty((2, 3, n)), np.empty((2, n)), np.empty(n), np.empty((1, n))
    for t in range(horizon):
        s, u = S[t], U[t]
        np.add(s[0, 1:], Vc[t], out=y)                             # 1 y = C x + v
        np.subtract(y, s[1, 1:], out=yt)                           # 2 ytilde = y - C xhat
        np.copyto(window.input(t), yt_models)                      #   the REN's input
        window.step(t, ut_models)                                  # 4 utilde (no filters)
        np.matmul(Ky, y, out=u)                                    # 6 u = Kx xhat + Ky y + utilde
        if use_kx:
            np.matmul(Kx, s[1], out=kx)
            np.add(u, kx, out=u)
        np.add(u, ut, out=u)
        _field(s, u, F, tmp)                                       # f(x, u), f(xhat, u)
        np.subtract(yt[1], yt[0], out=corr)                        # L (y - C xhat), row 3
        np.add(F[1, 2], corr, out=F[1, 2])
        np.multiply(F, dt, out=F)
        nxt = S[t + 1]
        np.add(s, F, out=nxt)                                      # 7, 9 Euler steps
        np.add(nxt[0], Wc[t], out=nxt[0])                          #   plant noise
    # the economic cost (39) of the whole window, and its cotangent
    c = task.cost
    abs_u = np.abs(U)                                              # (T, 1, n)
    excess = abs_u - c.u_max
    G = np.sum(abs_u + c.weight * np.maximum(excess, 0.0), axis=-2)   # (T, n)
    divisor = horizon if loss_divisor is None else loss_divisor
    loss = G.reshape(horizon, L, B).sum(axis=0).mean(axis=-1) / divisor
    gbar = 1.0 / (divisor * B)
    U_bar = gbar * np.sign(U) * (1.0 + c.weight * (excess > 0.0))  # direct terms of u_t
    # f's Jacobian entries of the whole window, both copies: 2 x1 - 2 x3, 1 - 2 x1
    X1, X3 = S[:horizon, :, 0], S[:horizon, :, 2]                 # (T, 2, n)
    J1 = 2.0 * X1 - 2.0 * X3
    J3 = 1.0 - 2.0 * X1
    # the reverse loop: Lam = [x_bar; xhat_bar] of step t + 1, then of step t
    Lam, Lam_prev = np.zeros((2, 3, n)), np.empty((2, 3, n))
    D = np.empty((2, 3, n))
    u_bar, y_bar, ky = np.empty((1, n)), np.empty((2, n)), np.empty((2, n))
    u_models, y_models, d3_models = models_of(u_bar), models_of(y_bar), models_of(D[1, 2:3])
    for t in reversed(range(horizon)):
        np.multiply(Lam, dt, out=D)                                # dt [x_bar; xhat_bar]+
        np.copyto(Lam_prev, Lam)                                   # the identity of Euler
        _field_vjp(J1[t], J3[t], D, Lam_prev, tmp)                 # 9, 7 through f
        d_hat3 = D[1, 2]                                           # dt xhat_bar+, row 3
        np.add(U_bar[t], D[0, 2], out=u_bar)                       # 8, 9, 7 u's cotangent
        np.add(u_bar, d_hat3, out=u_bar)
        if use_kx:
            np.add(Lam_prev[1], KxT @ u_bar, out=Lam_prev[1])
        r_bar = window.step_vjp(t, u_models)                       # 4 through the REN (L, 2, B)
        # ytilde's cotangent: the REN's, and L' (dt xhat_bar+) of the observer's correction
        np.subtract(r_bar[..., 0:1, :], d3_models, out=y_models[..., 0:1, :])
        np.add(r_bar[..., 1:2, :], d3_models, out=y_models[..., 1:2, :])
        np.subtract(Lam_prev[1, 1:], y_bar, out=Lam_prev[1, 1:])   # 2 ytilde = y - C xhat
        np.matmul(KyT, u_bar, out=ky)
        np.add(y_bar, ky, out=y_bar)                               # 6 base controller
        np.add(Lam_prev[0, 1:], y_bar, out=Lam_prev[0, 1:])        # 1 y = C x + v
        Lam, Lam_prev = Lam_prev, Lam
    theta_bar = ren.direct_to_explicit_vjp(window.params_vjp(), prep_cache)
    state_T = loop.LoopState(x=np.array(models_of(S[horizon, 0])),
                             xhat=np.array(models_of(S[horizon, 1])),
                             s2=np.array(state0.s2), q=window.state(horizon),
                             s1=np.array(state0.s1))
    return (loss[0] if single else loss), theta_bar, state_T
