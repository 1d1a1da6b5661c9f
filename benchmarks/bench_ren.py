"""Speed of the REN step, its VJP and a BPTT window, against this machine's dgemm rate.

Run ``python benchmarks/bench_ren.py`` (``--quick`` for a smoke run, ``--json PATH`` to
save the numbers). Three workloads, the REN parts of the paper's policies:

========== ==== ==== ===== ======= ============================ =========== ========
workload    nx   nv  batch  nu, ny  variant                      activation  init
========== ==== ==== ===== ======= ============================ =========== ========
doyle        2    8    50   1, 1   contracting                  tanh        random
nonlinear   16  128    32   2, 1   contracting                  tanh        long_memory
cartpole    84  128    64   1, 1   Lipschitz, gamma = 115.6     relu        long_memory
========== ==== ==== ===== ======= ============================ =========== ========

For each it reports the median time of one ``step``, one ``step_vjp`` (alone, on a
fixed cache) and one ``step`` + ``step_vjp``; their flop counts (below) and GFLOP/s;
and one ``horizon``-step ``rollout`` + ``rollout_vjp`` window (what a training window
costs for the REN part alone), for one model and for an ensemble of S models
(``ensemble=S``, x of shape (S, nx, batch)), per seed. ``direct_to_explicit`` + its
VJP, paid once per window, is timed too but not flop-counted. The reference rate is
the median of an n x n @ n x n float64 matmul (n = 1024) in the same run and thread
configuration.

``main`` first calls :func:`youla_ref.fast.configure` (one BLAS thread, set at run time
in the loaded OpenBLAS libraries, and glibc malloc tuning), as the figure command does,
and prints what it did; the thread count actually in effect is then queried from the
loaded OpenBLAS and printed. To compare thread counts, use ``--blas-threads N``.

Flop count
----------
Conventions: a matmul (m, k) @ (k, n) is 2 m k n flops (the first add of each
dot product is not subtracted). Every elementwise add, multiply, comparison and
activation is 1 flop per entry (tanh counts 1, though it costs tens of cycles);
a sum over the batch of an (m, B) array is m B. Transposes, copies, ``tril``
masks and allocations are 0. One model, B = batch, n_in = nx + nv + nu; an
ensemble of S models costs S times as much.

step (forward)::

    b      = C1 x + D12 u + bv           2 B nv (nx + nu)      + 2 nv B
    w      = equilibrium(D11, b)         B nv (nv - 1)         + 2 nv B   (v_i += b_i, sigma)
    x_next = A x + B1 w + B2 u + bx      2 B nx n_in           + 3 nx B
    y      = C2 x + D21 w + D22 u + by   2 B ny n_in           + 3 ny B

The equilibrium row i is a (1, i) @ (i, B) product: sum_i 2 i B = B nv (nv - 1),
i.e. nv (nv - 1) / 2 multiply-adds per batch column (D11 strictly lower triangular).

step_vjp (one step; ``rollout_vjp`` does the same work, with the parameter
products batched over the window into one product each)::

    C2, D21, D22 += y_bar [x; w; u]^T    2 B ny n_in + ny n_in  ;  by += sum: ny B
    A, B1, B2    += x_next_bar [..]^T    2 B nx n_in + nx n_in  ;  bx += sum: nx B
    w_bar = B1^T x_next_bar + D21^T y_bar                2 B nv (nx + ny) + nv B
    J = sigma'(v)                        2 nv B (tanh: 1 - w w), nv B (relu), 0 (identity)
    back-substitution for v_bar          B nv (nv - 1) + 2 nv B   (+ w_bar_i, * J_i)
    D11 += tril(v_bar w^T)               2 nv^2 B + nv^2  (the full product is formed)
    C1, D12 += v_bar [x; u]^T            2 B nv (nx + nu) + nv (nx + nu) ;  bv: nv B
    x_bar = A^T .. + C2^T .. + C1^T ..   2 B nx (nx + ny + nv) + 2 nx B
    u_bar = B2^T .. + D22^T .. + D12^T ..  2 B nu (nx + ny + nv) + 2 nu B

(b_bar = v_bar is free.) A window is horizon x (step + step_vjp): ``rollout_vjp`` is
called with X_bar = None, so it adds nothing per step.

Timing: ``time.perf_counter``; each function is warmed up, then timed in samples of
enough calls to last ``min_sample`` seconds; the reported time is the median over
``repeats`` samples (the machine may be shared, so medians, not means).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))   # run from a clone

import youla_ref  # noqa: E402
from youla_ref import fast, ren, tree  # noqa: E402

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")

SEED = 0


@dataclass(frozen=True)
class Workload:
    """One REN configuration to time. ``gamma`` set means a Lipschitz REN."""

    name: str
    nu: int
    nx: int
    nv: int
    ny: int
    batch: int
    ensemble: int
    activation: str = "tanh"
    init: str = "random"
    gamma: float | None = None


WORKLOADS = {
    "doyle": Workload("doyle", nu=1, nx=2, nv=8, ny=1, batch=50, ensemble=10),
    "nonlinear": Workload("nonlinear", nu=2, nx=16, nv=128, ny=1, batch=32, ensemble=10,
                          init="long_memory"),
    "cartpole": Workload("cartpole", nu=1, nx=84, nv=128, ny=1, batch=64, ensemble=6,
                         activation="relu", init="long_memory", gamma=115.6),
    # Not a paper policy: small enough for the smoke test.
    "tiny": Workload("tiny", nu=1, nx=2, nv=3, ny=1, batch=4, ensemble=2),
}
PAPER_WORKLOADS = ("doyle", "nonlinear", "cartpole")


# ---------------------------------------------------------------------------------
# Flop counts (formulas in the module docstring)
# ---------------------------------------------------------------------------------

def step_flops(nu: int, nx: int, nv: int, ny: int, batch: int) -> int:
    """Flops of one forward :func:`ren.step` of one model (module docstring)."""
    B, n_in = batch, nx + nv + nu
    b = 2 * B * nv * (nx + nu) + 2 * nv * B
    w = B * nv * (nv - 1) + 2 * nv * B
    x_next = 2 * B * nx * n_in + 3 * nx * B
    y = 2 * B * ny * n_in + 3 * ny * B
    return b + w + x_next + y


def step_vjp_flops(nu: int, nx: int, nv: int, ny: int, batch: int,
                   activation: str = "tanh") -> int:
    """Flops of one :func:`ren.step_vjp` of one model."""
    B, n_in = batch, nx + nv + nu
    out_weights = 2 * B * ny * n_in + ny * n_in + ny * B
    state_weights = 2 * B * nx * n_in + nx * n_in + nx * B
    w_bar = 2 * B * nv * (nx + ny) + nv * B
    J = {"tanh": 2, "relu": 1, "identity": 0}[activation] * nv * B
    back_substitution = B * nv * (nv - 1) + 2 * nv * B
    D11_bar = 2 * nv * nv * B + nv * nv
    in_weights = 2 * B * nv * (nx + nu) + nv * (nx + nu) + nv * B
    x_bar = 2 * B * nx * (nx + ny + nv) + 2 * nx * B
    u_bar = 2 * B * nu * (nx + ny + nv) + 2 * nu * B
    return (out_weights + state_weights + w_bar + J + back_substitution + D11_bar
            + in_weights + x_bar + u_bar)


# ---------------------------------------------------------------------------------
# Machine: BLAS threads and the dgemm reference rate
# ---------------------------------------------------------------------------------

def blas_threads() -> tuple[int | None, str]:
    """Threads OpenBLAS is using now, queried from the loaded library (Linux).

    Returns (threads, how it was found); threads is None if it could not be queried.
    """
    return fast.blas_threads()


def configure_summary(configured: dict[str, Any] | None) -> str:
    """One line on what :func:`youla_ref.fast.configure` did (its returned dict)."""
    if configured is None:
        return "youla_ref.fast.configure() not called: BLAS threads and malloc as found"
    n, libs = configured["blas_threads"], configured["blas_libraries"]
    threads = ("BLAS threads left as found" if n is None else
               f"blas_threads={n} set in {', '.join(libs)}" if libs else
               f"blas_threads={n} in the environment only (no loaded OpenBLAS reached)")
    malloc = "glibc malloc tuned" if configured["malloc_tuned"] else "malloc not tuned"
    return f"youla_ref.fast.configure(): {threads}; {malloc}"


def blas_report(configured: dict[str, Any] | None = None) -> dict[str, Any]:
    """Library name, thread count in effect, and what ``fast.configure`` did.

    ``configured`` is the dict :func:`youla_ref.fast.configure` returned (None: it was
    not called by the caller); the thread count is queried from OpenBLAS itself.
    """
    try:
        blas = np.show_config(mode="dicts")["Build Dependencies"]["blas"]
        library = f"{blas.get('name', '?')} {blas.get('version', '')}".strip()
        config = blas.get("openblas configuration", "")
    except Exception:   # older NumPy: no dict mode
        library, config = "unknown", ""
    threads, source = blas_threads()
    return dict(library=library, config=config, threads=threads, threads_source=source,
                configure=configured, setting=configure_summary(configured),
                env={v: os.environ.get(v) for v in _BLAS_VARS})


def cpu_model() -> str:
    """The processor's name (``/proc/cpuinfo`` on Linux, else :func:`platform.processor`):
    timings here differ severalfold between machines, so every report names its CPU."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown"


