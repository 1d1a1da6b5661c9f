"""The converse construction: the Youla parameter Q_K that realises a given controller K.

Implements the construction in the proof of Theorem 6 (``thm:partial-converse``,
proofs.tex, Sec. "Proof of Theorem 6 & Associated Corollaries"; Fig. 5 of main.tex,
``fig:youla-parameter``). Given a controller K (eq. ``eqn:generic-ctrl``), the observer
O (eq. ``eqn:observer``) and the base controller K_b (eq. ``eqn:base-controller``), the
Youla parameter Q_K : ytilde -> utilde is the feedback interconnection of a *copy* of
the observer with K (red in Fig. 5), in series/parallel with a copy of K_b (green),
with utilde = u - uhat. Run as the Youla parameter of the Youla controller (eq.
``eqn:youla-ctrl``), it makes that controller produce exactly K's control signal.

The construction, as the proof writes it (known inputs eta dropped, see below)::

    y'_t          = h(xhat'_t) + ytilde_t                  measurement, rebuilt from ytilde
    u_t           = h_K(phi_t, y'_t)                       K's control
    uhat'_t       = k(s'_t, y'_t)                          the base controller's copy
    utilde_t      = u_t - uhat'_t                          Q_K's output
    xhat'_{t+1}   = f_o(xhat'_t, u_t, y'_t)                observer copy, driven by K's u
    s'_{t+1}      = f_b(s'_t, u_t, y'_t)                   base-controller copy
    phi_{t+1}     = f_K(phi_t, y'_t)                       K's own state

In this library the base controller reads the observer, u_b = Kx xhat + Ky y
(:class:`blocks.BaseController`): its state s *is* the observer state, f_b = f_o and
k(s, y) = Kx s + Ky y. The two copies s' and xhat' therefore obey the same recursion
from the same initial value and are stored once, so Q_K's state is q = [xhat'; phi].

**Why the control is unchanged (the proof's last paragraph).** In the Youla loop the
observer runs xhat_{t+1} = f_o(xhat_t, u_t, y_t) with ytilde_t = y_t - h(xhat_t). If
xhat'_0 = xhat_0, then by induction xhat'_t = xhat_t, hence y'_t = y_t and
u^Youla_t = Kx xhat_t + Ky y_t + utilde_t = h_K(phi_t, y_t): exactly K's control. So
the construction requires two initial conditions: **the observer copy starts at the
Youla controller's observer state (xhat'_0 = xhat_0), and K's copy at the state K
itself would start from (phi_0)**. The plant's x_0 and the noise are arbitrary.

**A mismatched copy, and round-off.** Let e_t = xhat_t - xhat'_t. The innovation terms
cancel exactly (y' - h(xhat') = ytilde = y - h(xhat)), and the loop applies
u = h_K(phi, y') + k(xhat, y) - k(xhat', y'), so e evolves by the noise-free observer
model under the *base* feedback; for an LTI observer e_{t+1} = (A + B (Kx + Ky C)) e_t.
So with xhat'_0 != xhat_0 the controls differ from K's by a transient that decays when
the base controller stabilises the model (assumption A1) and K stabilises the plant.
The same recursion carries floating-point round-off: the identity holds to round-off
over long horizons under A1, while with a base feedback that does not stabilise the
model (e.g. a random Ky, or a strongly expansive nonlinear f) it holds algebraically
but round-off grows like that unstable mode.

**Why Q_K is contracting and Lipschitz.** Its state dynamics under a fixed ytilde are
the observer in feedback with K (eq. ``eqn:innov-obsv-base-ctrl``), contracting with a
Lipschitz (ytilde -> [xhat; u]) map by condition (b) of Theorem 6; the output adds the
Lipschitz base controller. For an LTI plant and observer, xhat'_{t+1} = A xhat' + B u
+ L ytilde, so the state matrix of Q_K is the nominal closed loop of K with (A, B, C):
condition (b) holds exactly when K stabilises the plant (Theorem 1.2 as a corollary).

Known inputs eta: the paper's maps carry eta_t. The closed loop of
:mod:`youla_ref.closed_loop` has an optional eta channel, but the construction here is
for loops without one (Q_K reads ytilde only), so every map drops it.

Symbols (``lead`` = optional ensemble axes, B = batch; paper eq. in brackets)

========= ================= ===================================================
symbol    shape             meaning
========= ================= ===================================================
ytilde    (*lead, ny, B)    innovation, Q_K's input r              (innovations)
utilde    (*lead, nu, B)    Q_K's output u - uhat                  (youla-ctrl)
xhat'     (*lead, nxo, B)   observer copy inside Q_K (also s')     (observer)
phi       (*lead, nphi, B)  K's state inside Q_K                   (generic-ctrl)
q         (*lead, nxo+nphi, B)  Q_K's state [xhat'; phi]
y'        (*lead, ny, B)    rebuilt measurement h(xhat') + ytilde
u         (*lead, nu, B)    K's control h_K(phi, y')
f_K, h_K  callables         K's state and output maps              (generic-ctrl)
C_o       (ny, nxo)         the observer's (linear) output map h   (observer)
Kx, Ky    (nu, nxo), (nu, ny)  base controller k(s, y) = Kx s + Ky y  (base-controller)
========= ================= ===================================================

API
---
- :class:`Controller`: K as four callables (f_K, its VJP, h_K, its VJP) and sizes;
  :func:`linear_controller` (K an LTI :class:`blocks.LinearSS`) and
  :func:`certainty_equivalence_controller` (u = k(xhat_K) with K's own observer,
  Corollary 3) build one.
- :class:`QK`: the Youla parameter Q_K, registered in :mod:`youla_ref.models`
  (``prepare``, ``sizes``, ``step``, ``step_vjp_signals``, ``params_vjp``), so
  ``closed_loop.simulate(task, Policy("youla"), qk, state0, W, V, prepared=True)`` runs
  it; :func:`step` / :func:`step_vjp` are its step pair; :func:`initial_state` builds
  the state that reproduces K; :func:`linear_qk` is its state-space realisation when
  K and the observer are LTI.
- :func:`rollout_controller`: K applied directly to a plant (the reference signal).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

from . import models
from .blocks import BaseController, LinearObserver, LinearSS, T
from .tree import static

__all__ = ["Controller", "linear_controller", "certainty_equivalence_controller", "QK",
           "QKCache", "step", "step_vjp", "initial_state", "split_state", "linear_qk",
           "DirectTrajectory", "rollout_controller"]


# ---------------------------------------------------------------------------------
# The controller K (eq. generic-ctrl): phi+ = f_K(phi, y), u = h_K(phi, y)
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Controller:
    """A controller K in state-space form (main.tex eq. ``eqn:generic-ctrl``, eta dropped).

    Attributes
    ----------
    f_K : (phi, y) -> (phi_next, cache)
        State map; phi (*lead, n_phi, B), y (*lead, n_y, B).
    f_K_vjp : (phi_next_bar, cache) -> (phi_bar, y_bar)
    h_K : (phi, y) -> (u, cache)
        Output map; u (*lead, n_u, B).
    h_K_vjp : (u_bar, cache) -> (phi_bar, y_bar)
    n_phi, n_y, n_u : int
        Sizes of phi, y and u.

    Every field is static: K is fixed (no trainable parameters), so Q_K built from it
    has an empty parameter tree and is trained *through* (signal VJPs), not trained.
    """

    f_K: Callable = static()
    f_K_vjp: Callable = static()
    h_K: Callable = static()
    h_K_vjp: Callable = static()
    n_phi: int = static()
    n_y: int = static()
    n_u: int = static()


def linear_controller(K: LinearSS) -> Controller:
    """LTI K: phi+ = A_K phi + B_K y, u = C_K phi + D_K y (a :class:`blocks.LinearSS`).

    Parameters
    ----------
    K : LinearSS
        A_K (n_phi, n_phi), B_K (n_phi, n_y), C_K (n_u, n_phi), D_K (n_u, n_y).
    """
    def f_K(phi, y):
        return K.A @ phi + K.B @ y, None

    def f_K_vjp(phi_next_bar, cache):
        return T(K.A) @ phi_next_bar, T(K.B) @ phi_next_bar

    def h_K(phi, y):
        return K.C @ phi + K.D @ y, None

    def h_K_vjp(u_bar, cache):
        return T(K.C) @ u_bar, T(K.D) @ u_bar

    n_phi, n_y, n_u = K.sizes
    return Controller(f_K, f_K_vjp, h_K, h_K_vjp, n_phi, n_y, n_u)


class CECache(NamedTuple):
    """Cache of the certainty-equivalence state map: K's observer step and k."""

    observer: Any
    k: Any


