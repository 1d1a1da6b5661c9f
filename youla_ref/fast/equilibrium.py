"""The equilibrium layer as a blocked, in-place row loop: the speed path of :mod:`youla_ref.ren`.

The reference :func:`youla_ref.ren.equilibrium` evaluates neuron i as
``w_i = sigma(D11[i, :i] @ w[:i] + v_in_i)`` (three NumPy calls and two temporaries per
neuron) and its VJP by back substitution. The loop over neurons is sequential, and its
work per neuron is tiny (nv = 128 neurons, 32-64 batch columns), so what it costs is the
number of NumPy calls and the length of the products. Here, for one D11 (a
:class:`Substitution`, built once per window):

* **two calls per neuron, no temporaries:** the work arrays start as a copy of v_in
  (forward) or w_bar (VJP), and with the unit diagonal of D = D11 + I the term v_in_i
  (w_bar_i) is summed inside the product, ``v_i = D[i, :i+1] @ w[:i+1]``; the result is
  written in place by ``ndarray.dot(..., out=)`` and the ufunc sigma(out=);
* **every view built once:** the row slices of D and D^T and the views of the work
  arrays that each neuron reads and writes are made once per batch shape and reused,
  step after step (slicing them anew costs about as much as the products);
* **blocks of neurons:** the neurons are taken in blocks of ``block`` (32 by default);
  everything a block reads from earlier blocks (later ones in the VJP) is one matrix
  product, so the per-neuron products are at most ``block`` long;
* sigma'(v) is one call per step, from w: tanh' = 1 - w^2, relu' = [w > 0]
  (= [v > 0], since relu(v) > 0 exactly when v > 0).

Against the reference loops, forward + VJP of one step (``python benchmarks/bench_fast.py``,
2-core Intel Xeon @ 2.00GHz, BLAS 1 thread), these take 0.25x (nonlinear, nv = 128,
one model) to 0.57x (the 10- and 6-seed ensembles) of the time; against the same row
loops without blocks and with views sliced per step, a 128-neuron tanh forward loop of
batch 32 takes 0.52x (one model, 0.95 to 0.49 ms) and 0.74x (10 seeds, 2.06 to 1.52 ms).
Equal to the reference to rounding (``tests/unit/test_fast.py``, 1e-12).

:func:`layer` bundles both loops for one D11 as a :class:`youla_ref.ren.EquilibriumLayer`,
which :func:`youla_ref.ren.step` accepts; :class:`FastREN` is an explicit REN that steps
with it (what :func:`youla_ref.fast.prepare` returns).
"""
from __future__ import annotations

from functools import partial
from typing import NamedTuple

import numpy as np

from .. import models, ren
from ..arrays import T

__all__ = ["BLOCK", "Substitution", "substitution", "sigma_prime", "equilibrium", "equilibrium_input_vjp",
           "layer", "FastREN", "prepare"]

BLOCK = 32      # neurons per block (nv = 128: 32 and 64 are within a few % of each other)


def _unit_diagonal(M: np.ndarray) -> np.ndarray:
    """A contiguous copy of M with its diagonal set to 1 (over the last two axes).

    The loops read only the diagonal and the strict lower triangle of D11 (the upper
    triangle of its transpose), so the rest is left as it is, never masked.
    """
    out = np.array(M, dtype=np.float64, copy=True, order="C")
    idx = np.arange(M.shape[-1])
    out[..., idx, idx] = 1.0
    return out


class _Work(NamedTuple):
    """Work arrays of one batch shape and their per-neuron views (built once)."""

    w: np.ndarray        # (*lead, nv, B): v_in, overwritten by w
    v: np.ndarray        # (*lead, nv, B): the pre-activations
    g: np.ndarray        # (*lead, nv, B): w_bar, overwritten by v_bar
    J: np.ndarray        # (*lead, nv, B): sigma'(v)
    acc: np.ndarray      # (*lead, nv, B): the VJP's per-neuron products
    tmp: list            # per block (*lead, b, B): the product with the other blocks
    fwd: list            # per block: (w block, w before it, [(product by row i of D,
                         #                                      w slice, v_i, w_i)])
    bwd: list            # per block, last first: (g block, g after it, [(product by
                         #                   row i of Dt, g slice, acc, J_i, g_i)])


