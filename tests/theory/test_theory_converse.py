"""Converse results and the frequency-weighted small gain, as property tests.

Theorem 6 with Corollaries 2-3 (Sec. VI, "Converse Results") exercise
:mod:`youla_ref.theory.converse`; Proposition 2 (Sec. V-D) runs on the cart-pole of the
paper's Sec. VII-D ("Robust Stability with Model Uncertainty"): its base LQG loop, the
weighting filter W2 and the bound ||W2 G_d||_inf of Table 2.

=================================================== ============================== ===========
test                                                paper result                   Table 1 row
=================================================== ============================== ===========
test_thm6_lti_controller_reproduced                 Thm 6 / Cor 3 with f linear,   1 (LTI, PO)
                                                    i.e. Thm 1.2 (converse)
test_cor2_full_state_controller_reproduced          Cor 2 = Thm 2.2 (converse),    2 (NL, SF)
                                                    innovations eq. (20)
test_cor3_certainty_equivalence_reproduced          Cor 3, Thm 6                   8 (NL, PO)
test_thm6_lti_controller_reproduced_with_eta        Thm 6 with K(eta, y),          1 (LTI, PO)
                                                    Q_K(eta, ytilde)
test_cor2_full_state_controller_reproduced_with_eta Cor 2 with eta                 2 (NL, SF)
test_cor3_certainty_equivalence_reproduced_with_eta Cor 3 with eta (eq. (35))       8 (NL, PO)
test_qk_contracting                                 Thm 6: Q_K contracting         1 and 8
test_qk_lipschitz                                   Thm 6: Q_K Lipschitz           1 and 8
test_qk_step_vjp_gradcheck                          (trainability of Q_K,          --
                                                    requirement R3)
test_qk_step_vjp_gradcheck_with_eta                 (the same, eta paths)          --
test_prop2_hinf_norm                                Prop 2 hypothesis, Table 2's   8 (NL, PO)
                                                    bound
test_prop2_linear_small_gain                        Prop 2 / Remark 3, LTI Qbar    8
test_prop2_ren_closed_loop_contracting              Prop 2, REN Qbar               8
=================================================== ============================== ===========

Table 1 rows (counted top to bottom, 8 in all): 1 = LTI partially observed
(Sec. IV-A, Wang++2022), 2 = nonlinear state feedback (Sec. IV-B, this paper), 8 =
the last row, nonlinear partially observed with incremental stability (Secs. V, VI,
this paper; its converse column is the "(check) under Theorems 4-6" entry). The
``HYPOTHESIS_PROFILE=thorough`` run checks every property on more examples (8x for the
reproduction tests, 4-13x for the others; the counts are in the ``examples`` calls) and
on larger systems: sizes up to nx = 6 (Q_K tests: 5), nu, ny, n_eta up to 3, horizons up
to 400 (Q_K contracting: 1000, Lipschitz: 1600), eps = 2 too in
:func:`test_cor3_certainty_equivalence_reproduced`, drawn REN sizes for Proposition 2.

Random systems come from ``tests/random_systems.py``, each a
``ConverseSystem`` (Youla loop task plus the controller K to reproduce):
``converse_lti_system`` (random plant + LQG base + a random stabilising LTI K),
``converse_certainty_equivalence_system`` (x+ = A x + B u + eps_f E tanh(F x), a
certainty-equivalence base and a certainty-equivalence K with its own observer and
u = -K_K xhat_K + eps_k G2 tanh(G1 xhat_K); with ``eps=None`` the eps are chosen so that
a quadratic certificate proves Q_K contracting with a computed gain bound) and
``converse_state_feedback_system`` (y = x). Base controllers satisfy A1 (checked by a
spectral radius / certificate); without it the identity still holds algebraically but
round-off grows (converse module docstring). H-infinity norms are
``analysis.hinf_norm`` (Q_K's realisation, a safe upper bound) and
``analysis.hinf_peak`` (the cart-pole's W2 G_d with its peak frequency: a dense grid
plus a bounded 1-D refinement; ``control.linfnorm`` needs slycot, which is not
installed); Q_K's gains are measured with ``analysis.model_incremental_gain``.

The known input eta (the plant of eq. (2); Theorem 6 is about K(eta, y) and
Q_K : (eta, ytilde) -> utilde). The ``*_with_eta`` tests draw n_eta in {1, 2}
(thorough: {1, 2, 3}) and Eta = 2 N(0, 1): eta enters plant and observer (B_eta) and the base
controller (K_eta), K reads it, Q_K copies the loop's eta terms
(``converse.QK.for_task``) and runs as Q(eta, ytilde) (``Policy(eta_to_model=True)``).
The other tests have no eta, and their random draws are those of the eta-free
generators (the eta terms are drawn last).

Initial conditions the converse construction requires (converse module docstring):
Q_K's observer copy starts at the Youla loop's observer state (xhat'_0 = xhat_0, drawn
at random here) and K's copy at K's own initial state phi_0 (random). Plant x_0 and
noise are arbitrary. For the full-state case the convention f(x_{-1}, .) := 0 of eq.
(18) means xhat_0 = 0, so ytilde_0 = x_0 = w_{-1}.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import control
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from youla_ref import blocks, gradcheck, models, ren
from youla_ref.theory import analysis, converse
from youla_ref import loop as cl
import random_systems as rs
from youla_ref.theory.analysis import spectral_radius
from youla_ref.systems import cartpole as cp

from _profiles import by_profile, examples

U_TOL = 1e-10          # |u_Youla - u_K| <= U_TOL max(1, |u_K|)
GRAD_TOL = 1e-6
# examples of the reproduction properties (both 200 under the thorough profile)
EXAMPLES = settings(max_examples=examples(25, thorough=200), deadline=None)
EXAMPLES_ETA = settings(max_examples=examples(15, thorough=200), deadline=None)

seeds = st.integers(0, 2**31 - 1)


# ---------------------------------------------------------------------------------
# Helpers
# ---------------------------------------------------------------------------------

def _youla_u(task, qk, x0, xhat0, q0, W, V, Eta=None):
    """Trajectory of the Youla controller with Q = qk (loop.simulate); a Q_K that
    reads eta is wired in as Q(eta, ytilde) (Policy eta_to_model) and run with Eta."""
    B = x0.shape[-1]
    state0 = cl.LoopState(x=x0, xhat=xhat0, s2=np.zeros((0, B)), q=q0, s1=np.zeros((0, B)))
    policy = cl.Policy("youla", eta_to_model=bool(qk.n_eta))
    return cl.simulate(task, policy, qk, state0, W, V, prepared=True, Eta=Eta)


def _direct(task, K, x0, phi0, W, V, Eta=None):
    """K applied directly to the task's plant (with eta through E_p = task.eta_plant)."""
    return converse.rollout_controller(task.plant, K, x0, phi0, W, V, Eta=Eta,
                                       eta_plant=task.eta_plant)


