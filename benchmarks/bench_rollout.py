"""Speed of one closed-loop training window (forward + BPTT) and paper-scale projections.

Run ``python benchmarks/bench_rollout.py`` (``--quick`` for a smoke run, ``--json PATH``
to save the numbers). Where ``bench_ren.py`` times the REN alone, this times what a
training epoch really pays: the whole closed loop of :mod:`youla_ref.loop`
(plant, observer, base controller, filter, REN, cost), through public functions only.

========== ============================== ====== ===== === ================================
workload   policy (REN nx/nv, sigma)      batch  T     S   paper-scale run projected
========== ============================== ====== ===== === ================================
nonlinear  Youla-REN 16/128 tanh           32    200   10  2500 epochs x 10 seeds, + a
                                                            200-step x 64 test every epoch
doyle      Youla-REN 2/8 tanh              50    200   10  2 architectures x 4000 epochs
                                                            x 10 seeds
cartpole   Youla-gammaREN "yr" 84/128      64    200    6  5 architectures x 1600 epochs x
           relu, with W2, 64 masses                         6 seeds, + a 1600-step x 64
                                                            test every 5 epochs
========== ============================== ====== ===== === ================================

For each workload, for one seed and for an ensemble of S seeds (parameters with a
leading axis S; x0 (S, nx, B), W (T, S, nw, B), V (T, S, ny, B), per-seed draws stacked),
it reports the median time of

* **window** = ``fast.loss_and_grad`` (:mod:`youla_ref.fast`, the training path):
  ``models.prepare`` (direct -> explicit), the rollout, the rollout VJP and
  ``models.prepare_vjp``, i.e. one training update's gradient;
* **forward** = ``models.prepare`` + ``loop.rollout`` (with its caches);
* **backward** = window - forward, and the ratio backward / forward;
* **test** (ensemble only, workloads with a test) = ``fast.simulate`` (forward,
  no caches) with the test batch, over min(T, test horizon) steps, scaled linearly to
  the test horizon (the cost per step of ``simulate`` does not depend on the horizon).

``fast.loss_and_grad`` takes the fused LTI loop (``youla_ref.fast.fused``) where
``fused.supports`` the loop (Doyle's LTI loop), the linear loop of ``fast.recurrent``
around a ``fast.window.LoopWindow`` for the cart-pole's 64 per-sample plants, and the
generic loop of ``youla_ref.loop`` with the REN as a ``fast.window.RENWindow`` for the
nonlinear plant (rows "generic"); ``fast.simulate`` the fused forward or the generic
loop with a forward-only window. Where the fused path applies, the reference
``loop.loss_and_grad`` (the "generic" row below it) is timed too, with prepare + rollout
as its forward.

Beside each default window: NumPy calls per step forward and backward, and the floor,
the REN's unavoidable work alone timed interleaved with the window (``numpy_floor.py``);
the header gives the fixed cost of one NumPy call and the dgemm rate.

The parameters are those training starts from (zero output); the arithmetic is dense,
so their values do not change the cost.

Projected wall time of a paper-scale run::

    runs x ceil(seeds / S) x (epochs x t_window(S) x 200 / T  +  tests x t_test(S))

with ``tests = epochs // test_every + 1`` (``train.train`` also tests once before
training). The Doyle figure uses the Youla-REN window for both architectures and the
cart-pole figure the ``yr`` window for all five (a proxy: the other four differ in size
or kind). Not included: Adam and clipping, drawing the noise, the Python of the training
loop, and reference or figure rollouts.

Flop count
----------
Conventions as in ``bench_ren.py`` (a matmul (m, k) @ (k, n) is 2 m k n flops; every
elementwise operation, comparison and activation 1 flop per entry; a sum of an (m, B)
array m B; copies, slices, stacks and allocations 0; a matmul with a 0-sized axis 0).
One model, B = batch; an ensemble of S models costs S times as much. The REN (sizes
nu = n_in, nx, nv, ny = n_out of the policy's model) is counted with ``bench_ren``'s
:func:`step_flops` and :func:`step_vjp_flops` (its docstring has the formulas; as there,
the parameter products that ``models.params_vjp`` batches over the window are counted
as one per step). The rest of one closed-loop step, for plant sizes (nx, nu, nw, ny),
observer size no and a filter (n, m, p) = (states, inputs, outputs)::

    forward                                         flops
    1 y = C x + v                                   2 B ny nx + ny B
    2 ytilde = y - C_o xhat                         2 B ny no + ny B
    3,5 filter r = C s + D e, s+ = A s + B e        2 B p (n + m) + p B + 2 B n (n + m) + n B
        (W2 on ytilde; "no filter" is n = 0, D = I; W1 is always "no filter" here)
    6 u = Kx xhat + Ky y + utilde                   2 B nu (no + ny) + 2 nu B
    7 observer, linear: A xhat + B u              2 B no (no + nu) + 4 B ny no + ny B + 2 no B
                    + L (y - C xhat)
               nonlinear: xhat + dt f_o(..)     45 B (f 10, C xhat 12, - 2, L 12, + 3, dt 3, + 3)
    8 cost, quadratic: x^T Qc x + u^T Rc u          2 B (nx^2 + nu^2) + 2 B (nx + nu) + B
            economic: |u| + 500 max(|u| - 15, 0)    8 nu B (incl. sign(u), |u| > 15 for the cache)
    9 plant, linear: A x + B u + Bw w               2 B nx (nx + nu + nw) + 2 nx B
            nonlinear: x + dt f(x, u) + w           19 B (f 10, dt 3, + 3, + 3)

    vjp (9 -> 1)
    9 plant, linear: A^T .., B^T ..                 2 B nx (nx + nu)
            nonlinear: dt, f_vjp 12, +              18 B
    8 cost, quadratic: (Q + Q^T) x, * g_bar         2 B (nx^2 + nu^2) + nx^2 + nu^2 + B (nx + nu)
            economic: g_bar sign(u) (1 + 500 [..])  4 nu B
      x_bar, u_bar += cost's                        (nx + nu) B
    7 observer, linear: L^T, A^T - C^T, B^T         2 B ny no + 2 B no^2 + 2 B no ny + no B
                                                    + 2 B nu no
               nonlinear: dt, L^T, f_vjp, C^T, +    45 B (3, 12, 12, 15, 3)
      u_bar += observer's                           nu B
    6 xhat_bar += Kx^T u_bar, y_bar += Ky^T u_bar   2 B nu (no + ny) + (no + ny) B
    5,3 filter: A^T .. + C^T .., B^T .. + D^T ..    2 B n (n + p) + n B + 2 B m (n + p) + m B
    2 y_bar += e_bar, xhat_bar -= C_o^T e_bar       ny B + 2 B no ny + no B
    1 x_bar += C^T y_bar                            2 B nx ny + nx B

Once per window (prepare = direct -> explicit, n = 2 nx + nv, k = nx + nv + nu; the
LU factorisation of an (nx, nx) matrix is 2 nx^3 / 3, a triangular solve pair 2 nx^2
per right-hand side)::

    prepare      X^T X 2 n^3;  s G + eps I 2 n^2;  E \\ [H31 H32 B2]  2 nx^3/3 + 2 nx^2 k
      gamma-REN: + V Z 2 n^2 nu + W^T Q W (2 n ny^2 + 2 n^2 ny) + the update 2 n^2
    prepare_vjp  E^-T solve 2 nx^3/3 + 2 nx^2 k;  Zb ABB^T 2 nx^2 k;  X (H_bar + H_bar^T)
                 2 n^3 + n^2;  polar s_bar and scalings 5 n^2
      gamma-REN: + H_sym Z^T 2 n^2 nu + Z H_bar Z^T (2 nu n^2 + 2 nu^2 n)
                 + Q W H_sym (2 ny^2 n + 2 ny n^2)
    loss         sum over time, mean over the batch  T B + B

Not counted: the block slicing and adding of H_bar, the row scalings of C1, D11, D12
(O(n nv) together), the tiny Cayley / D22 terms of the gamma-REN (d = 1 here), and
the shape checks of ``rollout``. So::

    forward flops = T (REN step + loop forward) + prepare
    window flops  = forward flops + T (REN step_vjp + loop vjp) + prepare_vjp + loss

(the generic path's count; the fused path composes the linear parts of the loop into one
system and does somewhat different arithmetic, so its GF/s is an equivalent rate),
and GFLOP/s = flops / median time, compared with the dgemm rate (``bench_ren``'s
n x n float64 matmul, n = 1024, same run and BLAS threads). The closed loop is a chain
of small dependent products plus a Python loop over neurons, so expect a small
fraction of dgemm.

Timing and machine report reuse ``bench_ren`` (imported from this folder): medians over
``repeats`` samples after a warm-up. ``main`` first calls :func:`youla_ref.fast.configure`
(one BLAS thread, glibc malloc tuning), as the figure command does, and prints what it
did and the OpenBLAS thread count in effect (queried from the library).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from functools import partial
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))   # bench_ren sits beside us

from bench_ren import (blas_report, dgemm_rate, format_machine, machine_report,  # noqa: E402
                       step_flops, step_vjp_flops, time_call)
from numpy_floor import call_overhead, calls_per_step, interleaved, ren_floor  # noqa: E402

from youla_ref import blocks, fast, models, train  # noqa: E402
from youla_ref import loop as cl  # noqa: E402
from youla_ref.systems import cartpole as cp  # noqa: E402
from youla_ref.systems import doyle  # noqa: E402
from youla_ref.systems import nonlinear as nl  # noqa: E402

SEED = 0
PAPER_HORIZON = 200   # every paper workload trains on 200-step windows
SYSTEMS = {"nonlinear": nl, "doyle": doyle, "cartpole": cp}


@dataclass(frozen=True)
class Workload:
    """One closed-loop training setup to time, and the paper-scale run it stands for.

    ``runs`` counts architectures trained with this window (``proxy`` says how the
    window stands in for them); ``test_every = 0`` means no test rollouts.
    """

    name: str
    batch: int
    ensemble: int
    epochs: int
    seeds: int
    runs: int = 1
    proxy: str = ""
    test_every: int = 0
    test_batch: int = 0
    test_horizon: int = 0


WORKLOADS = {
    "nonlinear": Workload("nonlinear", batch=32, ensemble=10, epochs=2500, seeds=10,
                          test_every=1, test_batch=64, test_horizon=200),
    "doyle": Workload("doyle", batch=50, ensemble=10, epochs=4000, seeds=10, runs=2,
                      proxy="Youla-REN window used for both architectures (Youla, Residual)"),
    "cartpole": Workload("cartpole", batch=64, ensemble=6, epochs=1600, seeds=6, runs=5,
                         proxy="yr window used as a proxy for all 5 architectures",
                         test_every=5, test_batch=64, test_horizon=1600),
}

# ---------------------------------------------------------------------------------
# Flop counts (formulas in the module docstring)
# ---------------------------------------------------------------------------------

def filter_flops(sizes: tuple[int, int, int], batch: int) -> tuple[int, int]:
    """(forward, vjp) flops of one :class:`blocks.LinearSS` step, (n, m, p) = sizes."""
    n, m, p = sizes
    B = batch
    forward = 2 * B * p * (n + m) + p * B + 2 * B * n * (n + m) + n * B
    vjp = 2 * B * n * (n + p) + n * B + 2 * B * m * (n + p) + m * B
    return forward, vjp


def plant_flops(plant: Any, batch: int) -> tuple[int, int]:
    """(forward, vjp) flops of one plant step (without the measurement)."""
    nx, nu, nw, ny = plant.sizes
    B = batch
    if isinstance(plant, blocks.LinearPlant):
        return 2 * B * nx * (nx + nu + nw) + 2 * nx * B, 2 * B * nx * (nx + nu)
    if isinstance(plant, nl.NonlinearPlant):
        return 19 * B, 18 * B
    raise TypeError(f"no flop count for plant {type(plant).__name__}")


def observer_flops(observer: Any, nu: int, ny: int, batch: int) -> tuple[int, int]:
    """(forward, vjp) flops of one observer step."""
    no, B = observer.nx, batch
    if isinstance(observer, blocks.LinearObserver):
        forward = 2 * B * no * (no + nu) + 4 * B * ny * no + ny * B + 2 * no * B
        vjp = 2 * B * ny * no + 2 * B * no * no + 2 * B * no * ny + no * B + 2 * B * nu * no
        return forward, vjp
    if isinstance(observer, nl.NonlinearObserver):
        return 45 * B, 45 * B
    raise TypeError(f"no flop count for observer {type(observer).__name__}")


def cost_flops(cost: Any, nx: int, nu: int, batch: int) -> tuple[int, int]:
    """(forward, vjp) flops of one stage cost."""
    B = batch
    if isinstance(cost, blocks.QuadraticCost):
        squares = nx * nx + nu * nu
        return 2 * B * squares + 2 * B * (nx + nu) + B, 2 * B * squares + squares + B * (nx + nu)
    if isinstance(cost, nl.EconomicCost):
        return 8 * nu * B, 4 * nu * B
    raise TypeError(f"no flop count for cost {type(cost).__name__}")


def loop_step_flops(task: cl.Task, policy: cl.Policy, batch: int) -> tuple[int, int]:
    """(forward, vjp) flops of one Youla closed-loop step without the learned model."""
    if policy.architecture != "youla" or policy.W1 is not None:
        raise ValueError("the flop count is written for the Youla loop without W1")
    nx, nu, nw, ny = task.plant.sizes
    no, B = task.observer.nx, batch
    W2 = policy.W2.sizes if policy.W2 is not None else (0, ny, ny)
    W1 = (0, nu, nu)
    parts = [plant_flops(task.plant, B), observer_flops(task.observer, nu, ny, B),
             cost_flops(task.cost, nx, nu, B), filter_flops(W2, B), filter_flops(W1, B)]
    glue_forward = (2 * B * ny * nx + ny * B              # 1 y
                    + 2 * B * ny * no + ny * B            # 2 ytilde
                    + 2 * B * nu * (no + ny) + 2 * nu * B)   # 6 u
    glue_vjp = ((nx + nu) * B + nu * B                    # cost's and observer's adds
                + 2 * B * nu * (no + ny) + (no + ny) * B   # 6 Kx^T, Ky^T
                + ny * B + 2 * B * no * ny + no * B       # 2 innovation
                + 2 * B * nx * ny + nx * B)               # 1 C^T
    return (glue_forward + sum(f for f, _ in parts), glue_vjp + sum(v for _, v in parts))


def prepare_flops(config: Any) -> tuple[int, int]:
    """(prepare, prepare_vjp) flops of one REN's direct -> explicit map and its VJP."""
    nu, nx, nv, ny = config.nu, config.nx, config.nv, config.ny
    n, k = 2 * nx + nv, nx + nv + nu
    lu = (2 * nx ** 3) // 3
    forward = 2 * n ** 3 + 2 * n * n + lu + 2 * nx * nx * k
    vjp = lu + 4 * nx * nx * k + 2 * n ** 3 + n * n + (5 * n * n if config.polar else 0)
    if config.kind != "contracting":
        forward += 2 * n * n * nu + 2 * n * ny * ny + 2 * n * n * ny + 2 * n * n
        vjp += 2 * n * n * nu + 2 * nu * n * n + 2 * nu * nu * n + 2 * ny * ny * n + 2 * ny * n * n
    return forward, vjp


