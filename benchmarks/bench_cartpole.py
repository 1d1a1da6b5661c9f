"""Speed of every cart-pole architecture's training window and test, and the projected
wall time of the paper-scale cart-pole runs (Figs 10-13).

Run ``python benchmarks/bench_cartpole.py`` (``--quick`` for a smoke run, ``--json
PATH`` to save the numbers, ``--architectures yr fl`` for some, ``--reference`` to time
the reference window beside the training path's). ``bench_rollout.py`` projects the
cart-pole runs with the Youla-gammaREN window as a proxy for all five; this times each
architecture of docs/experiments.md (Table 3, Figs 10 and 13) itself, at the paper's
sizes and with the paper's ensemble of S = 6 seeds, through the code the runs use
(``paper_figures.cartpole_runs``):

* **window** = ``fast.loss_and_grad`` (the training path, :mod:`youla_ref.fast`) on one
  200-step window, batch 64 (one training epoch's gradient, without Adam): for the
  LSTM and MLP policies (``fl``, ``bb_lstm``, ``bb_mlp``) the window buffers of
  :mod:`youla_ref.fast.recurrent`; for the REN policies the reference
  ``loop.loss_and_grad`` with the in-place equilibrium loops (the fused LTI loop does
  not apply to the cart-pole's per-sample plants);
* **reference** (``--reference``) = ``loop.loss_and_grad`` with ``fast.prepare``, what
  ``fast.loss_and_grad`` ran for the LSTM and MLP policies before their fast path;
* **floor** (LSTM and MLP policies) = the matrix products and ``tanh`` evaluations one
  window needs and nothing else, same shapes, same process (:func:`floor`): per step
  the forward products (LSTM: A h, B r, C h+; MLP: W1 z, W2 h1, W3 h2), their
  transposes on the cotangents (A^T z_bar, ...), and ``tanh`` over the four gates and
  the cell (the sigmoids are tanh: sigmoid(z) = (1 + tanh(z / 2)) / 2); per window the
  parameter products, each one product of inner size T x batch (A_bar = Z_bar H^T,
  ...), as :func:`youla_ref.lstm.params_vjp` forms them. Operands are preallocated
  and contiguous, results written in place; window / floor says how much of a
  window is anything else;
* **test** = ``train.test_cost`` (the forward rollout of the training-time test) over
  ``test_steps`` steps, scaled linearly to the 1600-step test (its cost per step does
  not depend on the horizon).

Window, reference and floor are timed interleaved (one of each per round, ``repeats``
rounds), so that a change in the load of a shared machine falls on all three alike;
the report gives their medians and minima, the ratios of the minima and the median of
each round's own ratio.

Projected wall time of one run (one architecture, or one black-box learning rate, all
seeds in one ensemble)::

    epochs x window + (epochs / test_every + 1) x test       (1600 epochs, test every 5)

with the median window (and, with ``--reference``, once more with the reference's).
Figs 10-12 need the five runs yr, lr, nf, fr, fl (nf and fr cost what yr costs); Fig 13
needs 5 learning rates x 2 black-box models = 10 runs. Not included: Adam, drawing the
noise, saving checkpoints, the figures' own rollouts and the mass sweep. Runs share
nothing, so two processes could run two at a time, but on this 2-core machine two
memory-hungry runs slow each other down (measured: together they did about 85% of the
work of one run alone; see the README).

``main`` first calls :func:`youla_ref.fast.configure` (one BLAS thread, glibc malloc
tuning), as the figure command does, and the report says what it did.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))   # bench_ren sits beside us
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench_ren import (blas_report, format_machine, machine_report,  # noqa: E402
                       time_call, time_interleaved)

from paper_figures import cartpole_runs as runs  # noqa: E402
from youla_ref import loop as cl  # noqa: E402
from youla_ref import fast, lstm, mlp, models, train  # noqa: E402
from youla_ref.arrays import T  # noqa: E402
from youla_ref.systems import cartpole as cp  # noqa: E402

ARCHITECTURES = ("yr", "lr", "nf", "fr", "fl", "bb_mlp", "bb_lstm")
PAPER = dict(seeds=6, batch=64, window=200, test_horizon=1600, epochs=1600, test_every=5)
QUICK = dict(seeds=2, batch=4, window=10, test_horizon=20, epochs=1600, test_every=5)


def floor(theta, batch: int, horizon: int, rng: np.random.Generator):
    """A call doing the matrix products and ``tanh`` evaluations of one training window
    of an LSTM or MLP model ``theta`` (module docstring), or None for other models.

    Each product is ``np.matmul`` of preallocated random operands into a preallocated
    result, shaped as the window's own: (*lead, rows, inner) @ (*lead, inner, batch) per
    step, (*lead, rows, T batch) @ (*lead, T batch, cols) per window.
    """
    lead = getattr(theta, "lead", ())

    def signal(rows, cols=batch):
        return rng.standard_normal(lead + (rows, cols))

    if isinstance(theta, lstm.LSTM):
        n, nu, ny = theta.nh, theta.nu, theta.ny
        weights, widths = (theta.A, theta.B, theta.C), (n, nu, n)       # A h, B r, C h+
        params = [(4 * n, n), (4 * n, nu), (ny, n)]                     # A_bar, B_bar, C_bar
        tanh = [signal(4 * n), signal(n)]                               # the gates, tanh(c+)
    elif isinstance(theta, mlp.MLP):
        (n1, n2), nz = theta.widths, theta.W1.shape[-1]
        weights, widths = (theta.W1, theta.W2, theta.W3), (nz, n1, n2)
        params = [(n1, nz), (n2, n1), (theta.ny, n2)]
        tanh = []                                                       # relu: none
    else:
        return None
    step = [(M, signal(k)) for M, k in zip(weights, widths)]            # forward
    step += [(T(M), signal(M.shape[-2])) for M in weights]              # backward
    step = [(M, x, np.empty(M.shape[:-1] + x.shape[-1:])) for M, x in step]
    window = [(signal(r, horizon * batch), T(signal(c, horizon * batch)),
               np.empty(lead + (r, c))) for r, c in params]
    tanh = [(x, np.empty_like(x)) for x in tanh]

    def run():
        for _ in range(horizon):
            for M, x, out in step:
                np.matmul(M, x, out=out)
            for x, out in tanh:
                np.tanh(x, out=out)
        for a, b, out in window:
            np.matmul(a, b, out=out)

    return run


def bench_architecture(name: str, s: dict, repeats: int, min_sample: float,
                       test_steps: int, reference: bool = False) -> dict:
    rngs = [np.random.default_rng(seed) for seed in range(s["seeds"])]
    S, B = s["seeds"], s["batch"]
    policy, theta = cp.architecture(name, rngs, ensemble=S)
    task = cp.task(cp.masses(B))
    x0 = np.stack([cp.sample_episode_x0(r, B) for r in rngs])
    draws = [cp.sample_window_noise(r, B, s["window"]) for r in rngs]
    W = np.stack([d.W for d in draws], axis=1)                      # (T, S, 4, B)
    V = np.stack([d.V for d in draws], axis=1)
    state0 = cl.initial_state(task, policy, models.prepare(theta)[0], x0)
    calls = {"window": lambda: fast.loss_and_grad(task, policy, theta, state0, W, V)}
    if reference:
        calls["reference"] = lambda: cl.loss_and_grad(task, policy, theta, state0, W, V,
                                                      prepare=fast.prepare)
    floor_call = floor(theta, B, s["window"], np.random.default_rng(0))
    if floor_call is not None:
        calls["floor"] = floor_call
    timed = time_interleaved(calls, repeats)
    data = cp.test_set(1, B, test_steps)
    test = train.TestSet(data.x0, data.W, data.V)
    fwd = time_call(lambda: train.test_cost(task, policy, theta, test, S), repeats,
                    min_sample, warmup=1)
    test_seconds = fwd["median"] * s["test_horizon"] / test_steps
    n_tests = s["epochs"] // s["test_every"] + 1

    def run_hours(window_seconds):
        return (s["epochs"] * window_seconds + n_tests * test_seconds) / 3600

    out = dict(window_seconds=timed["window"]["median"], window_min=timed["window"]["min"],
               test_seconds=test_seconds, run_hours=run_hours(timed["window"]["median"]))
    for what in ("reference", "floor"):
        if what in timed:
            out[f"{what}_seconds"] = timed[what]["median"]
            out[f"{what}_min"] = timed[what]["min"]
    if "floor" in timed:
        for what in ("window", "reference"):
            if what in timed:
                out[f"{what}_over_floor"] = timed[what]["min"] / timed["floor"]["min"]
                out[f"{what}_over_floor_paired"] = float(np.median(
                    np.divide(timed[what]["samples"], timed["floor"]["samples"])))
    if "reference" in timed:
        out["reference_run_hours"] = run_hours(timed["reference"]["median"])
    return out


def run(names, quick: bool = False, repeats: int | None = None,
        configured: dict | None = None, reference: bool = False) -> dict:
    """Every architecture's numbers; ``configured`` is what ``fast.configure`` returned."""
    s = QUICK if quick else PAPER
    repeats = repeats or (1 if quick else 3)
    test_steps = min(200, s["test_horizon"])
    out = {"settings": s, "machine": machine_report(), "blas": blas_report(configured),
           "repeats": repeats, "architectures": {}}
    for name in names:
        out["architectures"][name] = bench_architecture(name, s, repeats, 0.0, test_steps,
                                                        reference)
    arch = out["architectures"]
    main = [n for n in runs.MAIN_ARCHITECTURES if n in arch]
    out["figs_10_12_hours"] = sum(arch[n]["run_hours"] for n in main)
    out["fig_13_hours"] = sum(5 * arch[n]["run_hours"] for n in runs.BLACK_BOX if n in arch)
    return out