def _eta(rng, horizon, n_eta, B, scale=2.0):
    """A known input sequence (T, n_eta, B), or None for n_eta = 0 (nothing drawn)."""
    return scale * rng.standard_normal((horizon, n_eta, B)) if n_eta else None


ETA_SIZES = st.integers(1, by_profile(2, 3))        # n_eta (thorough: up to 3)


def _u_error(u_youla, u_direct):
    """max |u_Y - u_K| / max(1, max |u_K|)."""
    return float(np.max(np.abs(u_youla - u_direct)) / max(1.0, np.max(np.abs(u_direct))))


def _qk_rollout(qk, q0, R):
    Q, OUT, _ = models.rollout(qk, q0, R)
    return Q, OUT


def _fit_rate(d: np.ndarray, floor: float, envelope: bool = True) -> float:
    """Exponential rate of a distance sequence: exp(slope) of a least-squares line
    through log d_t over the second half of the horizon, using only d_t > floor (the
    round-off level of the states, where the distance stops carrying information).

    With ``envelope`` the fit is on the tail maximum max_{s >= t} d_s, so that a
    decaying but oscillating distance (complex modes) is not misread; the raw sequence
    is used for growing distances (the contrast cases)."""
    if envelope:
        d = np.maximum.accumulate(d[::-1])[::-1]
    t = np.arange(d.size)
    keep = (t >= d.size // 2) & (d > floor)
    if keep.sum() < 3:   # reached round-off in the first half: fit where it is alive
        keep = d > floor
    slope = np.polyfit(t[keep], np.log(d[keep]), 1)[0]
    return float(np.exp(slope))


# ---------------------------------------------------------------------------------
# Theorem 6 / Corollaries 2-3: Q_K reproduces K
# ---------------------------------------------------------------------------------

def _check_lti_reproduced(seed, nx, nu, ny, ky, horizon, n_eta=0):
    sysm = rs.converse_lti_system(np.random.default_rng(seed), nx, nu, ny, feedthrough=ky,
                                  n_eta=n_eta)
    task, K = sysm.task, sysm.controller
    rng = np.random.default_rng(seed + 1)
    qk = converse.QK.for_task(K, task)               # copies E_o, E_b when there is eta
    assert qk.n_eta == n_eta
    B = 3
    x0 = rng.standard_normal((nx, B))
    xhat0 = rng.standard_normal((nx, B))            # any value: the copy must match it
    phi0 = rng.standard_normal((K.n_phi, B))
    W = 0.3 * rng.standard_normal((horizon, nx, B))
    V = 0.3 * rng.standard_normal((horizon, ny, B))
    Eta = _eta(rng, horizon, n_eta, B)                 # None (no draw) without eta
    direct = _direct(task, K, x0, phi0, W, V, Eta)
    youla = _youla_u(task, qk, x0, xhat0, converse.initial_state(qk, xhat0, phi0), W, V, Eta)
    err = _u_error(youla.u, direct.u)
    assert err <= U_TOL, err
    np.testing.assert_allclose(youla.x, direct.x, rtol=0,
                               atol=U_TOL * max(1, np.abs(direct.x).max()))
    # Q_K's realisation (converse.linear_qk) is the same map as the model step
    # (with eta its input is [ytilde; eta]).
    R = rng.standard_normal((horizon, ny + n_eta, B))
    q0 = rng.standard_normal((qk.sizes[1], B))
    _, OUT = _qk_rollout(qk, q0, R)
    lin = converse.linear_qk(sysm.K, task.observer, task.base, task.eta_observer,
                             task.eta_base)
    s, OUT_lin = q0, []
    for t in range(horizon):
        s, r, _ = lin.step(s, R[t])
        OUT_lin.append(r)
    assert np.max(np.abs(OUT - np.array(OUT_lin))) <= 1e-10 * max(1, np.abs(OUT).max())
    # Q_K of the base controller itself (K = K_b, realised with its own observer copy)
    # is the zero Youla parameter when both copies start equal. With eta, K_b reads it
    # as the loop does: its observer adds E_o eta and its output E_b eta.
    A, Bm, C, L = task.observer.A, task.observer.B, task.observer.C, task.observer.L
    Kx, Ky = task.base.Kx, task.base.Ky
    if n_eta:
        Eo, Eb = task.eta_observer, task.eta_base
        Kb_ss = blocks.LinearSS(A + Bm @ Kx - L @ C, np.hstack([L + Bm @ Ky, Eo + Bm @ Eb]),
                                Kx, np.hstack([Ky, Eb]))
    else:
        Kb_ss = blocks.LinearSS(A + Bm @ Kx - L @ C, L + Bm @ Ky, Kx, Ky)
    qb = converse.QK.for_task(converse.linear_controller(Kb_ss, n_eta), task)
    xh = rng.standard_normal((nx, B))
    _, OUT_b = _qk_rollout(qb, converse.initial_state(qb, xh, xh), R)
    assert np.max(np.abs(OUT_b)) <= 1e-10 * max(1, np.abs(R).max())
    # The initial condition is required: a wrong copy xhat'_0 changes u.
    wrong = _youla_u(task, qk, x0, xhat0, converse.initial_state(qk, xhat0 + 1.0, phi0),
                     W, V, Eta)
    assert _u_error(wrong.u, direct.u) > 1e-6
    if n_eta:
        # ... and so are the copies of the loop's eta terms: a Q_K whose observer and
        # base copies omit E_o eta and E_b eta (K itself still reads eta) does not.
        no_copy = converse.QK(K, task.observer, task.base)
        blind = _youla_u(task, no_copy, x0, xhat0,
                         converse.initial_state(no_copy, xhat0, phi0), W, V, Eta)
        assert _u_error(blind.u, direct.u) > 1e-6
    return err


@given(seed=seeds, nx=st.integers(1, by_profile(4, 6)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)), ky=st.booleans(),
       horizon=st.integers(20, by_profile(120, 400)))
