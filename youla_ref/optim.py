"""Optimiser: per-array gradient clipping, Adam, and step learning-rate drops.

Every experiment trains with the same update (experiments.md §0.6, §0.7):

1. **Per-array ClipNorm.** Each trainable array's gradient is rescaled by
   ``min(1, max_norm / ||g_i||_2)``, the norm taken over all entries of *that*
   array, as in the paper's authors' code. A global-norm clip over all parameters
   is not faithful (experiments.md §11, row 21).
2. **Adam**, exactly Algorithm 1 of Kingma & Ba (2015), "Adam: A Method for
   Stochastic Optimization", ICLR: ``eps`` is added to the bias-corrected
   ``sqrt(v_hat)``, not to the raw ``sqrt(v)``.
3. **Step drops** of the learning rate to 0.1 and 0.01 of its base value after
   fixed fractions of training; the Adam moments and step counter are kept.

Everything here is a pure function of its inputs: the optimiser state is an
explicit :class:`AdamState` value that the training loop threads through, and no
array is modified in place.

Leading ensemble axes (STYLE.md, "Arrays"): Adam is elementwise, so an ensemble
of S models stacked along a leading axis is updated exactly as S separate models
would be (they share one step counter, which they would have anyway since they
are updated together). Clipping is not elementwise; :func:`clip_per_array` takes
``ensemble_axes`` so that the norm is taken per ensemble member.

Symbols
-------
=============  ==============  ===============================================
symbol         shape           meaning
=============  ==============  ===============================================
theta_i        any             one trainable array (a leaf of the params tree)
g_i            theta_i.shape   its gradient (cotangent ``theta_bar``), clipped
m_i, v_i       theta_i.shape   Adam first / second raw moment estimates
tau            int             Adam step counter, 0 before the first update
eta            float           learning rate (``learning_rate``), §0.7
beta1, beta2   float           moment decay rates (0.9, 0.999)
eps            float           denominator offset (1e-8)
k1, k2         int             drop epochs: eta = 0.1 eta0 after epoch k1,
                               0.01 eta0 after epoch k2
=============  ==============  ===============================================
"""
from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from youla_ref.tree import leaves, static, tree_map, zeros_like

__all__ = [
    "AdamState", "adam_init", "adam_update",
    "array_norms", "clip_per_array",
    "StepSchedule", "step_schedule",
]

Tree = Any  # a parameter tree (dataclass, dict or ndarray), see youla_ref.tree


# ---------------------------------------------------------------------------
# Validation helpers
# ---------------------------------------------------------------------------

def _is_int(x: Any) -> bool:
    # bool is an int subclass; True epochs or sizes are always a bug.
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def _check_positive_finite(name: str, x: Any) -> float:
    try:
        value = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise ValueError(f"{name} must be a finite number > 0, got {x!r}")
    return value


def _check_same_structure(reference: Tree, other: Tree, ref_name: str, other_name: str) -> None:
    """Raise ValueError, naming the field, unless ``other`` has the leaves and shapes of ``reference``."""
    ref_leaves = leaves(reference)
    other_leaves = dict(leaves(other))
    ref_paths = {path for path, _ in ref_leaves}
    for path, a in ref_leaves:
        if path not in other_leaves:
            raise ValueError(f"{other_name} has no array at field {path!r}, which {ref_name} has")
        b = other_leaves[path]
        if b.shape != a.shape:
            raise ValueError(
                f"{other_name} field {path!r} has shape {b.shape}, "
                f"but {ref_name} field {path!r} has shape {a.shape}"
            )
    extra = [path for path in other_leaves if path not in ref_paths]
    if extra:
        raise ValueError(f"{other_name} has array field(s) {extra} that {ref_name} does not have")


