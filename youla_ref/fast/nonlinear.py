"""The nonlinear example's training window (Fig 7) as one loop over window buffers.

The generic closed loop (:func:`youla_ref.loop.loss_and_grad`) steps the plant, the
observer, the base controller and the cost of :mod:`youla_ref.systems.nonlinear` through
their blocks, each step and each adjoint returning fresh arrays and caches: about 80
NumPy calls and as many Python calls per step around the REN. Here the same window is
written out for this one loop, with the models of an ensemble side by side (column
l B + b, :func:`.recurrent.columns`) and the REN as a
:class:`youla_ref.fast.window.LoopWindow`:

* the plant state and the observer state are one buffer ``S`` (T + 1, 2, 3, L B), so
  that the vector field f of eq. (37), which the observer copies noise-free, is one
  call of the example's own :func:`~youla_ref.systems.nonlinear.f` for both at once
  (``S[t, 0]`` = x_t, ``S[t, 1]`` = xhat_t), and its adjoint one call of ``f_vjp``; the
  observer's correction L (y - C xhat) = (ytilde2 - ytilde1) e3 reuses the innovation
  ytilde that the REN reads;
* the stage cost and its cotangent are the task's own ``stage`` and ``stage_vjp``,
  called once for the whole window (time as a leading axis) after the forward loop;
* the adjoint is the same recursion transposed: f for both copies, then the observer's
  correction, the base controller, the REN's step adjoint and the measurement.

About 35 NumPy calls per step forward and 45 backward besides the REN (f and its
adjoint written out in place here instead measured 1.5-1.8% faster: not worth a second
copy of them). Measured with
``python benchmarks/compare_trees.py`` (2-core Intel Xeon @ 2.00GHz, T = 200, batch 32),
a one-seed window takes 0.55-0.84x the time of the generic loop with a
:class:`~youla_ref.fast.window.RENWindow` and a 10-seed window 0.83-1.01x (bound by the
REN itself), 1.27-1.37x and 1.17-1.27x the REN's floor (``benchmarks/bench_rollout.py``).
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
    corr, kx = np.empty(n), np.empty((1, n))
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
        F, _ = nl.f(s, u)                                          # f(x, u), f(xhat, u)
        np.subtract(yt[1], yt[0], out=corr)                        # L (y - C xhat), row 3
        np.add(F[1, 2], corr, out=F[1, 2])
        np.multiply(F, dt, out=F)
        nxt = S[t + 1]
        np.add(s, F, out=nxt)                                      # 7, 9 Euler steps
        np.add(nxt[0], Wc[t], out=nxt[0])                          #   plant noise
    # the stage cost of the whole window (time is a leading axis), and its cotangent
    G, cost_cache = task.cost.stage(S[:horizon, 0], U)            # (T, n)
    divisor = horizon if loss_divisor is None else loss_divisor
    loss = G.reshape(horizon, L, B).sum(axis=0).mean(axis=-1) / divisor
    _, U_bar = task.cost.stage_vjp(np.full(G.shape, 1.0 / (divisor * B)), cost_cache)
    # the reverse loop: Lam = [x_bar; xhat_bar] of step t + 1, then of step t
    Lam, Lam_prev = np.zeros((2, 3, n)), np.empty((2, 3, n))
    D = np.empty((2, 3, n))
    u_bar, y_bar, ky = np.empty((1, n)), np.empty((2, n)), np.empty((2, n))
    u_models, y_models, d3_models = models_of(u_bar), models_of(y_bar), models_of(D[1, 2:3])
    for t in reversed(range(horizon)):
        np.multiply(Lam, dt, out=D)                                # dt [x_bar; xhat_bar]+
        x_bar_f, u_bar_f = nl.f_vjp(D, nl.FieldCache(S[t, :, 0], S[t, :, 2]))
        np.add(Lam, x_bar_f, out=Lam_prev)                         # 9, 7 Euler steps through f
        np.add(U_bar[t], u_bar_f[0], out=u_bar)                    # 8, 9, 7 u's cotangent
        np.add(u_bar, u_bar_f[1], out=u_bar)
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
