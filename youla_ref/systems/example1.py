"""Example 1 of the paper: loss of contraction under a nonlinear Youla controller.

Implements Example 1 (Fig 3; settings in docs/experiments.md): a scalar plant,
an exact disturbance-free copy of it as the observer, the base controller K_b = 0 and
a memoryless Youla parameter Q. Each part is contracting and Lipschitz, yet with a
constant disturbance w = 2 the closed loop has two distinct steady states (a period-3
cycle and a fixed point) depending on the initial condition, so it is neither
contracting nor Lipschitz.

The system is written with the block interfaces of :mod:`youla_ref.blocks` and run by
the same closed-loop engine as every other experiment (:mod:`youla_ref.loop`),
with Q as a fixed :class:`youla_ref.models.StaticMap`.

The known reference eta. The paper's plant and observer read x+ = 0.5|x| + (u - eta) + w
and xhat+ = 0.5|xhat| + (u - eta); Fig 3 is drawn with eta = 0, which is the default
here (no eta channel at all, so Fig 3 and its numbers are unchanged). ``task(with_eta=
True)`` adds it through the closed loop's eta terms, E_p = E_o = -1 (``eta_plant``,
``eta_observer``; K_b = 0 and Q(ytilde) do not read it), and ``simulate(w, eta=c)`` runs
a constant eta = c.

Symbols (scalar system, ``lead`` = optional leading ensemble axes, batch last)

======= ================ ========================================== =====================
symbol  shape            meaning                                    paper equation
======= ================ ========================================== =====================
x       (*lead, 1, B)    plant state, y = C x (+ v) with C = [[1]]  (21)
w       (*lead, 1, B)    disturbance (constant in Fig 3)            (21)
eta     (*lead, 1, B)    known reference, enters as u - eta (0 in   (21), (22)
                         Fig 3; optional)
u       (*lead, 1, B)    control u = K_b + utilde, K_b = 0          (13), Youla controller
xhat    (*lead, 1, B)    observer state, yhat = xhat                (22)
ytilde  (*lead, 1, B)    innovation y - yhat                        (11), innovations
utilde  (*lead, 1, B)    Q(ytilde) = min(2.5 - 5 ytilde, 0)         (23)
======= ================ ========================================== =====================

Subgradients follow the convention of docs/experiments.md: d|x|/dx = sign(x) with
sign(0) = 0, and d min(a, 0)/da = 1 if a < 0 else 0.

Also the measurement-noise variant of the authors' code (not in the paper;
docs/experiments.md): y = x + v, the observer puts the measurement inside the
nonlinearity, xhat+ = 0.5|y| + u, and Q has gain 1.5 instead of 5.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import partial
from typing import NamedTuple

import numpy as np

from youla_ref import loop, models
from youla_ref.blocks import BaseController, QuadraticCost

__all__ = ["Example1Plant", "Example1Observer", "MeasuredObserver", "base_controller",
           "youla_q", "youla_q_vjp", "youla_map", "task", "simulate", "simulate_noisy",
           "Q_GAIN", "Q_GAIN_NOISY", "Q_THRESHOLD", "IC_A", "IC_B", "DISTURBANCES", "ETA_INPUT",
           "IC_A_NOISY", "IC_B_NOISY", "NOISE_LEVELS", "N_SAMPLES"]

# Fig 3 setup (docs/experiments.md): arrays of 25 samples, i.e. 24 updates.
N_SAMPLES = 25
IC_A = (-1.0, 0.0)          # trajectory a: (x0, xhat0)
IC_B = (0.0, -1.0)          # trajectory b: (x0, xhat0)
DISTURBANCES = (2.0, 0.0)   # constant w, in the order Fig 3 draws them

# Measurement-noise variant (docs/experiments.md).
IC_A_NOISY = (0.0, -1.5)
IC_B_NOISY = (-1.0, 0.5)
NOISE_LEVELS = (1.0, 0.0)   # constant v, in drawing order
Q_GAIN_NOISY = 1.5

Q_GAIN = 5.0        # Lipschitz constant of Q, eq. (23)
ETA_INPUT = -1.0    # E_p = E_o: eta enters plant and observer as u - eta
Q_THRESHOLD = 0.5   # Q(ytilde) = Q_GAIN (Q_THRESHOLD - ytilde) for ytilde >= Q_THRESHOLD, else 0


def _one() -> np.ndarray:
    return np.array([[1.0]])


class AbsCache(NamedTuple):
    sign: np.ndarray  # (*lead, 1, B), sign of the argument of |.| (sign(0) = 0)


@dataclass(frozen=True)
class Example1Plant:
    """x_{t+1} = 0.5 |x_t| + u_t + w_t, y_t = x_t (+ v_t), eq. (21).

    Sizes (nx, nu, nw, ny) = (1, 1, 1, 1). The reference term -eta_t is added by the
    closed loop (``Task.eta_plant``, see :func:`task`).
    """

    C: np.ndarray = field(default_factory=_one, init=False, repr=False)

    @property
    def sizes(self) -> tuple[int, int, int, int]:
        """(nx, nu, nw, ny)."""
        return 1, 1, 1, 1

    def step(self, x: np.ndarray, u: np.ndarray, w: np.ndarray):
        """One plant update.

        Parameters
        ----------
        x, u, w : ndarray, shape (*lead, 1, B)

        Returns
        -------
        x_next : ndarray, shape (*lead, 1, B)
        cache : AbsCache
        """
        x_next = 0.5 * np.abs(x) + u + w
        return x_next, AbsCache(np.sign(x))

    def step_vjp(self, x_next_bar: np.ndarray, cache: AbsCache):
        """(x_bar, u_bar) = (0.5 sign(x) x_next_bar, x_next_bar).

        Parameters
        ----------
        x_next_bar : ndarray, shape (*lead, 1, B)
        cache : AbsCache

        Returns
        -------
        x_bar, u_bar : ndarray, shape (*lead, 1, B)
        """
        x_bar = 0.5 * cache.sign * x_next_bar   # undoes 0.5 |x|
        u_bar = x_next_bar                      # u enters additively
        return x_bar, u_bar


@dataclass(frozen=True)
class Example1Observer:
    """xhat_{t+1} = 0.5 |xhat_t| + u_t, yhat = xhat, eq. (22).

    A disturbance-free copy of the plant; the measurement y is not used, so its
    cotangent is zero. The reference term -eta_t is added by the closed loop
    (``Task.eta_observer``).
    """

    C: np.ndarray = field(default_factory=_one, init=False, repr=False)

    @property
    def nx(self) -> int:
        return 1

    def step(self, xhat: np.ndarray, y: np.ndarray, u: np.ndarray):
        """One observer update.

        Parameters
        ----------
        xhat, y, u : ndarray, shape (*lead, 1, B)

        Returns
        -------
        xhat_next : ndarray, shape (*lead, 1, B)
        cache : AbsCache
        """
        xhat_next = 0.5 * np.abs(xhat) + u
        return xhat_next, AbsCache(np.sign(xhat))

    def step_vjp(self, xhat_next_bar: np.ndarray, cache: AbsCache):
        """(xhat_bar, y_bar, u_bar) = (0.5 sign(xhat) xhat_next_bar, 0, xhat_next_bar).

        Parameters
        ----------
        xhat_next_bar : ndarray, shape (*lead, 1, B)
        cache : AbsCache

        Returns
        -------
        xhat_bar, y_bar, u_bar : ndarray, shape (*lead, 1, B)
            y_bar has xhat's shape because ny = nxhat = 1.
        """
        xhat_bar = 0.5 * cache.sign * xhat_next_bar   # undoes 0.5 |xhat|
        y_bar = np.zeros_like(xhat_next_bar)          # y does not enter
        u_bar = xhat_next_bar                         # u enters additively
        return xhat_bar, y_bar, u_bar


def base_controller() -> BaseController:
    """K_b = 0 (Example 1): Kx = Ky = [[0]]."""
    return BaseController(Kx=np.zeros((1, 1)), Ky=np.zeros((1, 1)))


def youla_q(ytilde: np.ndarray, gain: float = Q_GAIN) -> np.ndarray:
    """Memoryless Youla parameter Q(ytilde) = min(2.5 - 5 ytilde, 0), eq. (23).

    Parameters
    ----------
    ytilde : ndarray, shape (*lead, 1, B)

    Returns
    -------
    utilde : ndarray, shape (*lead, 1, B)
    """
    return np.minimum(gain * (Q_THRESHOLD - ytilde), 0.0)


def youla_q_vjp(ytilde: np.ndarray, out_bar: np.ndarray, gain: float = Q_GAIN) -> np.ndarray:
    """ytilde_bar of :func:`youla_q`: -5 out_bar where 2.5 - 5 ytilde < 0, else 0.

    Q is memoryless and its only intermediate is its input, so the input itself
    plays the role of the cache (hence the argument order, input first).

    Parameters
    ----------
    ytilde : ndarray, shape (*lead, 1, B)
    out_bar : ndarray, shape (*lead, 1, B)

    Returns
    -------
    ytilde_bar : ndarray, shape (*lead, 1, B)
    """
    active = gain * (Q_THRESHOLD - ytilde) < 0.0       # d min(a, 0)/da = [a < 0]
    return -gain * active * out_bar


@dataclass(frozen=True)
class MeasuredObserver:
    """Example 1 with a measured output (the d-tube tests): xhat_{t+1} = 0.5 |y_t| + u_t with
    y = x + v, yhat = xhat."""

    C: np.ndarray = field(default_factory=_one, init=False, repr=False)

    @property
    def nx(self) -> int:
        return 1

    def step(self, xhat: np.ndarray, y: np.ndarray, u: np.ndarray):
        return 0.5 * np.abs(y) + u, AbsCache(np.sign(y))

    def step_vjp(self, xhat_next_bar: np.ndarray, cache: AbsCache):
        """(xhat_bar, y_bar, u_bar) = (0, 0.5 sign(y) xhat_next_bar, xhat_next_bar)."""
        return np.zeros_like(xhat_next_bar), 0.5 * cache.sign * xhat_next_bar, xhat_next_bar


def youla_map(gain: float = Q_GAIN) -> models.StaticMap:
    """Q as a fixed model for the closed-loop engine."""
    return models.StaticMap(partial(youla_q, gain=gain), partial(youla_q_vjp, gain=gain), 1, 1)


def task(measured: bool = False, with_eta: bool = False) -> loop.Task:
    """The Example 1 loop. Example 1 has no cost; a placeholder x^2 is recorded.

    ``with_eta`` adds the known reference (n_eta = 1) as u - eta in plant and observer:
    ``eta_plant = eta_observer = [[-1]]`` (observer correctness A3 still holds).
    """
    observer = MeasuredObserver() if measured else Example1Observer()
    t = loop.Task(Example1Plant(), observer, base_controller(),
                  QuadraticCost(np.eye(1), np.zeros((1, 1))), "example1")
    if not with_eta:
        return t
    E_eta = np.array([[ETA_INPUT]])
    return dataclasses.replace(t, eta_plant=E_eta, eta_observer=E_eta)


def _run(measured: bool, gain: float, ics, n_samples: int, w: float, v: float,
         eta: float):
    with_eta = eta != 0.0                                     # eta = 0: Fig 3's loop, no Eta
    t = task(measured, with_eta)
    pairs = np.asarray(ics, dtype=np.float64)                 # (batch, 2)
    x0, xhat0 = pairs[:, 0][None, :], pairs[:, 1][None, :]    # (1, batch) each
    policy = loop.Policy("youla")
    Q = youla_map(gain)
    state0 = loop.initial_state(t, policy, Q, x0)
    state0 = loop.LoopState(x=state0.x, xhat=xhat0, s2=state0.s2, q=state0.q, s1=state0.s1)
    shape = (n_samples - 1, 1, pairs.shape[0])                # (T, 1, batch)
    Eta = np.full(shape, float(eta)) if with_eta else None
    return loop.simulate(t, policy, Q, state0, np.full(shape, float(w)),
                         np.full(shape, float(v)), prepared=True, Eta=Eta)


def simulate(w: float, ics=(IC_A, IC_B), n_samples: int = N_SAMPLES,
             eta: float = 0.0) -> loop.Trajectory:
    """Example 1 under a constant disturbance w (Fig 3), one batch column per IC.

    ``eta`` is a constant known reference (0, the default, is Fig 3: the loop without an
    eta channel). Returns a :class:`loop.Trajectory` with ``x`` and ``xhat`` of
    shape (n_samples, 1, len(ics)); column 0 is trajectory a by default.
    """
    return _run(False, Q_GAIN, ics, n_samples, w, 0.0, eta)


def simulate_noisy(v: float, ics=(IC_A_NOISY, IC_B_NOISY),
                   n_samples: int = N_SAMPLES, eta: float = 0.0) -> loop.Trajectory:
    """Measurement-noise variant (docs/experiments.md): constant v, no process noise,
    gain 1.5; ``eta`` as in :func:`simulate`."""
    return _run(True, Q_GAIN_NOISY, ics, n_samples, 0.0, v, eta)