class Substitution:
    """The blocked neuron loops of one strictly lower-triangular D11 (*lead, nv, nv).

    Built once per window (:func:`layer`); the work arrays and their views are made at
    the first call with a batch shape and kept for the next calls.
    """

    def __init__(self, D11: np.ndarray, block: int = BLOCK):
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self.D11 = D11
        self.lead, self.nv = D11.shape[:-2], D11.shape[-1]
        self.D = _unit_diagonal(D11)                    # row i read up to column i
        self.Dt = _unit_diagonal(T(D11))                # row i read from column i on
        self.bounds = [(b0, min(b0 + block, self.nv)) for b0 in range(0, self.nv, block)]
        # the products with the other blocks: D11[b0:b1, :b0] and D11[b1:, b0:b1]^T
        self.before = [np.ascontiguousarray(D11[..., b0:b1, :b0]) for b0, b1 in self.bounds]
        self.after = [np.ascontiguousarray(T(D11[..., b1:, b0:b1])) for b0, b1 in self.bounds]
        self._work: dict = {}

    def forward(self, work: _Work, activation: str) -> None:
        """The forward loop in place: ``work.w`` holds v_in on entry and w on exit,
        ``work.v`` the pre-activations v."""
        matmul = np.matmul
        if activation == "tanh":
            sigma, second = np.tanh, None
        elif activation == "relu":
            sigma, second = np.maximum, 0.0
        else:
            sigma, second = np.positive, None
        for (w_block, w_before, rows), G, tmp in zip(work.fwd, self.before, work.tmp):
            if w_before.shape[-2]:
                matmul(G, w_before, out=tmp)
                np.add(w_block, tmp, out=w_block)
            # product_i(w_slice, out=v_i) is D_i.dot (one model) or matmul by D_i
            if second is None:
                for product_i, w_slice, v_i, w_i in rows:
                    product_i(w_slice, out=v_i)
                    sigma(v_i, out=w_i)
            else:
                for product_i, w_slice, v_i, w_i in rows:
                    product_i(w_slice, out=v_i)
                    sigma(v_i, second, out=w_i)

    def backward(self, work: _Work) -> None:
        """The back substitution in place: ``work.g`` holds w_bar on entry and v_bar on
        exit; ``work.J`` must hold sigma'(v)."""
        matmul, multiply = np.matmul, np.multiply
        for (g_block, g_after, rows), Gt, tmp in zip(work.bwd, reversed(self.after),
                                                     reversed(work.tmp)):
            if g_after.shape[-2]:
                matmul(Gt, g_after, out=tmp)
                np.add(g_block, tmp, out=g_block)
            for product_i, g_slice, acc, J_i, g_i in rows:
                product_i(g_slice, out=acc)
                multiply(acc, J_i, out=g_i)

    def work(self, batch: int) -> _Work:
        """The work arrays for ``batch`` columns (made once)."""
        if batch not in self._work:
            self._work[batch] = self._make_work(batch)
        return self._work[batch]

    def _make_work(self, batch: int) -> _Work:
        lead, nv = self.lead, self.nv
        w, v, g, J, acc = (np.empty(lead + (nv, batch)) for _ in range(5))
        if lead in ((), (1,)):          # rows are 1-D views; ndarray.dot has no dispatch
            first = (lambda a: a) if not lead else (lambda a: a[0])   # an ensemble of one

            def row(a, i):
                return first(a)[i]

            def rows_of(a, start, stop):
                return first(a)[start:stop]

            def D_row(M, i, a, b):
                return first(M)[i, a:b].dot
        else:                           # (*lead, 1, n) rows; the matmul ufunc by the row
            def row(a, i):
                return a[..., i:i + 1, :]

            def rows_of(a, start, stop):
                return a[..., start:stop, :]

            def D_row(M, i, a, b):
                return partial(np.matmul, M[..., i:i + 1, a:b])
        tmp, fwd, bwd = [], [], []
        for b0, b1 in self.bounds:
            tmp.append(np.empty(lead + (b1 - b0, batch)))
            fwd.append((w[..., b0:b1, :], w[..., :b0, :],
                        [(D_row(self.D, i, b0, i + 1), rows_of(w, b0, i + 1), row(v, i),
                          row(w, i)) for i in range(b0, b1)]))
        for b0, b1 in reversed(self.bounds):
            bwd.append((g[..., b0:b1, :], g[..., b1:, :],
                        [(D_row(self.Dt, i, i, b1), rows_of(g, i, b1), row(acc, i), row(J, i),
                          row(g, i)) for i in reversed(range(b0, b1))]))
        return _Work(w, v, g, J, acc, tmp, fwd, bwd)


def sigma_prime(activation: str, w: np.ndarray, out: np.ndarray) -> np.ndarray:
    """sigma'(v) from w = sigma(v), written into ``out``: tanh' = 1 - w^2, relu' = [w > 0]
    (= [v > 0]: relu(v) > 0 exactly when v > 0), identity' = 1."""
    if activation == "tanh":
        np.multiply(w, w, out=out)
        np.subtract(1.0, out, out=out)
    elif activation == "relu":
        np.greater(w, 0.0, out=out)
    else:
        out[...] = 1.0
    return out


def substitution(D11: np.ndarray, block: int = BLOCK) -> Substitution:
    """The :class:`Substitution` of D11 (*lead, nv, nv), strictly lower triangular."""
    return Substitution(D11, block)


