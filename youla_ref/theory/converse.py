"""The converse construction: the Youla parameter Q_K that realises a given controller K.

Implements the construction in the proof of Theorem 6 (the paper's appendix, "Proof of
Theorem 6 & Associated Corollaries"; Fig. 5 of the paper). Given a controller K
(eq. (17)), the observer O (eq. (10)) and the base controller K_b (eq. (9)), the
Youla parameter Q_K : (eta, ytilde) -> utilde is the feedback interconnection of a
*copy* of the observer with K (red in Fig. 5), in series/parallel with a copy of K_b
(green), with utilde = u - uhat. Run as the Youla parameter of the Youla controller
(eq. (13)), it makes that controller produce exactly K's control signal.

The construction, as the proof of Theorem 6 writes it (eta is the known input)::

    y'_t          = h(xhat'_t) + ytilde_t                  measurement, rebuilt from ytilde
    u_t           = h_K(phi_t, eta_t, y'_t)                K's control
    uhat'_t       = k(s'_t, eta_t, y'_t)                   the base controller's copy
    utilde_t      = u_t - uhat'_t                          Q_K's output
    xhat'_{t+1}   = f_o(xhat'_t, eta_t, u_t, y'_t)         observer copy, driven by K's u
    s'_{t+1}      = f_b(s'_t, eta_t, u_t, y'_t)            base-controller copy
    phi_{t+1}     = f_K(phi_t, eta_t, y'_t)                K's own state

In this library the base controller reads the observer, u_b = Kx xhat + Ky y
(:class:`blocks.BaseController`): its state s *is* the observer state, f_b = f_o and
k(s, y) = Kx s + Ky y. The two copies s' and xhat' therefore obey the same recursion
from the same initial value and are stored once, so Q_K's state is q = [xhat'; phi].

**Known inputs eta.** The closed loop of :mod:`youla_ref.loop` lets eta enter
additively, xhat+ = f_o(xhat, y, u) + E_o eta and u_b = Kx xhat + Ky y + E_b eta (the
task's ``eta_observer`` and ``eta_base``). Q_K copies exactly those terms (its fields
``eta_observer``, ``eta_base``; :meth:`QK.for_task` takes them from a task), and K may
read eta in any way it likes (``Controller.n_eta`` > 0: f_K(phi, y, eta),
h_K(phi, y, eta); eta comes last, as in :func:`loop.step`). Q_K then reads
[ytilde; eta], so it runs under ``Policy("youla", eta_to_model=True)``: the Youla
parameter Q_K(eta, ytilde) of the paper's eq. (12). Without any of these
(the default) Q_K reads ytilde alone, exactly as before.

**Why the control is unchanged (the proof's last paragraph).** In the Youla loop the
observer runs xhat_{t+1} = f_o(xhat_t, u_t, y_t) with ytilde_t = y_t - h(xhat_t). If
xhat'_0 = xhat_0, then by induction xhat'_t = xhat_t, hence y'_t = y_t and
u^Youla_t = Kx xhat_t + Ky y_t + E_b eta_t + utilde_t = h_K(phi_t, y_t, eta_t): exactly
K's control (the base controller's eta term cancels against its copy's). So
the construction requires two initial conditions: **the observer copy starts at the
Youla controller's observer state (xhat'_0 = xhat_0), and K's copy at the state K
itself would start from (phi_0)**. The plant's x_0 and the noise are arbitrary.

**A mismatched copy, and round-off.** Let e_t = xhat_t - xhat'_t. The innovation terms
cancel exactly (y' - h(xhat') = ytilde = y - h(xhat)), and the loop applies
u = h_K(phi, y') + k(xhat, y) - k(xhat', y'), so e evolves by the noise-free observer
model under the *base* feedback; for an LTI observer e_{t+1} = (A + B (Kx + Ky C)) e_t
(eta does not enter it: E_o eta is added to both observers and E_b eta to both base
controllers, so it cancels from e and from the applied u). So with xhat'_0 != xhat_0
the controls differ from K's by a transient that decays when the base controller
stabilises the model (assumption A1) and K stabilises the plant.
The same recursion carries floating-point round-off: the identity holds to round-off
over long horizons under A1, while with a base feedback that does not stabilise the
model (e.g. a random Ky, or a strongly expansive nonlinear f) it holds algebraically
but round-off grows like that unstable mode. Likewise when K's own loop with the plant
is not contracting (outside the hypotheses of Corollary 3): K run directly and the
Youla loop are two different floating-point evaluations of one trajectory, and their
round-off difference grows like that loop's sensitivity.

**Why Q_K is contracting and Lipschitz.** Its state dynamics under a fixed ytilde are
the observer in feedback with K (eq. (34) of Theorem 6), contracting with a
Lipschitz (ytilde -> [xhat; u]) map by condition (b) of Theorem 6; the output adds the
Lipschitz base controller. For an LTI plant and observer, xhat'_{t+1} = A xhat' + B u
+ L ytilde, so the state matrix of Q_K is the nominal closed loop of K with (A, B, C):
condition (b) holds exactly when K stabilises the plant (Theorem 1.2 as a corollary).

Symbols (``lead`` = optional ensemble axes, B = batch; paper eq. in brackets)

========= ================= ===================================================
symbol    shape             meaning
========= ================= ===================================================
ytilde    (*lead, ny, B)    innovation, Q_K's input r              (11)
eta       (*lead, n_eta, B) known input (optional); Q_K then reads  (2)
                            r = [ytilde; eta]
utilde    (*lead, nu, B)    Q_K's output u - uhat                  (13)
xhat'     (*lead, nxo, B)   observer copy inside Q_K (also s')     (10)
phi       (*lead, nphi, B)  K's state inside Q_K                   (17)
q         (*lead, nxo+nphi, B)  Q_K's state [xhat'; phi]
y'        (*lead, ny, B)    rebuilt measurement h(xhat') + ytilde
u         (*lead, nu, B)    K's control h_K(phi, y' [, eta])
f_K, h_K  callables         K's state and output maps              (17)
C_o       (ny, nxo)         the observer's (linear) output map h   (10)
Kx, Ky    (nu, nxo), (nu, ny)  base controller k(s, y) = Kx s + Ky y  (9)
E_o, E_b  (nxo, n_eta),     eta into the observer and the base     (10), (9)
          (nu, n_eta)       controller (the task's eta_observer,
                            eta_base), copied inside Q_K
========= ================= ===================================================

API
---
- :class:`Controller`: K as four callables (f_K, its VJP, h_K, its VJP) and sizes;
  :func:`linear_controller` (K an LTI :class:`blocks.LinearSS`) and
  :func:`certainty_equivalence_controller` (u = k(xhat_K) with K's own observer,
  Corollary 3) build one.
- :class:`QK`: the Youla parameter Q_K, registered in :mod:`youla_ref.models`
  (``prepare``, ``sizes``, ``step``, ``step_vjp_signals``, ``params_vjp``), so
  ``loop.simulate(task, Policy("youla"), qk, state0, W, V, prepared=True)`` runs
  it (with eta: ``Policy("youla", eta_to_model=True)`` and ``Eta=...``); :func:`step` /
  :func:`step_vjp` are its step pair; :func:`initial_state` builds the state that
  reproduces K; :func:`linear_qk` is its state-space realisation when K and the
  observer are LTI.
- :func:`rollout_controller`: K applied directly to a plant (the reference signal),
  optionally with eta.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, NamedTuple

import numpy as np

from .. import models
from ..blocks import BaseController, LinearObserver, LinearSS, T
from ..tree import static

__all__ = ["Controller", "linear_controller", "certainty_equivalence_controller", "QK",
           "QKCache", "step", "step_vjp", "initial_state", "split_state", "split_input",
           "linear_qk", "DirectTrajectory", "rollout_controller"]


# ---------------------------------------------------------------------------------
# The controller K (the form stated before Theorem 1):
#     phi+ = f_K(phi, y [, eta]), u = h_K(phi, y [, eta])
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class Controller:
    """A controller K in state-space form (the paper's eq. (17)).

    Attributes
    ----------
    f_K : (phi, y) -> (phi_next, cache), or (phi, y, eta) -> ... when n_eta > 0
        State map; phi (*lead, n_phi, B), y (*lead, n_y, B), eta (*lead, n_eta, B).
    f_K_vjp : (phi_next_bar, cache) -> (phi_bar, y_bar) [+ (eta_bar,) when n_eta > 0]
    h_K : (phi, y) -> (u, cache), or (phi, y, eta) -> ... when n_eta > 0
        Output map; u (*lead, n_u, B).
    h_K_vjp : (u_bar, cache) -> (phi_bar, y_bar) [+ (eta_bar,) when n_eta > 0]
    n_phi, n_y, n_u : int
        Sizes of phi, y and u.
    n_eta : int
        Size of the known input eta that K reads (0, the default: K is K(y) and its
        maps take two arguments). The paper writes f_K(phi, eta, y); here eta comes
        last so that a controller without it keeps the two-argument form.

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
    n_eta: int = static(0)


def _k_inputs(K: Controller, y: np.ndarray, eta: np.ndarray | None) -> tuple:
    """The signal arguments of K's maps after phi: (y,) or, when K reads eta, (y, eta)."""
    return (y, eta) if K.n_eta else (y,)


def linear_controller(K: LinearSS, n_eta: int = 0) -> Controller:
    """LTI K: phi+ = A_K phi + B_K e, u = C_K phi + D_K e with e = y, or e = [y; eta]
    when ``n_eta`` > 0 (a :class:`blocks.LinearSS` whose last n_eta inputs are eta).

    Parameters
    ----------
    K : LinearSS
        A_K (n_phi, n_phi), B_K (n_phi, n_y + n_eta), C_K (n_u, n_phi),
        D_K (n_u, n_y + n_eta).
    n_eta : int
        Number of K's inputs that are the known input eta (0: K reads y only).
    """
    n_phi, n_e, n_u = K.sizes
    n_y = n_e - n_eta
    if n_y < 1 or n_eta < 0:
        raise ValueError(f"K has {n_e} inputs, so it cannot read n_eta = {n_eta} of them "
                         f"as eta and at least one measurement")
    if not n_eta:
        def f_K(phi, y):
            return K.A @ phi + K.B @ y, None

        def f_K_vjp(phi_next_bar, cache):
            return T(K.A) @ phi_next_bar, T(K.B) @ phi_next_bar

        def h_K(phi, y):
            return K.C @ phi + K.D @ y, None

        def h_K_vjp(u_bar, cache):
            return T(K.C) @ u_bar, T(K.D) @ u_bar

        return Controller(f_K, f_K_vjp, h_K, h_K_vjp, n_phi, n_y, n_u)

    B_y, B_eta = K.B[:, :n_y], K.B[:, n_y:]          # K.B [y; eta] = B_y y + B_eta eta
    D_y, D_eta = K.D[:, :n_y], K.D[:, n_y:]

    def f_K_eta(phi, y, eta):
        return K.A @ phi + B_y @ y + B_eta @ eta, None

    def f_K_eta_vjp(phi_next_bar, cache):
        return T(K.A) @ phi_next_bar, T(B_y) @ phi_next_bar, T(B_eta) @ phi_next_bar

    def h_K_eta(phi, y, eta):
        return K.C @ phi + D_y @ y + D_eta @ eta, None

    def h_K_eta_vjp(u_bar, cache):
        return T(K.C) @ u_bar, T(D_y) @ u_bar, T(D_eta) @ u_bar

    return Controller(f_K_eta, f_K_eta_vjp, h_K_eta, h_K_eta_vjp, n_phi, n_y, n_u, n_eta)


class CECache(NamedTuple):
    """Cache of the certainty-equivalence state map: K's observer step and k."""

    observer: Any
    k: Any


def certainty_equivalence_controller(observer_K: Any, k: Callable, k_vjp: Callable,
                                     n_u: int, n_eta: int = 0,
                                     eta_observer: np.ndarray | None = None) -> Controller:
    """K in certainty-equivalence form: u = k(xhat_K), xhat_K+ = f_o^K(xhat_K, y, u).

    K's state is its own observer's estimate, phi = xhat_K (Corollary 3:
    any such K, with an observer of the certainty-equivalence form (35) that may
    differ from the base one).

    With ``n_eta`` > 0, K reads the known input as that form does: its observer adds
    E_K eta (``eta_observer``, as the task's observers do) and the feedback is
    u = k(xhat_K, eta).

    Parameters
    ----------
    observer_K : observer with ``step(xhat, y, u) -> (xhat_next, cache)``,
        ``step_vjp(xhat_next_bar, cache) -> (xhat_bar, y_bar, u_bar)``, ``C``, ``nx``
        (e.g. :class:`blocks.LinearObserver`)
    k : (xhat_K) -> (u, cache), the static state feedback, u (*lead, n_u, B); with
        n_eta > 0, (xhat_K, eta) -> (u, cache)
    k_vjp : (u_bar, cache) -> xhat_K_bar; with n_eta > 0, -> (xhat_K_bar, eta_bar)
    n_u : int
    n_eta : int
        Size of eta (0: K does not read it).
    eta_observer : (nx_K, n_eta) or None
        E_K; None with n_eta > 0 means eta reaches K only through k.
    """
    n_y = observer_K.C.shape[0]
    if not n_eta:
        if eta_observer is not None:
            raise ValueError("eta_observer needs n_eta > 0")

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

    E_K = None if eta_observer is None else np.asarray(eta_observer, dtype=np.float64)
    if E_K is not None and E_K.shape != (observer_K.nx, n_eta):
        raise ValueError(f"eta_observer must be ({observer_K.nx}, {n_eta}), got {E_K.shape}")

    def h_K_eta(phi, y, eta):
        return k(phi, eta)                                  # cache: k's cache

    def h_K_eta_vjp(u_bar, cache):
        phi_bar, eta_bar = k_vjp(u_bar, cache)
        return phi_bar, np.zeros(u_bar.shape[:-2] + (n_y, u_bar.shape[-1])), eta_bar

    def f_K_eta(phi, y, eta):
        u, c_k = k(phi, eta)                                # the control K applies now
        phi_next, c_o = observer_K.step(phi, y, u)
        if E_K is not None:
            phi_next = phi_next + E_K @ eta                 # f(xhat_K, eta, u): + E_K eta
        return phi_next, CECache(c_o, c_k)

    def f_K_eta_vjp(phi_next_bar, cache):
        # + E_K eta
        eta_bar = (np.zeros(phi_next_bar.shape[:-2] + (n_eta, phi_next_bar.shape[-1]))
                   if E_K is None else T(E_K) @ phi_next_bar)
        # phi_next = f_o^K(phi, y, u)
        phi_bar, y_bar, u_bar = observer_K.step_vjp(phi_next_bar, cache.observer)
        # u = k(phi, eta): phi feeds f_o and k, eta feeds E_K and k: cotangents add
        phi_bar_k, eta_bar_k = k_vjp(u_bar, cache.k)
        return phi_bar + phi_bar_k, y_bar, eta_bar + eta_bar_k

    return Controller(f_K_eta, f_K_eta_vjp, h_K_eta, h_K_eta_vjp, observer_K.nx, n_y, n_u,
                      n_eta)


# ---------------------------------------------------------------------------------
# Q_K, the Youla parameter of the proof of Theorem 6
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class QK:
    """Q_K : (eta, ytilde) -> utilde of the proof of Theorem 6.

    State q = [xhat'; phi] (*lead, nxo + n_phi, B): the observer copy (which is also
    the base controller's state, see the module docstring) and K's state. Input
    r = ytilde (*lead, ny, B), or r = [ytilde; eta] (*lead, ny + n_eta, B) when
    :attr:`n_eta` > 0 (run it with ``loop.Policy(eta_to_model=True)``).

    Attributes
    ----------
    controller : Controller
        K (n_y must equal the observer's output size, n_u the base controller's).
    observer : observer with ``step``, ``step_vjp``, ``C`` (ny, nxo), ``nx``
        The Youla controller's observer O (the very same object the loop runs).
    base : BaseController
        The Youla controller's base controller, k(s, y) = Kx s + Ky y.
    eta_observer : (nxo, n_eta) or None
        E_o, the loop's eta term of the observer (``Task.eta_observer``), copied here.
    eta_base : (nu, n_eta) or None
        E_b, the loop's eta term of the base controller (``Task.eta_base``), copied.

    All fields are static (an empty parameter tree), as for :class:`models.StaticMap`.
    """

    controller: Controller = static()
    observer: Any = static()
    base: BaseController = static()
    eta_observer: np.ndarray | None = static(None)
    eta_base: np.ndarray | None = static(None)

    def __post_init__(self):
        K, nxo, ny = self.controller, self.observer.nx, self.observer.C.shape[0]
        if K.n_y != ny:
            raise ValueError(f"K reads {K.n_y} measurements but the observer outputs {ny}")
        if self.base.Kx.shape != (K.n_u, nxo) or self.base.Ky.shape != (K.n_u, ny):
            raise ValueError(f"base controller must have Kx ({K.n_u}, {nxo}) and Ky "
                             f"({K.n_u}, {ny}), got {self.base.Kx.shape}, {self.base.Ky.shape}")
        widths = {K.n_eta} - {0}
        for name, rows in (("eta_observer", nxo), ("eta_base", K.n_u)):
            M = getattr(self, name)
            if M is None:
                continue
            M = np.asarray(M, dtype=np.float64)
            if M.ndim != 2 or M.shape[0] != rows:
                raise ValueError(f"{name} must have {rows} rows, got shape {M.shape}")
            object.__setattr__(self, name, M)
            widths.add(M.shape[1])
        if len(widths) > 1:
            raise ValueError(f"K, eta_observer and eta_base disagree on n_eta: {widths}")

    @classmethod
    def for_task(cls, controller: Controller, task: Any) -> QK:
        """Q_K for a :class:`loop.Task`: its observer, base controller and eta
        terms (``eta_observer``, ``eta_base``; None without eta)."""
        return cls(controller, task.observer, task.base, task.eta_observer, task.eta_base)

    @property
    def n_eta(self) -> int:
        """Rows of eta in Q_K's input (0: Q_K reads ytilde alone)."""
        for M in (self.eta_observer, self.eta_base):
            if M is not None:
                return M.shape[1]
        return self.controller.n_eta

    @property
    def sizes(self) -> tuple[int, int, int]:
        """(n_in = ny + n_eta, n_state = nxo + n_phi, n_out = nu), as :func:`models.sizes`."""
        K = self.controller
        return K.n_y + self.n_eta, self.observer.nx + K.n_phi, K.n_u


def split_state(qk: QK, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """q (*lead, nxo + n_phi, B) -> (xhat' (*lead, nxo, B), phi (*lead, n_phi, B))."""
    nxo = qk.observer.nx
    return q[..., :nxo, :], q[..., nxo:, :]


def split_input(qk: QK, r: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    """r (*lead, ny [+ n_eta], B) -> (ytilde (*lead, ny, B), eta (*lead, n_eta, B) or None)."""
    if not qk.n_eta:
        return r, None
    ny = qk.controller.n_y
    return r[..., :ny, :], r[..., ny:, :]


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


def step(qk: QK, q: np.ndarray, r: np.ndarray):
    """One step of Q_K (the displayed dynamics of Q_K in the proof of Theorem 6).

    Parameters
    ----------
    q : (*lead, nxo + n_phi, B)
        [xhat'; phi].
    r : (*lead, ny, B) ytilde, or (*lead, ny + n_eta, B) [ytilde; eta] when n_eta > 0

    Returns
    -------
    q_next : (*lead, nxo + n_phi, B), utilde : (*lead, nu, B), cache : QKCache
    """
    K, O, Kb = qk.controller, qk.observer, qk.base
    xhat, phi = split_state(qk, q)
    ytilde, eta = split_input(qk, r)
    y = O.C @ xhat + ytilde                          # y' = h(xhat') + ytilde      (ny, B)
    u, c_h = K.h_K(phi, *_k_inputs(K, y, eta))       # u = h_K(phi, y' [, eta])    (nu, B)
    uhat = Kb.Kx @ xhat + Kb.Ky @ y                  # uhat' = k(s', y'), s' = xhat'
    if qk.eta_base is not None:
        uhat = uhat + qk.eta_base @ eta              #   k(s', eta, y'): + E_b eta
    utilde = u - uhat                                # utilde = u - uhat'
    xhat_next, c_o = O.step(xhat, y, u)              # xhat'+ = f_o(xhat', u, y')
    if qk.eta_observer is not None:
        xhat_next = xhat_next + qk.eta_observer @ eta  #   f_o(xhat', eta, u, y'): + E_o eta
    phi_next, c_f = K.f_K(phi, *_k_inputs(K, y, eta))  # phi+ = f_K(phi, y' [, eta])
    q_next = np.concatenate([xhat_next, phi_next], axis=-2)
    return q_next, utilde, QKCache(qk, c_o, c_f, c_h)


def step_vjp(q_next_bar: np.ndarray, utilde_bar: np.ndarray, cache: QKCache):
    """Adjoint of :func:`step`, its lines in reverse order.

    Parameters
    ----------
    q_next_bar : (*lead, nxo + n_phi, B), utilde_bar : (*lead, nu, B)

    Returns
    -------
    qk_bar : the cotangent of Q_K's parameters: none, so Q_K itself (an empty tree)
    q_bar : (*lead, nxo + n_phi, B)
    r_bar : (*lead, ny, B) ytilde_bar, or (*lead, ny + n_eta, B) [ytilde_bar; eta_bar]
    """
    qk = cache.qk
    K, O, Kb = qk.controller, qk.observer, qk.base
    xhat_next_bar, phi_next_bar = split_state(qk, q_next_bar)
    eta_bar = None
    if qk.n_eta:
        eta_bar = np.zeros(utilde_bar.shape[:-2] + (qk.n_eta, utilde_bar.shape[-1]))
    # phi+ = f_K(phi, y' [, eta])
    bars = K.f_K_vjp(phi_next_bar, cache.f_K)
    phi_bar, y_bar = bars[0], bars[1]
    if K.n_eta:
        eta_bar = eta_bar + bars[2]
    # xhat'+ = f_o(xhat', u, y') + E_o eta: y' also feeds f_K, eta too, cotangents add
    if qk.eta_observer is not None:
        eta_bar = eta_bar + T(qk.eta_observer) @ xhat_next_bar
    xhat_bar, y_bar_o, u_bar = O.step_vjp(xhat_next_bar, cache.observer)
    y_bar = y_bar + y_bar_o
    # utilde = u - uhat': u also feeds the observer copy, cotangents add
    u_bar = u_bar + utilde_bar
    uhat_bar = -utilde_bar
    # uhat' = Kx xhat' + Ky y' + E_b eta
    if qk.eta_base is not None:
        eta_bar = eta_bar + T(qk.eta_base) @ uhat_bar
    xhat_bar = xhat_bar + T(Kb.Kx) @ uhat_bar
    y_bar = y_bar + T(Kb.Ky) @ uhat_bar
    # u = h_K(phi, y' [, eta])
    bars = K.h_K_vjp(u_bar, cache.h_K)
    phi_bar = phi_bar + bars[0]
    y_bar = y_bar + bars[1]
    if K.n_eta:
        eta_bar = eta_bar + bars[2]
    # y' = C_o xhat' + ytilde
    ytilde_bar = y_bar
    xhat_bar = xhat_bar + T(O.C) @ y_bar
    q_bar = np.concatenate([xhat_bar, phi_bar], axis=-2)
    if eta_bar is None:
        return qk, q_bar, ytilde_bar
    return qk, q_bar, np.concatenate([ytilde_bar, eta_bar], axis=-2)     # r = [ytilde; eta]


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


@models.step_vjp_signals_of.register
def _(cache: QKCache, q_next_bar, out_bar):
    _, q_bar, r_bar = step_vjp(q_next_bar, out_bar, cache)
    return None, q_bar, r_bar


@models.params_vjp_of.register
def _(first: QKCache, caches, auxes):
    return first.qk               # no parameters: the (empty) cotangent tree


# ---------------------------------------------------------------------------------
# LTI realisation of Q_K (K a LinearSS, O a LinearObserver)
# ---------------------------------------------------------------------------------

def linear_qk(K: LinearSS, observer: LinearObserver, base: BaseController,
              eta_observer: np.ndarray | None = None, eta_base: np.ndarray | None = None
              ) -> LinearSS:
    """State-space realisation of Q_K when K and the observer are LTI.

    K's inputs are [y; eta] (its last n_eta columns of B_K, D_K read eta, as in
    :func:`linear_controller`; n_eta = 0 without eta). Substituting y' = C xhat' +
    ytilde, u = C_K phi + D_Ky y' + D_Keta eta and uhat' = Kx xhat' + Ky y' + E_b eta
    into the dynamics of :func:`step`, with q = [xhat'; phi]::

        xhat'+ = (A + B D_Ky C) xhat' + B C_K phi + (B D_Ky + L) ytilde + (B D_Keta + E_o) eta
        phi+   = B_Ky C xhat'         + A_K phi   + B_Ky ytilde         + B_Keta eta
        utilde = (D_Ky C - Kx - Ky C) xhat' + C_K phi + (D_Ky - Ky) ytilde + (D_Keta - E_b) eta

    (the observer term L (y' - C xhat') = L ytilde). The state matrix is the nominal
    closed loop of K with (A, B, C), whatever eta does.

    Parameters
    ----------
    K : LinearSS with ny + n_eta inputs
    eta_observer : (nx, n_eta) E_o or None; eta_base : (nu, n_eta) E_b or None

    Returns
    -------
    LinearSS
        (nxo + n_phi) states, ny + n_eta inputs ([ytilde; eta]), nu outputs.
    """
    A, B, C, L = observer.A, observer.B, observer.C, observer.L
    ny, nu = C.shape[0], B.shape[1]
    n_eta = K.sizes[1] - ny
    for M in (eta_observer, eta_base):
        if M is not None:
            if n_eta not in (0, M.shape[1]):
                raise ValueError(f"K reads {n_eta} eta inputs but an eta matrix has {M.shape[1]} columns")
            n_eta = M.shape[1]
    n_phi = K.sizes[0]

    def eta_cols(M, rows):               # a missing eta term is a zero block
        return np.zeros((rows, n_eta)) if M is None or M.shape[1] == 0 else M

    AK, CK = K.A, K.C
    BK, DK = K.B[:, :ny], K.D[:, :ny]
    BKe, DKe = eta_cols(K.B[:, ny:], n_phi), eta_cols(K.D[:, ny:], nu)
    Eo, Eb = eta_cols(eta_observer, A.shape[0]), eta_cols(eta_base, nu)
    Aq = np.block([[A + B @ DK @ C, B @ CK], [BK @ C, AK]])
    Bq = np.block([[B @ DK + L, B @ DKe + Eo], [BK, BKe]])
    Cq = np.hstack([DK @ C - base.Kx - base.Ky @ C, CK])
    Dq = np.hstack([DK - base.Ky, DKe - Eb])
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
                       W: np.ndarray, V: np.ndarray, *, Eta: np.ndarray | None = None,
                       eta_plant: np.ndarray | None = None) -> DirectTrajectory:
    """K in feedback with a plant: y = C x + v, u = h_K(phi, y [, eta]),
    phi+ = f_K(phi, y [, eta]), x+ = plant.step(x, u, w) [+ E_p eta].

    Parameters
    ----------
    plant : with ``C`` (ny, nx) and ``step(x, u, w) -> (x_next, cache)``
    x0 : (*lead, nx, B), phi0 : (*lead, n_phi, B)
    W : (T, *lead, nw, B), V : (T, *lead, ny, B)
    Eta : (T, *lead, n_eta, B) known input, or None (eta = 0)
    eta_plant : (nx, n_eta) E_p (``Task.eta_plant``), or None (eta does not reach x)
    """
    horizon = W.shape[0]
    lead, B = x0.shape[:-2], x0.shape[-1]
    n_eta = K.n_eta or (0 if eta_plant is None else eta_plant.shape[1])
    if Eta is None and n_eta:
        Eta = np.zeros((horizon,) + lead + (n_eta, B))
    if Eta is not None and Eta.shape != (horizon,) + lead + (n_eta, B):
        raise ValueError(f"Eta must have shape ({horizon}, *{lead}, {n_eta}, {B}), "
                         f"got {Eta.shape}")
    X = np.empty((horizon + 1,) + x0.shape)
    Phi = np.empty((horizon + 1,) + phi0.shape)
    U = np.empty((horizon,) + lead + (K.n_u, B))
    Y = np.empty((horizon,) + V.shape[1:])
    X[0], Phi[0] = x0, phi0
    for t in range(horizon):
        eta = None if Eta is None else Eta[t]
        Y[t] = plant.C @ X[t] + V[t]
        U[t] = K.h_K(Phi[t], *_k_inputs(K, Y[t], eta))[0]
        Phi[t + 1] = K.f_K(Phi[t], *_k_inputs(K, Y[t], eta))[0]
        X[t + 1] = plant.step(X[t], U[t], W[t])[0]
        if eta_plant is not None:
            X[t + 1] = X[t + 1] + eta_plant @ eta
    return DirectTrajectory(X, Phi, U, Y)