@EXAMPLES
def test_thm6_lti_controller_reproduced(seed, nx, nu, ny, ky, horizon):
    """Thm 6 with an LTI plant, LQG base (random weights, optional Ky) and a random
    stabilising LTI K (sr < 0.999): the Youla loop with Q = Q_K gives K's u (and x) to
    1e-10 (relative to max(1, |u|)) from random x0, xhat0, phi0 and noise; Q_K's
    model step equals its LTI realisation to 1e-10; Q_K of K = K_b is zero (to 1e-10);
    a mismatched copy xhat'_0 = xhat_0 + 1 gives a control error > 1e-6 (the initial
    condition is needed)."""
    _check_lti_reproduced(seed, nx, nu, ny, ky, horizon)


@given(seed=seeds, nx=st.integers(1, by_profile(4, 6)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)), ky=st.booleans(),
       horizon=st.integers(20, by_profile(120, 400)), n_eta=ETA_SIZES)
@EXAMPLES_ETA
def test_thm6_lti_controller_reproduced_with_eta(seed, nx, nu, ny, ky, horizon, n_eta):
    """Thm 6 with the known input: as :func:`test_thm6_lti_controller_reproduced`, with
    eta (n_eta in {1, 2}, Eta = 2 N(0, 1)) entering plant and observer (B_eta) and the
    base controller (K_eta), and K = K(eta, y) reading it (random B_Keta, D_Keta). Q_K
    (eta, ytilde) -> utilde, run as Q(eta, ytilde) (Policy eta_to_model), gives K's u
    and x to 1e-10; linear_qk with its eta columns equals the model step to 1e-10;
    Q_K of K_b(eta, y) is zero; a Q_K without the copies of the loop's eta terms
    (E_o eta in the observer, E_b eta in the base controller) gives a control error
    > 1e-6."""
    _check_lti_reproduced(seed, nx, nu, ny, ky, horizon, n_eta)


def _check_full_state(seed, nx, nu, horizon, n_eta=0):
    s = rs.converse_state_feedback_system(np.random.default_rng(seed), nx, nu, n_eta=n_eta)
    task, K = s.task, s.controller
    qk = converse.QK.for_task(K, task)
    assert qk.n_eta == K.n_eta == n_eta
    rng = np.random.default_rng(seed + 1)
    B = 3
    x0 = rng.standard_normal((nx, B))
    xhat0 = np.zeros((nx, B))                        # f(x_{-1}, .) := 0 (the state-feedback system of Theorem 2)
    phi0 = rng.standard_normal((K.n_phi, B))
    W = 0.1 * rng.standard_normal((horizon, nx, B))
    V = np.zeros((horizon, nx, B))                   # y = x exactly
    Eta = _eta(rng, horizon, n_eta, B)
    direct = _direct(task, K, x0, phi0, W, V, Eta)
    assert np.all(np.isfinite(direct.u))
    youla = _youla_u(task, qk, x0, xhat0, converse.initial_state(qk, xhat0, phi0), W, V, Eta)
    err = _u_error(youla.u, direct.u)
    assert err <= U_TOL, err
    # innovations are ytilde_t = w_{t-1} (eq. (20)), w_{-1} = x_0
    ytilde = youla.y - youla.xhat[:-1]
    w_prev = np.concatenate([x0[None], W[:-1]])
    assert np.max(np.abs(ytilde - w_prev)) <= 1e-10 * max(1, np.abs(youla.x).max())
    return err


