"""Linearised cart-pole with uncertain pole mass (Figs 9-12): plant, LQG, W2 filters.

The paper's Sec. "Robust Stability with Model Uncertainty" (Sec. VII-D), with the
settings of docs/experiments.md (cart-pole): the plant (one pole mass per batch
column), the LTI base LQG designed at the nominal mass, the hard-coded discrete W2
filters (and the continuous W2 of eq. (43) they were discretised from), the
base-controlled loop G_Delta and the gain bounds (Table 2), the reference controllers
(base, LTI LQG at the nominal or the known mass, and the authors' time-varying LQG),
the training draws and the training-time test set. The closed-loop step
(docs/closed_loop.md) composes the blocks built here::

    y = C x + v ;  ytilde = y - C xhat ;  (s+, r) = W2(s, ytilde or y)
    (q+, utilde) = policy(q, r) ;  u = -K xhat + utilde
    xhat+ = A_nom xhat + B u + L ytilde ;  g = x^T diag(1, 0, 1, 0) x + u^2
    x+ = A(m_p) x + B u + w           (per batch column: its own pole mass)

Symbols
-------
=========== ============== ===========================================
symbol      shape          meaning
=========== ============== ===========================================
x           (4, B)         [x_c, xdot_c, theta, thetadot]
A(m_p)      (4, 4) or      I + dt A_c(m_p), forward Euler, dt = 0.02
            (B, 4, 4)      (one per batch column)
A_nom       (4, 4)         A(0.2), used by the observer
B           (4, 1)         dt [0; 1/m_c; 0; -1/m_c]
C           (1, 4)         [1, 0, 0, 0] (cart position only)
w           (4, B)         added to every state (Bw = I4), var 2e-5
v           (1, B)         measurement noise, var 5e-3
K           (1, 4)         LQR gain at A_nom
L           (4, 1)         predictor gain at A_nom, robust design
A_F, B_F,   (4, 4), (4, 1) hard-coded ZOH W2 filters
C_F, D_F    (1, 4), (1, 1)
x0_max      (4,)           [5, 0.5, 1.0, 0.5]; x0 ~ U[-x0_max, x0_max]
W, V        (T, 4, B),     noise, time-major
            (T, 1, B)
=========== ============== ===========================================

Values and random-draw conventions: docs/experiments.md; shapes: docs/notation.md.
"""
from __future__ import annotations

from typing import NamedTuple

import control
import numpy as np
from numpy.typing import ArrayLike

from youla_ref import loop, lstm, mlp, ren
from youla_ref.blocks import (BaseController, LinearObserver, LinearPlant, LinearSS,
                              QuadraticCost, from_statespace)
from youla_ref.systems.lqg import (LQGDesign, LQGTrajectory, lqg_design, lqr_gain, predictor_gain,
                           simulate_lqg, tv_lqg_gains)

__all__ = [
    "DT", "M_C", "L_POLE", "GRAVITY", "M_P_NOMINAL", "M_P_MIN", "M_P_MAX", "N_MASSES",
    "B", "C", "Bw", "A_NOM", "SIGMA_W", "SIGMA_V", "SIGMA_W_DESIGN", "SIGMA_V_DESIGN",
    "Q_COST", "R_COST", "X0_MAX", "nx", "nu", "nw", "ny",
    "A_F", "B_F_YOULA", "C_F_YOULA", "D_F_YOULA",
    "B_F_RESIDUAL", "C_F_RESIDUAL", "D_F_RESIDUAL", "NU_YOULA", "NU_RESIDUAL",
    "HINF_Y_FILT", "HINF_DY_FILT", "HINF_Y_NOFILT", "HINF_DY_NOFILT", "GAMMA_MARGIN",
    "GAMMA_YOULA", "GAMMA_YOULA_NOFILT", "GAMMA_RESIDUAL",
    "WindowNoise", "TestSet",
    "A_matrix", "check_pole_mass", "masses", "base_lqg", "plant", "observer",
    "base_controller", "cost",
    "w2_youla", "w2_residual", "w2_continuous", "w2_continuous_zoh", "base_loop",
    "sample_episode_x0", "x0_deterministic", "sample_window_noise", "test_set",
    "REFERENCES", "REFERENCE_LABELS", "SIGMA0_TV_LQG", "nominal_true_noise_gain",
    "ReferenceDesign", "reference_design", "reference_rollout",
    "sweep_masses", "sweep_set", "trajectory_set", "FIG11_MASSES",
]

# ---------------------------------------------------------------------------------
# Constants (docs/experiments.md)
# ---------------------------------------------------------------------------------

DT = 0.02
M_C = 1.0          # cart mass [kg]
L_POLE = 10.0      # pole length [m]
GRAVITY = 9.81
M_P_NOMINAL = 0.2  # design mass of the base LQG [kg]
M_P_MIN, M_P_MAX = 0.14, 0.35
N_MASSES = 64
nx, nu, nw, ny = 4, 1, 4, 1