def window_flops(task: cl.Task, policy: cl.Policy, config: Any, batch: int,
                 horizon: int) -> dict[str, int]:
    """Forward and window flops of one model (see the module docstring)."""
    loop_forward, loop_vjp = loop_step_flops(task, policy, batch)
    ren_sizes = (config.nu, config.nx, config.nv, config.ny, batch)
    ren_forward = step_flops(*ren_sizes)
    ren_vjp = step_vjp_flops(*ren_sizes, config.activation)
    prep, prep_vjp = prepare_flops(config)
    forward = horizon * (ren_forward + loop_forward) + prep
    backward = horizon * (ren_vjp + loop_vjp) + prep_vjp + horizon * batch + batch
    return dict(forward=forward, backward=backward, window=forward + backward,
                ren=horizon * (ren_forward + ren_vjp))


# ---------------------------------------------------------------------------------
# One workload
# ---------------------------------------------------------------------------------

def build(w: Workload, rng: Any, ensemble: int | None):
    """(task, policy, theta) of the workload, one model or ``ensemble`` models."""
    if w.name == "cartpole":
        policy, theta = cp.architecture("yr", rng, ensemble=ensemble)
        return cp.task(), policy, theta
    system = SYSTEMS[w.name]
    return system.task(), cl.Policy("youla"), system.policy_model(rng, ensemble=ensemble)