@given(seed=seeds, nx=st.integers(1, by_profile(4, 6)), nu=st.integers(1, by_profile(2, 3)),
       horizon=st.integers(20, by_profile(120, 400)))
@EXAMPLES
def test_cor2_full_state_controller_reproduced(seed, nx, nu, horizon):
    """Cor 2 (Thm 2.2 converse): nonlinear full-state plant, observer xhat+ = f(y, u),
    static base k(y), a dynamic nonlinear K: Q_K reproduces K's u to 1e-10, and the
    innovations equal w_{t-1} to 1e-10."""
    _check_full_state(seed, nx, nu, horizon)


@given(seed=seeds, nx=st.integers(1, by_profile(4, 6)), nu=st.integers(1, by_profile(2, 3)),
       horizon=st.integers(20, by_profile(120, 400)), n_eta=ETA_SIZES)
@EXAMPLES_ETA
def test_cor2_full_state_controller_reproduced_with_eta(seed, nx, nu, horizon, n_eta):
    """Cor 2 with the known input: eta (Eta = 2 N(0, 1)) into plant and predictor
    (xhat+ = f(y) + B u + B_eta eta, the paper's f(y, eta, u)), the static base
    k(eta, y) = -K y + K_eta eta, and a dynamic nonlinear K(eta, y) that reads eta
    linearly and inside its tanh: Q_K (eta, ytilde) -> utilde reproduces K's u to 1e-10,
    and the innovations are still w_{t-1} (to 1e-10)."""
    _check_full_state(seed, nx, nu, horizon, n_eta)


def _check_cor3(seed, nx, nu, ny, horizon, eps, n_eta=0):
    s = rs.converse_certainty_equivalence_system(np.random.default_rng(seed), nx, nu, ny, eps,
                                                 n_eta=n_eta)
    qk = converse.QK.for_task(s.controller, s.task)
    assert qk.n_eta == s.controller.n_eta == n_eta
    rng = np.random.default_rng(seed + 1)
    B = 3
    x0 = rng.standard_normal((nx, B))
    xhat0 = rng.standard_normal((nx, B))
    phi0 = rng.standard_normal((nx, B))
    W = 0.3 * rng.standard_normal((horizon, nx, B))
    V = 0.3 * rng.standard_normal((horizon, ny, B))
    Eta = _eta(rng, horizon, n_eta, B)
    direct = _direct(s.task, s.controller, x0, phi0, W, V, Eta)
    assert np.all(np.isfinite(direct.u))
    youla = _youla_u(s.task, qk, x0, xhat0, converse.initial_state(qk, xhat0, phi0), W, V, Eta)
    err = _u_error(youla.u, direct.u)
    assert err <= U_TOL, err
    return err


@given(seed=seeds, nx=st.integers(1, by_profile(4, 6)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)), horizon=st.integers(20, by_profile(120, 400)),
       eps=st.sampled_from(by_profile([0.1, 0.5, 1.0], [0.1, 0.5, 1.0, 2.0])))
@EXAMPLES
def test_cor3_certainty_equivalence_reproduced(seed, nx, nu, ny, horizon, eps):
    """Cor 3: nonlinear plant x+ = A x + B u + eps_f E tanh(F x) + w, certainty-
    equivalence base (xhat+ = f(xhat, u) + L_b ytilde, u = -K_b xhat) and a nonlinear
    certainty-equivalence K with its own observer gain L_K and u = -K_K xhat_K +
    eps G2 tanh(G1 xhat_K): the Youla loop with Q_K gives K's u to 1e-10 (eps_f =
    min(eps, cap), the cap making the base-controlled model certifiably contracting, A1)."""
    _check_cor3(seed, nx, nu, ny, horizon, eps)


@given(seed=seeds, nx=st.integers(1, by_profile(4, 6)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)), horizon=st.integers(20, by_profile(120, 400)),
       eps=st.sampled_from([0.1, 0.5, 1.0]), n_eta=ETA_SIZES)
@EXAMPLES_ETA
def test_cor3_certainty_equivalence_reproduced_with_eta(seed, nx, nu, ny, horizon, eps,
                                                        n_eta):
    """Cor 3 with the known input, eq. (35) with eta: plant and both observers (the
    loop's and K's own) x+ = f(x) + B u + B_eta eta (+ L ytilde),
    base u = -K_b xhat + K_eta eta, K's u = k(xhat_K) + K_Keta eta; Eta = 2 N(0, 1):
    the Youla loop with Q_K(eta, ytilde) gives K's u to 1e-10.

    Unlike :func:`test_cor3_certainty_equivalence_reproduced` under the thorough profile
    it never draws eps = 2: there K's nonlinearity is large enough that the plant-K loop
    is not contracting on some draws (Corollary 3's hypothesis fails), and the round-off
    difference between K run directly and the Youla loop grows with it. That is not
    eta's doing: at T = 400 it exceeded 1e-10 on 1 of 400 eta-free eps = 2 systems
    (1.4e-8) and on 0 of 400 with eta; with eps <= 1 the worst of 2400 (with and without
    eta) was 3.9e-13."""
    _check_cor3(seed, nx, nu, ny, horizon, eps, n_eta)


# ---------------------------------------------------------------------------------
# Q_K is contracting and Lipschitz
# ---------------------------------------------------------------------------------

