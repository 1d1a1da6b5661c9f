"""A REN's training window in buffers: composite matrices, one parameter product per window.

The reference REN step (:func:`youla_ref.ren.step`) forms v_in, x_next and y from eleven
products and additions, returns fresh arrays that its cache keeps, and
:func:`youla_ref.ren.params_vjp` stacks the window's caches and forms twelve products.
:class:`RENWindow` is the same model for one training window of T steps, cut down to

* **one composite matrix** ``K = [A B2 bx B1; C2 D22 by D21; C1 D12 bv D11]`` acting
  on ``z = [x; u; 1; w]``: per step, ``v_in = K_v z[:nx+nu+1]`` (one product),
  the equilibrium (the blocked loops of :mod:`.equilibrium`, in their own work arrays),
  then ``[x_next; y] = K_xy z`` (one product); in the adjoint ``w_bar = K_xy,w^T [x_next_bar;
  y_bar]`` and ``[x_bar; u_bar] = K_:,xu^T [x_next_bar; y_bar; v_bar]`` (one product each);
* **window buffers** ``Z`` (*lead, nz, T, B) and ``Cbar`` (*lead, nx + ny + nv, T, B),
  filled in place step by step (no per-step caches, nothing stacked afterwards), so
  that the whole parameter cotangent is **one product** over the window,
  ``K_bar = Cbar Z^T`` (time and batch folded, (*lead, ., T B)), of which D11's block is
  kept strictly lower triangular and the bias columns are the sums of the cotangents
  (the constant row 1 of z);
* sigma'(v) from w (tanh: 1 - w^2, relu: w > 0), two calls per step.

It plugs into the generic closed loop as a model (:func:`youla_ref.models.step`,
``step_vjp_signals``, ``params_vjp``, registered below), so every task's loop, whatever
its plant, steps it: :func:`prepare` is the ``prepare`` of
:func:`youla_ref.loop.loss_and_grad` for one window, and ``fast.loss_and_grad`` passes
it for REN parameters. Steps must run in order, t = 0, ..., T-1, then their adjoints in
reverse, as a rollout and its BPTT run them; a step past T raises.

Equal to the reference to rounding (``tests/unit/test_fast.py``: loss, every gradient
array and the final state, 1e-12). Measured with ``python benchmarks/compare_trees.py``
against the generic loop with the row-loop REN before it (2-core Intel Xeon @ 2.00GHz,
T = 200), with the blocked loops it takes a nonlinear window 0.65x (one seed) and 0.75x
(10 seeds) of the time, and a cart-pole Youla-gammaREN window, as a :class:`LoopWindow`,
0.62x (one seed) and 0.67x (6 seeds); 1.2-1.5 times the REN's floor
(``benchmarks/numpy_floor.py``).
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from .. import models, ren
from ..arrays import T
from .equilibrium import Substitution, sigma_prime

__all__ = ["RENWindow", "LoopWindow", "WindowStep", "prepare", "prepare_forward", "buffers"]

_BUFFERS: dict = {}


def buffers(shapes: dict, owner: Any = None) -> dict:
    """Scratch arrays of the given shapes, kept for the next window with the same shapes.

    A window of the black-box LSTM ensemble holds about 0.6 GB; allocated afresh, its
    pages would be faulted in (and zeroed) again every window. Only the last set is
    kept, and the next window of its shapes takes it over: ``owner`` is recorded in the
    set (a :class:`RENWindow` whose buffers a newer one took refuses to go on). Nothing
    returned to a caller points into them. The windows of :mod:`.recurrent` use them too.
    """
    key = tuple(shapes.items())
    if key not in _BUFFERS:
        _BUFFERS.clear()
        _BUFFERS[key] = {name: np.empty(shape) for name, shape in shapes.items()}
    _BUFFERS[key]["owner"] = owner
    return _BUFFERS[key]


class WindowStep(NamedTuple):
    """The cache of step t of a :class:`RENWindow`: the window and t."""

    window: "RENWindow"
    t: int


class RENWindow:
    """An explicit REN ``e`` (*lead) for one window of ``horizon`` steps of ``batch``
    columns, stepping through window buffers (module docstring).

    ``step(q, r) -> (q_next, out, WindowStep)``, ``step_vjp(t, q_next_bar, out_bar) ->
    (q_bar, r_bar)`` and ``params_vjp() -> ExplicitREN`` (the cotangent of ``e``); the
    arrays returned are new, never views of the buffers. With ``record=False`` (forward
    only: tests, long rollouts) it keeps one step's slot, of any horizon and batch, and
    has no adjoint.
    """

    def __init__(self, e: ren.ExplicitREN, horizon: int | None, batch: int | None, *,
                 record: bool = True):
        if record and not (isinstance(horizon, int) and isinstance(batch, int)
                           and horizon >= 1 and batch >= 1):
            raise ValueError(f"RENWindow needs horizon >= 1 and batch >= 1, got {horizon}, {batch}")
        nu, nx, nv, ny = e.sizes
        lead = e.lead
        self.e, self.lead, self.horizon, self.batch = e, lead, horizon, batch
        self.nu, self.nx, self.nv, self.ny = nu, nx, nv, ny
        K = np.concatenate([np.concatenate([e.A, e.B2, e.bx, e.B1], axis=-1),
                            np.concatenate([e.C2, e.D22, e.by, e.D21], axis=-1),
                            np.concatenate([e.C1, e.D12, e.bv, e.D11], axis=-1)], axis=-2)
        n_xy, k = nx + ny, nx + nu + 1                  # rows of [x_next; y]; cols of [x; u; 1]
        self.K_xy = np.ascontiguousarray(K[..., :n_xy, :])           # [x_next; y] = K_xy z
        self.K_v = np.ascontiguousarray(K[..., n_xy:, :k])           # v_in = K_v [x; u; 1]
        self.K_w_T = np.ascontiguousarray(T(K[..., :n_xy, k:]))      # w_bar = K_w_T [xn_bar; y_bar]
        self.K_xu_T = np.ascontiguousarray(T(K[..., :, :nx + nu]))   # [x_bar; u_bar] = K_xu_T c_bar
        self.plan = Substitution(e.D11)
        self.nz, self.record = k + nv, record
        if record:
            self.work = self.plan.work(batch)
            self._pool = buffers(dict(Z=lead + (self.nz, horizon, batch),
                                       C=lead + (n_xy + nv, horizon, batch)), self)
            self.Z, self.C = self._pool["Z"], self._pool["C"]
            self.Z[..., nx + nu, :, :] = 1.0
        else:
            self.Z = None                               # one step's slot, at the first step
        self.t = 0

    def _check_owner(self) -> None:
        if self._pool["owner"] is not self:
            raise RuntimeError("this RENWindow's buffers were taken by a newer window of the "
                               "same shapes: run one window at a time (prepare, rollout, BPTT)")

    def _z(self, t: int) -> np.ndarray:
        return self.Z[..., t, :]                      # (*lead, nz, B), a strided view

    def _slot(self, batch: int) -> np.ndarray:
        """The buffer slot of the next step: step t's, or (forward only) the one slot."""
        if self.record:
            if self.t >= self.horizon:
                raise RuntimeError(f"RENWindow of {self.horizon} steps: step {self.t} is past "
                                   f"its end")
            self._check_owner()
            return self._z(self.t)
        if self.Z is None or self.Z.shape[-1] != batch:
            self.Z = np.empty(self.lead + (self.nz, 1, batch))
            self.Z[..., self.nx + self.nu, :, :] = 1.0
            self.work = self.plan.work(batch)
        return self.Z[..., 0, :]

    def step(self, q: np.ndarray, r: np.ndarray):
        """The next step t (ren.step): q = x_t (*lead, nx, B), r = u_t (*lead, nu, B)."""
        t, nx, nu = self.t, self.nx, self.nu
        z = self._slot(q.shape[-1])
        np.copyto(z[..., :nx, :], q)
        np.copyto(z[..., nx:nx + nu, :], r)
        work = self.work
        np.matmul(self.K_v, z[..., :nx + nu + 1, :], out=work.w)      # v_in
        self.plan.forward(work, self.e.activation)                     # w, in place
        np.copyto(z[..., nx + nu + 1:, :], work.w)
        xy = np.matmul(self.K_xy, z)                                   # [x_next; y], new
        if self.record:
            self.t = t + 1
        return xy[..., :nx, :], xy[..., nx:, :], WindowStep(self, t)

    def step_vjp(self, t: int, q_next_bar: np.ndarray | None, out_bar: np.ndarray | None):
        """Adjoint of step t (ren.step_vjp_signals); None is a zero cotangent. Stores the
        cotangents of [x_next; y; v_in] for :meth:`params_vjp`; returns (x_bar, u_bar)."""
        nx, ny = self.nx, self.ny
        if not self.record:
            raise RuntimeError("a forward-only RENWindow (record=False) has no adjoint")
        self._check_owner()
        c = self.C[..., t, :]
        for rows, bar in ((slice(0, nx), q_next_bar), (slice(nx, nx + ny), out_bar)):
            if bar is None:
                c[..., rows, :] = 0.0
            else:
                np.copyto(c[..., rows, :], bar)
        work = self.work
        np.matmul(self.K_w_T, c[..., :nx + ny, :], out=work.g)         # w_bar
        sigma_prime(self.e.activation, self._z(t)[..., nx + self.nu + 1:, :], work.J)
        self.plan.backward(work)                                       # v_bar, in place
        np.copyto(c[..., nx + ny:, :], work.g)
        xu = np.matmul(self.K_xu_T, c)                                 # [x_bar; u_bar], new
        return xu[..., :nx, :], xu[..., nx:, :]

    def params_vjp(self) -> ren.ExplicitREN:
        """The cotangent of ``e`` summed over the window: K_bar = Cbar Z^T, one product."""
        if not self.record:
            raise RuntimeError("a forward-only RENWindow (record=False) has no adjoint")
        self._check_owner()
        nu, nx, nv, ny = self.nu, self.nx, self.nv, self.ny
        cols = self.horizon * self.batch
        Z = self.Z.reshape(self.lead + (self.Z.shape[-3], cols))
        C = self.C.reshape(self.lead + (self.C.shape[-3], cols))
        Kb = np.matmul(C, T(Z))
        x, u, one, w = slice(0, nx), slice(nx, nx + nu), slice(nx + nu, nx + nu + 1), \
            slice(nx + nu + 1, nx + nu + 1 + nv)
        xn, y, v = slice(0, nx), slice(nx, nx + ny), slice(nx + ny, nx + ny + nv)

        def block(rows, columns):
            return np.ascontiguousarray(Kb[..., rows, columns])

        return ren.ExplicitREN(
            A=block(xn, x), B1=block(xn, w), B2=block(xn, u), bx=block(xn, one),
            C2=block(y, x), D21=block(y, w), D22=block(y, u), by=block(y, one),
            C1=block(v, x), D11=np.tril(block(v, w), -1), D12=block(v, u), bv=block(v, one),
            activation=self.e.activation)


