"""Fast path for LTI closed loops with a REN: the loop as one linear system + neurons.

When the plant, observer, base controller and filters are linear (Doyle's example,
the cart-pole at a single mass) and the learned model is a REN, the closed loop of
:mod:`youla_ref.loop` is itself a linear system in feedback with the REN's
equilibrium layer. With the loop state z = [x; xhat; s2; q; s1] and the noise
nu = [w; v], every signal is affine in (z, w_n, nu) (w_n = the REN's neurons)::

    v_in_t  = Cv z_t + Dv nu_t + bv                 (neuron input)
    w_t     = sigma(D11 w_t + v_in_t)               (equilibrium layer)
    z_{t+1} = Ez z_t + Gz w_t + Fz nu_t + cz
    u_t     = Eu z_t + Gu w_t + Fu nu_t + cu,   x_t = Px z_t,   g_t = x'Qx + u'Ru

The composite matrices are built once per window from the explicit REN and the task
(:func:`compose`), the noise terms ``Dv nu + bv`` etc. for the whole window in one
product each, so a step is three small products and the neuron loop. The adjoint is
the transposed recursion, lambda_t = Ez' lambda_{t+1} + Cv' v_in_bar_t + (cost terms),
and the REN's parameter cotangents come from the REN-level signals and cotangents
(q, r, w; q_next_bar, out_bar, v_in_bar) through :func:`ren.outer_products`, exactly
as in the generic path. Results equal the generic path to rounding (the fused-loop
tests in test_fast.py); :func:`youla_ref.fast.loss_and_grad` uses this path whenever
:func:`supports` says it applies. Measured with ``python benchmarks/bench_rollout.py
--workloads doyle`` (2 x Intel(R) Xeon(R) Processor @ 2.00GHz, BLAS 1 thread, medians of
7), a Doyle training window (T = 200, batch 50, forward + BPTT) takes 24 ms fused against
190 ms generic for one model and 114 ms against 378 ms for a 10-seed ensemble; its step
buffers took it to 0.68x (one model) and 0.82x (10 seeds) of its time before them
(``python benchmarks/compare_trees.py``).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .. import blocks, loop, models, ren
from ..arrays import fold_time
from .equilibrium import FastREN, Substitution, sigma_prime

__all__ = ["supports", "compose", "Composite", "loss_and_grad", "simulate"]


def supports(task: Any, policy: Any, theta: Any) -> bool:
    """True for a shared-matrix LinearPlant, a LinearObserver (unless black-box), a
    QuadraticCost, linear filters and REN parameters, in a loop without the known input
    eta (the composite has no eta columns; such loops take the generic path)."""
    return (isinstance(theta, ren.DirectREN)
            and not task.n_eta and not policy.eta_to_model
            and isinstance(task.plant, blocks.LinearPlant) and not task.plant.per_sample
            and isinstance(task.cost, blocks.QuadraticCost)
            and (policy.architecture == "blackbox"
                 or isinstance(task.observer, blocks.LinearObserver)))


class Composite(NamedTuple):
    """Composite matrices (see module docstring) and the index ranges of z's parts."""

    Cv: np.ndarray      # neuron input v_in = Cv z + Dv nu + bv
    Dv: np.ndarray
    bv: np.ndarray
    Ez: np.ndarray
    Gz: np.ndarray
    Fz: np.ndarray
    cz: np.ndarray
    Eu: np.ndarray
    Gu: np.ndarray
    Fu: np.ndarray
    cu: np.ndarray
    Er: np.ndarray      # REN input r = Er z + Fr nu
    Fr: np.ndarray
    out_u: np.ndarray   # d u / d out   (nu, n_out): D1f
    out_z: np.ndarray   # d z+ / d out through s1: B1f, placed on the s1 rows
    parts: dict         # name -> slice of z


def _blocks_row(items, widths, lead, rows):
    """Concatenate column blocks (None = zeros) of height ``rows``, broadcasting lead."""
    cols = []
    for M, w in zip(items, widths):
        if M is None:
            cols.append(np.zeros(lead + (rows, w)))
        else:
            cols.append(np.broadcast_to(M, lead + (rows, w)))
    return np.concatenate(cols, axis=-1)


