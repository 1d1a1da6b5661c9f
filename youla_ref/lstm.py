"""The authors' LSTM cell: the Residual-LSTM and black-box LSTM policies.

Implements the LSTM of ``shared/spec/experiments.md`` Sec. 5.1 (the cart-pole
Residual-LSTM, numerical_experiments.tex, and the black-box LSTM of Sec. 7 / Fig 13).
The equations are the standard ones; the initialisation is the authors' own
(std 1/sqrt(rows + cols), input-gate bias 1) and is reproduced on purpose.

    z   = A h + B r + bx = [z_f; z_i; z_o; z_g]       gate order (forget, input, output, candidate)
    f, i, o = sigmoid(z_f), sigmoid(z_i), sigmoid(z_o),   g = tanh(z_g)
    c+  = f * c + i * g,      h+ = o * tanh(c+),      out = C h+ + by

The model exposes the same step interface as the REN (:mod:`youla_ref.ren`): ``step``,
``step_vjp_signals``, ``step_vjp_params``, ``step_vjp``, so a closed loop can use
either; rollouts and their BPTT are the generic :func:`youla_ref.models.rollout` and
:func:`youla_ref.models.rollout_vjp`, written once for every model. The input is
called ``r`` (it is y, or a filtered innovation, depending on the loop) and the output
``out`` (u, or utilde).

Symbols (one model; with an ensemble every parameter gains a leading axis of length S,
and signals carry the same leading axis)

=========== ================ ============================================== ==========
symbol      shape            meaning                                        spec 5.1
=========== ================ ============================================== ==========
q           (2 nh, batch)    state [h; c] (h in rows 0..nh-1, c below)      "[h; c]"
h, c        (nh, batch)      hidden state and cell state                    step
r           (nu, batch)      input                                          "u"
out         (ny, batch)      output C h+ + by (uses the *new* h)            "output"
A           (4 nh, nh)       hidden-to-gates weights                        A
B           (4 nh, nu)       input-to-gates weights                         B
C           (ny, nh)         output weights                                 C
bx          (4 nh, 1)        gate biases, block 2 (input gate) = 1 at init  bx
by          (ny, 1)          output bias                                    by
z           (4 nh, batch)    gate pre-activations [z_f; z_i; z_o; z_g]      step
f, i, o, g  (nh, batch)      forget, input, output gates and candidate      step
=========== ================ ============================================== ==========

The spec calls the hidden size nv; here it is ``nh`` (154 in the paper, 96 251
parameters for nu = ny = 1).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from ._checks import check_fields, check_signal, check_size, draw_models
from .ren import T, stack_time

__all__ = [
    "LSTM", "StepCache", "StepAux", "init", "state_size", "sigmoid",
    "step", "step_vjp_signals", "step_vjp_params", "step_vjp",
]


# ---------------------------------------------------------------------------------
# Parameters and initialisation
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class LSTM:
    """LSTM parameters (a parameter tree: every field is a leaf). Spec Sec. 5.1.

    Shapes, without the optional leading ensemble axis: A (4 nh, nh), B (4 nh, nu),
    C (ny, nh), bx (4 nh, 1), by (ny, 1). Row blocks of A, B, bx are, in order, the
    forget, input, output and candidate gates.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    bx: np.ndarray
    by: np.ndarray

    @property
    def nh(self) -> int:
        return self.A.shape[-1]

    @property
    def nu(self) -> int:
        return self.B.shape[-1]

    @property
    def ny(self) -> int:
        return self.C.shape[-2]

    @property
    def lead(self) -> tuple[int, ...]:
        """Leading ensemble axes (``()`` for one model)."""
        return self.A.shape[:-2]

    def expected_shapes(self) -> dict[str, tuple[int, ...]]:
        nu, nh, ny, lead = self.nu, self.nh, self.ny, self.lead
        shapes = dict(A=(4 * nh, nh), B=(4 * nh, nu), C=(ny, nh), bx=(4 * nh, 1), by=(ny, 1))
        return {k: lead + s for k, s in shapes.items()}