def machine_report() -> dict[str, Any]:
    """Versions, CPU model and count, platform and load average of this machine."""
    return dict(python=platform.python_version(), numpy=np.__version__,
                cpus=os.cpu_count(), cpu=cpu_model(), platform=platform.platform(),
                loadavg=list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
                youla_ref=youla_ref.__version__)


def format_machine(m: dict[str, Any]) -> str:
    """One line of :func:`machine_report`."""
    load = " ".join(f"{x:.2f}" for x in m["loadavg"]) if m["loadavg"] else "n/a"
    return (f"youla-ref {m['youla_ref']}  numpy {m['numpy']}  python {m['python']}  "
            f"{m['cpus']} x {m['cpu']}  load avg {load}")


def time_call(fn: Callable[[], Any], repeats: int, min_sample: float,
              warmup: int = 3) -> dict[str, float]:
    """Median and min seconds per call of ``fn`` over ``repeats`` timed samples.

    Each sample runs ``fn`` enough times (found by doubling) to last ``min_sample``.
    """
    for _ in range(warmup):
        fn()
    number = 1
    while True:
        start = time.perf_counter()
        for _ in range(number):
            fn()
        elapsed = time.perf_counter() - start
        if elapsed >= min_sample:
            break
        number *= 2
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(number):
            fn()
        samples.append((time.perf_counter() - start) / number)
    return dict(median=float(np.median(samples)), min=float(np.min(samples)),
                number=number, repeats=repeats)