B = DT * np.array([[0.0], [1.0 / M_C], [0.0], [-1.0 / M_C]])  # (4, 1)
C = np.array([[1.0, 0.0, 0.0, 0.0]])                           # (1, 4)
Bw = np.eye(4)     # w is added to all four states directly

# True per-step noise variances (the authors' code's, not the paper's text;
# docs/experiments.md).
SIGMA_W = 1e-3 * DT    # = 2e-5, each of the four states
SIGMA_V = 1e-4 / DT    # = 5e-3
# Design covariances of the (robust, de-tuned) base Kalman predictor.
SIGMA_W_DESIGN = np.diag([1.0, 1e3, 1.0, 1e3]) * DT
SIGMA_V_DESIGN = 1e-3 / DT

Q_COST = np.diag([1.0, 0.0, 1.0, 0.0])  # g = x_c^2 + theta^2 + u^2
R_COST = np.array([[1.0]])

X0_MAX = np.array([5.0, 0.5, 1.0, 0.5])

# ---------------------------------------------------------------------------------
# Hard-coded discrete W2 filters (docs/experiments.md): the authors' MATLAB ZOH
# (dt = 0.02) of W2(s) = (s + 3)^4 / (nu (s + 50)^4) (eq. (43)), to 5 significant
# digits. Used in training.
# ---------------------------------------------------------------------------------

NU_YOULA = 5e-4
NU_RESIDUAL = 1e-2

A_F = np.array([[0.36788, 0.12589, -0.28194, -0.40305],
                [0.0, 0.36788, 1.0, 0.0],
                [0.0, 0.0, 0.36788, -0.48424],
                [0.0, 0.0, 0.0, 0.36788]])
B_F_YOULA = np.array([[32.445], [0.0], [38.981], [50.883]])
C_F_YOULA = np.array([[-15.842, 7.7605, -17.38, -24.845]])
D_F_YOULA = np.array([[2000.0]])
B_F_RESIDUAL = np.array([[4.0556], [0.0], [4.8726], [6.3604]])
C_F_RESIDUAL = np.array([[-6.3369, 3.1042, -6.9518, -9.9381]])
D_F_RESIDUAL = np.array([[100.0]])

# ---------------------------------------------------------------------------------
# Gain bounds (Table 2; docs/experiments.md): the authors' hard-coded H-infinity norms of the
# base-controlled loop, worst of m_p = 0.14 and 0.35, and gamma = 0.95 / norm.
# ---------------------------------------------------------------------------------

HINF_Y_FILT = 6.4858       # ||W2f G||, Residual filter, utilde -> y (worst at 0.35)
HINF_DY_FILT = 0.56251     # ||W2 G_d||, Youla filter, utilde -> ytilde (0.35)
HINF_Y_NOFILT = 5.3212     # ||G|| (0.14)
HINF_DY_NOFILT = 0.0082191  # ||G_d|| (0.35)
GAMMA_MARGIN = 0.95        # small-gain safety margin
GAMMA_YOULA = GAMMA_MARGIN / HINF_DY_FILT          # 1.68886 (yr and lr)
GAMMA_YOULA_NOFILT = GAMMA_MARGIN / HINF_DY_NOFILT  # 115.584 (nf)
GAMMA_RESIDUAL = GAMMA_MARGIN / HINF_Y_FILT         # 0.146474 (fr)


# ---------------------------------------------------------------------------------
# Records
# ---------------------------------------------------------------------------------

class WindowNoise(NamedTuple):
    """Noise for one training window, time-major (docs/experiments.md).

    Attributes
    ----------
    W : ndarray, shape (horizon, 4, batch)
        Process noise, std sqrt(2e-5), added to all four states (Bw = I4).
    V : ndarray, shape (horizon, 1, batch)
        Measurement noise, std sqrt(5e-3).
    """

    W: np.ndarray
    V: np.ndarray


class TestSet(NamedTuple):
    """The training-time test set (docs/experiments.md).

    Attributes
    ----------
    m_p : ndarray, shape (batch,)
        Pole mass of each batch column (the evenly spaced masses).
    x0 : ndarray, shape (4, batch)
    W : ndarray, shape (horizon, 4, batch)
    V : ndarray, shape (horizon, 1, batch)
    """

    m_p: np.ndarray
    x0: np.ndarray
    W: np.ndarray
    V: np.ndarray

    __test__ = False  # not a pytest test class, despite the name


# ---------------------------------------------------------------------------------
# Plant
# ---------------------------------------------------------------------------------