def _qk_and_certificate(kind, seed, nx, nu, ny):
    """(Q_K, rate rho, metric P, l2-gain bound gamma) for an LTI or a certified tanh case.

    LTI: Q_K's state matrix M (converse.linear_qk) with its metric from
    random_systems.linear_contraction (P from (M/r0)^T P (M/r0) - P = -I,
    r0 = (sr(M) + 1)/2, rho = |M|_P); gamma = H-infinity norm of the realisation
    (analysis.hinf_norm, an upper bound within 1e-9). tanh: the certificate of
    random_systems.converse_certainty_equivalence_system."""
    rng = np.random.default_rng(seed)
    if kind == "lti":
        s = rs.converse_lti_system(rng, nx, nu, ny, feedthrough=True)
        qk = converse.QK(s.controller, s.task.observer, s.task.base)
        lin = converse.linear_qk(s.K, s.task.observer, s.task.base)
        metric = rs.linear_contraction(lin.A)
        gamma = analysis.hinf_norm(lin.A, lin.B, lin.C, lin.D, tol=1e-10)
        return qk, metric.alpha, metric.P, gamma
    s = rs.converse_certainty_equivalence_system(rng, nx, nu, ny, eps=None)
    qk = converse.QK(s.controller, s.task.observer, s.task.base)
    return qk, s.certificate.alpha, s.certificate.P, s.gamma


def _check_contracting(kind, seed, nx, nu, ny, horizon):
    qk, rho, P, _ = _qk_and_certificate(kind, seed, nx, nu, ny)
    assert rho < 1
    rng = np.random.default_rng(seed + 2)
    B = 2
    nq = qk.sizes[1]
    R = rng.standard_normal((horizon, ny, B))        # same ytilde for both trajectories
    qa, qb = rng.standard_normal((nq, B)), rng.standard_normal((nq, B))
    Qa, _ = _qk_rollout(qk, qa, R)
    Qb, _ = _qk_rollout(qk, qb, R)
    dQ = Qa - Qb                                                   # (T+1, nq, B)
    dP = np.sqrt(np.einsum("tib,ij,tjb->tb", dQ, P, dQ))           # |dq_t|_P
    # certified bound |dq_t|_P <= rho^t |dq_0|_P (round-off floor 1e-12 |dq_0|_P)
    bound = rho ** np.arange(horizon + 1)[:, None] * dP[0] * (1 + 1e-9) + 1e-12 * dP[0]
    assert np.all(dP <= bound), float(np.max(dP / bound))
    floor = 1e-11 * max(1.0, np.abs(Qa).max(), np.abs(Qb).max())
    rates = [_fit_rate(np.linalg.norm(dQ[:, :, b], axis=1), floor) for b in range(B)]
    assert max(rates) < 1.0
    return float(np.max(dP[1:] / bound[1:])), max(rates), rho


@pytest.mark.parametrize("kind", ["lti", "tanh"])
@given(seed=seeds, nx=st.integers(1, by_profile(3, 5)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)))
@settings(max_examples=examples(10, thorough=80), deadline=None)
def test_qk_contracting(kind, seed, nx, nu, ny):
    """Thm 6: Q_K is contracting. Two Q_K trajectories from random different states
    under the same random ytilde satisfy the certified bound |dq_t|_P <= rho^t |dq_0|_P
    at every t (LTI: P from a Lyapunov equation of Q_K's state matrix; tanh: the
    quadratic certificate of ``random_systems.converse_certainty_equivalence_system``),
    and the decay rate fitted to the Euclidean distance is < 1."""
    _check_contracting(kind, seed, nx, nu, ny, horizon=by_profile(300, 1000))


def _check_lipschitz(kind, seed, nx, nu, ny, horizons):
    qk, _, _, gamma = _qk_and_certificate(kind, seed, nx, nu, ny)
    assert np.isfinite(gamma)
    rng = np.random.default_rng(seed + 3)
    q0 = rng.standard_normal((qk.sizes[1], 1))
    gains = []
    for horizon in horizons:
        R_b = rng.standard_normal((horizon, ny, 1))
        gains.append(analysis.model_incremental_gain(qk, q0, R_b, rng))
    assert all(g > 0 for g in gains)
    tol = 1e-6 if kind == "lti" else 0.0
    assert max(gains) <= gamma * (1 + tol), (gains, gamma)
    return max(gains) / gamma


@pytest.mark.parametrize("kind", ["lti", "tanh"])
@given(seed=seeds, nx=st.integers(1, by_profile(3, 5)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)))
@settings(max_examples=examples(5, thorough=40), deadline=None)
def test_qk_lipschitz(kind, seed, nx, nu, ny):
    """Thm 6: Q_K is Lipschitz. Over input pairs with the same initial state (found by
    power iteration with Q_K's own VJP), ||d utilde||_T / ||d ytilde||_T at horizons 25,
    100, 400 stays below one horizon-independent bound: the H-infinity norm of Q_K's
    realisation (LTI, to 1e-6) or the certified gain c g/(1 - rho) (tanh)."""
    _check_lipschitz(kind, seed, nx, nu, ny,
                     horizons=by_profile((25, 100, 400), (25, 100, 400, 1600)))


# ---------------------------------------------------------------------------------
# VJP of Q_K's step (so that a loop containing it can be trained through)
# ---------------------------------------------------------------------------------

