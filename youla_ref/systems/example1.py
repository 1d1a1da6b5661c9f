"""Example 1 of the paper: loss of contraction under a nonlinear Youla controller.

Implements Example ex:counter-example-1 (Fig 3): a scalar plant, an exact copy of
it as the observer, the base controller K_b = 0 and a memoryless Youla parameter.
Each part is contracting and Lipschitz, yet with a constant disturbance w = 2 the
closed loop has two distinct steady states (a period-3 cycle and a fixed point)
depending on the initial condition, so it is neither contracting nor Lipschitz.

Symbols (scalar system, batch on the last axis)
-----------------------------------------------
======= ========== ====================================== =====================
symbol  shape      meaning                                paper equation
======= ========== ====================================== =====================
x       (1, batch) plant state, y = x                     (eq:example-1-sys)
w       (1, batch) unknown disturbance (constant here)    (eq:example-1-sys)
eta     (1, batch) known reference, eta = 0 in Fig 3      (eq:example-1-sys)
u       (1, batch) control input u = uhat + utilde        (eqn:youla-ctrl)
xhat    (1, batch) observer state, yhat = xhat            (eq:example-1-obs)
ytilde  (1, batch) innovation y - yhat                    (eqn:innovations)
uhat    (1, batch) base control, K_b = 0                  Example 1
utilde  (1, batch) Q(ytilde) = min(2.5 - 5 ytilde, 0)     (eq:example-Q)
======= ========== ====================================== =====================

Also provides the measurement-noise variant of the authors' code (spec 1.4, not
in the paper): y = x + v, the observer puts the measurement inside the
nonlinearity, xhat+ = 0.5|y| + (u - eta), and Q has gain 1.5 instead of 5.
"""
from __future__ import annotations

import numpy as np

from youla_ref.closed_loop import (
    BaseController, Observer, Plant, YoulaParameter, YoulaTrajectory,
    memoryless_youla, simulate_youla, zero_base_controller,
)

__all__ = [
    "plant_f", "plant_h", "observer_f", "observer_h", "observer_f_measured", "Q",
    "PLANT", "OBSERVER", "BASE", "YOULA",
    "OBSERVER_NOISY", "YOULA_NOISY",
    "IC_A", "IC_B", "DISTURBANCES", "IC_A_NOISY", "IC_B_NOISY", "NOISE_LEVELS",
    "N_SAMPLES", "simulate", "simulate_noisy",
]

# Fig 3 setup (spec 1.2): arrays of 25 samples, i.e. 24 updates.
N_SAMPLES = 25
IC_A = (-1.0, 0.0)  # trajectory a: (x0, xhat0)
IC_B = (0.0, -1.0)  # trajectory b: (x0, xhat0)
DISTURBANCES = (2.0, 0.0)  # constant w, in the order Fig 3 draws them

# Measurement-noise variant (spec 1.4).
IC_A_NOISY = (0.0, -1.5)
IC_B_NOISY = (-1.0, 0.5)
NOISE_LEVELS = (1.0, 0.0)  # constant v, in drawing order