def compose(task: Any, policy: Any, e: ren.ExplicitREN) -> Composite:
    """Build the composite matrices of the closed loop (see module docstring)."""

    arch = policy.architecture
    P = task.plant
    nx, nu, nw, ny = P.sizes
    n_in, nq, n_out = models.sizes(e)
    W2, W1 = loop.filter_or_identity(policy.W2, ny), loop.filter_or_identity(policy.W1, n_out)
    n2, n1 = W2.sizes[0], W1.sizes[0]
    no = 0 if arch == "blackbox" else task.observer.nx
    lead = e.A.shape[:-2]
    widths = (nx, no, n2, nq, n1)
    offsets = np.cumsum((0,) + widths)
    parts = {k: slice(offsets[i], offsets[i + 1])
             for i, k in enumerate(("x", "xhat", "s2", "q", "s1"))}
    nz, nn = int(offsets[-1]), nw + ny
    # y = C x + v
    Ey = _blocks_row([P.C, None, None, None, None], widths, lead, ny)
    Fy = np.broadcast_to(np.concatenate([np.zeros((ny, nw)), np.eye(ny)], axis=1), lead + (ny, nn))
    # filter input: ytilde = y - C_o xhat (youla) or y
    if arch == "youla":
        Ee = Ey - _blocks_row([None, task.observer.C, None, None, None], widths, lead, ny)
    else:
        Ee = Ey
    Fe = Fy
    # r = C2f s2 + D2f e_in
    Er = W2.D @ Ee + _blocks_row([None, None, W2.C, None, None], widths, lead, W2.C.shape[0])
    Fr = W2.D @ Fe
    # v_in = C1 q + D12 r + bv
    Cv = _blocks_row([None, None, None, e.C1, None], widths, lead, e.C1.shape[-2]) + e.D12 @ Er
    Dv = e.D12 @ Fr
    # out = C2 q + D21 w + D22 r + by
    Eo = _blocks_row([None, None, None, e.C2, None], widths, lead, n_out) + e.D22 @ Er
    Go, Fo, co = e.D21, e.D22 @ Fr, e.by
    # utilde = C1f s1 + D1f out
    Eut = _blocks_row([None, None, None, None, W1.C], widths, lead, W1.C.shape[0]) + W1.D @ Eo
    Gut, Fut, cut = W1.D @ Go, W1.D @ Fo, W1.D @ co
    # u = Kx xhat + Ky y + utilde (black-box: u = utilde)
    if arch == "blackbox":
        Eu, Fu = Eut, Fut
    else:
        B = task.base
        Eu = _blocks_row([None, B.Kx, None, None, None], widths, lead, nu) + B.Ky @ Ey + Eut
        Fu = B.Ky @ Fy + Fut
    Gu, cu = Gut, cut
    # next state, block row by block row
    rows_E, rows_G, rows_F, rows_c = [], [], [], []
    Fw = np.broadcast_to(np.concatenate([P.Bw, np.zeros((nx, ny))], axis=1), lead + (nx, nn))
    rows_E.append(_blocks_row([P.A, None, None, None, None], widths, lead, nx) + P.B @ Eu)
    rows_G.append(P.B @ Gu)
    rows_F.append(P.B @ Fu + Fw)
    rows_c.append(P.B @ cu)
    if no:
        O = task.observer
        rows_E.append(_blocks_row([None, O.A - O.L @ O.C, None, None, None], widths, lead, no)
                      + O.B @ Eu + O.L @ Ey)
        rows_G.append(O.B @ Gu)
        rows_F.append(O.B @ Fu + O.L @ Fy)
        rows_c.append(O.B @ cu)
    rows_E.append(_blocks_row([None, None, W2.A, None, None], widths, lead, n2) + W2.B @ Ee)
    rows_G.append(np.zeros(lead + (n2, e.D11.shape[-1])))
    rows_F.append(W2.B @ Fe)
    rows_c.append(np.zeros(lead + (n2, 1)))
    rows_E.append(_blocks_row([None, None, None, e.A, None], widths, lead, nq) + e.B2 @ Er)
    rows_G.append(np.broadcast_to(e.B1, lead + e.B1.shape[-2:]))
    rows_F.append(e.B2 @ Fr)
    rows_c.append(np.broadcast_to(e.bx, lead + e.bx.shape[-2:]))
    rows_E.append(_blocks_row([None, None, None, None, W1.A], widths, lead, n1) + W1.B @ Eo)
    rows_G.append(W1.B @ Go)
    rows_F.append(W1.B @ Fo)
    rows_c.append(W1.B @ co)
    cat = lambda rows: np.concatenate([np.broadcast_to(r, lead + r.shape[-2:]) for r in rows],  # noqa: E731
                                      axis=-2)
    out_z = np.zeros(lead + (nz, n_out))
    out_z[..., parts["s1"], :] = W1.B
    return Composite(Cv=Cv, Dv=Dv, bv=e.bv, Ez=cat(rows_E), Gz=cat(rows_G), Fz=cat(rows_F),
                     cz=cat(rows_c), Eu=Eu, Gu=np.broadcast_to(Gu, lead + Gu.shape[-2:]),
                     Fu=np.broadcast_to(Fu, lead + (nu, nn)), cu=np.broadcast_to(cu, lead + (nu, 1)),
                     Er=Er, Fr=np.broadcast_to(Fr, lead + Fr.shape[-2:]),
                     out_u=np.broadcast_to(W1.D, lead + W1.D.shape), out_z=out_z, parts=parts)