def _plan_for(D11: np.ndarray, lead: tuple, plan: Substitution | None) -> Substitution:
    """``plan``, or one for D11 broadcast to ``lead`` (a shared D11 over an ensemble of
    inputs: built here, once per call)."""
    if plan is not None and plan.lead == lead:
        return plan
    D = D11 if D11.shape[:-2] == lead else np.broadcast_to(D11, lead + D11.shape[-2:])
    return Substitution(D, plan.bounds[0][1] if plan is not None and plan.bounds else BLOCK)


def equilibrium(D11: np.ndarray, v_in: np.ndarray, activation: str = "tanh",
                plan: Substitution | None = None):
    """Solve w = sigma(D11 w + v_in) exactly by forward substitution over neurons.

    Neuron i reads only neurons j < i: ``v_i = sum_{j<i} D11[i, j] w_j + v_in_i``,
    ``w_i = sigma(v_i)``. Block by block (module docstring): the block's rows of ``w``
    first get ``D11[b0:b1, :b0] @ w[:b0]`` added to v_in (one product), then each
    neuron i of the block is ``v_i = D[i, b0:i+1] @ w[b0:i+1]`` (D = D11 + I: row i of
    ``w`` still holds its input) and ``w_i = sigma(v_i)``, in place.

    Parameters
    ----------
    D11 : (..., nv, nv), only the strict lower triangle is read.
    v_in : (..., nv, batch) neuron input C1 x + D12 u + bv
    plan : optional ``substitution(D11)``, made once per rollout.

    Returns
    -------
    w : (..., nv, batch), a new array
    cache : EquilibriumCache (holds the pre-activations v for the VJP)
    """
    lead = np.broadcast_shapes(D11.shape[:-2], v_in.shape[:-2])
    plan = _plan_for(D11, lead, plan)
    work = plan.work(v_in.shape[-1])
    np.copyto(work.w, v_in)
    plan.forward(work, activation)
    w, v = work.w.copy(), work.v.copy()
    return w, ren.EquilibriumCache(D11, v, w, activation)


def equilibrium_input_vjp(w_bar: np.ndarray, cache: ren.EquilibriumCache,
                          plan: Substitution | None = None) -> np.ndarray:
    """v_in_bar of the equilibrium layer (implicit function theorem), blocked in place.

    With J = diag(sigma'(v)), dw = (I - J D11)^-1 J (dD11 w + dv_in). So
    ``g = (I - J D11)^-T w_bar`` (unit upper-triangular back substitution) and
    ``v_in_bar = v_bar = J g``; as one reverse loop,
    v_bar_i = sigma'(v_i) (w_bar_i + sum_{k>i} D11[k, i] v_bar_k).

    Blocks from the last: the block's rows of ``g`` (which hold w_bar) first get
    ``D11[b1:, b0:b1]^T @ v_bar[b1:]`` added (one product), then each neuron i, last
    first, is ``v_bar_i = J_i (Dt[i, i:b1] @ g[i:b1])`` (Dt = D11^T + I: row i of ``g``
    still holds its w_bar), in place.

    Returns
    -------
    v_in_bar : (..., nv, batch) (= v_bar), a new array
    """
    D11, v, w = cache.D11, cache.v, cache.w
    plan = _plan_for(D11, v.shape[:-2], plan)
    work = plan.work(v.shape[-1])
    np.copyto(work.g, w_bar)
    sigma_prime(cache.activation, w, work.J)
    plan.backward(work)
    return work.g.copy()


def layer(D11: np.ndarray) -> ren.EquilibriumLayer:
    """Both loops for this D11, with its :class:`Substitution` made once."""
    plan = substitution(D11)
    return ren.EquilibriumLayer(partial(_solve, plan=plan), partial(_input_vjp, plan=plan))


def _solve(D11, v_in, activation, plan):
    return equilibrium(D11, v_in, activation, plan)


def _input_vjp(w_bar, cache, plan):
    return equilibrium_input_vjp(w_bar, cache, plan)


class FastREN(NamedTuple):
    """An explicit REN with its blocked equilibrium layer (made once per window)."""

    e: ren.ExplicitREN
    layer: ren.EquilibriumLayer

    @property
    def lead(self) -> tuple[int, ...]:
        return self.e.lead


def prepare(theta):
    """:func:`youla_ref.models.prepare`, with a REN's model as a :class:`FastREN`."""
    m, cache = models.prepare(theta)
    if isinstance(m, ren.ExplicitREN):
        return FastREN(m, layer(m.D11)), cache
    return m, cache


@models.sizes.register
def _(m: FastREN):
    return models.sizes(m.e)


@models.step.register
def _(m: FastREN, q, r):
    return ren.step(m.e, q, r, m.layer)
