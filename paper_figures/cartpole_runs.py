"""The cart-pole training runs behind Figs 10-13 (settings: docs/experiments.md).

Every cart-pole figure reads the same trained models, so they are trained once here,
saved under ``<cache>/cartpole_runs/`` and resumed from there (the cache folder,
outside the source tree: ``paper_figures.common.cache_dir``):

* the five architectures of Table 3 and Fig 10 (``yr``, ``lr``, ``nf``, ``fr``, ``fl``), all seeds
  as one ensemble per architecture (Figs 10, 11, 12, and the Youla band of Fig 13);
* the black-box reconstruction of Fig 13 (``bb_mlp``, ``bb_lstm``), one ensemble of all
  seeds per learning rate of the sweep (Fig 13).

Per seed, the five architectures are created from one training generator in the order
yr, lr, nf, fr, fl, and then trained in that order, continuing the same generator
(docs/experiments.md). Because training draws do not depend on the parameters,
:func:`youla_ref.train.advance_generators` gives each architecture its starting
generator directly, so the runs are independent: they can go in parallel
(``--workers``) and be resumed in any order, with the numbers of the sequential run.
The black-box runs use a fresh generator per seed (our choice: no reference code).

Each run is a :func:`youla_ref.train.train_resumable` file, saved every
``save_every`` epochs: interrupting the command (or ``python -m paper_figures fig10``)
and running it again continues from the last save; finished runs are not redone.

    python -m paper_figures.cartpole_runs                               # every quick run
    python -m paper_figures.cartpole_runs --scale paper --workers 2     # all paper runs
    python -m paper_figures.cartpole_runs --scale paper yr fl           # some runs
"""
from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing
import os
import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from youla_ref import loop as cl
from youla_ref import fast, models, train, tree
from youla_ref.runs import train_resumable
from youla_ref.systems import cartpole as cp

from .common import (SCALES, HelpFormatter, cache_dir, cache_help, check_scale, load_results,
                     running_average, save_results)

MAIN_ARCHITECTURES = ("yr", "lr", "nf", "fr", "fl")    # creation and training order
BLACK_BOX = ("bb_mlp", "bb_lstm")
LABELS = {"yr": "Youla-$\\gamma$REN", "lr": "Youla-$\\gamma$REN (linear)", "nf": "Youla-$\\gamma$REN (no filter)",
          "fr": "Residual-$\\gamma$REN", "fl": "Residual-LSTM", "bb_mlp": "black-box MLP",
          "bb_lstm": "black-box LSTM"}

# learning rate and drop fractions per architecture (docs/experiments.md)
SCHEDULES = {"yr": (1e-3, (0.5, 0.875)), "lr": (1e-3, (0.5, 0.875)), "fr": (1e-3, (0.5, 0.875)),
             "nf": (1e-3, (0.75, 0.875)), "fl": (1e-2, (0.75, 0.875))}
BLACK_BOX_DROPS = (0.75, 0.875)

# docs/experiments.md (paper; ``bb_screen_epochs``: Fig 13's reduced protocol, every
# black-box learning rate trained to that epoch, the best per model on to ``epochs``;
# None: every rate to ``epochs``); the quick scale keeps windows, episodes, the test-set
# construction, the model sizes and the drop fractions, with fewer seeds, epochs,
# masses and learning rates and a one-episode test (docs/reproduction.md). The tests were half
# of the quick runs' time at the paper's 1600 steps.
SETTINGS = {
    "paper": dict(seeds=(0, 1, 2, 5, 6, 7), epochs=1600, batch=64, window=200, episode=800,
                  test_every=5, test_horizon=1600, save_every=25, progress_seconds=60.0,
                  bb_learning_rates=(1e-4, 3e-4, 1e-3, 3e-3, 1e-2), bb_screen_epochs=400,
                  long_episodes=12, sweep_episodes=8, sweep_per_range=50, sweep_batch=50,
                  trajectory_episodes=8),
    "quick": dict(seeds=(0, 2), epochs=16, batch=16, window=200, episode=800,
                  test_every=4, test_horizon=800, save_every=8, progress_seconds=10.0,
                  bb_learning_rates=(1e-3, 1e-2), bb_screen_epochs=None,
                  long_episodes=3, sweep_episodes=2, sweep_per_range=4, sweep_batch=8,
                  trajectory_episodes=2),
}
BEST_SEED = 2          # the authors' "particular policies" (Fig 10b)
TEST_SEED = 1
BEST_OF_LAST = 5       # a black-box run's best seed: the lowest mean of its last 5 tests


def settings(scale: str) -> dict:
    return SETTINGS[check_scale(scale)]