def certainty_equivalence_controller(observer_K: Any, k: Callable, k_vjp: Callable,
                                     n_u: int) -> Controller:
    """K in certainty-equivalence form: u = k(xhat_K), xhat_K+ = f_o^K(xhat_K, y, u).

    K's state is its own observer's estimate, phi = xhat_K (Corollary 3,
    ``cor:partial-conv-certainty-equivalence``: any such K, with an observer of the
    form ``eqn:observer-linear-innovations`` that may differ from the base one).

    Parameters
    ----------
    observer_K : observer with ``step(xhat, y, u) -> (xhat_next, cache)``,
        ``step_vjp(xhat_next_bar, cache) -> (xhat_bar, y_bar, u_bar)``, ``C``, ``nx``
        (e.g. :class:`blocks.LinearObserver`)
    k : (xhat_K) -> (u, cache), the static state feedback, u (*lead, n_u, B)
    k_vjp : (u_bar, cache) -> xhat_K_bar
    n_u : int
    """
    n_y = observer_K.C.shape[0]

    def h_K(phi, y):
        return k(phi)                                   # cache: k's cache

    def h_K_vjp(u_bar, cache):
        return k_vjp(u_bar, cache), np.zeros(u_bar.shape[:-2] + (n_y, u_bar.shape[-1]))

    def f_K(phi, y):
        u, c_k = k(phi)                                 # the control K applies now
        phi_next, c_o = observer_K.step(phi, y, u)
        return phi_next, CECache(c_o, c_k)

    def f_K_vjp(phi_next_bar, cache):
        phi_bar, y_bar, u_bar = observer_K.step_vjp(phi_next_bar, cache.observer)
        phi_bar = phi_bar + k_vjp(u_bar, cache.k)       # phi feeds f_o and k: cotangents add
        return phi_bar, y_bar

    return Controller(f_K, f_K_vjp, h_K, h_K_vjp, observer_K.nx, n_y, n_u)


