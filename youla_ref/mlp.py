"""The black-box MLP policy of Fig 13, with a tapped delay line as its state.

**Reconstruction: no reference code exists; architecture and sweep chosen by us**
(``shared/spec/experiments.md`` Sec. 7). A static map of the measurement alone cannot
stabilise the pendulum, so the MLP sees the last ``delays`` inputs and the last
``delays`` of its own outputs:

    z_t   = [r_t; r_{t-1}; ...; r_{t-d+1}; out_{t-1}; ...; out_{t-d}]   (zeros before t = 0)
    a1    = W1 z_t + b1,    h1 = relu(a1)
    a2    = W2 h1 + b2,     h2 = relu(a2)
    out_t = a3 = W3 h2 + b3                                             (linear output)

with d = ``delays`` = 10 and widths (300, 300) in the paper's setting (96 901
parameters for nu = ny = 1). Weights are Glorot normal, biases 0, output layer 0.

The delay line is the model's state q, one column vector per batch entry, ordered
so that the network input is simply ``z_t = [r_t; q_t]``:

    q_t = [r_{t-1}; ...; r_{t-d+1}; out_{t-1}; ...; out_{t-d}]
          ((d - 1) blocks of nu rows, newest first, then d blocks of ny rows, newest first)

    q_{t+1} = [r_t; ...; r_{t-d+2}; out_t; ...; out_{t-d+1}]

i.e. each half shifts down by one block, the newest value enters at the top of its
half and the oldest leaves at the bottom. q_0 = 0 is the "zeros before the episode
start" of the spec. The model exposes the REN's step interface (:mod:`youla_ref.ren`):
``step``, ``step_vjp_signals``, ``step_vjp_params``, ``step_vjp``; rollouts and their
BPTT are the generic :func:`youla_ref.models.rollout` and
:func:`youla_ref.models.rollout_vjp`, written once for every model.

Symbols (one model; with an ensemble every parameter gains a leading axis of length S,
and signals carry the same leading axis)

====== ====================== ================================================ ========
symbol shape                  meaning                                          spec 7
====== ====================== ================================================ ========
r      (nu, batch)            input (y for the black-box loop)                 "y"
out    (ny, batch)            output (u for the black-box loop)                "u"
d      -                      ``delays``, length of each tap line              10
q      (nq, batch)            delay line, nq = (d - 1) nu + d ny, see above    state
z      (nz, batch)            network input [r; q], nz = d (nu + ny)           input
W1, b1 (n1, nz), (n1, 1)      first hidden layer (relu)                        width 300
W2, b2 (n2, n1), (n2, 1)      second hidden layer (relu)                       width 300
W3, b3 (ny, n2), (ny, 1)      linear output layer (zero at init)               output
a1, a2 (n1, batch), (n2, b.)  hidden pre-activations; h1, h2 = relu(a1), relu(a2)
====== ====================== ================================================ ========

relu'(0) = 0 (spec Sec. 0.12). The depth is fixed at two hidden layers (the spec's
choice): named fields W1..b3 keep the parameter tree a flat dataclass whose names
match the equations above.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, NamedTuple, Sequence

import numpy as np

from ._checks import check_fields, check_signal, check_size, draw_models
from .ren import T, stack_time
from .tree import static

__all__ = [
    "MLP", "StepCache", "StepAux", "init", "state_size",
    "step", "step_vjp_signals", "step_vjp_params", "step_vjp",
]


# ---------------------------------------------------------------------------------
# Parameters and initialisation
# ---------------------------------------------------------------------------------

@dataclass(frozen=True)
class MLP:
    """Delay-line MLP parameters (a parameter tree; ``delays`` is static). Spec Sec. 7.

    Shapes, without the optional leading ensemble axis: W1 (n1, d (nu + ny)), b1 (n1, 1),
    W2 (n2, n1), b2 (n2, 1), W3 (ny, n2), b3 (ny, 1), with d = ``delays``.
    """

    W1: np.ndarray
    b1: np.ndarray
    W2: np.ndarray
    b2: np.ndarray
    W3: np.ndarray
    b3: np.ndarray
    delays: int = static(10)

    @property
    def ny(self) -> int:
        return self.W3.shape[-2]

    @property
    def nu(self) -> int:
        # W1 reads z = [r_t .. r_{t-d+1}; out_{t-1} .. out_{t-d}], d (nu + ny) columns
        return self.W1.shape[-1] // self.delays - self.ny

    @property
    def widths(self) -> tuple[int, int]:
        return self.W1.shape[-2], self.W2.shape[-2]

    @property
    def lead(self) -> tuple[int, ...]:
        """Leading ensemble axes (``()`` for one model)."""
        return self.W1.shape[:-2]

    def expected_shapes(self) -> dict[str, tuple[int, ...]]:
        nu, ny, (n1, n2), d, lead = self.nu, self.ny, self.widths, self.delays, self.lead
        shapes = dict(W1=(n1, d * (nu + ny)), b1=(n1, 1), W2=(n2, n1), b2=(n2, 1),
                      W3=(ny, n2), b3=(ny, 1))
        return {k: lead + s for k, s in shapes.items()}


def _init_one(nz: int, n1: int, n2: int, ny: int,
              rng: np.random.Generator) -> dict[str, np.ndarray]:
    """One model, draw order W1, W2, W3 (W3 is drawn even when it is then zeroed)."""
    def glorot(fan_out: int, fan_in: int) -> np.ndarray:
        return rng.standard_normal((fan_out, fan_in)) * np.sqrt(2.0 / (fan_in + fan_out))

    W1 = glorot(n1, nz)
    W2 = glorot(n2, n1)
    W3 = glorot(ny, n2)
    return dict(W1=W1, b1=np.zeros((n1, 1)), W2=W2, b2=np.zeros((n2, 1)),
                W3=W3, b3=np.zeros((ny, 1)))


def init(nu: int, widths: Sequence[int], ny: int, rng: Any, *, delays: int = 10,
         zero_output: bool = True, ensemble: int | None = None) -> MLP:
    """Draw delay-line MLP parameters (spec Sec. 7): Glorot normal weights, zero biases.

    Parameters
    ----------
    nu : int
        Input size (the plant's ny in the black-box loop), >= 1.
    widths : (n1, n2)
        The two hidden widths, each >= 1; the paper's setting is (300, 300).
    ny : int
        Output size (the plant's nu), >= 1.
    rng : numpy Generator, or (with ``ensemble=S``) a sequence of S Generators, one
        per model. With one Generator and an ensemble, the S models are drawn one
        after the other from it (the convention of ``ren._init``).
    delays : int
        Taps d >= 1 of each delay line (10 in the paper's setting).
    zero_output : bool
        Set W3 = 0 and b3 = 0 after the draws (spec Sec. 0.9): ``out`` is exactly 0.
    ensemble : None or int S >= 1
        Give every array a leading axis of length S.

    Returns
    -------
    p : MLP, W1 (*lead, n1, d (nu + ny)), b1 (*lead, n1, 1), W2 (*lead, n2, n1),
        b2 (*lead, n2, 1), W3 (*lead, ny, n2), b3 (*lead, ny, 1).
    """
    nu, ny = check_size("nu", nu, 1), check_size("ny", ny, 1)
    delays = check_size("delays", delays, 1)
    widths = tuple(widths) if isinstance(widths, (tuple, list)) else widths
    if not isinstance(widths, tuple) or len(widths) != 2:
        raise ValueError(f"widths must be two hidden widths (n1, n2), got {widths!r}")
    n1, n2 = (check_size(f"widths[{k}]", w, 1) for k, w in enumerate(widths))
    nz = delays * (nu + ny)
    fields = draw_models(lambda g: _init_one(nz, n1, n2, ny, g), rng, ensemble)
    if zero_output:
        fields["W3"] = np.zeros_like(fields["W3"])
        fields["b3"] = np.zeros_like(fields["b3"])
    return MLP(**fields, delays=delays)


def _validate(p: MLP) -> None:
    """Shapes, dtype, finiteness and sizes; ValueError naming the field."""
    if not isinstance(p, MLP):
        raise ValueError(f"expected MLP parameters, got {type(p).__name__}")
    for f in dataclasses.fields(p):
        if f.name != "delays" and (not isinstance(getattr(p, f.name), np.ndarray)
                                   or getattr(p, f.name).ndim < 2):
            raise ValueError(f"MLP field {f.name} must be an array with at least 2 axes")
    check_size("delays", p.delays, 1)
    if p.W1.shape[-1] % p.delays or p.nu < 1:
        raise ValueError(f"W1 must have delays * (nu + ny) columns with nu >= 1; got "
                         f"{p.W1.shape[-1]} columns for delays={p.delays}, ny={p.ny}")
    if min(p.widths) < 1 or p.ny < 1:
        raise ValueError(f"MLP sizes must be >= 1, got widths={p.widths}, ny={p.ny}")
    check_fields("MLP", p, p.expected_shapes())


def state_size(p: MLP) -> int:
    """nq = (d - 1) nu + d ny: past inputs r_{t-1..t-d+1}, then past outputs out_{t-1..t-d}."""
    return (p.delays - 1) * p.nu + p.delays * p.ny


# ---------------------------------------------------------------------------------
# One step
# ---------------------------------------------------------------------------------

class StepCache(NamedTuple):
    """What :func:`step_vjp_signals` and :func:`step_vjp_params` read (all (*lead, ., batch))."""

    p: MLP
    z: np.ndarray   # (nz, batch) network input [r; q]
    a1: np.ndarray  # (n1, batch)
    h1: np.ndarray  # (n1, batch)
    a2: np.ndarray  # (n2, batch)
    h2: np.ndarray  # (n2, batch)


class StepAux(NamedTuple):
    """Per-layer pre-activation cotangents (from :func:`step_vjp_signals`).

    a3 is the output itself, so ``a3_bar`` is the *total* cotangent of out_t: the
    external ``out_bar`` plus what reaches out_t through the delay line q_next.
    """

    a1_bar: np.ndarray  # (n1, batch)
    a2_bar: np.ndarray  # (n2, batch)
    a3_bar: np.ndarray  # (ny, batch)


def step(p: MLP, q: np.ndarray, r: np.ndarray):
    """One delay-line MLP step (spec Sec. 7): network on z = [r; q], then the shift.

    Parameters
    ----------
    p : MLP (leading ensemble axes ``lead``)
    q : (*lead, nq, batch) delay line [r_{t-1..t-d+1}; out_{t-1..t-d}], nq = state_size(p)
    r : (*lead, nu, batch) input r_t

    Returns
    -------
    q_next : (*lead, nq, batch) [r_{t..t-d+2}; out_{t..t-d+1}]
    out : (*lead, ny, batch) out_t
    cache : StepCache
    """
    _validate(p)
    nu, ny, d = p.nu, p.ny, p.delays
    check_signal("q", q, state_size(p), p.lead, None)
    check_signal("r", r, nu, p.lead, q.shape[-1])
    z = np.concatenate([r, q], axis=-2)                               # (nz, batch)
    a1 = p.W1 @ z + p.b1                                               # (n1, batch)
    h1 = np.maximum(a1, 0.0)
    a2 = p.W2 @ h1 + p.b2                                              # (n2, batch)
    h2 = np.maximum(a2, 0.0)
    out = p.W3 @ h2 + p.b3                                             # (ny, batch)
    # shift both tap lines: keep r_t .. r_{t-d+2} (the top of z) and out_{t-1} ..
    # out_{t-d+1} (the top of q's output half); the oldest entry of each falls out
    q_next = np.concatenate([z[..., :(d - 1) * nu, :], out,
                             q[..., (d - 1) * nu:(d - 1) * nu + (d - 1) * ny, :]], axis=-2)
    return q_next, out, StepCache(p, z, a1, h1, a2, h2)


def step_vjp_signals(q_next_bar: np.ndarray | None, out_bar: np.ndarray | None,
                     cache: StepCache):
    """Signal part of the step adjoint, reverse of :func:`step`.

    Parameters
    ----------
    q_next_bar : (*lead, nq, batch) or None (zero)
    out_bar : (*lead, ny, batch) or None (zero)

    Returns
    -------
    q_bar : (*lead, nq, batch)
    r_bar : (*lead, nu, batch)
    aux : StepAux (a1_bar, a2_bar, a3_bar) for :func:`step_vjp_params`
    """
    p, z, a1, h1, a2, h2 = cache
    nu, ny, d = p.nu, p.ny, p.delays
    lead_batch = (z.shape[:-2], z.shape[-1])
    if q_next_bar is None:
        q_next_bar = np.zeros(lead_batch[0] + (state_size(p), lead_batch[1]))
    if out_bar is None:
        out_bar = np.zeros(lead_batch[0] + (ny, lead_batch[1]))
    # undo the shift q_next = [z_top; out; q_mid]
    k = (d - 1) * nu
    z_top_bar = q_next_bar[..., :k, :]                                 # r_t .. r_{t-d+2}
    shifted_out_bar = q_next_bar[..., k:k + ny, :]                     # out_t in the line
    q_mid_bar = q_next_bar[..., k + ny:, :]                            # out_{t-1} .. out_{t-d+1}
    # out feeds the output and the delay line: its cotangents add
    a3_bar = out_bar + shifted_out_bar                                 # (ny, batch)
    # undo out = W3 h2 + b3
    h2_bar = T(p.W3) @ a3_bar                                          # (n2, batch)
    # undo h2 = relu(a2), relu'(0) = 0
    a2_bar = h2_bar * (a2 > 0.0)
    # undo a2 = W2 h1 + b2
    h1_bar = T(p.W2) @ a2_bar                                          # (n1, batch)
    # undo h1 = relu(a1)
    a1_bar = h1_bar * (a1 > 0.0)
    # undo a1 = W1 z + b1; z also feeds the shift, so its top block's cotangents add
    z_bar = T(p.W1) @ a1_bar                                           # (nz, batch)
    z_bar[..., :k, :] += z_top_bar
    # undo z = [r; q]; q's output half also feeds the shift, cotangents add
    r_bar = z_bar[..., :nu, :]
    q_bar = z_bar[..., nu:, :]
    q_bar[..., k:k + (d - 1) * ny, :] += q_mid_bar
    return q_bar, r_bar, StepAux(a1_bar, a2_bar, a3_bar)


def step_vjp_params(caches: Sequence[StepCache], auxes: Sequence[StepAux]) -> MLP:
    """Parameter part of the adjoint, summed over the steps and the batch.

    The per-step arrays are stacked and time is folded into the columns
    (:func:`youla_ref.ren.stack_time`), so each parameter costs one matrix product:

        W1_bar = sum a1_bar z^T,  W2_bar = sum a2_bar h1^T,  W3_bar = sum a3_bar h2^T,
        b_k_bar = sum a_k_bar.

    Parameters
    ----------
    caches : sequence of StepCache, one per step (from :func:`step`)
    auxes : sequence of StepAux, the matching outputs of :func:`step_vjp_signals`

    Returns
    -------
    p_bar : MLP with the shapes of the parameters (leading ensemble axes kept).
    """
    if len(caches) == 0 or len(caches) != len(auxes):
        raise ValueError(f"step_vjp_params needs one aux per cache and at least one step, "
                         f"got {len(caches)} caches and {len(auxes)} auxes")

    def folded(arrays: list) -> np.ndarray:
        return stack_time(arrays)                                      # (*lead, n, T*batch)

    def cols(a: np.ndarray) -> np.ndarray:
        return np.sum(a, axis=-1, keepdims=True)

    A1_bar = folded([a.a1_bar for a in auxes])
    A2_bar = folded([a.a2_bar for a in auxes])
    A3_bar = folded([a.a3_bar for a in auxes])
    Z = folded([c.z for c in caches])
    H1 = folded([c.h1 for c in caches])
    H2 = folded([c.h2 for c in caches])
    return MLP(W1=A1_bar @ T(Z), b1=cols(A1_bar), W2=A2_bar @ T(H1), b2=cols(A2_bar),
               W3=A3_bar @ T(H2), b3=cols(A3_bar), delays=caches[0].p.delays)


def step_vjp(q_next_bar: np.ndarray | None, out_bar: np.ndarray | None, cache: StepCache):
    """Adjoint of one :func:`step`: signals and parameters.

    Returns
    -------
    p_bar : MLP (summed over the batch)
    q_bar : (*lead, nq, batch)
    r_bar : (*lead, nu, batch)
    """
    q_bar, r_bar, aux = step_vjp_signals(q_next_bar, out_bar, cache)
    return step_vjp_params([cache], [aux]), q_bar, r_bar
