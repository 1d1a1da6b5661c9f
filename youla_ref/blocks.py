"""Closed-loop building blocks: plants, observers, base controllers, filters, costs.

Each block is a frozen dataclass of constants with a ``step`` and, directly below it,
its ``step_vjp``. :mod:`youla_ref.loop` composes them into the augmented controller
K_Q of Sec. "Nonlinear Youla Parameterization" (filtered, Q = W1 o Qbar o W2, as in
Sec. "Sufficient Condition for the Coupled Case and Uncertain Models via
Frequency-Weighted Gain Bounds")::

    y = C x + v                            plant measurement
    yhat = C_o xhat,  ytilde = y - yhat    observer output, innovation
    (s+, r) = W2(s, ytilde or y)           optional filter on the learned model's input
    (q+, utilde) = model(q, r)             learned model (REN, LSTM, MLP, static map)
    u = Kx xhat + Ky y + utilde            base controller plus the learned correction
    xhat+ = f_o(xhat, y, u)                observer
    g = cost(x, u)                         stage cost
    x+ = f(x, u) + Bw w                    plant (per-sample parameters allowed)

========  ===============================  =========================================
block     ``step(...) -> outputs, cache``  ``step_vjp(output cotangents, cache) ->``
========  ===============================  =========================================
plant     (x, u, w) -> x_next              (x_next_bar) -> x_bar, u_bar
observer  (xhat, y, u) -> xhat_next        (xhat_next_bar) -> xhat_bar, y_bar, u_bar
filter    (s, e) -> s_next, r              (s_next_bar, r_bar) -> s_bar, e_bar
cost      ``stage`` (x, u) -> g            ``stage_vjp`` (g_bar) -> x_bar, u_bar
========  ===============================  =========================================

Shapes (docs/notation.md): x (*lead, nx, B), u (*lead, nu, B), w (*lead, nw, B),
y (*lead, ny, B), ``lead`` optional ensemble axes, B the batch. The base controller is
static, Kx = -K, Ky = 0 for Doyle and cart-pole, Kx = 0, Ky = [1, -1.5] for the
nonlinear example, 0 for Example 1.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from .arrays import T  # re-exported: blocks.T is the ensemble-safe transpose

__all__ = ["T", "apply", "apply_T", "LinearSS", "LinearPlant", "LinearObserver",
           "BaseController", "QuadraticCost", "IdentityFilter", "identity_filter", "as_matrix",
           "from_statespace"]


def apply(M: np.ndarray, x: np.ndarray, per_sample: bool = False) -> np.ndarray:
    """M x for x (*, m, B): M (n, m) shared, or (B, n, m) one matrix per column of x."""
    return np.einsum("bij,...jb->...ib", M, x) if per_sample else M @ x


def apply_T(M: np.ndarray, x: np.ndarray, per_sample: bool = False) -> np.ndarray:
    """M^T x for x (*, n, B), the adjoint of :func:`apply`."""
    return np.einsum("bji,...jb->...ib", M, x) if per_sample else T(M) @ x


def as_matrix(name: str, M: Any, shape: tuple[int | None, ...]) -> np.ndarray:
    """A finite float64 copy of M of ``shape`` (None: any size), else ValueError."""
    M = np.array(M, dtype=np.float64)
    if M.ndim != len(shape) or any(s is not None and s != m for s, m in zip(shape, M.shape)):
        raise ValueError(f"{name} must have shape {shape}, got {M.shape}")
    if not np.all(np.isfinite(M)):
        raise ValueError(f"{name} has non-finite entries")
    return M


class EmptyCache(NamedTuple):
    """A linear block's cache: its VJP needs only the block's constant matrices."""


@dataclass(frozen=True)
class LinearSS:
    """Discrete linear block s+ = A s + B e, r = C s + D e: the filters W1, W2 and LQG
    controllers. A (n, n), B (n, m), C (p, n), D (p, m); n = 0 is the gain r = D e."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray

    def __post_init__(self):
        n = np.shape(self.A)[0] if np.ndim(self.A) == 2 else -1  # -1: A's error names A
        object.__setattr__(self, "A", as_matrix("A", self.A, (n, n)))
        object.__setattr__(self, "B", as_matrix("B", self.B, (n, None)))
        object.__setattr__(self, "C", as_matrix("C", self.C, (None, n)))
        object.__setattr__(self, "D", as_matrix("D", self.D, (self.C.shape[0], self.B.shape[1])))

    @property
    def sizes(self) -> tuple[int, int, int]:
        """(n states, m inputs, p outputs)."""
        return self.A.shape[0], self.B.shape[1], self.C.shape[0]

    def step(self, s: np.ndarray, e: np.ndarray):
        """s (*lead, n, B), e (*lead, m, B) -> s_next (*lead, n, B), r (*lead, p, B), cache."""
        r = self.C @ s + self.D @ e
        s_next = self.A @ s + self.B @ e
        return s_next, r, EmptyCache()

    def step_vjp(self, s_next_bar: np.ndarray, r_bar: np.ndarray, cache: EmptyCache):
        """-> s_bar, e_bar: s and e each feed r and s_next, so their cotangents add."""
        s_bar = T(self.A) @ s_next_bar + T(self.C) @ r_bar
        e_bar = T(self.B) @ s_next_bar + T(self.D) @ r_bar
        return s_bar, e_bar