def check_pole_mass(m_p: ArrayLike, where: str = "m_p") -> np.ndarray:
    """``m_p`` as a float64 array if every mass is finite and > 0 kg, else ValueError.

    The physical range is m_p > 0 (and finite): that is all that is refused. The paper's
    masses lie in [M_P_MIN, M_P_MAX] = [0.14, 0.35] kg (:func:`masses`), with the base
    LQG designed at M_P_NOMINAL = 0.2 kg; masses outside that range are accepted on
    purpose (stability and spectral-radius studies go beyond it, e.g. 0.135 and 0.36),
    so a mass like 0.5 kg is a valid plant, just not one the paper trained on.
    Called by every function that takes a pole mass (through :func:`A_matrix`).
    """
    a = np.asarray(m_p, dtype=np.float64)
    bad = ~(np.isfinite(a) & (a > 0.0))
    if np.any(bad):
        first = a[bad].reshape(-1)[:3]
        raise ValueError(f"{where} must be finite pole masses > 0 kg (the paper's range is "
                         f"[{M_P_MIN}, {M_P_MAX}] kg, design mass {M_P_NOMINAL}; masses "
                         f"outside it are allowed), got {int(bad.sum())} bad value(s): "
                         f"{', '.join(repr(float(x)) for x in first)}"
                         f"{', ...' if bad.sum() > 3 else ''}")
    return a


def A_matrix(m_p: ArrayLike) -> np.ndarray:
    """Forward-Euler A(m_p) = I4 + dt A_c(m_p).

    A_c(m_p) = [[0, 1, 0, 0], [0, 0, -m_p g/m_c, 0], [0, 0, 0, 1],
    [0, 0, (m_c + m_p) g/(m_c l), 0]].

    Parameters
    ----------
    m_p : float or array_like, shape (*S,)
        Pole mass(es) [kg], finite and > 0 (ValueError otherwise; masses outside the
        paper's [0.14, 0.35] are accepted, see :func:`check_pole_mass`).

    Returns
    -------
    ndarray, shape (*S, 4, 4)
    """
    m_p = check_pole_mass(m_p)
    A = np.broadcast_to(np.eye(4), m_p.shape + (4, 4)).copy()
    A[..., 0, 1] = DT
    A[..., 1, 2] = -DT * m_p * GRAVITY / M_C
    A[..., 2, 3] = DT
    A[..., 3, 2] = DT * (M_C + m_p) * GRAVITY / (M_C * L_POLE)
    return A


A_NOM = A_matrix(M_P_NOMINAL)  # (4, 4)


def masses(n: int = N_MASSES) -> np.ndarray:
    """The n evenly spaced pole masses 0.14..0.35 inclusive (the authors' code; the
    paper's text says "randomly sampled", docs/experiments.md).

    m_b = 0.14 + (b - 1) 0.21 / (n - 1). The same at every episode reset and in the
    test set.

    Returns
    -------
    ndarray, shape (n,)
    """
    return np.linspace(M_P_MIN, M_P_MAX, n)


def plant(m_p: ArrayLike | None = None) -> LinearPlant:
    """The true plant x+ = A(m_p) x + B u + w, y = C x + v.

    Parameters
    ----------
    m_p : float or array_like of shape (batch,), optional
        One pole mass per batch column (default: :func:`masses`), giving a
        ``per_sample=True`` plant with A of shape (batch, 4, 4). A scalar mass gives
        one shared A (4, 4), which broadcasts to every column (mass sweep) and so
        works for any batch size.

    Returns
    -------
    LinearPlant
        nx, nu, nw, ny = 4, 1, 4, 1.
    """
    m_p = masses() if m_p is None else check_pole_mass(m_p)
    if m_p.ndim not in (0, 1):
        raise ValueError(f"m_p must be a scalar or a (batch,) vector, got shape {m_p.shape}")
    return LinearPlant(A=A_matrix(m_p), B=B, Bw=Bw, C=C, per_sample=(m_p.ndim == 1))


# ---------------------------------------------------------------------------------
# Base controller
# ---------------------------------------------------------------------------------

def base_lqg() -> LQGDesign:
    """The LTI base LQG, designed at the nominal mass and made robust (docs/experiments.md).

    K: LQR for (A_nom, B, Q = diag(1, 0, 1, 0), R = 1). L: predictor gain for
    (A_nom, C) with the design covariances Sigma_w = diag(1, 1e3, 1, 1e3) dt and
    Sigma_v = 1e-3/dt (much larger than the true ones). Gives
    K = [0.96871, 2.69439, -4.09679, -0.48442],
    L = [0.94893, 13.97791, -16.97600, -21.53178]^T.

    Returns
    -------
    LQGDesign
        K (1, 4), L (4, 1).
    """
    return lqg_design(A_NOM, B, C, Q=Q_COST, R=R_COST,
                      Sigma_w=SIGMA_W_DESIGN, Sigma_v=SIGMA_V_DESIGN)


def observer(design: LQGDesign | None = None) -> LinearObserver:
    """xhat+ = A_nom xhat + B u + L (y - C xhat), always the nominal model.

    Parameters
    ----------
    design : LQGDesign, optional
        Default :func:`base_lqg`.
    """
    design = base_lqg() if design is None else design
    return LinearObserver(A=A_NOM, B=B, C=C, L=design.L)


def base_controller(design: LQGDesign | None = None) -> BaseController:
    """u_b = -K xhat: Kx = -K (1, 4), Ky = 0 (1, 1) (step order: docs/closed_loop.md)."""
    design = base_lqg() if design is None else design
    return BaseController(Kx=-design.K, Ky=np.zeros((nu, ny)))