# ---------------------------------------------------------------------------------
# Q_K, the Youla parameter of the proof of Theorem 6
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class QK:
    """Q_K : ytilde -> utilde of the proof of Theorem 6 (``thm:partial-converse``).

    State q = [xhat'; phi] (*lead, nxo + n_phi, B): the observer copy (which is also
    the base controller's state, see the module docstring) and K's state.

    Attributes
    ----------
    controller : Controller
        K (n_y must equal the observer's output size, n_u the base controller's).
    observer : observer with ``step``, ``step_vjp``, ``C`` (ny, nxo), ``nx``
        The Youla controller's observer O (the very same object the loop runs).
    base : BaseController
        The Youla controller's base controller, k(s, y) = Kx s + Ky y.

    All fields are static (an empty parameter tree), as for :class:`models.StaticMap`.
    """

    controller: Controller = static()
    observer: Any = static()
    base: BaseController = static()

    def __post_init__(self):
        K, nxo, ny = self.controller, self.observer.nx, self.observer.C.shape[0]
        if K.n_y != ny:
            raise ValueError(f"K reads {K.n_y} measurements but the observer outputs {ny}")
        if self.base.Kx.shape != (K.n_u, nxo) or self.base.Ky.shape != (K.n_u, ny):
            raise ValueError(f"base controller must have Kx ({K.n_u}, {nxo}) and Ky "
                             f"({K.n_u}, {ny}), got {self.base.Kx.shape}, {self.base.Ky.shape}")

    @property
    def sizes(self) -> tuple[int, int, int]:
        """(n_in = ny, n_state = nxo + n_phi, n_out = nu), as :func:`models.sizes`."""
        return self.controller.n_y, self.observer.nx + self.controller.n_phi, self.controller.n_u