def time_interleaved(fns: dict[str, Callable[[], Any]], repeats: int,
                     warmup: int = 1) -> dict[str, dict[str, float]]:
    """Median, min and all samples of the seconds per call of each function of ``fns``,
    one call of each per round for ``repeats`` rounds, so that a change in the load of a
    shared machine falls on all of them alike (for calls of a second or more: one call
    per sample)."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            start = time.perf_counter()
            fn()
            samples[name].append(time.perf_counter() - start)
    return {name: dict(median=float(np.median(s)), min=float(np.min(s)), repeats=repeats,
                       samples=s)
            for name, s in samples.items()}


def dgemm_rate(size: int, repeats: int) -> dict[str, float]:
    """Median float64 ``(size, size) @ (size, size)`` rate, GFLOP/s (2 size^3 flops)."""
    rng = np.random.default_rng(SEED)
    a = rng.standard_normal((size, size))
    b = rng.standard_normal((size, size))
    c = np.empty((size, size))
    timing = time_call(lambda: np.matmul(a, b, out=c), repeats, min_sample=0.0, warmup=2)
    flops = 2 * size ** 3
    return dict(size=size, seconds=timing["median"], gflops=flops / timing["median"] / 1e9,
                gflops_best=flops / timing["min"] / 1e9)


# ---------------------------------------------------------------------------------
# One workload
# ---------------------------------------------------------------------------------

def make_ren(w: Workload, rng: np.random.Generator, ensemble: int | None) -> ren.DirectREN:
    """Direct parameters of the workload's REN (one model, or ``ensemble`` models)."""
    if w.gamma is None:
        return ren.ContractingREN.init(w.nu, w.nx, w.nv, w.ny, rng=rng, init=w.init,
                                       activation=w.activation, ensemble=ensemble)
    return ren.LipschitzREN.init(w.nu, w.nx, w.nv, w.ny, gamma=w.gamma, rng=rng,
                                 init=w.init, activation=w.activation, ensemble=ensemble)