def cost() -> QuadraticCost:
    """g(x, u) = x^T diag(1, 0, 1, 0) x + u^2."""
    return QuadraticCost(Qc=Q_COST, Rc=R_COST)


# ---------------------------------------------------------------------------------
# W2 filters (eq. (43); docs/experiments.md)
# ---------------------------------------------------------------------------------

def w2_youla() -> LinearSS:
    """Hard-coded Youla filter, nu = 5e-4, on ytilde: 4 states, D = 2000."""
    return LinearSS(A_F, B_F_YOULA, C_F_YOULA, D_F_YOULA)


def w2_residual() -> LinearSS:
    """Hard-coded Residual filter, nu = 1e-2, on y: 4 states, D = 100.

    Its transfer function is 1/20 of :func:`w2_youla` up to the 5-digit rounding of
    the matrices.
    """
    return LinearSS(A_F, B_F_RESIDUAL, C_F_RESIDUAL, D_F_RESIDUAL)


def w2_continuous(nu_scale: float) -> control.StateSpace:
    """Continuous W2(s) = (s + 3)^4 / (nu (s + 50)^4) as a python-control system.

    Built as a cascade of four first-order sections (s + 3)/(s + 50) =
    1 - 47/(s + 50), realisation (a, b, c, d) = (-50, 1, -47, 1), joined with
    ``control.series``, then scaled by 1/nu on the output. A cascade keeps the
    4-fold pole well conditioned (a route through polynomial coefficients is not;
    docs/experiments.md). (The authors build W2^-1 as a zpk model and invert it; same W2.)

    Parameters
    ----------
    nu_scale : float
        The paper's nu: 5e-4 (Youla) or 1e-2 (Residual).

    Returns
    -------
    control.StateSpace
        Continuous time, 4 states, SISO, D = 1/nu.
    """
    section = control.ss([[-50.0]], [[1.0]], [[-47.0]], [[1.0]])
    cascade = control.series(section, section, section, section)
    return control.ss(cascade.A, cascade.B, cascade.C / nu_scale, cascade.D / nu_scale)


def w2_continuous_zoh(nu_scale: float, dt: float = DT) -> LinearSS:
    """Zero-order-hold discretisation of :func:`w2_continuous`.

    Uses ``control.c2d(..., method='zoh')`` (SciPy's ``cont2discrete``: the matrix
    exponential of [[A_W dt, B_W dt], [0, 0]]). This is an *independent*
    realisation of the filter the authors hard-coded: the transfer behaviour agrees,
    the matrix entries do not (a realisation is unique only up to a change of state
    basis).

    Parameters
    ----------
    nu_scale : float
        5e-4 (Youla) or 1e-2 (Residual).
    dt : float
        Sample time, default 0.02.

    Returns
    -------
    LinearSS
        4 states, 1 input, 1 output.
    """
    return from_statespace(control.c2d(w2_continuous(nu_scale), dt, method="zoh"))


# ---------------------------------------------------------------------------------
# Base-controlled loop G_Delta (Fig. 4 with W1 = 1; docs/experiments.md)
# ---------------------------------------------------------------------------------

def base_loop(m_p: float, design: LQGDesign | None = None) -> control.StateSpace:
    """The base-controlled loop G_Delta from utilde to [y; ytilde].

    State [x; xhat] (8), input utilde (1), noise-free::

        A_g(m_p) = [[A(m_p), -B K], [L C, A_nom - B K - L C]],  B_g = [B; B]
        C_g = [[C, 0],      ("G",   utilde -> y)
               [C, -C]]     ("G_d", utilde -> ytilde)

    Index the outputs with ``sys[0, 0]`` (G) and ``sys[1, 0]`` (G_d). At m_p = 0.2
    G_d is identically zero.

    Parameters
    ----------
    m_p : float
        Pole mass of the true plant [kg], finite and > 0 (checked by :func:`A_matrix`).
    design : LQGDesign, optional
        Default :func:`base_lqg`.

    Returns
    -------
    control.StateSpace
        Discrete (dt = 0.02), 8 states, 1 input, 2 outputs.
    """
    K, L = base_lqg() if design is None else design
    A_g = np.block([[A_matrix(m_p), -B @ K],
                    [L @ C, A_NOM - B @ K - L @ C]])            # (8, 8)
    B_g = np.vstack([B, B])                                     # (8, 1)
    C_g = np.block([[C, np.zeros_like(C)], [C, -C]])            # (2, 8)
    return control.ss(A_g, B_g, C_g, np.zeros((2, 1)), DT)


# ---------------------------------------------------------------------------------
# Random draws (order and generators: docs/experiments.md)
# ---------------------------------------------------------------------------------