class LoopWindow(RENWindow):
    """The window driven by a linear closed loop (the protocol of
    :mod:`youla_ref.fast.recurrent`, beside its LSTM and MLP windows): the REN's state
    stays in the buffers. :meth:`input` is the slot of u_t, :meth:`step` writes x_{t+1}
    into the slot of step t + 1 and y_t into ``out``, :meth:`step_vjp` returns u_bar_t and
    carries x's cotangent inside, :meth:`state` is a copy of x_t. ``e`` is one model or
    has one ensemble axis (L); q0 (*lead, nx, B)."""

    def __init__(self, e: ren.ExplicitREN, q0: np.ndarray, horizon: int):
        super().__init__(e, horizon, q0.shape[-1])
        nx, nu = self.nx, self.nu
        self.K_x = np.ascontiguousarray(self.K_xy[..., :nx, :])
        self.K_y = np.ascontiguousarray(self.K_xy[..., nx:, :])
        self.K_x_T = np.ascontiguousarray(self.K_xu_T[..., :nx, :])
        self.K_u_T = np.ascontiguousarray(self.K_xu_T[..., nx:, :])
        self.x_T = np.empty(q0.shape)
        self.u_bar = np.empty(q0.shape[:-2] + (nu, q0.shape[-1]))
        np.copyto(self.Z[..., :nx, 0, :], q0)

    def input(self, t: int) -> np.ndarray:
        """The slot of u_t (*lead, nu, B)."""
        return self.Z[..., self.nx:self.nx + self.nu, t, :]

    def step(self, t: int, out: np.ndarray) -> None:
        """Step t: the neurons, x_{t+1} into its slot, y_t into ``out`` (*lead, ny, B)."""
        nx, k = self.nx, self.nx + self.nu + 1
        z, work = self.Z[..., t, :], self.work
        np.matmul(self.K_v, z[..., :k, :], out=work.w)
        self.plan.forward(work, self.e.activation)
        np.copyto(z[..., k:, :], work.w)
        x_next = self.Z[..., :nx, t + 1, :] if t + 1 < self.horizon else self.x_T
        np.matmul(self.K_x, z, out=x_next)
        np.matmul(self.K_y, z, out=out)

    def state(self, t: int) -> np.ndarray:
        """x_t (*lead, nx, B), a copy."""
        return np.array(self.Z[..., :self.nx, t, :] if t < self.horizon else self.x_T)

    def step_vjp(self, t: int, out_bar: np.ndarray) -> np.ndarray:
        """Adjoint of step t given y_bar_t; x_{t+1}'s cotangent is the one the previous call
        left (0 at t = T-1: the window's end is detached). Returns u_bar_t, a view valid
        until the next call."""
        nx, ny, k = self.nx, self.ny, self.nx + self.nu + 1
        c, work = self.C[..., t, :], self.work
        if t == self.horizon - 1:
            c[..., :nx, :] = 0.0
        np.copyto(c[..., nx:nx + ny, :], out_bar)
        np.matmul(self.K_w_T, c[..., :nx + ny, :], out=work.g)
        sigma_prime(self.e.activation, self.Z[..., k:, t, :], work.J)
        self.plan.backward(work)
        np.copyto(c[..., nx + ny:, :], work.g)
        if t > 0:
            np.matmul(self.K_x_T, c, out=self.C[..., :nx, t - 1, :])   # x_bar_t
        np.matmul(self.K_u_T, c, out=self.u_bar)
        return self.u_bar