class IdentityFilter(LinearSS):
    """The identity on m signals (no filter): 0 states, r = e. Its step passes its
    input through (what A s + B e and C s + D e give with 0 states and D = I, exactly, for
    finite e) instead of forming four products with empty or identity matrices."""

    def step(self, s: np.ndarray, e: np.ndarray):
        return s, e, EmptyCache()

    def step_vjp(self, s_next_bar: np.ndarray, r_bar: np.ndarray, cache: EmptyCache):
        return s_next_bar, r_bar


@functools.lru_cache(maxsize=None)
def identity_filter(m: int = 1) -> IdentityFilter:
    """The identity (no filter) on m signals: 0 states, r = e. Memoised: it is immutable
    and the closed loop asks for it at every step."""
    return IdentityFilter(np.zeros((0, 0)), np.zeros((0, m)), np.zeros((m, 0)), np.eye(m))


def from_statespace(sys: Any) -> LinearSS:
    """A :class:`LinearSS` from a discrete python-control ``StateSpace`` (or anything
    with A, B, C, D attributes); ValueError for a continuous-time one."""
    dt = getattr(sys, "dt", None)
    if dt is not None and dt is not True and (dt == 0):
        raise ValueError("from_statespace needs a discrete-time system (dt > 0), got dt = 0")
    return LinearSS(np.asarray(sys.A), np.asarray(sys.B), np.asarray(sys.C), np.asarray(sys.D))


@dataclass(frozen=True)
class LinearPlant:
    """x+ = A x + B u + Bw w, y = C x + v (Doyle, cart-pole). B (nx, nu), Bw (nx, nw),
    C (ny, nx), A (nx, nx) or, with ``per_sample=True``, (B, nx, nx): one plant per batch
    column, for the pole masses of Sec. "Robust Stability with Model Uncertainty"."""

    A: np.ndarray
    B: np.ndarray
    Bw: np.ndarray
    C: np.ndarray
    per_sample: bool = False

    def __post_init__(self):
        nx = np.shape(self.A)[-1]
        lead = (None,) if self.per_sample else ()
        object.__setattr__(self, "A", as_matrix("A", self.A, lead + (nx, nx)))
        object.__setattr__(self, "B", as_matrix("B", self.B, (nx, None)))
        object.__setattr__(self, "Bw", as_matrix("Bw", self.Bw, (nx, None)))
        object.__setattr__(self, "C", as_matrix("C", self.C, (None, nx)))

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        """(nx, nu, nw, ny)."""
        return self.A.shape[-1], self.B.shape[1], self.Bw.shape[1], self.C.shape[0]

    def step(self, x: np.ndarray, u: np.ndarray, w: np.ndarray):
        """x (*lead, nx, B), u (*lead, nu, B), w (*lead, nw, B) -> x_next (*lead, nx, B), cache."""
        x_next = apply(self.A, x, self.per_sample) + self.B @ u + self.Bw @ w
        return x_next, EmptyCache()

    def step_vjp(self, x_next_bar: np.ndarray, cache: EmptyCache):
        """-> x_bar (*lead, nx, B), u_bar (*lead, nu, B); w is exogenous: no cotangent."""
        x_bar = apply_T(self.A, x_next_bar, self.per_sample)
        u_bar = T(self.B) @ x_next_bar
        return x_bar, u_bar