def sample_episode_x0(rng: np.random.Generator, batch: int = N_MASSES) -> np.ndarray:
    """x0 ~ U[-x0_max, x0_max] per component, one uniform draw (4, batch).

    The scaled uniform -x0_max + 2 x0_max U maps U[0, 1) to [-x0_max, x0_max)
    (docs/experiments.md). The masses are not random and consume no draws.

    Returns
    -------
    x0 : ndarray, shape (4, batch)
    """
    x0_max = X0_MAX[:, None]                                    # (4, 1)
    return -x0_max + 2.0 * x0_max * rng.random((nx, batch))


def x0_deterministic(batch: int = N_MASSES) -> np.ndarray:
    """The deterministic option x0 = x0_max in every column (Fig 11); (4, batch)."""
    return np.repeat(X0_MAX[:, None], batch, axis=1)


def sample_window_noise(rng: np.random.Generator, batch: int, horizon: int) -> WindowNoise:
    """w then v for one window, time-major (docs/experiments.md).

    W = sqrt(2e-5) * normal (horizon, 4, batch), then V = sqrt(5e-3) * normal
    (horizon, 1, batch), in that order from the same (continuing) generator.

    Returns
    -------
    WindowNoise
        W (horizon, 4, batch), V (horizon, 1, batch).
    """
    W = np.sqrt(SIGMA_W) * rng.standard_normal((horizon, nw, batch))
    V = np.sqrt(SIGMA_V) * rng.standard_normal((horizon, ny, batch))
    return WindowNoise(W=W, V=V)


def test_set(seed: int = 1, batch: int = N_MASSES, horizon: int = 1600) -> TestSet:
    """The fixed training-time test set (docs/experiments.md).

    One **fresh generator per array**, all seeded with ``seed``: x0 from
    generator(seed) (uniform, scaled to +-x0_max), W from another generator(seed),
    V from a third generator(seed). The masses are the ``batch`` evenly spaced
    masses. Because every array starts its own stream, a shorter horizon is a
    prefix of a longer one for both W and V.

    Parameters
    ----------
    seed : int
        Test seed, 1 in the paper.
    batch : int
        64 (one column per mass).
    horizon : int
        1600 (two episodes).

    Returns
    -------
    TestSet
        m_p (batch,), x0 (4, batch), W (horizon, 4, batch), V (horizon, 1, batch).
    """
    x0 = sample_episode_x0(np.random.default_rng(seed), batch)
    W = np.sqrt(SIGMA_W) * np.random.default_rng(seed).standard_normal((horizon, nw, batch))
    V = np.sqrt(SIGMA_V) * np.random.default_rng(seed).standard_normal((horizon, ny, batch))
    return TestSet(m_p=masses(batch), x0=x0, W=W, V=V)


test_set.__test__ = False  # not a pytest test function, despite the name


def sweep_masses(n: int = 50) -> np.ndarray:
    """The 3n masses of the Fig 10c sweep (docs/experiments.md): n evenly spaced in [0.14, 0.161],
    n in [0.161, 0.329], n in [0.329, 0.35] (0.161 and 0.329 appear twice).

    0.161 and 0.329 are 0.245 -+ 0.8 (0.245 - 0.14), 0.245 being the range midpoint.

    Returns
    -------
    ndarray, shape (3 n,)
    """
    mid = 0.5 * (M_P_MIN + M_P_MAX)
    lo, hi = mid + 0.8 * (M_P_MIN - mid), mid + 0.8 * (M_P_MAX - mid)
    return np.concatenate([np.linspace(M_P_MIN, lo, n), np.linspace(lo, hi, n),
                           np.linspace(hi, M_P_MAX, n)])


def sweep_set(batch: int = 50, horizon: int = 6400, seed: int = 1) -> TestSet:
    """ICs and noise of the mass sweep (Fig 10c), shared by every mass and controller.

    x0 (4, batch) from a fresh generator(seed), uniform scaled to +-x0_max; W and V
    each from a fresh generator(seed), time-major. ``m_p`` is left empty: the sweep
    gives every column of a block the same mass (tile the arrays over the masses).
    """
    data = test_set(seed, batch, horizon)
    return data._replace(m_p=np.empty(0))


def trajectory_set(m_p: ArrayLike, horizon: int = 6400, seed: int = 1) -> TestSet:
    """The Fig 11 rollouts (docs/experiments.md): one column per mass, x0 = x0_max in every column,
    W (horizon, 4, B) and V (horizon, 1, B) each from a fresh generator(seed)."""
    m_p = np.atleast_1d(check_pole_mass(m_p))
    B = m_p.size
    W = np.sqrt(SIGMA_W) * np.random.default_rng(seed).standard_normal((horizon, nw, B))
    V = np.sqrt(SIGMA_V) * np.random.default_rng(seed).standard_normal((horizon, ny, B))
    return TestSet(m_p=m_p, x0=x0_deterministic(B), W=W, V=V)


FIG11_MASSES = (0.145, 0.2, 0.345)


# ---------------------------------------------------------------------------------
# Reference controllers (Figs 10, 11; docs/experiments.md)
# ---------------------------------------------------------------------------------