def draw(w: Workload, rngs: Sequence[np.random.Generator], ensemble: int | None,
         batch: int, horizon: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x0 (*lead, nx, B), W (T, *lead, nw, B), V (T, *lead, ny, B): per-seed draws, stacked."""
    system = SYSTEMS[w.name]
    x0s = [system.sample_episode_x0(r, batch) for r in rngs]
    noise = [system.sample_window_noise(r, batch, horizon) for r in rngs]
    return (train.stack_draws(x0s, ensemble, axis=0),
            train.stack_draws([n[0] for n in noise], ensemble, axis=1),
            train.stack_draws([n[1] for n in noise], ensemble, axis=1))


def paths(task: cl.Task, policy: cl.Policy, theta: Any) -> tuple[str, ...]:
    """Implementations of the window to time, the one ``fast.loss_and_grad`` takes first."""
    if fast.fused.supports(task, policy, theta):
        return "fused", "generic"
    return ("generic",)


def bench_seeds(w: Workload, ensemble: int | None, horizon: int, repeats: int,
                min_sample: float) -> dict[str, Any]:
    """Window and forward times (per path), and the ensemble's test time."""
    models_n = 1 if ensemble is None else ensemble
    rngs = [np.random.default_rng(SEED + s) for s in range(models_n)]
    task, policy, theta = build(w, rngs[0] if ensemble is None else rngs, ensemble)
    x0, W, V = draw(w, rngs, ensemble, w.batch, horizon)
    m, _ = models.prepare(theta)
    state0 = cl.initial_state(task, policy, m, x0)
    flops = {k: models_n * v for k, v in
             window_flops(task, policy, theta.config, w.batch, horizon).items()}
    timed = paths(task, policy, theta)

    def rollout(prepare, W, V) -> None:
        m, _ = prepare(theta)
        cl.rollout(task, policy, m, state0, W, V)

    def window_of(loss_and_grad, T: int):
        """One training window of the first T steps through ``loss_and_grad``."""
        return lambda: loss_and_grad(task, policy, theta, state0, W[:T], V[:T])

    def timings(path: str) -> dict[str, Any]:
        # The default path is called as training calls it, through fast.loss_and_grad
        # (its forward: fast.window.prepare + rollout, or the fused fast.simulate); a secondary
        # "generic" path is the reference loop.loss_and_grad (forward: models.prepare +
        # rollout).
        default = path == timed[0]
        loss_and_grad = fast.loss_and_grad if default else cl.loss_and_grad

        def forward_of(T: int):
            if path == "generic":
                prep = partial(fast.window.prepare, horizon=T, batch=W.shape[-1]) if default \
                    else models.prepare
                return lambda: rollout(prep, W[:T], V[:T])
            return lambda: fast.simulate(task, policy, theta, state0, W[:T], V[:T])

        window = time_call(window_of(loss_and_grad, horizon), repeats, min_sample,
                           warmup=1)["median"]
        fwd = time_call(forward_of(horizon), repeats, min_sample, warmup=1)["median"]
        calls_fwd = calls_per_step(forward_of)
        calls_bwd = calls_per_step(partial(window_of, loss_and_grad)) - calls_fwd
        return dict(window=window, forward=fwd, backward=window - fwd,
                    calls_per_step_forward=calls_fwd, calls_per_step_backward=calls_bwd,
                    backward_over_forward=(window - fwd) / fwd,
                    window_per_seed=window / models_n, forward_per_seed=fwd / models_n,
                    forward_is="prepare + rollout" if path == "generic" else "simulate",
                    gflops_window=flops["window"] / window / 1e9,
                    gflops_forward=flops["forward"] / fwd / 1e9)

    out = dict(models=models_n, horizon=horizon, flops=flops, path=timed[0],
               paths={path: timings(path) for path in timed}, test=None)
    out["window"] = out["paths"][timed[0]]["window"]
    rounds = interleaved({"window": window_of(fast.loss_and_grad, horizon),
                          "floor": ren_floor(m, horizon, W.shape[-1])}, max(repeats, 3))
    out["floor"] = float(np.median(rounds["floor"]))
    out["window_over_floor"] = float(np.median(np.array(rounds["window"]) /
                                               np.array(rounds["floor"])))
    if ensemble is not None and w.test_every:
        steps = min(horizon, w.test_horizon)
        tx0, tW, tV = draw(w, rngs, ensemble, w.test_batch, steps)
        test_state0 = cl.initial_state(task, policy, m, tx0)
        t = time_call(lambda: fast.simulate(task, policy, theta, test_state0, tW, tV),
                      repeats, min_sample, warmup=1)["median"]
        out["test"] = dict(batch=w.test_batch, steps_timed=steps, seconds_timed=t,
                           horizon=w.test_horizon, seconds=t * w.test_horizon / steps)
    return out


def project(w: Workload, ens: dict[str, Any]) -> dict[str, Any]:
    """Projected wall time of the paper-scale run from the ensemble timings."""
    groups = math.ceil(w.seeds / w.ensemble)
    window = ens["window"] * PAPER_HORIZON / ens["horizon"]
    tests = w.epochs // w.test_every + 1 if w.test_every else 0
    train_s = w.runs * groups * w.epochs * window
    test_s = w.runs * groups * tests * (ens["test"]["seconds"] if tests else 0.0)
    return dict(runs=w.runs, ensembles_per_run=groups, epochs=w.epochs, tests=tests,
                window_seconds=window, train_seconds=train_s, test_seconds=test_s,
                total_seconds=train_s + test_s, scaled_from_horizon=ens["horizon"])


# ---------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------

def run(names: Sequence[str], repeats: int, horizon: int, gemm_size: int,
        min_sample: float, progress: bool = False,
        configured: dict[str, Any] | None = None) -> dict[str, Any]:
    """Machine and BLAS information, the dgemm rate, every workload's numbers.

    ``configured``: what :func:`youla_ref.fast.configure` returned, for the report.
    """
    blas = blas_report(configured)
    gemm = dgemm_rate(gemm_size, max(repeats, 3))
    overhead = call_overhead()
    results = {}
    for name in names:
        w = WORKLOADS[name]
        if progress:
            print(f"  timing {name} ...", file=sys.stderr, flush=True)
        single = bench_seeds(w, None, horizon, repeats, min_sample)
        ens = bench_seeds(w, w.ensemble, horizon, repeats, min_sample)
        for r in (single, ens):
            for t in r["paths"].values():
                t["fraction_of_dgemm"] = t["gflops_window"] / gemm["gflops"]
        results[name] = dict(workload=asdict(w), single=single, ensemble=ens,
                             projection=project(w, ens))
    return dict(machine=machine_report(), blas=blas, dgemm=gemm, call_overhead=overhead,
                repeats=repeats, horizon=horizon, seed=SEED, results=results)


def _hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def format_report(res: dict[str, Any]) -> str:
    """Text tables of :func:`run`'s results."""
    mach, blas, g, T = res["machine"], res["blas"], res["dgemm"], res["horizon"]
    out = [format_machine(mach),
           f"BLAS {blas['library']}: {blas['threads']} thread(s) in effect "
           f"[{blas['threads_source']}]; {blas['setting']}",
           f"dgemm reference ({g['size']}^2 float64): {g['gflops']:.1f} GFLOP/s "
           f"(best sample {g['gflops_best']:.1f}); one NumPy call (np.add, 32 numbers, "
           f"out=): {1e9 * res['call_overhead']:.0f} ns",
           f"closed-loop windows of T = {T} steps; medians over {res['repeats']} samples "
           f"after a warm-up; seed {res['seed']}; flop count in the module docstring", "",
           "Times in ms. window = loss_and_grad (prepare + rollout + BPTT + prepare_vjp): "
           "fast.loss_and_grad, the reference loop.loss_and_grad on a generic row below a "
           "fused one; forward = prepare + rollout (generic path); backward = window - forward"]
    head = (f"{'workload':<10} {'seeds':>5} {'path':>7} | {'forward':>8} {'window':>8} "
            f"{'backward':>8} {'bwd/fwd':>7} | {'fwd/seed':>8} {'win/seed':>8} | "
            f"{'MFLOP':>8} {'GF/s fwd':>8} {'GF/s win':>8} {'%gemm':>6} | "
            f"{'calls/step':>11} | {'floor':>7} {'win/floor':>9}")
    out += [head, "-" * len(head)]
    for name, r in res["results"].items():
        for s in (r["single"], r["ensemble"]):
            for path, t in s["paths"].items():
                out.append(
                    f"{name:<10} {s['models']:>5} {path:>7} | "
                    f"{1e3 * t['forward']:>8.1f} {1e3 * t['window']:>8.1f} "
                    f"{1e3 * t['backward']:>8.1f} {t['backward_over_forward']:>7.2f} | "
                    f"{1e3 * t['forward_per_seed']:>8.1f} {1e3 * t['window_per_seed']:>8.1f} | "
                    f"{s['flops']['window'] / 1e6:>8.1f} {t['gflops_forward']:>8.2f} "
                    f"{t['gflops_window']:>8.2f} {100 * t['fraction_of_dgemm']:>5.1f}% | "
                    f"{t['calls_per_step_forward']:>5.0f} {t['calls_per_step_backward']:>5.0f} | "
                    + (f"{1e3 * s['floor']:>7.1f} {s['window_over_floor']:>9.2f}"
                       if path == s["path"] else f"{'':>7} {'':>9}"))
    fused_names = [n for n, r in res["results"].items() if r["single"]["path"] == "fused"]
    if fused_names:
        out.append(f"fused ({', '.join(fused_names)}): fast.loss_and_grad takes "
                   "youla_ref.fast.fused (training's path; the projections use it); "
                   "its forward is timed with fast.simulate (the fused forward, no caches), "
                   "the generic row (the reference loop.loss_and_grad) with prepare + "
                   "rollout; MFLOP is the generic count for both")
    out.append("calls/step = NumPy calls per step, forward and backward (benchmarks/"
               "numpy_floor.py: call and operator opcodes in youla_ref's frames); floor = the "
               "REN's unavoidable work alone (neuron loops, one composite product each way "
               "per step, one parameter product per window), same shapes and process; "
               "win/floor = median of the ratios of rounds timing both one after the other")
    single_flops = {n: r["single"]["flops"] for n, r in res["results"].items()}
    shares = ", ".join(f"{n} {100 * f['ren'] / f['window']:.0f}%" for n, f in single_flops.items())
    out.append(f"REN step + step_vjp share of the window flops: {shares}")
    out += ["", "Projected wall time of the paper-scale runs (ensemble timings; optimiser, "
            "noise draws and loop overhead not included):"]
    for name, r in res["results"].items():
        w, p, test = r["workload"], r["projection"], r["ensemble"]["test"]
        runs = f"{w['runs']} architectures x " if w["runs"] > 1 else ""
        line = (f"  {name:<10} {runs}{w['epochs']} epochs x {w['seeds']} seeds "
                f"({p['ensembles_per_run']} ensemble(s) of {w['ensemble']} per run): "
                f"train {_hours(p['train_seconds'])}")
        if test is not None:
            line += (f" + {p['tests']} tests of {w['test_horizon']} steps x {w['test_batch']} "
                     f"({1e3 * test['seconds']:.0f} ms each, simulate timed over "
                     f"{test['steps_timed']} steps) {_hours(p['test_seconds'])}")
        out.append(line + f" = {_hours(p['total_seconds'])}")
        if w["proxy"] and w["runs"] > 1:
            out.append(f"  {'':<10} ({w['proxy']})")
    if T != PAPER_HORIZON:
        out.append(f"  (windows scaled linearly from T = {T} to {PAPER_HORIZON} steps)")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse options, run, print the tables, optionally save JSON; return the results."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed samples per measurement (default 7, 2 with --quick)")
    parser.add_argument("--quick", action="store_true",
                        help="2 samples and T = 20 windows, for smoke tests")
    parser.add_argument("--json", type=Path, default=None, help="also save the numbers here")
    parser.add_argument("--workloads", nargs="+", choices=list(WORKLOADS),
                        default=list(WORKLOADS))
    parser.add_argument("--horizon", type=int, default=None,
                        help=f"window length in steps (default {PAPER_HORIZON}, 20 with --quick)")
    parser.add_argument("--gemm-size", type=int, default=1024,
                        help="n of the n x n dgemm reference")
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="BLAS threads for youla_ref.fast.configure (default 1, as the "
                             "figures run)")
    args = parser.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (2 if args.quick else 7)
    horizon = args.horizon if args.horizon is not None else (20 if args.quick else PAPER_HORIZON)
    if repeats < 1 or horizon < 1 or args.gemm_size < 1 or args.blas_threads < 1:
        parser.error("--repeats, --horizon, --gemm-size and --blas-threads must be >= 1")
    configured = fast.configure(blas_threads=args.blas_threads)
    res = run(args.workloads, repeats, horizon, args.gemm_size,
              min_sample=1e-3 if args.quick else 1e-2, progress=True, configured=configured)
    print(format_report(res))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
        print(f"saved {args.json}")
    return res


if __name__ == "__main__":
    main()