def _init_one(nu: int, nh: int, ny: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One model, draw order A, B, C (spec Sec. 5.1)."""
    def draw(rows: int, cols: int) -> np.ndarray:
        # the authors' scale 1/sqrt(rows + cols), not Glorot's sqrt(2/(rows + cols))
        return rng.standard_normal((rows, cols)) / np.sqrt(rows + cols)

    A = draw(4 * nh, nh)
    B = draw(4 * nh, nu)
    C = draw(ny, nh)
    bx = np.zeros((4 * nh, 1))
    # the usual forget-gate bias trick, applied by the authors to the *input* gate
    # (second block by the gate order); reproduced on purpose, spec Sec. 5.1 and 11
    bx[nh:2 * nh] = 1.0
    by = np.zeros((ny, 1))
    return dict(A=A, B=B, C=C, bx=bx, by=by)


def init(nu: int, nh: int, ny: int, rng: Any, *, zero_output: bool = True,
         ensemble: int | None = None) -> LSTM:
    """Draw LSTM parameters with the authors' initialisation (spec Sec. 5.1).

    Parameters
    ----------
    nu, nh, ny : int
        Input, hidden and output sizes (all >= 1); the paper uses (1, 154, 1).
    rng : numpy Generator, or (with ``ensemble=S``) a sequence of S Generators, one
        per model. With one Generator and an ensemble, the S models are drawn one
        after the other from it (the convention of ``ren._init``).
    zero_output : bool
        Set C = 0 and by = 0 after the draws (spec Sec. 0.9), so ``out`` is exactly 0.
        The draws are the same either way: C is drawn, then zeroed.
    ensemble : None or int S >= 1
        Give every array a leading axis of length S.

    Returns
    -------
    p : LSTM, A (*lead, 4 nh, nh), B (*lead, 4 nh, nu), C (*lead, ny, nh),
        bx (*lead, 4 nh, 1), by (*lead, ny, 1) with lead = () or (S,).
    """
    nu, nh, ny = check_size("nu", nu, 1), check_size("nh", nh, 1), check_size("ny", ny, 1)
    fields = draw_models(lambda g: _init_one(nu, nh, ny, g), rng, ensemble)
    if zero_output:
        fields["C"] = np.zeros_like(fields["C"])
        fields["by"] = np.zeros_like(fields["by"])
    return LSTM(**fields)


def _validate(p: LSTM) -> None:
    """Shapes, dtype and finiteness of the parameters; ValueError naming the field."""
    if not isinstance(p, LSTM):
        raise ValueError(f"expected LSTM parameters, got {type(p).__name__}")
    for f in dataclasses.fields(p):
        if not isinstance(getattr(p, f.name), np.ndarray) or getattr(p, f.name).ndim < 2:
            raise ValueError(f"LSTM field {f.name} must be an array with at least 2 axes")
    if p.nh < 1 or p.nu < 1 or p.ny < 1:
        raise ValueError(f"LSTM sizes must be >= 1, got nu={p.nu}, nh={p.nh}, ny={p.ny}")
    check_fields("LSTM", p, p.expected_shapes())


def state_size(p: LSTM) -> int:
    """nq = 2 nh: the state is q = [h; c] (h in rows 0..nh-1, c in rows nh..2nh-1)."""
    return 2 * p.nh


# ---------------------------------------------------------------------------------
# One step
# ---------------------------------------------------------------------------------

def sigmoid(z: np.ndarray) -> np.ndarray:
    """Logistic function, as 0.5 (1 + tanh(z / 2)): no overflow for any finite z."""
    return 0.5 * (1.0 + np.tanh(0.5 * z))


class StepCache(NamedTuple):
    """What :func:`step_vjp_signals` and :func:`step_vjp_params` read (all (*lead, ., batch))."""

    p: LSTM
    h: np.ndarray            # (nh, batch) old hidden state
    c: np.ndarray            # (nh, batch) old cell state
    r: np.ndarray            # (nu, batch) input
    f: np.ndarray            # (nh, batch) forget gate
    i: np.ndarray            # (nh, batch) input gate
    o: np.ndarray            # (nh, batch) output gate
    g: np.ndarray            # (nh, batch) candidate
    tanh_c_next: np.ndarray  # (nh, batch)
    h_next: np.ndarray       # (nh, batch)


class StepAux(NamedTuple):
    """Cotangents the parameter part of the adjoint needs (from :func:`step_vjp_signals`)."""

    z_bar: np.ndarray    # (4 nh, batch) gate pre-activation cotangent
    out_bar: np.ndarray  # (ny, batch) output cotangent


def step(p: LSTM, q: np.ndarray, r: np.ndarray):
    """One LSTM step (spec Sec. 5.1); the output uses the new hidden state.

    Parameters
    ----------
    p : LSTM (leading ensemble axes ``lead``)
    q : (*lead, 2 nh, batch) state [h; c]
    r : (*lead, nu, batch) input

    Returns
    -------
    q_next : (*lead, 2 nh, batch) new state [h+; c+]
    out : (*lead, ny, batch) C h+ + by
    cache : StepCache
    """
    _validate(p)
    nh = p.nh
    check_signal("q", q, 2 * nh, p.lead, None)
    check_signal("r", r, p.nu, p.lead, q.shape[-1])
    h, c = q[..., :nh, :], q[..., nh:, :]
    z = p.A @ h + p.B @ r + p.bx                                       # (4nh, batch)
    f = sigmoid(z[..., :nh, :])                                        # (nh, batch)
    i = sigmoid(z[..., nh:2 * nh, :])
    o = sigmoid(z[..., 2 * nh:3 * nh, :])
    g = np.tanh(z[..., 3 * nh:, :])
    c_next = f * c + i * g
    tanh_c_next = np.tanh(c_next)
    h_next = o * tanh_c_next
    out = p.C @ h_next + p.by                                          # (ny, batch)
    q_next = np.concatenate([h_next, c_next], axis=-2)                 # (2nh, batch)
    return q_next, out, StepCache(p, h, c, r, f, i, o, g, tanh_c_next, h_next)


def step_vjp_signals(q_next_bar: np.ndarray | None, out_bar: np.ndarray | None,
                     cache: StepCache):
    """Signal part of the step adjoint (spec Sec. 5.1, "Adjoint"), reverse of :func:`step`.

    Parameters
    ----------
    q_next_bar : (*lead, 2 nh, batch) or None (zero)
    out_bar : (*lead, ny, batch) or None (zero)

    Returns
    -------
    q_bar : (*lead, 2 nh, batch)
    r_bar : (*lead, nu, batch)
    aux : StepAux (z_bar, out_bar) for :func:`step_vjp_params`
    """
    p, h, c, r, f, i, o, g, tanh_c_next, h_next = cache
    nh = p.nh
    if q_next_bar is None:
        q_next_bar = np.zeros(h.shape[:-2] + (2 * nh, h.shape[-1]))
    if out_bar is None:
        out_bar = np.zeros(h.shape[:-2] + (p.ny, h.shape[-1]))
    # undo q_next = [h_next; c_next]
    h_next_bar = q_next_bar[..., :nh, :]
    c_next_bar = q_next_bar[..., nh:, :]
    # undo out = C h_next + by: h_next feeds q_next and out, its cotangents add
    h_next_bar = h_next_bar + T(p.C) @ out_bar                         # (nh, batch)
    # undo h_next = o * tanh(c_next): c_next feeds q_next and h_next, cotangents add
    o_bar = h_next_bar * tanh_c_next
    c_next_bar = c_next_bar + h_next_bar * o * (1.0 - tanh_c_next ** 2)
    # undo c_next = f * c + i * g
    f_bar = c_next_bar * c
    c_bar = c_next_bar * f
    i_bar = c_next_bar * g
    g_bar = c_next_bar * i
    # undo the gate nonlinearities, blocks in gate order (f, i, o, g)
    z_bar = np.concatenate([f_bar * f * (1.0 - f), i_bar * i * (1.0 - i),
                            o_bar * o * (1.0 - o), g_bar * (1.0 - g ** 2)], axis=-2)
    # undo z = A h + B r + bx
    h_bar = T(p.A) @ z_bar                                             # (nh, batch)
    r_bar = T(p.B) @ z_bar                                             # (nu, batch)
    # undo the split q = [h; c]
    q_bar = np.concatenate([h_bar, c_bar], axis=-2)
    return q_bar, r_bar, StepAux(z_bar, out_bar)


def step_vjp_params(caches: Sequence[StepCache], auxes: Sequence[StepAux]) -> LSTM:
    """Parameter part of the adjoint, summed over the steps and the batch.

    The per-step arrays are stacked and time is folded into the columns
    (:func:`youla_ref.ren.stack_time`), so each parameter costs one matrix product:

        A_bar = sum z_bar h^T,  B_bar = sum z_bar r^T,  bx_bar = sum z_bar,
        C_bar = sum out_bar h+^T,  by_bar = sum out_bar.

    Parameters
    ----------
    caches : sequence of StepCache, one per step (from :func:`step`)
    auxes : sequence of StepAux, the matching outputs of :func:`step_vjp_signals`

    Returns
    -------
    p_bar : LSTM with the shapes of the parameters (leading ensemble axes kept:
        every model gets the sum over its own steps and batch).
    """
    if len(caches) == 0 or len(caches) != len(auxes):
        raise ValueError(f"step_vjp_params needs one aux per cache and at least one step, "
                         f"got {len(caches)} caches and {len(auxes)} auxes")

    def folded(arrays: list) -> np.ndarray:
        return stack_time(arrays)                                      # (*lead, n, T*batch)

    Z_bar = folded([a.z_bar for a in auxes])
    OUT_bar = folded([a.out_bar for a in auxes])
    H = folded([c.h for c in caches])
    R = folded([c.r for c in caches])
    H_next = folded([c.h_next for c in caches])
    return LSTM(A=Z_bar @ T(H), B=Z_bar @ T(R), C=OUT_bar @ T(H_next),
                bx=np.sum(Z_bar, axis=-1, keepdims=True),
                by=np.sum(OUT_bar, axis=-1, keepdims=True))


def step_vjp(q_next_bar: np.ndarray | None, out_bar: np.ndarray | None, cache: StepCache):
    """Adjoint of one :func:`step`: signals and parameters.

    Returns
    -------
    p_bar : LSTM (summed over the batch)
    q_bar : (*lead, 2 nh, batch)
    r_bar : (*lead, nu, batch)
    """
    q_bar, r_bar, aux = step_vjp_signals(q_next_bar, out_bar, cache)
    return step_vjp_params([cache], [aux]), q_bar, r_bar