def split_state(qk: QK, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q (*lead, nxo + n_phi, B) -> (xhat' (*lead, nxo, B), phi (*lead, n_phi, B))."""
    nxo = qk.observer.nx
    return q[..., :nxo, :], q[..., nxo:, :]


def initial_state(qk: QK, xhat0: np.ndarray, phi0: np.ndarray) -> np.ndarray:
    """The state q_0 = [xhat_0; phi_0] under which the Youla loop reproduces K exactly.

    Parameters
    ----------
    xhat0 : (*lead, nxo, B)
        The Youla controller's own observer initial state (``LoopState.xhat``).
    phi0 : (*lead, n_phi, B)
        The initial state of K when K is applied directly.

    Returns
    -------
    q0 : (*lead, nxo + n_phi, B)
    """
    xhat0, phi0 = np.asarray(xhat0, dtype=np.float64), np.asarray(phi0, dtype=np.float64)
    if xhat0.shape[-2] != qk.observer.nx or phi0.shape[-2] != qk.controller.n_phi:
        raise ValueError(f"xhat0 needs {qk.observer.nx} rows and phi0 "
                         f"{qk.controller.n_phi}, got {xhat0.shape}, {phi0.shape}")
    return np.concatenate([xhat0, phi0], axis=-2)


class QKCache(NamedTuple):
    """What :func:`step_vjp` reads (the sub-caches of the observer and of K)."""

    qk: QK
    observer: Any
    f_K: Any
    h_K: Any


def step(qk: QK, q: np.ndarray, ytilde: np.ndarray):
    """One step of Q_K (proofs.tex, the displayed dynamics of Q_K in the proof of Thm 6).

    Parameters
    ----------
    q : (*lead, nxo + n_phi, B)
        [xhat'; phi].
    ytilde : (*lead, ny, B)

    Returns
    -------
    q_next : (*lead, nxo + n_phi, B), utilde : (*lead, nu, B), cache : QKCache
    """
    K, O, Kb = qk.controller, qk.observer, qk.base
    xhat, phi = split_state(qk, q)
    y = O.C @ xhat + ytilde                          # y' = h(xhat') + ytilde      (ny, B)
    u, c_h = K.h_K(phi, y)                           # u = h_K(phi, y')            (nu, B)
    uhat = Kb.Kx @ xhat + Kb.Ky @ y                  # uhat' = k(s', y'), s' = xhat'
    utilde = u - uhat                                # utilde = u - uhat'
    xhat_next, c_o = O.step(xhat, y, u)              # xhat'+ = f_o(xhat', u, y')
    phi_next, c_f = K.f_K(phi, y)                    # phi+ = f_K(phi, y')
    q_next = np.concatenate([xhat_next, phi_next], axis=-2)
    return q_next, utilde, QKCache(qk, c_o, c_f, c_h)


def step_vjp(cache: QKCache, q_next_bar: np.ndarray, utilde_bar: np.ndarray):
    """Adjoint of :func:`step`, its lines in reverse order.

    Parameters
    ----------
    q_next_bar : (*lead, nxo + n_phi, B), utilde_bar : (*lead, nu, B)

    Returns
    -------
    q_bar : (*lead, nxo + n_phi, B), ytilde_bar : (*lead, ny, B)
    """
    qk = cache.qk
    K, O, Kb = qk.controller, qk.observer, qk.base
    xhat_next_bar, phi_next_bar = split_state(qk, q_next_bar)
    # phi+ = f_K(phi, y')
    phi_bar, y_bar = K.f_K_vjp(phi_next_bar, cache.f_K)
    # xhat'+ = f_o(xhat', u, y'): y' also feeds f_K, cotangents add
    xhat_bar, y_bar_o, u_bar = O.step_vjp(xhat_next_bar, cache.observer)
    y_bar = y_bar + y_bar_o
    # utilde = u - uhat': u also feeds the observer copy, cotangents add
    u_bar = u_bar + utilde_bar
    uhat_bar = -utilde_bar
    # uhat' = Kx xhat' + Ky y'
    xhat_bar = xhat_bar + T(Kb.Kx) @ uhat_bar
    y_bar = y_bar + T(Kb.Ky) @ uhat_bar
    # u = h_K(phi, y')
    phi_bar_h, y_bar_h = K.h_K_vjp(u_bar, cache.h_K)
    phi_bar = phi_bar + phi_bar_h
    y_bar = y_bar + y_bar_h
    # y' = C_o xhat' + ytilde
    ytilde_bar = y_bar
    xhat_bar = xhat_bar + T(O.C) @ y_bar
    return np.concatenate([xhat_bar, phi_bar], axis=-2), ytilde_bar


# Registration in the model dispatch of :mod:`youla_ref.models`: Q_K is its own
# evaluable model, has no parameters (empty tree), and its signal VJP is step_vjp.

@models.prepare.register
def _(theta: QK):
    return theta, None


@models.sizes.register
def _(m: QK):
    return m.sizes


@models.step.register
def _(m: QK, q, r):
    return step(m, q, r)


@models.step_vjp_signals.register
def _(cache: QKCache, q_next_bar, out_bar):
    q_bar, r_bar = step_vjp(cache, q_next_bar, out_bar)
    return q_bar, r_bar, None


@models.params_vjp.register
def _(m: QK, caches, auxes, q_next_bars, out_bars):
    return m                      # no parameters: the (empty) cotangent tree


# ---------------------------------------------------------------------------------
# LTI realisation of Q_K (K a LinearSS, O a LinearObserver)
# ---------------------------------------------------------------------------------

def linear_qk(K: LinearSS, observer: LinearObserver, base: BaseController) -> LinearSS:
    """State-space realisation of Q_K when K and the observer are LTI.

    Substituting y' = C xhat' + ytilde, u = C_K phi + D_K y' and uhat' = Kx xhat' + Ky y'
    into the dynamics of :func:`step`, with q = [xhat'; phi]::

        xhat'+ = (A + B D_K C) xhat' + B C_K phi + (B D_K + L) ytilde
        phi+   = B_K C xhat'        + A_K phi   + B_K ytilde
        utilde = (D_K C - Kx - Ky C) xhat' + C_K phi + (D_K - Ky) ytilde

    (the observer term L (y' - C xhat') = L ytilde). The state matrix is the nominal
    closed loop of K with (A, B, C).

    Returns
    -------
    LinearSS
        (nxo + n_phi) states, ny inputs, nu outputs.
    """
    A, B, C, L = observer.A, observer.B, observer.C, observer.L
    AK, BK, CK, DK = K.A, K.B, K.C, K.D
    Aq = np.block([[A + B @ DK @ C, B @ CK], [BK @ C, AK]])
    Bq = np.vstack([B @ DK + L, BK])
    Cq = np.hstack([DK @ C - base.Kx - base.Ky @ C, CK])
    Dq = DK - base.Ky
    return LinearSS(Aq, Bq, Cq, Dq)


# ---------------------------------------------------------------------------------
# K applied directly (the reference control signal)
# ---------------------------------------------------------------------------------

class DirectTrajectory(NamedTuple):
    """Rollout of plant and K in feedback (time-first)."""

    x: np.ndarray      # (T + 1, *lead, nx, B)
    phi: np.ndarray    # (T + 1, *lead, n_phi, B)
    u: np.ndarray      # (T, *lead, nu, B)
    y: np.ndarray      # (T, *lead, ny, B)


def rollout_controller(plant: Any, K: Controller, x0: np.ndarray, phi0: np.ndarray,
                       W: np.ndarray, V: np.ndarray) -> DirectTrajectory:
    """K in feedback with a plant: y = C x + v, u = h_K(phi, y), phi+ = f_K(phi, y),
    x+ = plant.step(x, u, w).

    Parameters
    ----------
    plant : with ``C`` (ny, nx) and ``step(x, u, w) -> (x_next, cache)``
    x0 : (*lead, nx, B), phi0 : (*lead, n_phi, B)
    W : (T, *lead, nw, B), V : (T, *lead, ny, B)
    """
    horizon = W.shape[0]
    X = np.empty((horizon + 1,) + x0.shape)
    Phi = np.empty((horizon + 1,) + phi0.shape)
    U = np.empty((horizon,) + x0.shape[:-2] + (K.n_u, x0.shape[-1]))
    Y = np.empty((horizon,) + V.shape[1:])
    X[0], Phi[0] = x0, phi0
    for t in range(horizon):
        Y[t] = plant.C @ X[t] + V[t]
        U[t] = K.h_K(Phi[t], Y[t])[0]
        Phi[t + 1] = K.f_K(Phi[t], Y[t])[0]
        X[t + 1] = plant.step(X[t], U[t], W[t])[0]
    return DirectTrajectory(X, Phi, U, Y)