def run_keys(scale: str, black_box: bool = True) -> list[str]:
    """Every run of a scale: the five architectures, then ``bb_*_lr<rate>``."""
    keys = list(MAIN_ARCHITECTURES)
    if black_box:
        keys += [bb_key(a, lr) for a in BLACK_BOX for lr in settings(scale)["bb_learning_rates"]]
    return keys


def bb_key(architecture: str, learning_rate: float) -> str:
    return f"{architecture}_lr{learning_rate:g}"


def parse_key(key: str) -> tuple[str, float, tuple[float, ...]]:
    """key -> (architecture, learning rate, drop fractions)."""
    if key in SCHEDULES:
        return (key,) + SCHEDULES[key]
    arch, _, rate = key.partition("_lr")
    if arch not in BLACK_BOX or not rate:
        raise ValueError(f"unknown cart-pole run {key!r}: expected one of {MAIN_ARCHITECTURES} "
                         f"or bb_mlp_lr<rate> / bb_lstm_lr<rate>")
    return arch, float(rate), BLACK_BOX_DROPS


def config(scale: str, key: str) -> train.TrainConfig:
    s = settings(scale)
    _, rate, drops = parse_key(key)
    return train.TrainConfig(epochs=s["epochs"], batch=s["batch"], window=s["window"],
                             episode=s["episode"], learning_rate=rate, drop_fractions=drops,
                             test_every=s["test_every"])


def task(scale: str) -> cl.Task:
    """The training plant: one evenly spaced mass per batch column."""
    return _task_of(settings(scale))


def test_set(scale: str, horizon: int | None = None) -> train.TestSet:
    """The training-time test set (docs/experiments.md): test seed 1, the batch's masses."""
    return _test_set_of(settings(scale), horizon)


test_set.__test__ = False


def _task_of(s: dict) -> cl.Task:
    return cp.task(cp.masses(s["batch"]))


def _test_set_of(s: dict, horizon: int | None = None) -> train.TestSet:
    data = cp.test_set(TEST_SEED, s["batch"], s["test_horizon"] if horizon is None else horizon)
    return train.TestSet(data.x0, data.W, data.V)


def _test_cost_of(s: dict, policy: cl.Policy, model: Any) -> float:
    """Time-averaged test cost of one model on the training-time test set of settings ``s``."""
    return train.test_cost(_task_of(s), policy, model, _test_set_of(s), None,
                           prepare=fast.prepare_forward)


def initial(scale: str, key: str) -> tuple[cl.Policy, Any, list[np.random.Generator]]:
    """(policy, zero-output theta0, training generators at the start of this run)."""
    arch, _, _ = parse_key(key)
    seeds = settings(scale)["seeds"]
    rngs = [np.random.default_rng(seed) for seed in seeds]
    S = len(seeds)
    if arch in BLACK_BOX:
        policy, theta = cp.architecture(arch, rngs, ensemble=S)
        return policy, theta, rngs
    made = {name: cp.architecture(name, rngs, ensemble=S) for name in MAIN_ARCHITECTURES}
    for earlier in MAIN_ARCHITECTURES[:MAIN_ARCHITECTURES.index(arch)]:
        train.advance_generators(task(scale), config(scale, earlier), rngs)
    policy, theta = made[arch]
    return policy, theta, rngs


def run_path(scale: str, key: str, cache: Path | str | None = None) -> Path:
    """The resumable run file ``<cache>/cartpole_runs/<scale>_<key>.npz`` (cache: :func:`cache_dir`)."""
    return cache_dir(cache) / "cartpole_runs" / f"{scale}_{key}.npz"


def trained(scale: str, key: str, cache: Path | str | None = None,
            progress=print, until: int | None = None) -> tuple[cl.Policy, train.TrainState]:
    """Train (or resume, or just load) one run; returns (policy, final TrainState).

    A paper-scale run that trained in this call writes its summary
    (:func:`write_run_summary`) at once, so that work done at different times and on
    different machines composes through the committed summaries."""
    s = settings(scale)
    policy, theta0, rngs = initial(scale, key)
    arch = parse_key(key)[0]
    path = run_path(scale, key, cache)
    epoch_before = _saved_epoch(path)
    state = train_resumable(
        path, task(scale), policy, theta0, rngs, config(scale, key),
        test_set(scale), save_every=s["save_every"], until=until, progress=progress,
        every=s["progress_seconds"], **fast.TRAINING,
        label=f"[cartpole {key}] ", nonfinite="skip" if arch in BLACK_BOX else "raise")
    if scale == "paper" and _saved_epoch(path) > epoch_before:
        write_run_summary(scale, key, cache, run=(policy, state))
    return policy, state