def _window(e: ren.ExplicitREN, x0: np.ndarray, U: np.ndarray, Y_bar: np.ndarray) -> None:
    """One BPTT window: rollout, then rollout_vjp with an output cotangent."""
    _, _, cache = ren.rollout(e, x0, U)
    ren.rollout_vjp(None, Y_bar, cache)


def bench_window(w: Workload, ensemble: int | None, horizon: int, repeats: int,
                 rng: np.random.Generator) -> dict[str, float]:
    """Time direct_to_explicit + VJP and one rollout + rollout_vjp window."""
    lead = () if ensemble is None else (ensemble,)
    p = make_ren(w, rng, ensemble)
    e, d2e_cache = ren.direct_to_explicit(p)
    x0 = 0.5 * rng.standard_normal(lead + (w.nx, w.batch))           # (*lead, nx, batch)
    U = rng.standard_normal((horizon,) + lead + (w.nu, w.batch))     # (T, *lead, nu, batch)
    Y_bar = rng.standard_normal((horizon,) + lead + (w.ny, w.batch))
    e_bar = tree.tree_map(lambda a: rng.standard_normal(a.shape), e)

    def d2e() -> None:
        _, c = ren.direct_to_explicit(p)
        ren.direct_to_explicit_vjp(e_bar, c)

    window = time_call(lambda: _window(e, x0, U, Y_bar), repeats, min_sample=0.0, warmup=1)
    d2e_time = time_call(d2e, repeats, min_sample=2e-3, warmup=1)
    models = 1 if ensemble is None else ensemble
    flops = models * horizon * (step_flops(w.nu, w.nx, w.nv, w.ny, w.batch)
                                + step_vjp_flops(w.nu, w.nx, w.nv, w.ny, w.batch,
                                                 w.activation))
    return dict(models=models, horizon=horizon, seconds=window["median"],
                seconds_per_model=window["median"] / models, flops=flops,
                gflops=flops / window["median"] / 1e9,
                direct_to_explicit_seconds=d2e_time["median"])