def plant_f(x: np.ndarray, eta: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Noise-free plant update 0.5|x| + (u - eta), eq. (eq:example-1-sys).

    Parameters
    ----------
    x, eta, u : ndarray, shape (1, batch)

    Returns
    -------
    ndarray, shape (1, batch)
        x_{t+1} before the disturbance w_t is added.
    """
    return 0.5 * np.abs(x) + (u - eta)


def plant_h(x: np.ndarray) -> np.ndarray:
    """Plant output y = x (the loop adds measurement noise v, zero in the paper)."""
    return x


def observer_f(xhat: np.ndarray, eta: np.ndarray, u: np.ndarray,
               y: np.ndarray) -> np.ndarray:
    """Observer update 0.5|xhat| + (u - eta), eq. (eq:example-1-obs).

    A copy of the plant without the disturbance; the measurement y is unused.
    All arrays have shape (1, batch).
    """
    return 0.5 * np.abs(xhat) + (u - eta)


def observer_h(xhat: np.ndarray) -> np.ndarray:
    """Observer output yhat = xhat, eq. (eq:example-1-obs)."""
    return xhat


def observer_f_measured(xhat: np.ndarray, eta: np.ndarray, u: np.ndarray,
                        y: np.ndarray) -> np.ndarray:
    """Observer of the measurement-noise variant: 0.5|y| + (u - eta) (spec 1.4).

    The measurement y = x + v replaces xhat inside the nonlinearity, so the
    observer state is unused. All arrays have shape (1, batch).
    """
    return 0.5 * np.abs(y) + (u - eta)


def Q(ytilde: np.ndarray, gain: float = 5.0) -> np.ndarray:
    """Memoryless Youla parameter min(gain (0.5 - ytilde), 0), eq. (eq:example-Q).

    With the paper's gain 5 this is min(2.5 - 5 ytilde, 0): zero for ytilde < 0.5
    and a steep negative feedback above. It is Lipschitz with constant ``gain``.

    Parameters
    ----------
    ytilde : ndarray, shape (1, batch)
    gain : float
        5 in the paper, 1.5 in the measurement-noise variant (spec 1.4).

    Returns
    -------
    ndarray, shape (1, batch)
        The augmenting control utilde.
    """
    return np.minimum(gain * (0.5 - ytilde), 0.0)


PLANT = Plant(f=plant_f, h=plant_h, nx=1, nu=1, ny=1, neta=1)
OBSERVER = Observer(f_o=observer_f, h_o=observer_h, nxhat=1)
BASE: BaseController = zero_base_controller(nu=1)
YOULA: YoulaParameter = memoryless_youla(Q)

OBSERVER_NOISY = Observer(f_o=observer_f_measured, h_o=observer_h, nxhat=1)
YOULA_NOISY: YoulaParameter = memoryless_youla(lambda ytilde: Q(ytilde, gain=1.5))


def _initial_columns(ics: tuple[tuple[float, float], ...]) -> tuple[np.ndarray, np.ndarray]:
    """Stack (x0, xhat0) pairs into x0, xhat0 of shape (1, batch) each."""
    pairs = np.asarray(ics, dtype=float)  # (batch, 2)
    return pairs[:, 0][None, :], pairs[:, 1][None, :]


def simulate(w: float, ics: tuple[tuple[float, float], ...] = (IC_A, IC_B),
             n_samples: int = N_SAMPLES) -> YoulaTrajectory:
    """Example 1 under a constant disturbance w (spec 1.2), one batch column per IC.

    Parameters
    ----------
    w : float
        The constant disturbance (2 or 0 in Fig 3).
    ics : tuple of (x0, xhat0) pairs
        Initial conditions; default (IC_A, IC_B), so column 0 is trajectory a.
    n_samples : int
        Number of samples including the initial condition (25 in Fig 3), so
        ``n_samples - 1`` updates.

    Returns
    -------
    YoulaTrajectory
        ``x`` and ``xhat`` of shape (n_samples, 1, len(ics)).
    """
    x0, xhat0 = _initial_columns(ics)
    W = np.full((n_samples - 1, 1, x0.shape[-1]), float(w))  # (T, 1, batch)
    return simulate_youla(PLANT, OBSERVER, BASE, YOULA, x0, xhat0, W)


def simulate_noisy(v: float,
                   ics: tuple[tuple[float, float], ...] = (IC_A_NOISY, IC_B_NOISY),
                   n_samples: int = N_SAMPLES) -> YoulaTrajectory:
    """Measurement-noise variant (spec 1.4): constant v, no process noise.

    Parameters
    ----------
    v : float
        The constant measurement noise (1 or 0).
    ics : tuple of (x0, xhat0) pairs
    n_samples : int

    Returns
    -------
    YoulaTrajectory
        ``x`` and ``xhat`` of shape (n_samples, 1, len(ics)).
    """
    x0, xhat0 = _initial_columns(ics)
    shape = (n_samples - 1, 1, x0.shape[-1])
    return simulate_youla(PLANT, OBSERVER_NOISY, BASE, YOULA_NOISY, x0, xhat0,
                          W=np.zeros(shape), V=np.full(shape, float(v)))