# ---------------------------------------------------------------------------
# Adam (Kingma & Ba 2015, Algorithm 1)
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class AdamState:
    """Adam optimiser state, threaded explicitly through training.

    ``tau`` is declared :func:`~youla_ref.tree.static`, so an ``AdamState`` is
    itself a parameter tree with leaves ``m.*`` and ``v.*`` (for example, it can
    be flattened into a checkpoint with :func:`youla_ref.tree.flatten`).

    Attributes
    ----------
    m : tree
        First raw moment estimate m_i, one float64 array per parameter array,
        same shapes as the params tree.
    v : tree
        Second raw moment estimate v_i (elementwise squares), same shapes.
    tau : int
        Number of updates taken so far (Algorithm 1's t); 0 before the first.
    """

    m: Tree
    v: Tree
    tau: int = static(0)


def adam_init(params: Tree) -> AdamState:
    """Initial Adam state for ``params``: zero moments, step counter 0.

    Parameters
    ----------
    params : tree
        The parameters to be optimised; only its structure and shapes are used.

    Returns
    -------
    AdamState
        ``m`` and ``v`` are float64 zero trees shaped like ``params``; ``tau = 0``.
    """
    return AdamState(m=zeros_like(params), v=zeros_like(params), tau=0)


def adam_update(
    params: Tree,
    grads: Tree,
    state: AdamState,
    learning_rate: float,
    beta1: float = 0.9,
    beta2: float = 0.999,
    eps: float = 1e-8,
) -> tuple[Tree, AdamState]:
    """One Adam step (Kingma & Ba 2015, Algorithm 1; experiments.md §0.6, step 2).

    For every parameter array theta_i with (already clipped) gradient g_i,
    elementwise::

        m_i   <- beta1 m_i + (1 - beta1) g_i
        v_i   <- beta2 v_i + (1 - beta2) g_i**2
        tau   <- tau + 1
        theta_i <- theta_i - eta * (m_i / (1 - beta1**tau))
                                 / (sqrt(v_i / (1 - beta2**tau)) + eps)

    Parameters
    ----------
    params : tree
        Current parameters theta; leaves of any shape (leading ensemble axes
        allowed, Adam being elementwise).
    grads : tree
        Gradients g, same structure and shapes as ``params`` (the output of
        :func:`clip_per_array`). Finiteness is not checked here; the clip step
        raises on non-finite gradients.
    state : AdamState
        Moments and step counter from :func:`adam_init` or the previous call.
    learning_rate : float
        eta > 0, the rate in effect for this update (see :class:`StepSchedule`).
    beta1, beta2 : float
        Moment decay rates in [0, 1).
    eps : float
        Denominator offset >= 0.

    Returns
    -------
    new_params : tree
        Updated parameters, same structure and shapes as ``params`` (new arrays).
    new_state : AdamState
        Updated moments and ``tau + 1`` (new arrays).

    Raises
    ------
    ValueError
        If ``grads`` or the state's moments do not match ``params`` (the message
        names the field), or a hyper-parameter is out of range.
    """
    eta = _check_positive_finite("learning_rate", learning_rate)
    for name, beta in (("beta1", beta1), ("beta2", beta2)):
        if not (math.isfinite(float(beta)) and 0.0 <= float(beta) < 1.0):
            raise ValueError(f"{name} must lie in [0, 1), got {beta!r}")
    if not (math.isfinite(float(eps)) and float(eps) >= 0.0):
        raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
    if not isinstance(state, AdamState):
        raise ValueError(f"state must be an AdamState, got {type(state).__name__}")
    _check_same_structure(params, grads, "params", "grads")
    _check_same_structure(params, state.m, "params", "state.m")
    _check_same_structure(params, state.v, "params", "state.v")

    tau = state.tau + 1
    # Bias corrections undo the zero initialisation of m and v (Algorithm 1).
    m_correction = 1.0 - beta1 ** tau
    v_correction = 1.0 - beta2 ** tau

    # np.asarray(..., float64) so that integer gradients or params cannot make
    # the arithmetic integer; the expressions build new arrays, inputs untouched.
    m = tree_map(lambda m_i, g_i: beta1 * m_i + (1.0 - beta1) * np.asarray(g_i, np.float64),
                 state.m, grads)
    v = tree_map(lambda v_i, g_i: beta2 * v_i + (1.0 - beta2) * np.square(np.asarray(g_i, np.float64)),
                 state.v, grads)

    def step(theta_i: np.ndarray, m_i: np.ndarray, v_i: np.ndarray) -> np.ndarray:
        m_hat = m_i / m_correction
        v_hat = v_i / v_correction
        return np.asarray(theta_i, np.float64) - eta * m_hat / (np.sqrt(v_hat) + eps)

    new_params = tree_map(step, params, m, v)
    return new_params, AdamState(m=m, v=v, tau=tau)


