"""Stationary LQG design helpers: the LQR gain K and the Kalman *predictor* gain L.

The base and reference controllers of the Doyle and cart-pole examples (spec 3.3,
4.2, 4.5) are LTI LQG controllers in predictor form,

    u = -K xhat,      xhat+ = A xhat + B u + L (y - C xhat),

so the observer state xhat is the *prior* estimate of x given y up to the previous
step. Both gains come from discrete algebraic Riccati equations (DAREs), solved
with python-control.

Symbols
-------
======== ========== =========================================== ==============
symbol   shape      meaning                                     spec
======== ========== =========================================== ==============
A        (nx, nx)   plant (or design-model) state matrix        3.3, 4.2
B        (nx, nu)   input matrix                                3.3, 4.2
C        (ny, nx)   measurement matrix                          3.3, 4.2
Q, R     (nx, nx),  LQR state / input weights                   3.3, 4.2
         (nu, nu)
X        (nx, nx)   LQR DARE solution                           3.3
K        (nu, nx)   LQR gain (R + B^T X B)^-1 B^T X A           3.3
Sigma_w  (nx, nx)   process-noise covariance (already through   3.3, 4.2
                    the noise input matrix: Bw Sw Bw^T)
Sigma_v  (ny, ny)   measurement-noise covariance                3.3, 4.2
Sigma    (nx, nx)   stationary prior covariance, dual DARE      3.3
L        (nx, ny)   predictor gain A Sigma C^T (C Sigma C^T +   3.3
                    Sigma_v)^-1
======== ========== =========================================== ==============

Which python-control routine, and why
-------------------------------------
- ``control.dlqr(A, B, Q, R)`` returns exactly the K of spec 3.3 (its DARE is the
  one for (A, B, Q, R)).
- For L we call ``control.dare(A^T, C^T, Sigma_w, Sigma_v)``, the dual DARE, take
  its solution Sigma (the stationary *prior* covariance) and form L with the
  predictor formula of spec 3.3 explicitly, so the code reads like the spec.
  ``control.dlqe(A, G, C, QN, RN)`` returns the same matrix (it is the transpose of
  the gain of that same dual DARE, with Sigma_w = G QN G^T), which the tests check.
  Note it is the *predictor* gain A Sigma C^T (...)^-1, not the filter
  ("current estimator") gain Sigma C^T (...)^-1 that MATLAB's ``kalman`` also
  returns: the two differ by the factor A.
"""
from __future__ import annotations

from typing import NamedTuple

import control
import numpy as np
from numpy.typing import ArrayLike

__all__ = ["LQGDesign", "lqr_gain", "predictor_gain", "lqg_design"]


class LQGDesign(NamedTuple):
    """An LTI LQG controller in predictor form (spec 3.3): u = -K xhat.

    Attributes
    ----------
    K : ndarray, shape (nu, nx)
        LQR gain.
    L : ndarray, shape (nx, ny)
        Kalman predictor gain.
    """

    K: np.ndarray
    L: np.ndarray


def _matrix(M: ArrayLike) -> np.ndarray:
    """A float64 2-D copy (scalars become 1x1, as for a scalar R or Sigma_v)."""
    return np.array(M, dtype=np.float64, ndmin=2)


def lqr_gain(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike) -> np.ndarray:
    """Discrete LQR gain K = (R + B^T X B)^-1 B^T X A (spec 3.3, 4.2).

    X is the stabilising solution of the DARE for (A, B, Q, R); the optimal state
    feedback is u = -K x. Computed with ``control.dlqr``.

    Parameters
    ----------
    A : array_like, shape (nx, nx)
    B : array_like, shape (nx, nu)
    Q : array_like, shape (nx, nx)
        State weight (positive semi-definite; rank-deficient is fine).
    R : array_like, shape (nu, nu) or scalar
        Input weight (positive definite).

    Returns
    -------
    K : ndarray, shape (nu, nx)
    """
    K, _X, _poles = control.dlqr(_matrix(A), _matrix(B), _matrix(Q), _matrix(R))
    return np.asarray(K, dtype=np.float64)


def predictor_gain(A: ArrayLike, C: ArrayLike, Sigma_w: ArrayLike,
                   Sigma_v: ArrayLike) -> np.ndarray:
    """Stationary Kalman predictor gain L = A Sigma C^T (C Sigma C^T + Sigma_v)^-1.

    Sigma, the stationary prior covariance, solves the dual DARE for
    (A^T, C^T, Sigma_w, Sigma_v) (spec 3.3). Computed with ``control.dare``; the
    result equals ``control.dlqe`` (see the module docstring).

    Parameters
    ----------
    A : array_like, shape (nx, nx)
    C : array_like, shape (ny, nx)
    Sigma_w : array_like, shape (nx, nx)
        Process-noise covariance as it enters the state (e.g. Bw sw Bw^T).
    Sigma_v : array_like, shape (ny, ny) or scalar
        Measurement-noise covariance.

    Returns
    -------
    L : ndarray, shape (nx, ny)
        Gain of the predictor xhat+ = A xhat + B u + L (y - C xhat).
    """
    A, C = _matrix(A), _matrix(C)
    Sigma_w, Sigma_v = _matrix(Sigma_w), _matrix(Sigma_v)
    Sigma, _poles, _G = control.dare(A.T, C.T, Sigma_w, Sigma_v)
    S = C @ Sigma @ C.T + Sigma_v                          # (ny, ny) innovation covariance
    # L = A Sigma C^T S^-1, written as a solve with the symmetric S.
    return np.linalg.solve(S, C @ Sigma @ A.T).T


def lqg_design(A: ArrayLike, B: ArrayLike, C: ArrayLike, Q: ArrayLike, R: ArrayLike,
               Sigma_w: ArrayLike, Sigma_v: ArrayLike) -> LQGDesign:
    """Both gains at once: ``LQGDesign(lqr_gain(A, B, Q, R), predictor_gain(A, C, Sigma_w, Sigma_v))``.

    Shapes as in :func:`lqr_gain` and :func:`predictor_gain`.
    """
    return LQGDesign(K=lqr_gain(A, B, Q, R), L=predictor_gain(A, C, Sigma_w, Sigma_v))