@dataclass(frozen=True)
class LinearObserver:
    """Luenberger predictor xhat+ = A xhat + B u + L (y - C xhat), yhat = C xhat: the
    observer O. A (n, n), B (n, nu), C (ny, n), L (n, ny)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    L: np.ndarray

    def __post_init__(self):
        n = np.shape(self.A)[0]
        object.__setattr__(self, "A", as_matrix("A", self.A, (n, n)))
        object.__setattr__(self, "B", as_matrix("B", self.B, (n, None)))
        object.__setattr__(self, "C", as_matrix("C", self.C, (None, n)))
        object.__setattr__(self, "L", as_matrix("L", self.L, (n, self.C.shape[0])))

    @property
    def nx(self) -> int:
        return self.A.shape[0]

    def step(self, xhat: np.ndarray, y: np.ndarray, u: np.ndarray):
        """xhat (*lead, n, B), y (*lead, ny, B), u (*lead, nu, B) -> xhat_next, cache."""
        xhat_next = self.A @ xhat + self.B @ u + self.L @ (y - self.C @ xhat)
        return xhat_next, EmptyCache()

    def step_vjp(self, xhat_next_bar: np.ndarray, cache: EmptyCache):
        """-> xhat_bar, y_bar, u_bar. xhat feeds A xhat and the innovation: cotangents add."""
        y_bar = T(self.L) @ xhat_next_bar                      # through L (y - C xhat)
        xhat_bar = T(self.A) @ xhat_next_bar - T(self.C) @ y_bar
        u_bar = T(self.B) @ xhat_next_bar
        return xhat_bar, y_bar, u_bar


@dataclass(frozen=True)
class BaseController:
    """Static linear base controller u_b = Kx xhat + Ky y: Kx (nu, nxhat), Ky (nu, ny)."""

    Kx: np.ndarray
    Ky: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "Kx", as_matrix("Kx", self.Kx, (None, None)))
        object.__setattr__(self, "Ky", as_matrix("Ky", self.Ky, (self.Kx.shape[0], None)))


class CostCache(NamedTuple):
    x: np.ndarray  # (*lead, nx, B)
    u: np.ndarray  # (*lead, nu, B)


@dataclass(frozen=True)
class QuadraticCost:
    """g(x, u) = x^T Qc x + u^T Rc u per batch column (Doyle, cart-pole).
    Qc (nx, nx), Rc (nu, nu)."""

    Qc: np.ndarray
    Rc: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "Qc", as_matrix("Qc", self.Qc, (None, None)))
        object.__setattr__(self, "Rc", as_matrix("Rc", self.Rc, (None, None)))

    def stage(self, x: np.ndarray, u: np.ndarray):
        """x (*lead, nx, B), u (*lead, nu, B) -> g (*lead, B), cache."""
        g = np.sum(x * (self.Qc @ x), axis=-2) + np.sum(u * (self.Rc @ u), axis=-2)
        return g, CostCache(x, u)

    def stage_vjp(self, g_bar: np.ndarray, cache: CostCache):
        """g_bar (*lead, B) -> x_bar, u_bar; d(x^T Q x)/dx = (Q + Q^T) x."""
        x, u = cache
        gb = g_bar[..., None, :]                               # (*lead, 1, B)
        x_bar = gb * ((self.Qc + T(self.Qc)) @ x)
        u_bar = gb * ((self.Rc + T(self.Rc)) @ u)
        return x_bar, u_bar