# ---------------------------------------------------------------------------
# Per-array ClipNorm (experiments.md §0.6, step 1)
# ---------------------------------------------------------------------------

def _check_ensemble_axes(ensemble_axes: Any) -> int:
    if not (_is_int(ensemble_axes) and ensemble_axes >= 0):
        raise ValueError(f"ensemble_axes must be an integer >= 0, got {ensemble_axes!r}")
    return int(ensemble_axes)


def _member_norms(g: np.ndarray, ensemble_axes: int) -> np.ndarray:
    """2-norm over all axes but the first ``ensemble_axes``; shape ``g.shape[:ensemble_axes]``.

    Computed as ``a * sqrt(sum((g / a)**2))`` with ``a = max |g|`` (the scaling of
    BLAS dnrm2), so that a gradient with huge but finite entries, whose squares
    would overflow, still gets its finite norm and is clipped rather than
    rejected. Any inf or nan entry gives a non-finite norm.
    """
    member_axes = tuple(range(ensemble_axes, g.ndim))
    a = np.max(np.abs(g), axis=member_axes, keepdims=True)
    # Members that are all zero have norm 0; divide them by 1 instead of 0.
    safe_a = np.where(a > 0.0, a, 1.0)
    with np.errstate(invalid="ignore"):  # inf / inf -> nan is the intended signal
        ratio = g / safe_a
        norms = safe_a * np.sqrt(np.sum(np.square(ratio), axis=member_axes, keepdims=True))
    return norms.reshape(g.shape[:ensemble_axes])


def array_norms(grads: Tree, ensemble_axes: int = 0) -> dict[str, np.ndarray]:
    """The 2-norm of every gradient array (per ensemble member), by tree path.

    Parameters
    ----------
    grads : tree
        Gradient tree; arrays of shape ``E + s_i`` where ``E`` (length
        ``ensemble_axes``) is the ensemble shape shared by all arrays.
    ensemble_axes : int
        Number of leading axes that index independent models (0: one model).

    Returns
    -------
    dict of str to ndarray
        ``{path: norms}`` in field order, with ``norms`` of shape ``E`` (0-d
        for ``ensemble_axes = 0``): norms[e] = ||grads_i[e]||_2 over all
        remaining entries. Size-0 arrays are not parameters and are omitted.

    Raises
    ------
    ValueError
        If an array has fewer than ``ensemble_axes`` axes, or arrays disagree
        on the ensemble shape (which usually means a non-ensembled array was
        mixed into an ensemble tree).
    """
    ensemble_axes = _check_ensemble_axes(ensemble_axes)
    norms: dict[str, np.ndarray] = {}
    ensemble_shape: tuple[int, ...] | None = None
    first_path = ""
    for path, g in leaves(grads, skip_empty=True):
        g = np.asarray(g, dtype=np.float64)
        if g.ndim < ensemble_axes:
            raise ValueError(
                f"array {path!r} has shape {g.shape}, expected at least "
                f"{ensemble_axes} leading ensemble axes"
            )
        if ensemble_shape is None:
            ensemble_shape, first_path = g.shape[:ensemble_axes], path
        elif g.shape[:ensemble_axes] != ensemble_shape:
            raise ValueError(
                f"array {path!r} has ensemble shape {g.shape[:ensemble_axes]}, expected "
                f"{ensemble_shape} as for {first_path!r} (ensemble_axes={ensemble_axes})"
            )
        norms[path] = _member_norms(g, ensemble_axes)
    return norms


