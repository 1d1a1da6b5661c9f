"""Analytic policy gradient training (experiments.md Secs. 0.4-0.11), one loop for all.

One epoch is one gradient update from one batched window (Sec. 0.4)::

    if the epoch starts an episode:   x0 ~ task.sample_x0(rng_s); controller states = 0
    W, V ~ task.sample_noise(rng_s, batch, window)          (fresh noise every window)
    [test before the update at epochs k with k % test_every == 0, and once before training]
    loss, grad, state_T = closed_loop.loss_and_grad(...)    (BPTT through the window)
    grad <- ClipNorm(1) per array and per seed;  theta <- Adam(theta, grad, lr(k))
    carry state_T into the next window (detached), unless the episode ended

Seeds train together as an ensemble: every array of ``theta`` has a leading axis of
length S, each seed has its own training generator (used first for its model
initialisation by the caller, then for every draw here), and clipping is per seed, so
an ensemble of S equals S separate runs.

Training is deterministic for given generators and resumable: :class:`TrainState`
holds everything (parameters, Adam moments, generator states, carried loop state,
histories, checkpoints); :func:`save_state` / :func:`load_state` write it to ``.npz``.
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from . import closed_loop, models, optim, tree

__all__ = ["TrainConfig", "TestSet", "TrainState", "TrainingError", "train", "test_cost",
           "save_state", "load_state", "stack_draws", "select_seed", "generators",
           "advance_generators", "train_resumable"]


@dataclass(frozen=True)
class TrainConfig:
    """Settings of one training run (experiments.md Secs. 2.6, 3.6, 5.3).

    epochs : number of updates; batch : batch size B; window : T_w steps per update;
    episode : T_ep steps (a multiple of window; = window for no truncation);
    learning_rate : eta_0, dropped x0.1 and x0.01 after the epochs at drop_fractions;
    clip : per-array gradient-norm bound; test_every : test period in epochs;
    checkpoints : epochs after whose update the parameters are stored;
    last_window_bug : reproduce the authors' loss / T_ep in an episode's last window.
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
    progress_seconds: float = 5.0

    def __post_init__(self):
        for name in ("epochs", "batch", "window", "episode", "test_every"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {v!r}")
        if self.episode % self.window:
            raise ValueError(f"episode ({self.episode}) must be a multiple of window ({self.window})")
        if not (np.isfinite(self.learning_rate) and self.learning_rate > 0):
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        optim.step_schedule(self.learning_rate, self.epochs, self.drop_fractions)  # validates
        if any(not (1 <= k <= self.epochs) for k in self.checkpoints):
            raise ValueError(f"checkpoints must lie in 1..{self.epochs}, got {self.checkpoints}")

    @property
    def windows_per_episode(self) -> int:
        return self.episode // self.window


@dataclass(frozen=True)
class TestSet:
    """A fixed test set: x0 (nx, B), W (T, nw, B), V (T, ny, B), shared by all seeds."""

    x0: np.ndarray
    W: np.ndarray
    V: np.ndarray


@dataclass
class TrainState:
    """Everything needed to continue a run exactly (see :func:`save_state`)."""

    theta: Any
    adam: optim.AdamState
    rng_states: list
    loop_state: Any            # closed_loop.LoopState or None (episode start)
    epoch: int                 # epochs completed
    train_loss: list = field(default_factory=list)     # per epoch: (S,) losses
    test_epochs: list = field(default_factory=list)    # epochs at which tests ran (0 = before training)
    test_cost: list = field(default_factory=list)      # per test: (S,) costs
    checkpoints: dict = field(default_factory=dict)    # epoch -> theta
    skipped: list = field(default_factory=list)        # (epoch, seed index) updates skipped


class TrainingError(RuntimeError):
    """Non-finite loss or gradient. ``state`` is the last good TrainState (nothing lost)."""

    def __init__(self, message: str, state: TrainState):
        super().__init__(message)
        self.state = state


def _n_seeds(theta: Any) -> int | None:
    """Ensemble size S of a parameter tree (None for a single model)."""
    return models.ensemble_size(theta)


def stack_draws(draws: Sequence[np.ndarray], ensemble: int | None, axis: int) -> np.ndarray:
    """Per-seed draws -> one array with the ensemble axis inserted at ``axis``."""
    if ensemble is None:
        return draws[0]
    return np.stack(draws, axis=axis)


def test_cost(task, policy, theta, test: TestSet, ensemble: int | None) -> np.ndarray:
    """Time-averaged batch-mean test cost per seed (experiments.md Sec. 0.11): (S,) or ()."""
    m, _ = models.prepare(theta)
    lead = () if ensemble is None else (ensemble,)
    x0 = np.broadcast_to(test.x0, lead + test.x0.shape)
    W = np.broadcast_to(test.W[:, None] if lead else test.W, (test.W.shape[0],) + lead + test.W.shape[1:])
    V = np.broadcast_to(test.V[:, None] if lead else test.V, (test.V.shape[0],) + lead + test.V.shape[1:])
    state0 = closed_loop.initial_state(task, policy, m, x0)
    traj = closed_loop.simulate(task, policy, m, state0, W, V, prepared=True)
    return traj.g.mean(axis=(0, -1))


def _format_seconds(s: float) -> str:
    s = max(0.0, s)
    return f"{s / 60:.1f} min" if s >= 120 else f"{s:.0f} s"


def train(task: closed_loop.Task, policy: closed_loop.Policy, theta0: Any,
          rngs: Sequence[np.random.Generator] | np.random.Generator, config: TrainConfig,
          test: TestSet | None = None, *, state: TrainState | None = None,
          until: int | None = None, progress: Callable[[str], None] | None = print,
          label: str = "", nonfinite: str = "raise",
          clock: tuple[float, int] | None = None) -> TrainState:
    """Train ``theta0`` (optionally an ensemble of S models) and return the final state.

    Parameters
    ----------
    rngs : one Generator per seed (a single Generator for a non-ensemble model)
    test : fixed test set, evaluated every ``config.test_every`` epochs
    state : resume from this TrainState (``theta0`` and ``rngs`` are then ignored)
    until : stop after this epoch (default ``config.epochs``), e.g. to test resuming
    progress : callable for progress lines (None = silent), at most every few seconds
    nonfinite : ``"raise"`` (default) or ``"skip"``. With "skip" (experiments.md Sec. 7,
        the black-box runs), a seed whose loss or gradient is not finite keeps its
        parameters and Adam moments unchanged for that epoch; the pair (epoch, seed
        index) is appended to ``state.skipped``. The Adam step counter is shared by
        the ensemble and still advances, so a skipped seed's later bias corrections
        differ slightly from a separate run's.
    clock : (``time.perf_counter()`` value, epoch) from which the progress lines'
        elapsed time and ETA are measured (default: the start of this call);
        :func:`train_resumable` passes its own start so they span its save chunks.

    Raises
    ------
    TrainingError : non-finite loss or gradient (with ``nonfinite="raise"``), naming
        the epoch and seed; its ``state`` attribute is the last good state.
    """
    if nonfinite not in ("raise", "skip"):
        raise ValueError(f"nonfinite must be 'raise' or 'skip', got {nonfinite!r}")
    if state is None:
        S = _n_seeds(theta0)
        rng_list = [rngs] if isinstance(rngs, np.random.Generator) else list(rngs)
        if len(rng_list) != (1 if S is None else S):
            raise ValueError(f"need {1 if S is None else S} generator(s), got {len(rng_list)}")
        state = TrainState(theta=tree.copy(theta0), adam=optim.adam_init(theta0),
                           rng_states=[r.bit_generator.state for r in rng_list],
                           loop_state=None, epoch=0)
    S = _n_seeds(state.theta)
    lead_axes = 0 if S is None else 1
    rng_list = generators(state.rng_states)
    schedule = optim.step_schedule(config.learning_rate, config.epochs, config.drop_fractions)
    last_epoch = config.epochs if until is None else min(until, config.epochs)
    t_start, start_epoch = (time.perf_counter(), state.epoch) if clock is None else clock
    t_last = time.perf_counter() - config.progress_seconds   # print the first line at once
    if test is not None and state.epoch == 0 and not state.test_epochs:
        state.test_epochs.append(0)
        state.test_cost.append(test_cost(task, policy, state.theta, test, S))
    for k in range(state.epoch + 1, last_epoch + 1):
        window_index = (k - 1) % config.windows_per_episode      # 0 = episode start
        loop_state = state.loop_state
        if window_index == 0:
            x0 = stack_draws([task.sample_x0(r, config.batch) for r in rng_list], S, axis=0)
            m0, _ = models.prepare(state.theta)
            loop_state = closed_loop.initial_state(task, policy, m0, x0)
        draws = [task.sample_noise(r, config.batch, config.window) for r in rng_list]
        W = stack_draws([d[0] for d in draws], S, axis=1)
        V = stack_draws([d[1] for d in draws], S, axis=1)
        if test is not None and k % config.test_every == 0:
            state.test_epochs.append(k)
            state.test_cost.append(test_cost(task, policy, state.theta, test, S))
        last_window = window_index == config.windows_per_episode - 1
        divisor = config.episode if (config.last_window_bug and last_window) else None
        loss, grad, state_T = closed_loop.loss_and_grad(task, policy, state.theta, loop_state,
                                                        W, V, loss_divisor=divisor)
        bad = _bad_seeds(loss, grad, S)
        if bad.size and (nonfinite == "raise" or S is None):
            raise TrainingError(f"{label}non-finite loss or gradient at epoch {k}, "
                                f"seed index {int(bad[0])}", state)
        if bad.size:        # skip: zero the bad seeds' gradients, restore them after Adam
            grad = tree.tree_map(lambda g: _zero_rows(g, bad), grad)
        try:
            grad = optim.clip_per_array(grad, config.clip, ensemble_axes=lead_axes)
        except FloatingPointError as err:
            raise TrainingError(f"{label}epoch {k}: {err}", state) from None
        theta, adam = optim.adam_update(state.theta, grad, state.adam, schedule(k))
        if bad.size:
            theta = tree.tree_map(lambda new, old: _restore_rows(new, old, bad), theta, state.theta)
            adam = optim.AdamState(
                m=tree.tree_map(lambda new, old: _restore_rows(new, old, bad), adam.m, state.adam.m),
                v=tree.tree_map(lambda new, old: _restore_rows(new, old, bad), adam.v, state.adam.v),
                tau=adam.tau)
        state = dataclasses.replace(
            state, theta=theta, adam=adam, epoch=k,
            loop_state=None if last_window else state_T,
            rng_states=[r.bit_generator.state for r in rng_list],
            train_loss=state.train_loss + [np.array(loss)],
            skipped=state.skipped + [(k, int(b)) for b in bad])
        if k in config.checkpoints:
            state.checkpoints[k] = tree.copy(theta)
        now = time.perf_counter()
        if progress is not None and (now - t_last >= config.progress_seconds or k == last_epoch):
            t_last = now
            done = k - start_epoch
            eta = (now - t_start) / done * (config.epochs - k)     # to the end of the run
            tested = f"  last test {np.mean(state.test_cost[-1]):.4g}" if state.test_cost else ""
            progress(f"{label}epoch {k}/{config.epochs}  train loss {np.mean(loss):.4g}"
                     f"{tested}  elapsed {_format_seconds(now - t_start)}  "
                     f"ETA {_format_seconds(eta)}")
    return state


def _bad_seeds(loss: np.ndarray, grad: Any, S: int | None) -> np.ndarray:
    """Indices of the seeds with a non-finite loss or gradient ([0] without ensemble)."""
    loss = np.asarray(loss)
    ok = np.isfinite(loss) if S is not None else np.array([np.isfinite(loss)])
    for _, a in tree.leaves(grad):
        fin = np.isfinite(a)
        ok = ok & (fin.reshape(fin.shape[0], -1).all(axis=1) if S is not None else fin.all())
    return np.flatnonzero(~np.atleast_1d(ok))


def _zero_rows(a: np.ndarray, rows: np.ndarray) -> np.ndarray:
    out = np.array(a)
    out[rows] = 0.0
    return out


def _restore_rows(new: np.ndarray, old: np.ndarray, rows: np.ndarray) -> np.ndarray:
    out = np.array(new)
    out[rows] = old[rows]
    return out


def advance_generators(task: closed_loop.Task, config: TrainConfig,
                       rngs: Sequence[np.random.Generator], epochs: int | None = None) -> None:
    """Consume, in place, exactly the draws :func:`train` makes from ``rngs`` in
    ``epochs`` epochs (default ``config.epochs``), without simulating anything.

    Training draws depend only on the config, never on the parameters: x0 at every
    episode start, then the window's noise. So when several architectures share one
    continuing training generator per seed (experiments.md Sec. 5.3), the generator a
    later architecture starts from is known in advance, and the architectures can be
    trained independently (in parallel, or resumed in any order) with the same result.
    """
    epochs = config.epochs if epochs is None else epochs
    for k in range(1, epochs + 1):
        for r in rngs:
            if (k - 1) % config.windows_per_episode == 0:
                task.sample_x0(r, config.batch)
            task.sample_noise(r, config.batch, config.window)


def train_resumable(path: str | Path, task: closed_loop.Task, policy: closed_loop.Policy,
                    theta0: Any, rngs: Sequence[np.random.Generator] | np.random.Generator,
                    config: TrainConfig, test: TestSet | None = None, *,
                    save_every: int = 50, progress: Callable[[str], None] | None = print,
                    label: str = "", nonfinite: str = "raise") -> TrainState:
    """:func:`train`, saved to ``path`` every ``save_every`` epochs and resumed from it.

    If ``path`` exists it must hold a run of the same ``config`` (else ValueError: delete
    it to start again); training continues from its last saved epoch, so an interrupted
    run loses at most ``save_every`` epochs, and a finished one returns at once. The
    result is bitwise the same as one uninterrupted :func:`train` call.
    """
    path = Path(path)
    if save_every < 1:
        raise ValueError(f"save_every must be >= 1, got {save_every}")
    wanted = json.loads(json.dumps(dataclasses.asdict(config)))
    state = _load_run(path, theta0, wanted)
    if state is not None and state.epoch >= config.epochs:
        return state                                       # finished: nothing to lock
    with _run_lock(path):
        state = _load_run(path, theta0, wanted)            # again, now that it is ours
        if progress is not None and state is not None and state.epoch < config.epochs:
            progress(f"{label}resuming from epoch {state.epoch} ({path})")
        clock = (time.perf_counter(), 0 if state is None else state.epoch)
        while state is None or state.epoch < config.epochs:
            done = 0 if state is None else state.epoch
            state = train(task, policy, theta0, rngs, config, test, state=state,
                          until=min(config.epochs, done + save_every), progress=progress,
                          label=label, nonfinite=nonfinite, clock=clock)
            save_state(path, state, config)
    return state


def _load_run(path: Path, theta0: Any, wanted: dict) -> TrainState | None:
    """The TrainState saved at ``path`` (None if absent); ValueError for another config."""
    if not path.exists():
        return None
    with np.load(path, allow_pickle=False) as z:
        saved = json.loads(str(z["config"]))
    if saved != wanted:
        raise ValueError(f"{path} holds a run with a different configuration "
                         f"({saved} != {wanted}); delete it to start again")
    return load_state(path, theta0)


@contextlib.contextmanager
def _run_lock(path: Path):
    """Hold ``<path>.lock`` (our pid) while training the run saved at ``path``.

    A second process training the same run would waste the machine and race on the
    file, so it gets RuntimeError naming the owner. A lock left by a process that no
    longer exists is taken over.
    """
    lock = path.with_name(path.name + ".lock")
    path.parent.mkdir(parents=True, exist_ok=True)
    while True:
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            break
        except FileExistsError:
            try:
                owner = int(lock.read_text().strip() or -1)
            except (FileNotFoundError, ValueError):
                owner = -1
            if owner > 0 and _process_exists(owner):
                raise RuntimeError(f"{path} is being trained by process {owner} "
                                   f"(lock file {lock}); wait for it to finish or stop it"
                                   ) from None
            lock.unlink(missing_ok=True)                   # stale: its owner is gone
    with os.fdopen(fd, "w") as f:
        f.write(str(os.getpid()))
    try:
        yield
    finally:
        lock.unlink(missing_ok=True)


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


# ---------------------------------------------------------------------------------
# Saving and resuming
# ---------------------------------------------------------------------------------

def save_state(path: str | Path, state: TrainState, config: TrainConfig | None = None,
               extra: dict | None = None) -> Path:
    """Write a TrainState to ``path`` (.npz). Parameter trees are stored flat; load with
    the same parameter template."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "theta": tree.flatten(state.theta),
        "adam_m": tree.flatten(state.adam.m), "adam_v": tree.flatten(state.adam.v),
        "adam_tau": np.array(state.adam.tau),
        "epoch": np.array(state.epoch),
        "rng_states": np.array(json.dumps(state.rng_states, default=int)),
        "train_loss": np.array(state.train_loss, dtype=np.float64),
        "test_epochs": np.array(state.test_epochs, dtype=np.int64),
        "test_cost": np.array(state.test_cost, dtype=np.float64),
        "checkpoint_epochs": np.array(sorted(state.checkpoints), dtype=np.int64),
        "skipped": np.array(state.skipped, dtype=np.int64).reshape(-1, 2),
        "config": np.array(json.dumps(dataclasses.asdict(config) if config else {})),
    }
    for k in sorted(state.checkpoints):
        arrays[f"checkpoint_{k}"] = tree.flatten(state.checkpoints[k])
    if state.loop_state is not None:
        for f in dataclasses.fields(state.loop_state):
            arrays[f"loop_{f.name}"] = getattr(state.loop_state, f.name)
    for key, value in (extra or {}).items():
        arrays[f"extra_{key}"] = np.asarray(value)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)   # atomic: an interrupted save never leaves a broken file
    return path


def load_state(path: str | Path, theta_template: Any) -> TrainState:
    """Read a TrainState written by :func:`save_state`."""
    with np.load(Path(path), allow_pickle=False) as z:
        theta = tree.unflatten(theta_template, z["theta"])
        adam = optim.AdamState(m=tree.unflatten(theta_template, z["adam_m"]),
                               v=tree.unflatten(theta_template, z["adam_v"]),
                               tau=int(z["adam_tau"]))
        loop = None
        if "loop_x" in z:
            loop = closed_loop.LoopState(**{f.name: np.array(z[f"loop_{f.name}"])
                                            for f in dataclasses.fields(closed_loop.LoopState)})
        checkpoints = {int(k): tree.unflatten(theta_template, z[f"checkpoint_{k}"])
                       for k in z["checkpoint_epochs"]}
        return TrainState(theta=theta, adam=adam,
                          rng_states=json.loads(str(z["rng_states"])), loop_state=loop,
                          epoch=int(z["epoch"]), train_loss=list(z["train_loss"]),
                          test_epochs=[int(e) for e in z["test_epochs"]],
                          test_cost=list(z["test_cost"]), checkpoints=checkpoints,
                          skipped=[(int(e), int(b)) for e, b in z["skipped"]]
                          if "skipped" in z else [])


def generators(states: Sequence[dict]) -> list[np.random.Generator]:
    """PCG64 Generators continuing from saved ``bit_generator.state`` dicts (e.g. a
    TrainState's ``rng_states``), so a second run can continue the training generators."""
    out = []
    for st in states:
        g = np.random.Generator(np.random.PCG64())
        g.bit_generator.state = st
        out.append(g)
    return out


def select_seed(theta: Any, s: int) -> Any:
    """Model ``s`` of an ensemble as a single model (the leading axis removed)."""
    S = _n_seeds(theta)
    if S is None or not (0 <= s < S):
        raise ValueError(f"seed index must lie in 0..{(S or 1) - 1} of an ensemble, got {s}")
    one = tree.tree_map(lambda a: np.array(a[s]), theta)
    cfg = getattr(one, "config", None)
    if cfg is not None and hasattr(cfg, "ensemble"):
        one = dataclasses.replace(one, config=dataclasses.replace(cfg, ensemble=None))
    return one