def _saved_epoch(path: Path) -> int:
    """The epoch a run file has reached (0 when there is none)."""
    if not path.exists():
        return 0
    with np.load(path, allow_pickle=False) as z:
        return int(z["epoch"])


def rolled_out_index(scale: str, key: str, state: train.TrainState) -> int:
    """Where in the ensemble (an index into the scale's seeds) the model the figures roll
    out of a run sits: seed 2 for the five architectures (the authors' "particular
    policies"), the best run (:func:`best_run`) for a black-box run (Fig 13's highlighted
    run, whose rollouts Fig 10b shows)."""
    if parse_key(key)[0] in BLACK_BOX:
        return best_run(np.array(state.test_cost))[0]
    return list(settings(scale)["seeds"]).index(BEST_SEED)


def rolled_out_model(scale: str, key: str, state: train.TrainState) -> Any:
    """The parameters of that model (:func:`rolled_out_index`), taken from the ensemble."""
    return train.select_seed(state.theta, rolled_out_index(scale, key, state))


def best_run(curves: np.ndarray, last: int = BEST_OF_LAST) -> tuple[int, float]:
    """(seed index, score) of the lowest mean of the last ``last`` tests (our choice, for
    the black-box runs); non-finite tests count as +inf. ``curves`` is (n_tests, seeds)."""
    curves = np.asarray(curves, dtype=np.float64)
    tail = np.where(np.isfinite(curves[-last:]), curves[-last:], np.inf)
    score = tail.mean(axis=0)
    s = int(np.argmin(score))
    return s, float(score[s])


def screening_choice(states: dict, screen: int | None) -> float:
    """The learning rate whose best seed has the lowest :func:`best_run` score over the
    tests up to epoch ``screen`` (all tests when None). ``states``: {rate: TrainState}."""
    scores = {}
    for rate, state in states.items():
        epochs, cost = np.array(state.test_epochs), np.array(state.test_cost)
        upto = cost if screen is None else cost[epochs <= screen]
        scores[rate] = best_run(upto)[1]
    return min(scores, key=scores.get)


def black_box_sweep(scale: str, cache: Path | str | None = None, architectures=BLACK_BOX,
                    progress=print) -> tuple[dict, dict]:
    """Fig 13's sweep, trained (or read) by the scale's protocol (``bb_screen_epochs``):
    every learning rate to the screening epoch, then the best rate per model
    (:func:`screening_choice`) on to the full run; without a screening epoch every rate
    runs in full. Returns ({key: TrainState}, {architecture: chosen rate})."""
    s = settings(scale)
    screen = s["bb_screen_epochs"]
    states, chosen = {}, {}
    for arch in architectures:
        by_rate = {lr: trained(scale, bb_key(arch, lr), cache, progress, until=screen)[1]
                   for lr in s["bb_learning_rates"]}
        rate = chosen[arch] = screening_choice(by_rate, screen)
        if screen is not None:                                     # on to the full run
            by_rate[rate] = trained(scale, bb_key(arch, rate), cache, progress)[1]
        states.update({bb_key(arch, lr): state for lr, state in by_rate.items()})
    return states, chosen


# ---------------------------------------------------------------------------------
# Evaluations shared by Figs 10-13
# ---------------------------------------------------------------------------------

SWEEP_CONTROLLERS = ("base", "lti_lqg_nominal", "yr", "lr", "nf", "fr", "fl", "tv_lqg",
                     "lti_lqg_known")                     # the 9 swept (Fig 10c plots 6)


def best_controller(scale: str, key: str, cache: Path | str | None = None,
                    progress=print) -> tuple[cl.Policy, Any]:
    """(policy, prepared model) of the model the figures roll out of a trained run
    (:func:`rolled_out_index`; training it first if needed)."""
    policy, state = trained(scale, key, cache, progress)
    return policy, fast.prepare_forward(rolled_out_model(scale, key, state))[0]


def test_curves(scale: str, keys, cache: Path | str | None = None, progress=print) -> dict:
    """{key: test costs (n_tests, seeds)} and the shared test epochs."""
    out = {}
    for key in keys:
        _, state = trained(scale, key, cache, progress)
        out[key] = np.array(state.test_cost)
        out["test_epochs"] = np.array(state.test_epochs)
    return out


def rollout_costs(policy: cl.Policy, model: Any, data: cp.TestSet) -> np.ndarray:
    """Stage costs g (T, B) of a prepared learned controller on ``data`` (true masses)."""
    task = cp.task(data.m_p)
    state0 = cl.initial_state(task, policy, model, data.x0)
    return cl.simulate(task, policy, model, state0, data.W, data.V, prepared=True).g