def _qk_step_error(qk, rng, B):
    """Entrywise central-difference error of Q_K's step VJP over (q, r); asserts < tol."""
    n_in, nq, n_out = qk.sizes
    q, r = rng.standard_normal((nq, B)), rng.standard_normal((n_in, B))
    q_next_bar, out_bar = rng.standard_normal((nq, B)), rng.standard_normal((n_out, B))
    _, _, cache = models.step(qk, q, r)
    _, q_bar, r_bar = models.step_vjp_signals(q_next_bar, out_bar, cache)

    def loss(z):
        qn, o, _ = models.step(qk, z["q"], z["r"])
        return float(np.sum(qn * q_next_bar) + np.sum(o * out_bar))

    err = gradcheck.entrywise_error(loss, {"q": q_bar, "r": r_bar}, {"q": q, "r": r})
    assert err < GRAD_TOL, err
    return err


def _check_gradcheck(seed, nx, nu, ny):
    s = rs.converse_certainty_equivalence_system(np.random.default_rng(seed), nx, nu, ny,
                                                 eps=0.5)
    qk = converse.QK(s.controller, s.task.observer, s.task.base)
    rng = np.random.default_rng(seed + 4)
    B = 2
    nq = qk.sizes[1]
    err_step = _qk_step_error(qk, rng, B)
    # Whole closed loop with Q_K inside (plant, observer, base, Q_K): directional check
    # of loop.rollout_vjp w.r.t. the initial LoopState.
    task = s.task
    horizon = 15
    W = 0.1 * rng.standard_normal((horizon, nx, B))
    V = 0.1 * rng.standard_normal((horizon, ny, B))
    state0 = cl.LoopState(x=rng.standard_normal((nx, B)), xhat=rng.standard_normal((nx, B)),
                          s2=np.zeros((0, B)), q=rng.standard_normal((nq, B)),
                          s1=np.zeros((0, B)))
    policy = cl.Policy("youla")

    def J(st0):
        return float(np.sum(cl.rollout(task, policy, qk, st0, W, V)[0]))

    G, _, c = cl.rollout(task, policy, qk, state0, W, V)
    _, state0_bar = cl.rollout_vjp(np.ones_like(G), c)
    err_loop, _, _ = gradcheck.directional_error(J, state0_bar, state0, rng, h=1e-6)
    assert err_loop < GRAD_TOL, err_loop
    return max(err_step, err_loop)


@given(seed=seeds, nx=st.integers(1, by_profile(3, 5)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)))
@settings(max_examples=examples(15, thorough=60), deadline=None)
def test_qk_step_vjp_gradcheck(seed, nx, nu, ny):
    """Q_K's step VJP (registered as models.step_vjp_signals) against entrywise central
    differences over (q, ytilde), and loop.rollout_vjp of a loop containing Q_K
    against a directional central difference, both rel err < 1e-6 (tanh system)."""
    _check_gradcheck(seed, nx, nu, ny)


def _converse_with_eta(kind, seed, nx, nu, ny, n_eta):
    """A ConverseSystem with eta of each family: (system, ny of its measurement)."""
    rng = np.random.default_rng(seed)
    if kind == "lti":
        return rs.converse_lti_system(rng, nx, nu, ny, feedthrough=True, n_eta=n_eta), ny
    if kind == "ce":
        return rs.converse_certainty_equivalence_system(rng, nx, nu, ny, eps=0.5,
                                                        n_eta=n_eta), ny
    return rs.converse_state_feedback_system(rng, nx, nu, n_eta=n_eta), nx


def _check_gradcheck_eta(kind, seed, nx, nu, ny, n_eta):
    s, ny = _converse_with_eta(kind, seed, nx, nu, ny, n_eta)
    qk = converse.QK.for_task(s.controller, s.task)
    rng = np.random.default_rng(seed + 4)
    B = 2
    n_in, nq, _ = qk.sizes
    assert n_in == ny + n_eta
    # Q_K's step, entrywise over (q, r = [ytilde; eta]): K's eta VJPs, the E_o and E_b
    # copies, and the split of r's cotangent
    err_step = _qk_step_error(qk, rng, B)
    # The loop with Q = Q_K(eta, ytilde): loop.rollout_inputs_vjp (W, V, Eta and the
    # initial state) against a directional central difference, and eta's cotangent alone.
    task, policy, horizon = s.task, cl.Policy("youla", eta_to_model=True), 15
    W = 0.1 * rng.standard_normal((horizon, nx, B))
    V = 0.1 * rng.standard_normal((horizon, ny, B))
    Eta = rng.standard_normal((horizon, n_eta, B))
    state0 = cl.LoopState(x=rng.standard_normal((nx, B)), xhat=rng.standard_normal((nx, B)),
                          s2=np.zeros((0, B)), q=rng.standard_normal((nq, B)),
                          s1=np.zeros((0, B)))
    G, _, c = cl.rollout(task, policy, qk, state0, W, V, Eta=Eta)
    G_bar = rng.standard_normal(G.shape)
    bars = cl.rollout_inputs_vjp(G_bar, c)

    def J(z):
        return float(np.sum(G_bar * cl.rollout(task, policy, qk, z["s0"], z["W"], z["V"],
                                               Eta=z["Eta"])[0]))

    inputs = {"s0": state0, "W": W, "V": V, "Eta": Eta}
    claimed = {"s0": bars.state0_bar, "W": bars.W_bar, "V": bars.V_bar, "Eta": bars.Eta_bar}
    err_loop, _, _ = gradcheck.directional_error(J, claimed, inputs, rng, h=1e-6)
    assert err_loop < GRAD_TOL, err_loop
    err_eta, _, _ = gradcheck.directional_error(lambda e: J({**inputs, "Eta": e}), bars.Eta_bar,
                                                Eta, rng, h=1e-6)
    assert err_eta < GRAD_TOL, err_eta
    return max(err_step, err_loop, err_eta)