def clip_per_array(grads: Tree, max_norm: float = 1.0, ensemble_axes: int = 0) -> Tree:
    """Per-array ClipNorm (experiments.md §0.6, step 1).

    Every gradient array g_i (and, with ensembles, every member's slice g_i[e])
    is scaled by its own factor::

        g_i[e] <- g_i[e] * min(1, max_norm / ||g_i[e]||_2)

    with the norm over all entries of that array (member). Arrays are clipped
    independently: this is not a global-norm clip. An ensemble of S models is
    therefore clipped exactly as S separate models would be.

    Parameters
    ----------
    grads : tree
        Gradient tree; arrays of shape ``E + s_i`` with ensemble shape ``E``.
    max_norm : float
        Clip threshold > 0 (1 in all experiments).
    ensemble_axes : int
        Number of leading axes that index independent models (0: one model).

    Returns
    -------
    tree
        Clipped gradients (new float64 arrays), same structure and shapes as
        ``grads``. Arrays within the threshold are returned with their values
        unchanged; size-0 arrays pass through.

    Raises
    ------
    FloatingPointError
        If some norm is not finite. The message names the array path and, with
        ensembles, the ensemble index (seed) or indices; the training loop adds
        the epoch when it re-raises (experiments.md §0.6 asks for both).
    ValueError
        For a bad ``max_norm`` or ``ensemble_axes``, see :func:`array_norms`.
    """
    max_norm = _check_positive_finite("max_norm", max_norm)
    norms = array_norms(grads, ensemble_axes)
    ensemble_axes = int(ensemble_axes)

    for path, n in norms.items():
        bad = ~np.isfinite(n)
        if np.any(bad):
            where = "" if ensemble_axes == 0 else (
                f" at ensemble index (seed) {_format_indices(np.argwhere(bad))}"
            )
            raise FloatingPointError(f"gradient norm of {path!r} is not finite{where}")

    # tree_map visits array fields in the same order as leaves() (youla_ref.tree),
    # so the k-th array it hands us is the k-th non-None leaf; the shape check
    # below guards that pairing.
    ordered = iter(leaves(grads))

    def clip(g: np.ndarray) -> np.ndarray:
        path, same = next(ordered)
        assert same.shape == g.shape, "leaves() and tree_map() disagree on leaf order"
        g = np.asarray(g, dtype=np.float64)
        if g.size == 0:
            return g.copy()
        n = norms[path].reshape(g.shape[:ensemble_axes] + (1,) * (g.ndim - ensemble_axes))
        # Scale only members above the threshold (factor exactly 1.0 otherwise,
        # so their values stay bit-identical); this also avoids max_norm / 0.
        factor = np.where(n > max_norm, max_norm / np.where(n > max_norm, n, 1.0), 1.0)
        return g * factor

    return tree_map(clip, grads)


def _format_indices(indices: np.ndarray) -> str:
    """Ensemble indices as '2, 5' (one ensemble axis) or '(0, 1), (2, 0)' (several)."""
    if indices.shape[1] == 1:
        return ", ".join(str(int(i[0])) for i in indices)
    return ", ".join(str(tuple(int(j) for j in i)) for i in indices)