def reference_costs(kind: str, data: cp.TestSet) -> np.ndarray:
    """Stage costs g (T, B) of a reference controller (``cartpole.REFERENCES``) on ``data``."""
    return cp.reference_rollout(kind, data.m_p, data.x0, data.W, data.V, keep="cost").g


def test_references(scale: str) -> dict:
    """J_base and J_opt (TV-LQG, known mass) on the training-time test set."""
    s = settings(scale)
    data = cp.test_set(TEST_SEED, s["batch"], s["test_horizon"])
    return {"J_base": reference_costs("base", data).mean(),
            "J_opt": reference_costs("tv_lqg", data).mean()}


def long_rollouts(scale: str, keys, cache: Path | str | None = None, progress=print) -> dict:
    """Running time-averages of the batch-mean cost over ``long_episodes`` episodes
    (Figs 10b, 12b): seed-2 models of ``keys``, then "base" and "tv_lqg"."""
    s = settings(scale)
    data = cp.test_set(TEST_SEED, s["batch"], s["long_episodes"] * s["episode"])
    out = {}
    for key in keys:
        out[key] = running_average(rollout_costs(*best_controller(scale, key, cache, progress),
                                                 data).mean(axis=-1))
    for kind in ("base", "tv_lqg"):
        out[kind] = running_average(reference_costs(kind, data).mean(axis=-1))
    return out