@pytest.mark.parametrize("kind", ["lti", "ce", "sf"])
@given(seed=seeds, nx=st.integers(1, by_profile(3, 5)), nu=st.integers(1, by_profile(2, 3)),
       ny=st.integers(1, by_profile(2, 3)),
       n_eta=ETA_SIZES)
@settings(max_examples=examples(5, thorough=40), deadline=None)
def test_qk_step_vjp_gradcheck_with_eta(kind, seed, nx, nu, ny, n_eta):
    """The eta paths of Q_K's adjoint, for the three families of K (LTI K(eta, y),
    certainty equivalence with k(xhat_K) + K_Keta eta and E_K eta in K's observer, the
    full-state K with eta inside its tanh): Q_K's step VJP entrywise over
    (q, [ytilde; eta]), and loop.rollout_inputs_vjp of the loop with
    Q = Q_K(eta, ytilde) directionally over (x0, xhat0, q0, W, V, Eta) and over Eta alone,
    against central differences, rel err < 1e-6."""
    _check_gradcheck_eta(kind, seed, nx, nu, ny, n_eta)


# ---------------------------------------------------------------------------------
# Proposition 2 on the cart-pole (Sec. VII-D)
# ---------------------------------------------------------------------------------

def _w2_gd(m_p: float) -> control.StateSpace:
    """W2 G_d: utilde -> ytilde of the base loop followed by the Youla W2."""
    F = cp.w2_youla()
    W2 = control.ss(F.A, F.B, F.C, F.D, cp.DT)
    return control.series(cp.base_loop(m_p)[1, 0], W2)


def _w2_gd_peak(m_p: float) -> tuple[float, float]:
    """(||W2 G_d||_inf, peak frequency in Hz) at pole mass m_p (analysis.hinf_peak)."""
    G = _w2_gd(m_p)
    return analysis.hinf_peak(G.A, G.B, G.C, G.D, dt=G.dt)


PROP2_MASSES = np.array([0.14, 0.2, 0.275, 0.35])


def test_prop2_hinf_norm():
    """The bound behind Table 2's gamma: ||W2 G_d||_inf computed on a dense frequency
    grid with a 1-D refinement (analysis.hinf_peak) is 0.56251 (cartpole.HINF_DY_FILT;
    gamma = 0.95 / 0.56251 = 1.69, printed 1.7) to 4 digits (rel 1e-4), worst at
    m_p = 0.35 with the peak at 0.344 Hz (to 1e-3 Hz); at every test mass it is <= that
    value, and the base loop G_Delta is stable (spectral radius < 1) there, as
    Proposition 2 assumes."""
    n14, _ = _w2_gd_peak(0.14)
    n35, f35 = _w2_gd_peak(0.35)
    norm = max(n14, n35)
    assert norm == n35
    assert abs(norm / cp.HINF_DY_FILT - 1) < 1e-4, norm
    assert abs(f35 - 0.344) < 1e-3
    for m in PROP2_MASSES:
        assert _w2_gd_peak(m)[0] <= norm * (1 + 1e-9)
        assert spectral_radius(cp.base_loop(m).A) < 1


def _cartpole_closed_loop_matrix(m_p: float, Aq, Bq, Cq, Dq) -> np.ndarray:
    """State matrix of the noise-free cart-pole loop with a linear Qbar (Aq, Bq, Cq, Dq)
    after the Youla W2: state [x; xhat; s2; q], as in loop.step."""
    K, L = cp.base_lqg()
    A, An, Bc, C = cp.A_matrix(m_p), cp.A_NOM, cp.B, cp.C
    F = cp.w2_youla()
    nq = Aq.shape[0]
    n = 12 + nq
    sel = lambda i, k: np.eye(n)[i:i + k]                      # noqa: E731
    X, Xh, S, Q = sel(0, 4), sel(4, 4), sel(8, 4), sel(12, nq)
    Ey = C @ X - C @ Xh                                        # ytilde
    Er = F.C @ S + F.D @ Ey                                    # r = W2(ytilde)
    Eu = -K @ Xh + Cq @ Q + Dq @ Er                            # u = -K xhat + utilde
    return np.vstack([A @ X + Bc @ Eu, An @ Xh + Bc @ Eu + L @ Ey,
                      F.A @ S + F.B @ Ey, Aq @ Q + Bq @ Er])


def _delay_qbar(k: int, c: float) -> ren.ExplicitREN:
    """Qbar(z) = c z^-k as a linear explicit REN (nv = 0): gain exactly |c|."""
    A = np.eye(k, k=-1)
    B2 = np.zeros((k, 1))
    B2[0, 0] = 1.0
    C2 = np.zeros((1, k))
    C2[0, -1] = c
    z = np.zeros
    return ren.ExplicitREN(A=A, B1=z((k, 0)), B2=B2, C1=z((0, k)), C2=C2, D11=z((0, 0)),
                           D12=z((0, 1)), D21=z((1, 0)), D22=z((1, 1)), bx=z((k, 1)),
                           bv=z((0, 1)), by=z((1, 1)), activation="identity")


CONTRAST_DELAY, CONTRAST_PRODUCT = 30, 4.0   # gamma(Qbar) ||W2 G_d|| = 4, well above 1