REFERENCES = ("base", "tv_lqg", "lti_lqg_known", "lti_lqg_nominal")
REFERENCE_LABELS = {
    "base": "Base",
    "tv_lqg": "LQG (known $m_p$)",
    "lti_lqg_known": "LTI LQG (known $m_p$)",
    "lti_lqg_nominal": "LTI LQG (nominal $m_p$)",
}
# Prior covariance of the authors' time-varying Kalman pass: diag(x0_max^2), not the
# diag(x0_max^2 / 3) of U[-x0_max, x0_max] (the authors' code; docs/experiments.md).
SIGMA0_TV_LQG = np.diag(X0_MAX ** 2)


def _true_noise() -> tuple[np.ndarray, np.ndarray]:
    """The true per-step covariances (Sigma_w (4, 4), Sigma_v (1, 1))."""
    return SIGMA_W * np.eye(nx), np.array([[SIGMA_V]])


def nominal_true_noise_gain() -> np.ndarray:
    """L_nom: the predictor gain at A_nom with the *true* noise covariances.

    Sigma_w = 2e-5 I4, Sigma_v = 5e-3 (not the de-tuned design covariances of the
    base controller). Gives L_nom = [0.13048, 0.33123, -0.24798, -0.26777]^T. With
    the base K and the observer on A_nom, the loop is stable only for m_p in about
    (0.1793, 0.2348).

    Returns
    -------
    L_nom : ndarray, shape (4, 1)
    """
    Sigma_w, Sigma_v = _true_noise()
    return predictor_gain(A_NOM, C, Sigma_w, Sigma_v)


class ReferenceDesign(NamedTuple):
    """The gains of one reference controller, one design per distinct mass.

    Attributes
    ----------
    kind : str
        One of :data:`REFERENCES`.
    m_p : ndarray, shape (M,)
        The distinct (sorted) pole masses the designs are for.
    K : ndarray, shape (1, 4), (M, 1, 4) or (M, gain_horizon, 1, 4)
    L : ndarray, shape (4, 1), (M, 4, 1) or (M, gain_horizon, 4, 1)
    A_obs : ndarray, shape (4, 4) or (M, 4, 4)
        The observer's model.
    gain_horizon : int or None
        Design horizon of time-varying gains ("tv_lqg"), None for the LTI kinds.
    """

    kind: str
    m_p: np.ndarray
    K: np.ndarray
    L: np.ndarray
    A_obs: np.ndarray
    gain_horizon: int | None


def reference_design(kind: str, m_p: ArrayLike, gain_horizon: int | None = None
                     ) -> ReferenceDesign:
    """Gains of a reference controller for the distinct masses in m_p.

    See :func:`reference_rollout` for what each kind is. Compute it once and pass it
    as ``design=`` to every chunk of a long chunked rollout: the "tv_lqg" gains of
    150 masses over 6400 steps take 1-3 s, the rollout chunks a few ms per step.

    Parameters
    ----------
    kind : str
        One of :data:`REFERENCES`.
    m_p : float or array_like, shape (Bt,)
        Pole masses (repeats are designed once).
    gain_horizon : int
        Required for "tv_lqg" (the full horizon of the run); ignored otherwise.

    Returns
    -------
    ReferenceDesign
    """
    if kind not in REFERENCES:
        raise ValueError(f"kind must be one of {REFERENCES}, got {kind!r}")
    m_unique = np.unique(check_pole_mass(m_p).reshape(-1))
    A_models = A_matrix(m_unique)                                   # (M, 4, 4)
    Sigma_w, Sigma_v = _true_noise()
    if kind in ("base", "lti_lqg_nominal"):
        K, L_base = base_lqg()
        L = L_base if kind == "base" else nominal_true_noise_gain()
        return ReferenceDesign(kind, m_unique, K, L, A_NOM, None)
    if kind == "lti_lqg_known":
        K = np.stack([lqr_gain(A, B, Q_COST, R_COST) for A in A_models])          # (M, 1, 4)
        L = np.stack([predictor_gain(A, C, Sigma_w, Sigma_v) for A in A_models])  # (M, 4, 1)
        return ReferenceDesign(kind, m_unique, K, L, A_models, None)
    if gain_horizon is None or int(gain_horizon) != gain_horizon or gain_horizon < 1:
        raise ValueError(f"kind 'tv_lqg' needs gain_horizon, an integer >= 1 (the full "
                         f"horizon of the run), got {gain_horizon!r}")
    K, L = tv_lqg_gains(A_models, B, C, Q_COST, R_COST, Sigma_w, Sigma_v, SIGMA0_TV_LQG,
                        int(gain_horizon))           # (M, T_gain, 1, 4), (M, T_gain, 4, 1)
    return ReferenceDesign(kind, m_unique, K, L, A_models, int(gain_horizon))