# ---------------------------------------------------------------------------
# Learning-rate drops (experiments.md §0.7)
# ---------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class StepSchedule:
    """Piecewise-constant learning rate with drops by factors of 10.

    ``schedule(k)`` is the rate used for the update of epoch k (1-based). With
    drop epochs k1 < k2: epochs 1..k1 use ``base_rate``, epochs k1+1..k2 use
    ``0.1 * base_rate``, epochs k2+1..num_epochs use ``0.01 * base_rate``; that
    is, each drop happens right after the update of its epoch (§0.7). In
    general the rate is ``base_rate * 10**(-j)`` with j the number of drop
    epochs strictly before k. No drop epochs gives a constant rate.

    Attributes
    ----------
    base_rate : float
        eta0 > 0.
    num_epochs : int
        Number of epochs (updates) of training, >= 1.
    drop_epochs : tuple of int
        Strictly increasing epochs in 1..num_epochs, e.g. (1250, 1875).
    """

    base_rate: float
    num_epochs: int
    drop_epochs: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        _check_positive_finite("base_rate", self.base_rate)
        if not (_is_int(self.num_epochs) and self.num_epochs >= 1):
            raise ValueError(f"num_epochs must be an integer >= 1, got {self.num_epochs!r}")
        drops = tuple(self.drop_epochs)
        if not all(_is_int(k) and 1 <= k <= self.num_epochs for k in drops):
            raise ValueError(
                f"drop_epochs must be integers in 1..num_epochs={self.num_epochs}, got {drops!r}"
            )
        if any(a >= b for a, b in zip(drops, drops[1:])):
            raise ValueError(f"drop_epochs must be strictly increasing (k1 < k2), got {drops!r}")
        # Normalise to plain Python numbers (numpy scalars compare fine but print noisily).
        object.__setattr__(self, "base_rate", float(self.base_rate))
        object.__setattr__(self, "num_epochs", int(self.num_epochs))
        object.__setattr__(self, "drop_epochs", tuple(int(k) for k in drops))

    def __call__(self, epoch: int) -> float:
        """The learning rate in effect for the update of ``epoch`` (1-based)."""
        if not (_is_int(epoch) and 1 <= epoch <= self.num_epochs):
            raise ValueError(
                f"epoch must be an integer in 1..num_epochs={self.num_epochs}, got {epoch!r}"
            )
        drops_before = sum(1 for k in self.drop_epochs if k < epoch)
        # 10.0 ** -j is the float nearest 0.1, 0.01 (0.1 ** 2 is not). The product
        # can sit one ulp off the decimal value (3e-4 * 0.1 = 2.9999999999999997e-05);
        # compare rates with a relative tolerance, never with ==.
        return self.base_rate * 10.0 ** (-drops_before)


def step_schedule(
    base_rate: float,
    num_epochs: int,
    drop_fractions: tuple[float, ...] = (0.5, 0.75),
) -> StepSchedule:
    """The §0.7 schedule with drop epochs at fixed fractions of training.

    Drop epoch k_j = floor(f_j * num_epochs + 1/2), i.e. f_j * num_epochs
    rounded to the nearest integer with halves rounded **up** (not Python's
    round-half-to-even), so that a quick run keeps its drops at the same
    fractions as the paper run (§0.14). All paper settings give exact integers:
    2500 x (1/2, 3/4) -> (1250, 1875); 4000 x (1/4, 3/4) -> (1000, 3000);
    1600 x (1/2, 7/8) -> (800, 1400); 1600 x (3/4, 7/8) -> (1200, 1400).

    Parameters
    ----------
    base_rate : float
        eta0 > 0.
    num_epochs : int
        Number of epochs of training, >= 1.
    drop_fractions : tuple of float
        Fractions in (0, 1], strictly increasing, whose rounded epochs must be
        distinct and >= 1. ``()`` gives a constant rate.

    Returns
    -------
    StepSchedule
        Callable ``schedule(epoch) -> float`` for epochs 1..num_epochs.

    Raises
    ------
    ValueError
        For a bad rate, epoch count or fraction, or if two drops round to the
        same epoch or a drop rounds to epoch 0.
    """
    if not (_is_int(num_epochs) and num_epochs >= 1):
        raise ValueError(f"num_epochs must be an integer >= 1, got {num_epochs!r}")
    fractions = tuple(drop_fractions)
    for f in fractions:
        if isinstance(f, (bool, np.bool_)) or not isinstance(f, (int, float, np.integer, np.floating)) \
                or not (0.0 < float(f) <= 1.0):
            raise ValueError(f"drop_fractions must be numbers in (0, 1], got {fractions!r}")
    drop_epochs = tuple(math.floor(float(f) * num_epochs + 0.5) for f in fractions)
    if any(k < 1 for k in drop_epochs):
        raise ValueError(
            f"drop_fractions {fractions!r} of num_epochs={num_epochs} give drop epochs "
            f"{drop_epochs}; expected every drop epoch >= 1"
        )
    if any(a >= b for a, b in zip(drop_epochs, drop_epochs[1:])):
        raise ValueError(
            f"drop_fractions {fractions!r} of num_epochs={num_epochs} give drop epochs "
            f"{drop_epochs}; expected strictly increasing integers k1 < k2"
        )
    return StepSchedule(base_rate=base_rate, num_epochs=num_epochs, drop_epochs=drop_epochs)