def _check_linear_small_gain(seed, nx):
    rng = np.random.default_rng(seed)
    gamma = cp.GAMMA_YOULA                                    # 0.95 / 0.56251
    p = ren.LipschitzREN.init(1, nx, 0, 1, gamma=gamma, rng=rng)
    e, _ = ren.direct_to_explicit(p)
    radii = [spectral_radius(_cartpole_closed_loop_matrix(m, e.A, e.B2, e.C2, e.D22))
             for m in cp.masses(64)]
    assert max(radii) < 1.0, max(radii)
    return max(radii)


@given(seed=seeds, nx=st.integers(1, by_profile(6, 12)))
@settings(max_examples=examples(10, thorough=60), deadline=None)
def test_prop2_linear_small_gain(seed, nx):
    """Prop 2 / Remark 3 with a linear Qbar (random Lipschitz REN with nv = 0, gamma =
    0.95/0.56251): the cart-pole loop is stable (spectral radius < 1, i.e. contracting)
    at all 64 masses in [0.14, 0.35]. Contrast: Qbar = c z^-30 with |c| ||W2 G_d|| = 4
    has spectral radius > 1 at m_p = 0.35."""
    _check_linear_small_gain(seed, nx)
    d = _delay_qbar(CONTRAST_DELAY, CONTRAST_PRODUCT / cp.HINF_DY_FILT)
    assert spectral_radius(_cartpole_closed_loop_matrix(0.35, d.A, d.B2, d.C2, d.D22)) > 1


def _cartpole_distances(m: Any, horizon: int, seed: int) -> tuple[np.ndarray, float]:
    """|chi^a_t - chi^b_t| per mass (PROP2_MASSES) for two cart-pole loops with the same
    noise and different random initial states chi = [x; xhat; s2; q]: (T + 1, n_m), and
    the round-off floor 1e-11 max(1, max |chi|) of those distances."""
    rng = np.random.default_rng(seed)
    nm = PROP2_MASSES.size
    task = cp.task(np.concatenate([PROP2_MASSES, PROP2_MASSES]))   # columns a | b
    policy = cl.Policy("youla", W2=cp.w2_youla())
    W = np.sqrt(cp.SIGMA_W) * rng.standard_normal((horizon, cp.nw, nm))
    V = np.sqrt(cp.SIGMA_V) * rng.standard_normal((horizon, cp.ny, nm))
    W, V = np.concatenate([W, W], -1), np.concatenate([V, V], -1)
    state = cl.initial_state(task, policy, m, cp.sample_episode_x0(rng, 2 * nm))
    state = dataclasses.replace(state, xhat=0.5 * rng.standard_normal(state.xhat.shape),
                                s2=1e-3 * rng.standard_normal(state.s2.shape),
                                q=rng.standard_normal(state.q.shape))
    D = np.empty((horizon + 1, nm))
    scale = 1.0
    for t in range(horizon + 1):
        chi = np.concatenate([state.x, state.xhat, state.s2, state.q])
        D[t] = np.linalg.norm(chi[:, :nm] - chi[:, nm:], axis=0)
        scale = max(scale, float(np.abs(chi).max()))
        if t < horizon:
            state, _, _ = cl.step(task, policy, m, state, W[t], V[t])
    return D, 1e-11 * scale


PROP2_HORIZON = 6000


def _check_ren_contracting(seed, activation, nx, nv):
    rng = np.random.default_rng(seed)
    gamma = 0.95 / _w2_gd_peak(0.35)[0]
    assert gamma * _w2_gd_peak(0.35)[0] < 1
    p = ren.LipschitzREN.init(1, nx, nv, 1, gamma=gamma, rng=rng, activation=activation)
    m, _ = models.prepare(p)
    D, floor = _cartpole_distances(m, PROP2_HORIZON, seed + 1)
    worst, worst_rate = 0.0, 0.0
    for j in range(PROP2_MASSES.size):
        rate = _fit_rate(D[:, j], floor)
        assert rate < 1.0, (PROP2_MASSES[j], rate)
        shrink = D[-1, j] / D.max(axis=0)[j]
        assert shrink < 0.5, (PROP2_MASSES[j], shrink)
        worst = max(worst, shrink)
        worst_rate = max(worst_rate, rate)
    return worst, worst_rate


@given(seed=seeds, activation=st.sampled_from(["relu", "tanh"]),
       nx=by_profile(st.just(4), st.integers(1, 8)), nv=by_profile(st.just(6), st.integers(1, 16)))
@settings(max_examples=examples(4, thorough=20), deadline=None)
def test_prop2_ren_closed_loop_contracting(seed, activation, nx, nv):
    """Prop 2 with a random (Glorot) Lipschitz REN Qbar, gamma(Qbar) ||W2 G_d|| = 0.95:
    at m_p = 0.14, 0.2, 0.275, 0.35 two closed-loop trajectories with the same noise
    from different random [x; xhat; s2; q] converge: over 6000 steps the distance falls
    below half its maximum and its fitted rate is < 1. Contrast: the linear
    Qbar = c z^-30 with |c| ||W2 G_d|| = 4 makes the distance at m_p = 0.35 grow by > 100."""
    _check_ren_contracting(seed, activation, nx, nv)
    D, floor = _cartpole_distances(
        _delay_qbar(CONTRAST_DELAY, CONTRAST_PRODUCT / cp.HINF_DY_FILT), PROP2_HORIZON, seed + 1)
    assert D[-1, -1] / D[0, -1] > 100
    assert _fit_rate(D[:, -1], floor, envelope=False) > 1