def reference_rollout(kind: str, m_p: ArrayLike, x0: ArrayLike | None, W: np.ndarray,
                      V: np.ndarray, *, textbook: bool = False, keep: str = "all",
                      state0: tuple[np.ndarray, np.ndarray] | None = None, t0: int = 0,
                      gain_horizon: int | None = None,
                      design: ReferenceDesign | None = None) -> LQGTrajectory:
    """Roll out one reference controller (docs/experiments.md) on the true per-column plants.

    Every kind runs on x+ = A(m_p) x + B u + w, y = C x + v, with u = -K xhat and
    xhat_0 = 0 (:func:`youla_ref.lqg.simulate_lqg`):

    =================== ======================== ============================ ========
    kind                K                        L                            observer
    =================== ======================== ============================ ========
    "base"              base K                   base (robust) L              A_nom
    "lti_lqg_nominal"   base K                   L_nom (true noise, A_nom)    A_nom
    "lti_lqg_known"     dlqr(A(m_p), B, Q, R)    predictor gain at A(m_p),    A(m_p)
                                                 true noise
    "tv_lqg"            K_t of tv_lqg_gains      L_t of tv_lqg_gains (true    A(m_p)
                        at A(m_p)                noise, Sigma_0 =
                                                 diag(x0_max^2))
    =================== ======================== ============================ ========

    "tv_lqg" is the paper's "optimal time-varying implementation", **as coded**
    (L_t without the factor A, control from the prior estimate); ``textbook=True``
    gives the textbook form (docs/experiments.md). "base" equals the closed-loop engine
    with a zero-output Youla policy (docs/experiments.md), to rounding.

    Gains are computed once per *distinct* mass (``np.unique``), so a sweep batch of
    150 masses x 50 columns designs 150 controllers, and the time-varying gains are
    indexed per column step by step (no (Bt, T, ...) copies).

    Chunked rollouts (long sweeps, Fig 10c): split the horizon into chunks and pass,
    for every chunk after the first, ``x0=None``, ``state0=previous.state_T``, ``t0``
    = the number of steps already run and, for "tv_lqg", the same ``gain_horizon``
    (the full horizon) in every chunk. The chunks then reproduce one full rollout
    exactly. With ``keep="cost"`` a chunk holds only its own noise and g. For the LTI
    kinds t0 and gain_horizon change nothing. Pass ``design=reference_design(kind,
    m_p, gain_horizon)`` to every chunk so that the gains are computed once (the
    "tv_lqg" gains of 150 masses x 6400 steps take 1-3 s; otherwise they are
    recomputed in every chunk).

    Parameters
    ----------
    kind : str
        One of :data:`REFERENCES`; plot labels in :data:`REFERENCE_LABELS`.
    m_p : float or array_like, shape (Bt,)
        True pole mass of each column (a scalar is used for every column); may repeat.
    x0 : array_like, shape (4, Bt), or None
        Initial plant state. None exactly when ``state0`` is given.
    W : ndarray, shape (T, 4, Bt)
        Process noise, added to all four states.
    V : ndarray, shape (T, 1, Bt)
        Measurement noise.
    textbook : bool
        Only for "tv_lqg": the filtered-estimate form.
    keep : {"all", "cost"}
        "cost" returns only g (and state_T): x, xhat and u are None.
    state0 : tuple (x (4, Bt), xhat (4, Bt)), optional
        Continue from this plant and observer state (``state_T`` of the previous chunk).
    t0 : int
        Steps already run before this chunk: this chunk's step t uses K_{t0 + t}.
    gain_horizon : int, optional
        Design horizon of the "tv_lqg" gains; default t0 + T (or design.gain_horizon).
        Must be >= t0 + T.
    design : ReferenceDesign, optional
        Precomputed gains from :func:`reference_design` for this kind and these
        masses (checked).

    Returns
    -------
    LQGTrajectory
        x, xhat (T + 1, 4, Bt), u (T, 1, Bt), g (T, Bt) (the time-averaged batch-mean
        cost of docs/experiments.md is ``g.mean()``), state_T = (x_T, xhat_T).
    """
    if kind not in REFERENCES:
        raise ValueError(f"kind must be one of {REFERENCES}, got {kind!r}")
    if textbook and kind != "tv_lqg":
        raise ValueError(f"textbook=True applies only to kind 'tv_lqg', got {kind!r}")
    if not isinstance(W, np.ndarray) or W.ndim != 3 or W.shape[1] != nw:
        raise ValueError(f"W must be an ndarray of shape (T, {nw}, Bt), got "
                         f"{getattr(W, 'shape', type(W).__name__)}")
    horizon, batch = W.shape[0], W.shape[2]
    if (x0 is None) == (state0 is None):
        raise ValueError("pass exactly one of x0 (4, Bt) (a fresh start, xhat_0 = 0) and "
                         "state0 = (x, xhat) (continuing a chunk)")
    if state0 is not None:
        if not isinstance(state0, tuple) or len(state0) != 2:
            raise ValueError("state0 must be a tuple (x (4, Bt), xhat (4, Bt))")
        x0, xhat0 = state0
    else:
        xhat0 = None
    x0 = np.asarray(x0, dtype=np.float64)
    if x0.shape != (nx, batch):
        raise ValueError(f"x0 must have shape ({nx}, {batch}) to match W, got {x0.shape}")
    m_p = check_pole_mass(m_p)
    if m_p.ndim == 0:
        m_p = np.full(batch, float(m_p))
    if m_p.shape != (batch,):
        raise ValueError(f"m_p must be a scalar or have shape ({batch},) to match W, got "
                         f"{m_p.shape}")
    if int(t0) != t0 or t0 < 0:
        raise ValueError(f"t0 must be an integer >= 0, got {t0!r}")
    t0 = int(t0)
    if gain_horizon is None and design is None and kind == "tv_lqg":
        gain_horizon = t0 + horizon
    if gain_horizon is not None and (int(gain_horizon) != gain_horizon
                                     or gain_horizon < t0 + horizon):
        raise ValueError(f"gain_horizon must be an integer >= t0 + T = {t0 + horizon}, "
                         f"got {gain_horizon!r}")

    # One design per distinct mass; column b uses model column_model[b].
    m_unique, column_model = np.unique(m_p, return_inverse=True)
    column_model = column_model.reshape(-1)
    if design is None:
        design = reference_design(kind, m_unique, gain_horizon)
    elif (not isinstance(design, ReferenceDesign) or design.kind != kind
          or not np.array_equal(design.m_p, m_unique)):
        raise ValueError(f"design must be reference_design({kind!r}, m_p, ...) for the "
                         f"{m_unique.size} distinct masses of m_p")
    elif design.gain_horizon is not None and gain_horizon is not None \
            and design.gain_horizon != gain_horizon:
        raise ValueError(f"gain_horizon = {gain_horizon} differs from the design's "
                         f"{design.gain_horizon}")
    return simulate_lqg(A_matrix(m_unique), B, C, design.K, design.L, design.A_obs, x0, W,
                        V, Q_COST, R_COST, textbook=textbook, keep=keep,
                        column_model=column_model, xhat0=xhat0, t0=t0)