def bench_workload(w: Workload, repeats: int, horizon: int, min_sample: float) -> dict[str, Any]:
    """All numbers of one workload (seconds and flops; rates in GFLOP/s)."""
    rng = np.random.default_rng(SEED)
    p = make_ren(w, rng, None)
    e, _ = ren.direct_to_explicit(p)
    x = 0.5 * rng.standard_normal((w.nx, w.batch))                      # (nx, batch)
    u = rng.standard_normal((w.nu, w.batch))                            # (nu, batch)
    x_next_bar = rng.standard_normal((w.nx, w.batch))
    y_bar = rng.standard_normal((w.ny, w.batch))
    _, _, cache = ren.step(e, x, u)

    def step_and_vjp() -> None:
        _, _, c = ren.step(e, x, u)
        ren.step_vjp(x_next_bar, y_bar, c)

    t_step = time_call(lambda: ren.step(e, x, u), repeats, min_sample)["median"]
    t_vjp = time_call(lambda: ren.step_vjp(x_next_bar, y_bar, cache),
                      repeats, min_sample)["median"]
    t_both = time_call(step_and_vjp, repeats, min_sample)["median"]
    f_step = step_flops(w.nu, w.nx, w.nv, w.ny, w.batch)
    f_vjp = step_vjp_flops(w.nu, w.nx, w.nv, w.ny, w.batch, w.activation)
    single = bench_window(w, None, horizon, repeats, np.random.default_rng(SEED + 1))
    ens = bench_window(w, w.ensemble, horizon, repeats, np.random.default_rng(SEED + 2))
    return dict(
        workload=asdict(w),
        step=dict(seconds=t_step, flops=f_step, gflops=f_step / t_step / 1e9),
        step_vjp=dict(seconds=t_vjp, flops=f_vjp, gflops=f_vjp / t_vjp / 1e9),
        step_and_vjp=dict(seconds=t_both, flops=f_step + f_vjp,
                          gflops=(f_step + f_vjp) / t_both / 1e9),
        vjp_over_step=t_vjp / t_step,
        window=single,
        ensemble_window=ens,
        ensemble_speedup=single["seconds"] / ens["seconds_per_model"],
    )


# ---------------------------------------------------------------------------------
# Report
# ---------------------------------------------------------------------------------

def run(workloads: Sequence[Workload], repeats: int, horizon: int, gemm_size: int,
        min_sample: float, progress: bool = False,
        configured: dict[str, Any] | None = None) -> dict[str, Any]:
    """Machine information, the dgemm reference and every workload's numbers.

    ``configured``: what :func:`youla_ref.fast.configure` returned, for the report.
    """
    blas = blas_report(configured)
    gemm = dgemm_rate(gemm_size, max(repeats, 3))
    gemm["gflops_per_core"] = gemm["gflops"] / blas["threads"] if blas["threads"] else None
    results = []
    for w in workloads:
        if progress:
            print(f"  timing {w.name} ...", file=sys.stderr, flush=True)
        r = bench_workload(w, repeats, horizon, min_sample)
        for key in ("step", "step_vjp", "step_and_vjp", "window", "ensemble_window"):
            r[key]["fraction_of_dgemm"] = r[key]["gflops"] / gemm["gflops"]
        results.append(r)
    return dict(machine=machine_report(), blas=blas, dgemm=gemm, repeats=repeats,
                horizon=horizon, min_sample=min_sample, seed=SEED, results=results)