def mass_sweep(scale: str, controllers=SWEEP_CONTROLLERS, cache: Path | str | None = None,
               progress=print, chunk: int = 400, block_columns: int = 1500) -> dict:
    """Time-averaged batch-mean cost per mass of the Fig 10c sweep.

    Every mass gets ``sweep_batch`` columns with the same ICs and noise (the same for
    every controller). The masses enter only through each column's A(m_p), so they are
    batched: blocks of about ``block_columns`` columns (whole masses) run as one
    rollout each, and time runs in chunks of ``chunk`` steps so that only one chunk of
    tiled noise is in memory. (One batch of all 7500 columns gives the same numbers but
    is memory-bound: measured here 0.95 s per step against 24 ms per 1500-column block.)

    Each controller's sweep is saved in ``<cache>/cartpole_runs/<scale>_sweep_<name>.npz``
    with a fingerprint of the sweep settings and, for a learned controller, of its run
    file (:func:`evaluation_cache`), so an interrupted sweep resumes controller by
    controller and a retrained model is swept again.

    Returns {"m_p": (M,), controller: (M,)}.
    """
    s = settings(scale)
    masses = cp.sweep_masses(s["sweep_per_range"])
    nb, horizon = s["sweep_batch"], s["sweep_episodes"] * s["episode"]
    data = cp.sweep_set(nb, horizon, TEST_SEED)
    per_block = max(1, block_columns // nb)
    blocks = [masses[i:i + per_block] for i in range(0, masses.size, per_block)]
    out = {"m_p": masses}
    for name in controllers:
        learned = None if name in cp.REFERENCES else best_controller(scale, name, cache, progress)
        fingerprint = dict(evaluation="mass_sweep", controller=name, masses=masses.tolist(),
                           samples=nb, horizon=horizon, test_seed=TEST_SEED,
                           block_columns=per_block * nb, chunk=chunk,
                           run=None if learned is None else run_digest(scale, name, cache))

        def sweep(name=name, learned=learned) -> np.ndarray:
            t_start, costs = time.perf_counter(), []
            for j, block in enumerate(blocks):
                costs.append(_sweep_block(name, learned, block, data, horizon, chunk))
                elapsed = time.perf_counter() - t_start
                if progress is not None and j + 1 < len(blocks):
                    progress(f"[cartpole sweep] {name}: block {j + 1}/{len(blocks)} in "
                             f"{elapsed:.0f} s, ETA {elapsed / (j + 1) * (len(blocks) - j - 1):.0f} s")
            if progress is not None:
                progress(f"[cartpole sweep] {name}: {masses.size} masses x {nb} samples x "
                         f"{horizon} steps in {time.perf_counter() - t_start:.0f} s")
            return np.concatenate(costs)

        out[name] = evaluation_cache(cache_dir(cache) / "cartpole_runs" / f"{scale}_sweep_{name}.npz",
                                     fingerprint, sweep, progress)
    return out


def run_digest(scale: str, key: str, cache: Path | str | None = None) -> str:
    """SHA-256 of a run's saved file: identifies the trained parameters it holds."""
    return hashlib.sha256(run_path(scale, key, cache).read_bytes()).hexdigest()


def evaluation_cache(path: Path, fingerprint: dict, compute: Callable[[], np.ndarray],
                     progress=print) -> np.ndarray:
    """``compute()``, or its saved value if ``path`` holds one with the same fingerprint.

    ``fingerprint`` is a JSON-serialisable dict of everything the value depends on; a
    file with a different fingerprint is recomputed and overwritten (written atomically).
    """
    wanted = json.dumps(fingerprint, sort_keys=True)
    if path.exists():
        with np.load(path, allow_pickle=False) as saved:
            if str(saved["fingerprint"]) == wanted:
                if progress is not None:
                    progress(f"[cartpole] loaded {path}")
                return saved["value"]
    value = np.asarray(compute())
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npz")
    np.savez(tmp, value=value, fingerprint=np.array(wanted))
    tmp.replace(path)
    return value


def _sweep_block(name: str, learned, block: np.ndarray, data: cp.TestSet, horizon: int,
                 chunk: int) -> np.ndarray:
    """Time-averaged batch-mean cost (len(block),) of one controller on a block of masses."""
    nb = data.x0.shape[-1]
    m_cols = np.repeat(block, nb)                                # column = mass * nb + sample
    x0 = np.tile(data.x0, (1, block.size))

    def noise(t0: int, t_end: int):
        t1 = min(t_end, t0 + chunk)
        return (np.tile(data.W[t0:t1], (1, 1, block.size)),
                np.tile(data.V[t0:t1], (1, 1, block.size)))

    if learned is None:                                          # a reference controller
        total, state, t0 = np.zeros(m_cols.size), None, 0
        design = cp.reference_design(name, m_cols, gain_horizon=horizon)   # gains once
        while t0 < horizon:
            W, V = noise(t0, horizon)
            r = cp.reference_rollout(name, m_cols, x0 if state is None else None, W, V,
                                     keep="cost", state0=state, t0=t0,
                                     gain_horizon=horizon, design=design)
            total += r.g.sum(axis=0)
            state, t0 = r.state_T, t0 + len(W)
    else:
        policy, model = learned
        task = cp.task(m_cols)
        state0 = cl.initial_state(task, policy, model, x0)
        total, _ = cl.cost_sums(task, policy, model, state0, noise, horizon, prepared=True)
    return total.reshape(block.size, nb).mean(axis=1) / horizon


def trajectories(scale: str, keys, cache: Path | str | None = None, progress=print) -> dict:
    """Fig 11 rollouts: x_c and u (T, 3) for the seed-2 models and the base."""
    s = settings(scale)
    controllers = {key: best_controller(scale, key, cache, progress) for key in keys}
    controllers["base"] = (cl.Policy("youla"), models.zero_map(cp.ny, cp.nu))
    return trajectories_of(controllers, s["trajectory_episodes"] * s["episode"])


def trajectories_of(controllers: dict, horizon: int) -> dict:
    """x_c and u (horizon, 3) of each {name: (policy, prepared model)} from x0 = x0_max
    at the three masses of Fig 11 (``cartpole.FIG11_MASSES``), with one noise draw."""
    data = cp.trajectory_set(cp.FIG11_MASSES, horizon, TEST_SEED)
    out = {"m_p": data.m_p}
    task = cp.task(data.m_p)
    for key, (policy, model) in controllers.items():
        state0 = cl.initial_state(task, policy, model, data.x0)
        traj = cl.simulate(task, policy, model, state0, data.W, data.V, prepared=True)
        out[f"xc_{key}"], out[f"u_{key}"] = traj.x[:-1, 0, :], traj.u[:, 0, :]
    return out


def summary(scale: str, keys=None, cache: Path | str | None = None) -> list[dict]:
    """Per saved run: epochs done, final and last-5-mean test cost per seed, and the
    spikes before and after the first learning-rate drop: the (test, seed) entries above
    J_base, the largest entry, and the largest rise between consecutive tests of a seed
    (a rise counts where its later test is), and the number of (epoch, seed) updates
    skipped as non-finite (black-box runs, Fig 13). Read from the run files only; missing
    runs are left out. J_base is the base controller on the same test set."""
    J_base = test_references(scale)["J_base"]
    rows = []
    for key in run_keys(scale) if keys is None else keys:
        path = run_path(scale, key, cache)
        if not path.exists():
            continue
        with np.load(path, allow_pickle=False) as z:
            epochs, cost = z["test_epochs"], z["test_cost"]          # (n,), (n, seeds)
            done, skipped = int(z["epoch"]), len(z["skipped"])
        drop = int(round(parse_key(key)[2][0] * settings(scale)["epochs"]))
        finite = np.where(np.isfinite(cost), cost, np.inf)
        rise = finite[1:] / finite[:-1]
        row = dict(key=key, epochs=done, final=cost[-1], last5=cost[-5:].mean(axis=0),
                   J_base=J_base, skipped=skipped)
        for part, sel in (("before_drop", epochs <= drop), ("after_drop", epochs > drop)):
            c, r = finite[sel], rise[sel[1:]]
            row[part] = dict(tests=c.size, above_base=int((c > J_base).sum()),
                             max=float(c.max()) if c.size else np.nan,
                             max_rise=float(r.max()) if r.size else np.nan)
        rows.append(row)
    return rows


REFERENCE_RUNS = Path(__file__).resolve().parent / "reference" / "runs"


def code_version() -> str:
    """The git commit of this checkout (with "+dirty" for local changes), or the package
    version outside a git checkout."""
    import subprocess
    import youla_ref
    root = Path(__file__).resolve().parents[1]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=root, capture_output=True, text=True, check=True).stdout
        return head + ("+dirty" if dirty.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return f"youla-ref {youla_ref.__version__}"


# the runs whose model a figure rolls out when finished: the seed-2 models of the five
# architectures (Figs 10b/c, 11 and 12b) and the best black-box LSTM (Fig 10b)
ROLLED_OUT = MAIN_ARCHITECTURES + ("bb_lstm",)


def write_run_summary(scale: str, key: str, cache: Path | str | None = None,
                      dest: Path | str | None = None, trained_with: str | None = None,
                      run: tuple[cl.Policy, train.TrainState] | None = None) -> Path:
    """A small summary of one saved run, to commit: ``<dest>/<scale>_<key>.npz`` (default
    :data:`REFERENCE_RUNS`, ``paper_figures/reference/runs/``).

    Arrays: ``test_epochs``; ``test_cost`` (n_tests, seeds) and ``train_loss`` (epochs,
    seeds), the curves, in single precision where their values fit (black-box runs reach
    1e128: :func:`single_if_it_fits`); ``final_test_cost`` (seeds,), the last test,
    in double precision; ``skipped`` (n, 2), the (epoch, seed) updates skipped as
    non-finite. For a finished run the figures roll out (:data:`ROLLED_OUT`) also that
    model (:func:`model_record`). ``config``: the run's settings, its key, scale, seeds,
    epochs done, the scale's settings and the code version that trained it (``trained_with``, default this
    checkout's, :func:`code_version`). The run file itself stays in the cache.
    (About 46 kB for a 1600-epoch run, 380 kB more with a model.) ``run``: the (policy,
    state) of the saved run when the caller has it (:func:`trained`), else it is loaded."""
    path = run_path(scale, key, cache)
    if not path.exists():
        raise FileNotFoundError(f"no saved run {path}: train it first "
                                f"(python -m paper_figures.cartpole_runs --scale {scale} {key})")
    with np.load(path, allow_pickle=False) as z:
        done = int(z["epoch"])
        out = {"test_epochs": z["test_epochs"].astype(np.int32),
               "test_cost": single_if_it_fits(z["test_cost"]),
               "train_loss": single_if_it_fits(z["train_loss"]),
               "final_test_cost": z["test_cost"][-1],
               "skipped": z["skipped"].astype(np.int32).reshape(-1, 2),
               "config": dict(key=key, scale=scale, seeds=list(settings(scale)["seeds"]),
                              epochs_done=done, train=json.loads(str(z["config"])),
                              settings=settings(scale),
                              code_version=trained_with or code_version())}
    if parse_key(key)[0] in ROLLED_OUT and done == settings(scale)["epochs"]:
        policy, state = run or trained(scale, key, cache, progress=None)
        out.update(model_record(scale, key, policy, state))
    return save_results(Path(REFERENCE_RUNS if dest is None else dest) / f"{scale}_{key}.npz",
                        out, compressed=True)


def single_if_it_fits(a: np.ndarray) -> np.ndarray:
    """``a`` in single precision when every finite value lies within its range, else as is."""
    a = np.asarray(a)
    finite = np.abs(a[np.isfinite(a)])
    fits = finite.size == 0 or finite.max() < np.finfo(np.float32).max
    return a.astype(np.float32) if fits else a


def single_curves(results: dict) -> dict:
    """A copy of a figure's results with its test-cost curves (``test_*``, not
    ``test_epochs``) in single precision where they fit (:func:`single_if_it_fits`)."""
    return {k: single_if_it_fits(v) if k.startswith("test_") and k != "test_epochs" else v
            for k, v in results.items()}


def read_run_summary(scale: str, key: str, source: Path | str | None = None) -> dict:
    """A committed run summary (:func:`write_run_summary`; ``source`` default
    :data:`REFERENCE_RUNS`) as a dict of arrays and ``config``."""
    return load_results(Path(REFERENCE_RUNS if source is None else source) / f"{scale}_{key}.npz",
                        remedy=f"train the run (python -m paper_figures.cartpole_runs "
                               f"--scale {scale} {key})")


def model_record(scale: str, key: str, policy: cl.Policy, state: train.TrainState) -> dict:
    """The model the figures roll out of a finished run (:func:`rolled_out_index`), as
    the summary keeps it.

    ``model_seed``: its seed id. ``model_theta``: its direct parameters
    (:func:`youla_ref.tree.flatten` order) rounded to single precision, half the size. A
    rounded direct parameter is still a direct parameter, so the rounded model keeps the
    certificate of its class (contracting, γ-Lipschitz). ``model_test_cost``: the
    time-averaged test cost of the rounded model, which :func:`reproduce_seed`
    recomputes; ``model_test_cost_trained``: that of the trained model (the two differ
    at single-precision rounding)."""
    index = rolled_out_index(scale, key, state)
    model = train.select_seed(state.theta, index)
    flat = tree.flatten(model).astype(np.float32)
    s = settings(scale)
    return {"model_seed": np.array(s["seeds"][index]),
            "model_theta": flat,
            "model_test_cost": _test_cost_of(s, policy, tree.unflatten(model, flat)),
            "model_test_cost_trained": _test_cost_of(s, policy, model)}


def summary_model(summary: dict) -> tuple[cl.Policy, Any]:
    """(policy, parameters) of the model a run summary stores (:func:`model_record`)."""
    if "model_theta" not in summary:
        raise ValueError(f"the summary of {summary['config']['key']!r} stores no model: only a "
                         f"finished run of {ROLLED_OUT} does")
    policy, like = cp.architecture(parse_key(summary["config"]["key"])[0],
                                   np.random.default_rng(0))             # the tree's shape
    return policy, tree.unflatten(like, summary["model_theta"])


def reproduce_seed(summary: dict) -> list[tuple]:
    """``[(label, recomputed, stored)]``: the test cost of the model a run summary
    stores, recomputed from its parameters on the test set of its settings."""
    cfg = summary["config"]
    J = _test_cost_of(cfg["settings"], *summary_model(summary))
    return [(f"{cfg['key']} seed {int(summary['model_seed'])}, test cost", np.atleast_1d(J),
             np.atleast_1d(summary["model_test_cost"]))]


def print_summary(rows: list[dict], print_line=print) -> None:
    """The :func:`summary` rows as a Markdown table."""
    print_line("| run | epochs | final test per seed | mean of last 5 | (test, seed) entries > base "
               "(before / after drop) | max test (before / after) | max rise (before / after) "
               "| skipped updates |")
    print_line("|---|---|---|---|---|---|---|---|")
    for r in rows:
        b, a = r["before_drop"], r["after_drop"]
        print_line(f"| {r['key']} | {r['epochs']} | {', '.join(f'{v:.4g}' for v in r['final'])} "
                   f"| {np.mean(r['last5']):.4g} | {b['above_base']}/{b['tests']} / "
                   f"{a['above_base']}/{a['tests']} | {b['max']:.4g} / {a['max']:.4g} "
                   f"| {b['max_rise']:.3g} / {a['max_rise']:.3g} | {r['skipped']} |")
    if rows:
        print_line(f"(J_base = {rows[0]['J_base']:.4g} on the same test set)")


def episode_costs(scale: str, key: str, m_p: float | None = None,
                  cache: Path | str | None = None) -> np.ndarray:
    """Mean stage cost per episode (seeds, episodes) of every seed's model of a run.

    Without ``m_p``: the Fig 10b long rollout (test seed 1, the batch's masses,
    ``long_episodes`` episodes). With ``m_p``: the mass-sweep samples (``sweep_batch``
    ICs and noise, ``sweep_episodes`` episodes) at that one pole mass. A cost that grows
    from episode to episode beyond the training horizon (1 episode) shows instability
    the training never saw.
    """
    s = settings(scale)
    if m_p is None:
        n_ep = s["long_episodes"]
        data = cp.test_set(TEST_SEED, s["batch"], n_ep * s["episode"])
    else:
        n_ep = s["sweep_episodes"]
        data = cp.sweep_set(s["sweep_batch"], n_ep * s["episode"], TEST_SEED)
        data = data._replace(m_p=np.full(s["sweep_batch"], float(m_p)))
    policy, state = trained(scale, key, cache, None)
    out = []
    for i in range(len(s["seeds"])):
        model = fast.prepare_forward(train.select_seed(state.theta, i))[0]
        g = rollout_costs(policy, model, data).mean(axis=-1)            # (T,)
        out.append(g.reshape(n_ep, s["episode"]).mean(axis=1))
    return np.array(out)


def _train_one(args: tuple) -> tuple[str, float]:
    scale, key, cache, until = args
    t0 = time.perf_counter()
    trained(scale, key, cache, progress=lambda line: print(line, flush=True), until=until)
    return key, time.perf_counter() - t0


def train_all(scale: str, keys: list[str] | None = None, cache: Path | str | None = None,
              workers: int = 1, until: int | None = None) -> dict[str, float]:
    """Train every run in ``keys`` (default all), ``workers`` runs at a time.

    Returns the wall seconds spent on each run in this call (0 for finished ones).
    """
    keys = run_keys(scale) if keys is None else list(keys)
    for key in keys:
        parse_key(key)                                   # fail early on a bad name
    jobs = [(scale, key, str(cache_dir(cache)), until) for key in keys]
    if workers <= 1:
        return dict(map(_train_one, jobs))
    with multiprocessing.get_context("fork").Pool(workers) as pool:
        return dict(pool.imap_unordered(_train_one, jobs))


def command_line() -> argparse.ArgumentParser:
    """The parser of ``python -m paper_figures.cartpole_runs``."""
    parser = argparse.ArgumentParser(
        prog="python -m paper_figures.cartpole_runs", description=__doc__.splitlines()[0],
        formatter_class=HelpFormatter,
        epilog="Warning: --scale paper trains as in the paper; on a 2-core machine the five "
               "architectures take about 8 h, the black-box sweep about 15 h more (Fig 13's reduced "
               "protocol, two runs at a time). --scale quick "
               "(the default) trains every run in a few minutes.")
    parser.add_argument("keys", nargs="*", default=[],
                        help="runs, e.g. yr fl bb_lstm_lr0.001 (none given: every run of the scale)")
    parser.add_argument("--scale", choices=SCALES, default="quick",
                        help="'quick' for a small run of every architecture; 'paper' for the "
                             "paper's settings (hours: see below)")
    parser.add_argument("--workers", type=int, default=1,
                        help="runs trained at the same time, one process each")
    parser.add_argument("--no-black-box", action="store_true",
                        help="only the five main architectures (yr, lr, nf, fr, fl)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder for the resumable run files " + cache_help())
    parser.add_argument("--write-summaries", action="store_true",
                        help="write paper_figures/reference/runs/<scale>_<key>.npz for every "
                             "saved run among the keys (none given: all); train nothing")
    parser.add_argument("--summary", action="store_true",
                        help="print the saved runs' test costs and spikes; train nothing")
    parser.add_argument("--episodes", action="store_true",
                        help="print each seed's mean cost per episode of a long rollout "
                             "(trains the runs first if needed)")
    parser.add_argument("--until", type=int, default=None,
                        help="stop every run after this epoch (resumable to the full run later)")
    parser.add_argument("--mass", type=float, default=None,
                        help="with --episodes: the sweep samples at this pole mass (kg)")
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = command_line()
    args = parser.parse_args(argv)
    fast.configure()
    if args.mass is not None and not args.episodes:
        parser.error("--mass needs --episodes")
    if args.write_summaries:
        for key in args.keys or run_keys(args.scale):
            if run_path(args.scale, key, args.cache).exists():
                print(write_run_summary(args.scale, key, args.cache))
        return
    if args.summary:
        print_summary(summary(args.scale, args.keys or None, args.cache))
        return
    if args.episodes:
        for key in args.keys or list(MAIN_ARCHITECTURES):
            costs = episode_costs(args.scale, key, args.mass, args.cache)
            for seed, row in zip(settings(args.scale)["seeds"], costs):
                print(f"{key} seed {seed}: " + " ".join(f"{c:.4g}" for c in row), flush=True)
        return
    keys = args.keys or run_keys(args.scale, black_box=not args.no_black_box)
    t0 = time.perf_counter()
    for key, seconds in train_all(args.scale, keys, args.cache, args.workers, args.until).items():
        print(f"[cartpole] {key}: {seconds / 60:.1f} min")
    print(f"[cartpole] all done in {(time.perf_counter() - t0) / 60:.1f} min")


if __name__ == "__main__":
    main()