# ---------------------------------------------------------------------------------
# Closed-loop task and the paper's architectures (Table 3, Fig 13; docs/experiments.md)
# ---------------------------------------------------------------------------------

ARCHITECTURES = ("yr", "lr", "nf", "fr", "fl", "bb_lstm", "bb_mlp")


def task(m_p: ArrayLike | None = None) -> "loop.Task":
    """Cart-pole loop with the true per-sample masses (default: the 64 evenly spaced
    ones) and the nominal base LQG (docs/closed_loop.md).

    m_p must be finite and > 0 kg (ValueError naming m_p otherwise, from :func:`plant`);
    masses outside the paper's [0.14, 0.35] kg are accepted (:func:`check_pole_mass`)."""

    return loop.Task(plant(masses() if m_p is None else m_p), observer(),
                            base_controller(), cost(), "cartpole", sample_episode_x0,
                            sample_window_noise)


def architecture(name: str, rng, ensemble: int | None = None, *, nx: int = 84,
                 nv: int = 128, nx_linear: int = 138, nh: int = 154,
                 widths: tuple[int, int] = (300, 300), delays: int = 10):
    """(Policy, zero-output parameters) of one architecture of docs/experiments.md.

    ``yr`` Youla-gammaREN (W2 on ytilde), ``lr`` linear Youla-gammaREN (nv = 0),
    ``nf`` Youla-gammaREN without filter, ``fr`` Residual-gammaREN (W2f on y),
    ``fl`` Residual-LSTM, ``bb_lstm`` / ``bb_mlp`` black-box (reconstruction, Fig 13).
    Sizes default to the authors' code's (the paper prints none); smaller ones keep the
    structure (tests, quick runs).
    """

    def gamma_ren(n_x, n_v, gamma):
        return ren.LipschitzREN.init(1, n_x, n_v, 1, gamma=gamma, rng=rng, activation="relu",
                                     init="long_memory", zero_output=True, ensemble=ensemble)

    if name == "yr":
        return loop.Policy("youla", W2=w2_youla()), gamma_ren(nx, nv, GAMMA_YOULA)
    if name == "lr":
        return loop.Policy("youla", W2=w2_youla()), gamma_ren(nx_linear, 0, GAMMA_YOULA)
    if name == "nf":
        return loop.Policy("youla"), gamma_ren(nx, nv, GAMMA_YOULA_NOFILT)
    if name == "fr":
        return loop.Policy("residual", W2=w2_residual()), gamma_ren(nx, nv, GAMMA_RESIDUAL)
    if name == "fl":
        return loop.Policy("residual"), lstm.init(1, nh, 1, rng, ensemble=ensemble)
    if name == "bb_lstm":
        return loop.Policy("blackbox"), lstm.init(1, nh, 1, rng, ensemble=ensemble)
    if name == "bb_mlp":
        return (loop.Policy("blackbox"),
                mlp.init(1, widths, 1, rng, delays=delays, ensemble=ensemble))
    raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {name!r}")