def format_report(res: dict[str, Any]) -> str:
    """Fixed-width text tables of :func:`run`'s results."""
    m, blas, g = res["machine"], res["blas"], res["dgemm"]
    per_core = f"{g['gflops_per_core']:.1f}" if g["gflops_per_core"] else "n/a"
    lines = [
        format_machine(m),
        f"BLAS: {blas['library']}  ({blas['config']})",
        f"BLAS threads in effect: {blas['threads']}  [{blas['threads_source']}]; "
        f"{blas['setting']}",
        f"dgemm {g['size']}x{g['size']} @ {g['size']}x{g['size']} float64: "
        f"{1e3 * g['seconds']:.4g} ms median -> {g['gflops']:.1f} GFLOP/s "
        f"({per_core} per core, best sample {g['gflops_best']:.1f})",
        f"medians over {res['repeats']} samples; seed {res['seed']}; "
        "flop counts as in the bench_ren.py docstring",
        "",
        "One step (single model):  times in us, kflop per call, GF/s = GFLOP/s, "
        "%gemm = fraction of the dgemm rate",
    ]
    head = (f"{'workload':<10} {'nx':>3} {'nv':>4} {'batch':>5} | {'step':>8} {'vjp':>8} "
            f"{'step+vjp':>9} {'vjp/step':>8} | {'kflop':>8} {'kflop':>9} | "
            f"{'GF/s':>6} {'GF/s':>8} | {'%gemm':>6} {'%gemm':>8}")
    sub = (f"{'':<10} {'':>3} {'':>4} {'':>5} | {'':>8} {'':>8} {'':>9} {'':>8} | "
           f"{'step':>8} {'step+vjp':>9} | {'step':>6} {'step+vjp':>8} | "
           f"{'step':>6} {'step+vjp':>8}")
    lines += [head, sub, "-" * len(head)]
    for r in res["results"]:
        w, s, v, b = r["workload"], r["step"], r["step_vjp"], r["step_and_vjp"]
        lines.append(
            f"{w['name']:<10} {w['nx']:>3} {w['nv']:>4} {w['batch']:>5} | "
            f"{1e6 * s['seconds']:>8.1f} {1e6 * v['seconds']:>8.1f} {1e6 * b['seconds']:>9.1f} "
            f"{r['vjp_over_step']:>8.2f} | {s['flops'] / 1e3:>8.1f} {b['flops'] / 1e3:>9.1f} | "
            f"{s['gflops']:>6.2f} {b['gflops']:>8.2f} | "
            f"{100 * s['fraction_of_dgemm']:>5.1f}% {100 * b['fraction_of_dgemm']:>7.1f}%")
    lines += ["", f"One {res['horizon']}-step window, rollout + rollout_vjp:  times in ms; "
              "d2e = direct_to_explicit + its VJP (once per window, not in GF/s)"]
    head = (f"{'workload':<10} | {'window':>8} {'GF/s':>6} {'%gemm':>6} {'d2e':>6} | "
            f"{'S':>3} {'ensemble':>9} {'per seed':>8} {'GF/s':>6} {'%gemm':>6} "
            f"{'d2e':>6} {'speedup':>7}")
    lines += [head, "-" * len(head)]
    for r in res["results"]:
        w1, we = r["window"], r["ensemble_window"]
        lines.append(
            f"{r['workload']['name']:<10} | {1e3 * w1['seconds']:>8.1f} {w1['gflops']:>6.2f} "
            f"{100 * w1['fraction_of_dgemm']:>5.1f}% {1e3 * w1['direct_to_explicit_seconds']:>6.2f} | "
            f"{we['models']:>3} {1e3 * we['seconds']:>9.1f} {1e3 * we['seconds_per_model']:>8.1f} "
            f"{we['gflops']:>6.2f} {100 * we['fraction_of_dgemm']:>5.1f}% "
            f"{1e3 * we['direct_to_explicit_seconds']:>6.2f} {r['ensemble_speedup']:>6.2f}x")
    lines.append("speedup = single-model window / ensemble window per seed")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Parse options, run, print the tables, optionally save JSON; return the results."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=None,
                        help="timed samples per measurement (default 9, 3 with --quick)")
    parser.add_argument("--quick", action="store_true",
                        help="fewer and shorter samples, for smoke tests")
    parser.add_argument("--json", type=Path, default=None, help="also save the numbers here")
    parser.add_argument("--workloads", nargs="+", choices=sorted(WORKLOADS),
                        default=list(PAPER_WORKLOADS))
    parser.add_argument("--horizon", type=int, default=200, help="window length (steps)")
    parser.add_argument("--gemm-size", type=int, default=1024,
                        help="n of the n x n dgemm reference")
    parser.add_argument("--blas-threads", type=int, default=1,
                        help="BLAS threads for youla_ref.fast.configure (default 1, as the "
                             "figures run)")
    args = parser.parse_args(argv)
    repeats = args.repeats if args.repeats is not None else (3 if args.quick else 9)
    if repeats < 1 or args.horizon < 1 or args.gemm_size < 1 or args.blas_threads < 1:
        parser.error("--repeats, --horizon, --gemm-size and --blas-threads must be >= 1")
    configured = fast.configure(blas_threads=args.blas_threads)
    res = run([WORKLOADS[name] for name in args.workloads], repeats, args.horizon,
              args.gemm_size, min_sample=1e-3 if args.quick else 1e-2, progress=True,
              configured=configured)
    print(format_report(res))
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(res, indent=2))
        print(f"saved {args.json}")
    return res


if __name__ == "__main__":
    main()
