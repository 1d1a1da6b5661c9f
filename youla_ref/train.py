"""Analytic policy gradient training, one loop for every example and architecture.

The training protocol of the paper's examples (docs/experiments.md: episodes, windows, the
last-window flag, clipping, learning-rate drops, tests during training). One epoch is one
gradient update from one batched window::

    if the epoch starts an episode:   x0 ~ task.sample_x0(rng_s); controller states = 0
    W, V ~ task.sample_noise(rng_s, batch, window)          (fresh noise every window)
    [test before the update at epochs k with k % test_every == 0, and once before training]
    loss, grad, state_T = loop.loss_and_grad(...)    (BPTT through the window)
    grad <- ClipNorm(1) per array and per seed;  theta <- Adam(theta, grad, lr(k))
    carry state_T into the next window (detached), unless the episode ended

Seeds train together as an ensemble: every array of ``theta`` has a leading axis of
length S, each seed has its own training generator (used first for its model
initialisation by the caller, then for every draw here), and clipping is per seed, so
an ensemble of S equals S separate runs.

Training is deterministic for given generators and resumable: :class:`TrainState`
holds everything (parameters, Adam moments, generator states, carried loop state,
histories, checkpoints); :mod:`youla_ref.runs` saves it, resumes it and reports progress.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from . import loop, models, optim, tree

__all__ = ["TrainConfig", "TestSet", "TrainState", "TrainingError", "train", "test_cost",
           "stack_draws", "select_seed", "generators", "advance_generators"]


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (docs/experiments.md has each example's).

    epochs : number of updates; batch : batch size B; window : T_w steps per update;
    episode : T_ep steps (a multiple of window; = window for no truncation);
    learning_rate : the base rate lr0 (the paper's "learning rate"), dropped x0.1 and x0.01
    after the epochs at drop_fractions; clip : per-array gradient-norm bound;
    test_every : test period in epochs; checkpoints : epochs after whose update the
    parameters are stored; last_window_bug : reproduce the authors' loss / T_ep in an
    episode's last window. Run files store these fields (:mod:`youla_ref.runs`).
    """

    epochs: int
    batch: int
    window: int
    episode: int
    learning_rate: float
    drop_fractions: tuple[float, ...] = (0.5, 0.75)
    clip: float = 1.0
    test_every: int = 1
    checkpoints: tuple[int, ...] = ()
    last_window_bug: bool = False

    def __post_init__(self):
        for name in ("epochs", "batch", "window", "episode", "test_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.episode % self.window:
            raise ValueError(f"episode ({self.episode}) must be a multiple of window "
                             f"({self.window})")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        try:
            optim.step_schedule(self.learning_rate, self.epochs, self.drop_fractions)  # validates
        except ValueError as err:
            remedy = _drop_remedy(self.drop_fractions, self.epochs)
            if not remedy:
                raise ValueError(f"TrainConfig: {err}") from None
            raise ValueError(f"TrainConfig: epochs={self.epochs} cannot hold drop_fractions="
                             f"{tuple(self.drop_fractions)!r}: {remedy}") from None
        if any(not (1 <= k <= self.epochs) for k in self.checkpoints):
            raise ValueError(f"checkpoints must lie in 1..{self.epochs}, got {self.checkpoints}")

    @property
    def windows_per_episode(self) -> int:
        return self.episode // self.window


def _check_test_set(test: Any) -> None:
    """x0 (nx, B), W (T, nw, B), V (T, ny, B): float ndarrays with one T >= 1 and one B,
    all finite; ValueError naming the array (TypeError for a non-array)."""
    for name, ndim, shape in (("x0", 2, "(nx, B)"), ("W", 3, "(T, nw, B)"), ("V", 3, "(T, ny, B)")):
        a = getattr(test, name)
        if not isinstance(a, np.ndarray) or not np.issubdtype(a.dtype, np.number):
            raise TypeError(f"TestSet.{name} must be a numeric ndarray of shape {shape}, got "
                            f"{type(a).__name__}")
        if a.ndim != ndim:
            raise ValueError(f"TestSet.{name} must have shape {shape}, got {a.shape}")
    x0, W, V = test.x0, test.W, test.V
    B = x0.shape[-1]
    if W.shape[-1] != B or V.shape[-1] != B or W.shape[0] != V.shape[0] or W.shape[0] < 1:
        raise ValueError(f"TestSet: x0 (nx, B), W (T, nw, B) and V (T, ny, B) need one batch B "
                         f"and one horizon T >= 1, got x0 {x0.shape}, W {W.shape}, V {V.shape}")
    for name in ("x0", "W", "V"):
        loop.check_finite(f"TestSet.{name}", getattr(test, name), "the test cost would be NaN")


@dataclass(frozen=True)
class TestSet:
    """A fixed test set: x0 (nx, B), W (T, nw, B), V (T, ny, B), shared by all seeds.

    Checked on construction (and again by :func:`train`): ndarrays of these shapes with
    one T and one B, every entry finite (ValueError naming the array).
    """

    x0: np.ndarray
    W: np.ndarray
    V: np.ndarray

    __test__ = False  # not a pytest test class, despite the name

    def __post_init__(self):
        _check_test_set(self)


@dataclass
class TrainState:
    """Everything needed to continue a run exactly (:func:`youla_ref.runs.save_state`)."""

    theta: Any
    adam: optim.AdamState
    rng_states: list
    loop_state: Any            # loop.LoopState or None (episode start)
    epoch: int                 # epochs completed
    train_loss: list = field(default_factory=list)     # per epoch: (S,) losses
    test_epochs: list = field(default_factory=list)    # epochs tested (0: before training)
    test_cost: list = field(default_factory=list)      # per test: (S,) costs
    checkpoints: dict = field(default_factory=dict)    # epoch -> theta
    skipped: list = field(default_factory=list)        # (epoch, seed index) updates skipped


class TrainingError(RuntimeError):
    """Non-finite loss or gradient. ``state`` is the last good TrainState (nothing lost)."""

    def __init__(self, message: str, state: TrainState):
        super().__init__(message)
        self.state = state


def stack_draws(draws: Sequence[np.ndarray], ensemble: int | None, axis: int) -> np.ndarray:
    """Per-seed draws -> one array with the ensemble axis inserted at ``axis``."""
    if ensemble is None:
        return draws[0]
    return np.stack(draws, axis=axis)


def test_cost(task, policy, theta, test: TestSet, ensemble: int | None,
              prepare: Callable = models.prepare) -> np.ndarray:
    """Time-averaged batch-mean test cost per seed (docs/experiments.md): (S,) or ()."""
    m, _ = prepare(theta)
    lead = () if ensemble is None else (ensemble,)
    x0 = np.broadcast_to(test.x0, lead + test.x0.shape)
    W, V = (np.broadcast_to(A[:, None] if lead else A, (A.shape[0],) + lead + A.shape[1:])
            for A in (test.W, test.V))
    state0 = loop.initial_state(task, policy, m, x0)
    traj = loop.simulate(task, policy, m, state0, W, V, prepared=True)
    return traj.g.mean(axis=(0, -1))


def train(task: loop.Task, policy: loop.Policy, theta0: Any,
          rngs: Sequence[np.random.Generator] | np.random.Generator, config: TrainConfig,
          test: TestSet | None = None, *, state: TrainState | None = None,
          until: int | None = None, loss_and_grad: Callable = loop.loss_and_grad,
          prepare: Callable = models.prepare,
          nonfinite: str = "raise", label: str = "",
          callback: Callable[[TrainState], None] | None = None) -> TrainState:
    """Train ``theta0`` (optionally an ensemble of S models) and return the final state.

    Parameters
    ----------
    rngs : one Generator per seed (a single Generator for a non-ensemble model)
    test : fixed test set, evaluated every ``config.test_every`` epochs
    state : resume from this TrainState (``theta0`` and ``rngs`` are then ignored)
    until : stop after this epoch (default ``config.epochs``), e.g. to test resuming
    loss_and_grad : :func:`youla_ref.loop.loss_and_grad` (the reference) or a function
        with its signature, e.g. :func:`youla_ref.fast.loss_and_grad` (faster, the same
        numbers to rounding)
    prepare : parameters -> evaluable model for the tests, :func:`youla_ref.models.prepare`
        or :func:`youla_ref.fast.prepare_forward` (``**fast.TRAINING`` passes both fast ones)
    nonfinite : ``"raise"`` (default) or ``"skip"`` (the black-box runs): a seed whose
        loss or gradient is not finite keeps its parameters and Adam moments for that
        epoch, and (epoch, seed index) is appended to ``state.skipped``. The Adam step
        counter is shared and still advances, so a skipped seed's later bias corrections
        differ slightly from a separate run's.
    label : prefix of the error messages (e.g. the run's name)
    callback : called with the new TrainState after every epoch (e.g. a
        :class:`youla_ref.runs.Progress`)

    Raises
    ------
    TrainingError : non-finite loss or gradient (``nonfinite="raise"``), naming the epoch
        and seed; its ``state`` attribute is the last good state.
    """
    if nonfinite not in ("raise", "skip"):
        raise ValueError(f"nonfinite must be 'raise' or 'skip', got {nonfinite!r}")
    if test is not None:
        _check_test_set(test)
    if state is None:
        S = models.ensemble_size(theta0)
        rng_list = [rngs] if isinstance(rngs, np.random.Generator) else list(rngs)
        if len(rng_list) != (1 if S is None else S):
            raise ValueError(f"need {1 if S is None else S} generator(s), got {len(rng_list)}")
        state = TrainState(theta=tree.copy(theta0), adam=optim.adam_init(theta0),
                           rng_states=[r.bit_generator.state for r in rng_list],
                           loop_state=None, epoch=0)
    S = models.ensemble_size(state.theta)
    lead_axes = 0 if S is None else 1
    rng_list = generators(state.rng_states)
    schedule = optim.step_schedule(config.learning_rate, config.epochs, config.drop_fractions)
    last_epoch = config.epochs if until is None else min(until, config.epochs)
    if test is not None and state.epoch == 0 and not state.test_epochs:
        state.test_epochs.append(0)
        state.test_cost.append(test_cost(task, policy, state.theta, test, S, prepare))
    for k in range(state.epoch + 1, last_epoch + 1):
        window_index = (k - 1) % config.windows_per_episode      # 0 = episode start
        loop_state = state.loop_state
        if window_index == 0:
            x0 = stack_draws([task.sample_x0(r, config.batch) for r in rng_list], S, axis=0)
            m0, _ = models.prepare(state.theta)
            loop_state = loop.initial_state(task, policy, m0, x0)
        draws = [task.sample_noise(r, config.batch, config.window) for r in rng_list]
        W = stack_draws([d[0] for d in draws], S, axis=1)
        V = stack_draws([d[1] for d in draws], S, axis=1)
        if test is not None and k % config.test_every == 0:
            state.test_epochs.append(k)
            state.test_cost.append(test_cost(task, policy, state.theta, test, S, prepare))
        last_window = window_index == config.windows_per_episode - 1
        divisor = config.episode if (config.last_window_bug and last_window) else None
        # A seed whose carried state is no longer finite (its policy diverged earlier in
        # the episode) is skipped like a non-finite loss until its episode ends: its
        # columns enter the window as zeros (loss_and_grad refuses non-finite states)
        # and leave it non-finite again.
        lost = np.zeros(0, dtype=int) if loop_state is None else \
            np.flatnonzero(~_finite_per_seed(loop_state, S))
        if lost.size and (nonfinite == "raise" or S is None):
            raise TrainingError(f"{label}non-finite carried state at epoch {k}, "
                                f"seed index {int(lost[0])}", state)
        if lost.size:
            loop_state = tree.tree_map(lambda a: _set_rows(a, lost, 0.0), loop_state)
        loss, grad, state_T = loss_and_grad(task, policy, state.theta, loop_state, W, V,
                                            loss_divisor=divisor)
        if lost.size:
            loss = np.array(loss, dtype=np.float64)
            loss[lost] = np.nan
            state_T = tree.tree_map(lambda a: _set_rows(a, lost, np.nan), state_T)
        bad = np.flatnonzero(~(np.isfinite(np.atleast_1d(loss)) & _finite_per_seed(grad, S)))
        if bad.size and (nonfinite == "raise" or S is None):
            raise TrainingError(f"{label}non-finite loss or gradient at epoch {k}, "
                                f"seed index {int(bad[0])}", state)
        if bad.size:        # skip: zero the bad seeds' gradients, restore them after Adam
            grad = tree.tree_map(lambda g: _set_rows(g, bad, 0.0), grad)
        try:
            grad = optim.clip_per_array(grad, config.clip, ensemble_axes=lead_axes)
        except FloatingPointError as err:
            raise TrainingError(f"{label}epoch {k}: {err}", state) from None
        theta, adam = optim.adam_update(state.theta, grad, state.adam, schedule(k))
        if bad.size:        # the skipped seeds keep their parameters and moments
            keep = lambda new, old: tree.tree_map(          # noqa: E731
                lambda n, o: _restore_rows(n, o, bad), new, old)
            theta = keep(theta, state.theta)
            adam = optim.AdamState(m=keep(adam.m, state.adam.m), v=keep(adam.v, state.adam.v),
                                   tau=adam.tau)
        state = dataclasses.replace(
            state, theta=theta, adam=adam, epoch=k,
            loop_state=None if last_window else state_T,
            rng_states=[r.bit_generator.state for r in rng_list],
            train_loss=state.train_loss + [np.array(loss)],
            skipped=state.skipped + [(k, int(b)) for b in bad])
        if k in config.checkpoints:
            state.checkpoints[k] = tree.copy(theta)
        if callback is not None:
            callback(state)
    return state


def _finite_per_seed(t: Any, S: int | None) -> np.ndarray:
    """(S,) booleans (one without an ensemble): every entry of the seed's leaves is finite."""
    ok = np.ones(1 if S is None else S, dtype=bool)
    for _, a in tree.leaves(t):
        fin = np.isfinite(a)
        ok &= fin.reshape(fin.shape[0], -1).all(axis=1) if S is not None else fin.all()
    return ok


def _set_rows(a: np.ndarray, rows: np.ndarray, value: float) -> np.ndarray:
    """A copy of ``a`` with the seeds ``rows`` (axis 0) set to ``value`` (NaN: as float64)."""
    out = np.array(a, dtype=np.float64 if np.isnan(value) else None)
    out[rows] = value
    return out


def _restore_rows(new: np.ndarray, old: np.ndarray, rows: np.ndarray) -> np.ndarray:
    out = np.array(new)
    out[rows] = old[rows]
    return out


def advance_generators(task: loop.Task, config: TrainConfig,
                       rngs: Sequence[np.random.Generator], epochs: int | None = None) -> None:
    """Consume, in place, exactly the draws :func:`train` makes from ``rngs`` in
    ``epochs`` epochs (default ``config.epochs``), without simulating anything.

    Training draws depend only on the config, never on the parameters: x0 at every
    episode start, then the window's noise. So when several architectures share one
    continuing training generator per seed (the cart-pole runs), the generator a
    later architecture starts from is known in advance, and the architectures can be
    trained independently (in parallel, or resumed in any order) with the same result.
    """
    epochs = config.epochs if epochs is None else epochs
    for k in range(1, epochs + 1):
        for r in rngs:
            if (k - 1) % config.windows_per_episode == 0:
                task.sample_x0(r, config.batch)
            task.sample_noise(r, config.batch, config.window)


def generators(states: Sequence[dict]) -> list[np.random.Generator]:
    """PCG64 Generators continuing from saved ``bit_generator.state`` dicts (e.g. a
    TrainState's ``rng_states``), so a second run can continue the training generators."""
    out = [np.random.Generator(np.random.PCG64()) for _ in states]
    for g, st in zip(out, states):
        g.bit_generator.state = st
    return out


def select_seed(theta: Any, s: int) -> Any:
    """Model ``s`` of an ensemble as a single model (the leading axis removed)."""
    S = models.ensemble_size(theta)
    if S is None or not (0 <= s < S):
        raise ValueError(f"seed index must lie in 0..{(S or 1) - 1} of an ensemble, got {s}")
    one = tree.tree_map(lambda a: np.array(a[s]), theta)
    cfg = getattr(one, "config", None)
    if cfg is not None and hasattr(cfg, "ensemble"):
        one = dataclasses.replace(one, config=dataclasses.replace(cfg, ensemble=None))
    return one


# ---------------------------------------------------------------------------------
# Why a TrainConfig's learning-rate drops do not fit its epochs, and what would
# ---------------------------------------------------------------------------------

def _holds(fractions: tuple, epochs: int) -> bool:
    """True if ``optim.step_schedule`` accepts these drop fractions at ``epochs``."""
    try:
        optim.step_schedule(1.0, epochs, fractions)
    except ValueError:
        return False
    return True


def _drop_remedy(fractions: Any, epochs: int) -> str:
    """Why ``optim.step_schedule`` refuses the drop fractions at ``epochs`` and what works
    instead; "" when it is not about the drop epochs (e.g. fractions outside (0, 1]).

    The drop epochs are optim.step_schedule's k_j = floor(f_j epochs + 1/2); two drops on
    one epoch, or a drop on epoch 0 (before the first update), are refused there.
    """
    try:
        f = [float(x) for x in fractions]
    except (TypeError, ValueError):
        return ""
    if not f or not all(0.0 < x <= 1.0 for x in f):
        return ""
    if any(a >= b for a, b in zip(f, f[1:])):
        return (f"the fractions are not strictly increasing, so no epochs can hold them "
                f"(drop epochs k1 < k2 < ...). Use strictly increasing fractions, e.g. "
                f"drop_fractions={tuple(sorted(set(f)))!r}, or drop_fractions=() for a "
                f"constant rate.")
    drops = [int(np.floor(x * epochs + 0.5)) for x in f]
    where = f"(k_j = floor(f_j epochs + 1/2) gives drop epochs {tuple(drops)})"
    if drops[0] < 1:
        why = f"drop 1 would fall on epoch 0, before the first update {where}"
    else:
        j = next(i for i in range(len(drops) - 1) if drops[i] >= drops[i + 1])
        why = (f"drops {j + 1} and {j + 2} would fall on the same epoch {drops[j]} {where}; "
               f"each drop needs its own epoch")
    # k_{j+1} > k_j once (f_{j+1} - f_j) epochs >= 1, and k_1 >= 1 once f_1 epochs >= 1/2
    gap = min([b - a for a, b in zip(f, f[1:])] + [1.0])
    every = max(int(np.ceil(1.0 / gap)), int(np.ceil(0.5 / f[0])), 1)
    while not all(_holds(fractions, n) for n in range(every, every + 3)):
        every += 1                                        # rounding of the bound (not seen)
    text = f"{why}. Use epochs >= {every} (every such count holds these fractions"
    nxt = next(n for n in range(epochs + 1, every + 1) if _holds(fractions, n))
    text += ")" if nxt == every else f"; the next count that does is epochs={nxt})"
    n = len(f)
    if n > epochs:
        return text + (f"; epochs={epochs} has room for at most {epochs} drop(s), or use "
                       f"drop_fractions=() for a constant rate.")
    ks: list[int] = []                 # the drop epochs, collisions pushed later
    for k in drops:
        ks.append(max(k, ks[-1] + 1 if ks else 1))
    if ks[-1] > epochs:
        ks = list(range(epochs - n + 1, epochs + 1))
    if _holds(tuple(k / epochs for k in ks), epochs):
        text += (f", or fractions with distinct drop epochs at epochs={epochs}: "
                 f"drop_fractions=({', '.join(f'{k}/{epochs}' for k in ks)}"
                 f"{',' if n == 1 else ''}) (drop epochs {tuple(ks)})")
    return text + ", or drop_fractions=() for a constant rate."