def prepare(theta: Any, horizon: int, batch: int):
    """:func:`youla_ref.models.prepare` for one training window: a REN's model as a
    :class:`RENWindow` of ``horizon`` steps and ``batch`` columns (other models as they
    are)."""
    return _prepare(theta, lambda e: RENWindow(e, horizon, batch))


def prepare_forward(theta: Any):
    """:func:`youla_ref.models.prepare` for forward-only rollouts (tests, simulations): a
    REN's model as a :class:`RENWindow` with ``record=False`` (other models as they are)."""
    return _prepare(theta, lambda e: RENWindow(e, None, None, record=False))


def _prepare(theta: Any, wrap):
    m, cache = models.prepare(theta)
    return (wrap(m) if isinstance(m, ren.ExplicitREN) else m), cache


@models.sizes.register
def _(m: RENWindow):
    return models.sizes(m.e)


@models.step.register
def _(m: RENWindow, q, r):
    return m.step(q, r)


@models.step_vjp_signals_of.register
def _(c: WindowStep, q_next_bar, out_bar):
    q_bar, r_bar = c.window.step_vjp(c.t, q_next_bar, out_bar)
    return None, q_bar, r_bar


@models.params_vjp_of.register
def _(first: WindowStep, caches, auxes):
    if len(caches) != first.window.horizon or first.t != 0:
        raise ValueError(f"RENWindow.params_vjp sums a whole window of {first.window.horizon} "
                         f"steps from t = 0, got {len(caches)} steps from t = {first.t}")
    return first.window.params_vjp()