def format_report(res: dict) -> str:
    s = res["settings"]
    blas = res["blas"]
    arch = res["architectures"]
    reference = any("reference_seconds" in r for r in arch.values())
    lines = [format_machine(res["machine"]),
             f"BLAS: {blas.get('library', '?')}, {blas.get('threads', '?')} thread(s) in "
             f"effect; {blas.get('setting', '')}",
             f"S = {s['seeds']} seeds, batch {s['batch']}, {s['window']}-step window, "
             f"{s['test_horizon']}-step test; one run = {s['epochs']} epochs, a test every "
             f"{s['test_every']}; {res['repeats']} interleaved rounds: times in s, median "
             f"(min); ratios of the minima (median of the rounds' own ratios)"]
    header = f"{'architecture':<13}{'window':>16}"
    if reference:
        header += f"{'reference':>16}"
    header += f"{'floor':>16}{'window/floor':>16}"
    if reference:
        header += f"{'reference/floor':>17}"
    header += f"{'test':>8}{'run (h)':>9}"
    if reference:
        header += f"{'run before (h)':>16}"
    lines.append(header)

    def pair(r, what):
        if f"{what}_seconds" not in r:
            return f"{'-':>16}"
        return f"{r[what + '_seconds']:>8.3f} ({r[what + '_min']:.3f})"

    def ratio(r, what, width=16):
        if f"{what}_over_floor" not in r:
            return f"{'-':>{width}}"
        return f"{r[what + '_over_floor']:>{width - 7}.2f} ({r[what + '_over_floor_paired']:.2f})"

    for name, r in arch.items():
        line = f"{name:<13}{pair(r, 'window')}"
        if reference:
            line += pair(r, "reference")
        line += pair(r, "floor") + ratio(r, "window")
        if reference:
            line += ratio(r, "reference", 17)
        line += f"{r['test_seconds']:>8.2f}{r['run_hours']:>9.2f}"
        if reference:
            line += (f"{r['reference_run_hours']:>16.2f}" if "reference_run_hours" in r
                     else f"{'-':>16}")
        lines.append(line)
    lines.append(f"Figs 10-12 (yr, lr, nf, fr, fl): {res['figs_10_12_hours']:.2f} h; "
                 f"Fig 13 (5 learning rates x black-box models timed): "
                 f"{res['fig_13_hours']:.2f} h, one process")
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="tiny sizes: a smoke run")
    parser.add_argument("--architectures", nargs="+", choices=ARCHITECTURES,
                        default=list(ARCHITECTURES))
    parser.add_argument("--repeats", type=int, default=None,
                        help="interleaved rounds (default 3, 1 with --quick)")
    parser.add_argument("--reference", action="store_true",
                        help="also time the reference window, loop.loss_and_grad")
    parser.add_argument("--json", type=Path, default=None, help="also save the numbers here")
    args = parser.parse_args(argv)
    configured = fast.configure()
    res = run(args.architectures, args.quick, args.repeats, configured, args.reference)
    print(format_report(res))
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=2, default=str))
    return res


if __name__ == "__main__":
    main()