def _unpack(z: np.ndarray, parts: dict, state_type):
    return state_type(**{k: np.array(z[..., s, :]) for k, s in parts.items()})


def _apply(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """M @ X for a whole window, X (T, *lead, n, B) and M (*lead, m, n) or (m, n): one
    product per model with time and batch folded into the columns (fold_time), instead
    of T x S tiny stacked products. Returns (T, *lead, m, B), a strided view. Used on
    contiguous windows only: on a strided view (a part of the step buffers) the copy
    that folding needs costs more than it saves."""
    horizon, batch = X.shape[0], X.shape[-1]
    Y = M @ fold_time(X)                                               # (*lead, m, T B)
    return np.moveaxis(Y.reshape(Y.shape[:-1] + (horizon, batch)), -2, 0)


def _forward(task, policy, e: ren.ExplicitREN, state0, W, V):
    """The fused forward pass: (comp, Z (T+1, *lead, nz, B), Wn (T, *lead, nv, B), U, G,
    nu_all, plan).

    Per step: the neuron input ``v_in_t = Cv z_t + Nv_t`` straight into the neuron loop's
    work array, the loop, then ``z_{t+1} = [Ez Gz] [z_t; w_t] + Nz_t`` as one product
    (Nv, Nz: the window's noise terms, formed beforehand) in a buffer ``ZW[t] = [z_t;
    w_t]``."""
    comp = compose(task, policy, e)
    nu_all = np.concatenate([W, V], axis=-2)                           # (T, *lead, nn, B)
    Nv_in = _apply(comp.Dv, nu_all) + comp.bv                          # whole window at once
    Nz = _apply(comp.Fz, nu_all) + comp.cz
    horizon, lead, batch = W.shape[0], state0.x.shape[:-2], state0.x.shape[-1]
    nz, nv = comp.Ez.shape[-1], e.D11.shape[-1]
    EG = np.concatenate([comp.Ez, comp.Gz], axis=-1)                   # z+ = EG [z; w] + Nz
    ZW = np.empty((horizon + 1,) + lead + (nz + nv, batch))            # [z_t; w_t]
    ZW[0, ..., :nz, :] = loop.stack_state(state0)
    ZW[horizon, ..., nz:, :] = 0.0                                     # w_T: never computed
    plan = Substitution(e.D11)
    work = plan.work(batch)
    for t in range(horizon):
        zw = ZW[t]
        np.matmul(comp.Cv, zw[..., :nz, :], out=work.w)
        np.add(work.w, Nv_in[t], out=work.w)                           # v_in_t
        plan.forward(work, e.activation)                               # w_t, in place
        np.copyto(zw[..., nz:, :], work.w)
        nxt = ZW[t + 1, ..., :nz, :]
        np.matmul(EG, zw, out=nxt)
        np.add(nxt, Nz[t], out=nxt)
    Z, Wn = ZW[:, ..., :nz, :], ZW[:horizon, ..., nz:, :]
    U = comp.Eu @ Z[:-1] + comp.Gu @ Wn + _apply(comp.Fu, nu_all) + comp.cu
    X = Z[:, ..., comp.parts["x"], :]                                   # U: (T, *lead, nu, B)
    Qc, Rc = task.cost.Qc, task.cost.Rc
    G = np.sum(X[:-1] * (Qc @ X[:-1]), axis=-2) + np.sum(U * _apply(Rc, U), axis=-2)
    return comp, Z, Wn, U, G, nu_all, plan


def loss_and_grad(task, policy, theta: ren.DirectREN, state0, W, V, loss_divisor=None):
    """Same contract as :func:`loop.loss_and_grad`, through the fused loop.

    The adjoint is the transposed recursion: per step ``w_bar_t = Gz' lambda_{t+1} +
    Wd_t`` straight into the back substitution's work array, the back substitution, then
    ``lambda_t = [Ez' Cv'] [lambda_{t+1}; v_in_bar_t] + d_t`` as one product (d_t, Wd_t:
    the cost's direct terms) in a buffer ``LV[t+1] = [lambda_{t+1}; v_in_bar_t]``. (Merging
    the two products into one, with Gz' [Ez' Cv'] precomputed, saves a call per step but
    adds flops; on the 10-seed Doyle ensemble it was slower.)"""
    loop.check_noise(task, state0, W, V)
    e, prep_cache = ren.direct_to_explicit(theta)
    comp, Z, Wn, U, G, nu_all, plan = _forward(task, policy, e, state0, W, V)
    horizon, batch = G.shape[0], G.shape[-1]
    lead, nz, nv = Z.shape[1:-2], Z.shape[-2], Wn.shape[-2]
    divisor = horizon if loss_divisor is None else loss_divisor
    loss = G.sum(axis=0).mean(axis=-1) / divisor
    gbar = 1.0 / (divisor * batch)
    Qc, Rc = task.cost.Qc, task.cost.Rc
    xs = comp.parts["x"]
    # cost cotangents for the whole window: g = x'Qx + u'Ru
    U_bar = gbar * _apply(Rc + Rc.T, U)                                # (T, *lead, nu, B)
    X_bar = gbar * ((Qc + Qc.T) @ Z[:-1, ..., xs, :])
    Zd_bar = np.ascontiguousarray(_apply(blocks.T(comp.Eu), U_bar))     # direct z terms
    Zd_bar[..., xs, :] += X_bar
    Wd_bar = _apply(blocks.T(comp.Gu), U_bar)                            # direct neuron terms
    EzT, GzT, CvT = blocks.T(comp.Ez), blocks.T(comp.Gz), blocks.T(comp.Cv)
    EC = np.concatenate([EzT, CvT], axis=-1)                # lambda_t = EC [lambda_{t+1}; v_bar_t] + d_t
    LV = np.empty((horizon + 1,) + lead + (nz + nv, batch))            # [lambda_t; v_in_bar_{t-1}]
    LV[horizon, ..., :nz, :] = 0.0                                     # lambda_T = 0: detached
    LV[0, ..., nz:, :] = 0.0                                           # v_bar_{-1}: never formed
    work = plan.work(batch)
    for t in reversed(range(horizon)):
        lv = LV[t + 1]
        np.matmul(GzT, lv[..., :nz, :], out=work.g)
        np.add(work.g, Wd_bar[t], out=work.g)                          # w_bar_t
        sigma_prime(e.activation, Wn[t], work.J)
        plan.backward(work)                                            # v_in_bar_t, in place
        np.copyto(lv[..., nz:, :], work.g)
        prev = LV[t, ..., :nz, :]
        np.matmul(EC, lv, out=prev)
        np.add(prev, Zd_bar[t], out=prev)
    Lam_next, V_in_bar = LV[1:, ..., :nz, :], LV[1:, ..., nz:, :]
    # REN-level signals and cotangents, then one product per REN parameter
    qs = comp.parts["q"]
    R_in = comp.Er @ Z[:-1] + _apply(comp.Fr, nu_all)                        # REN input r_t
    u_total_bar = U_bar + _u_bar_from_next(task, policy, comp, Lam_next)
    Out_bar = _apply(blocks.T(comp.out_u), u_total_bar) + blocks.T(comp.out_z) @ Lam_next
    e_bar = ren.outer_products(fold_time(Lam_next[..., qs, :]), fold_time(Out_bar),
                               fold_time(V_in_bar), fold_time(Z[:-1, ..., qs, :]),
                               fold_time(R_in), fold_time(Wn), e.activation)
    theta_bar = ren.direct_to_explicit_vjp(e_bar, prep_cache)
    return loss, theta_bar, _unpack(Z[horizon], comp.parts, loop.LoopState)


def _u_bar_from_next(task, policy, comp: Composite, Lam_next: np.ndarray) -> np.ndarray:
    """Cotangent of u_t through x_{t+1} and xhat_{t+1} (u enters B u and B_o u)."""
    u_bar = blocks.T(task.plant.B) @ Lam_next[..., comp.parts["x"], :]
    if policy.architecture != "blackbox":
        u_bar = u_bar + blocks.T(task.observer.B) @ Lam_next[..., comp.parts["xhat"], :]
    return u_bar


def simulate(task, policy, theta: ren.DirectREN, state0, W, V):
    """Forward-only fused rollout: (X, Xhat, U, Y, G, state_T) as a loop.Trajectory."""
    loop.check_noise(task, state0, W, V)
    e = theta.e if isinstance(theta, FastREN) else ren.direct_to_explicit(theta)[0]
    comp, Z, Wn, U, G, nu_all, _ = _forward(task, policy, e, state0, W, V)
    Y = task.plant.C @ Z[:-1, ..., comp.parts["x"], :] + V
    return loop.Trajectory(Z[:, ..., comp.parts["x"], :], Z[:, ..., comp.parts["xhat"], :], U, Y, G,
                      _unpack(Z[-1], comp.parts, loop.LoopState))
