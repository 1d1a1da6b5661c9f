"""Smoke tests of the benchmarks (bench_ren, bench_rollout, bench_cartpole, bench_training,
bench_fast):
they run end to end and their numbers make sense.

No timing thresholds (the machine may be shared); only that every time, flop count
and rate is a positive finite number, that the flop bookkeeping is consistent, and
that --json saves what main() returns.

They take a few minutes and call ``youla_ref.fast.configure()`` in the test process
(each benchmark's main does), so they are out of the default run: select them with
``python -m pytest -m bench tests/bench``.
"""
from __future__ import annotations

import importlib.util
import json
import math
import os
import platform
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.bench

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"


def _load_bench(name: str = "bench_ren"):
    """Import benchmarks/<name>.py from its path (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location(name, BENCHMARKS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module   # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


def _numbers(tree, path=""):
    """(path, value) of every int/float leaf of a nested dict (bools excluded)."""
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from _numbers(value, f"{path}.{key}")
    elif isinstance(tree, (int, float)) and not isinstance(tree, bool):
        yield path, tree


def test_bench_ren_quick_tiny(tmp_path):
    bench = _load_bench()
    out = tmp_path / "bench.json"
    horizon = 3
    res = bench.main(["--quick", "--workloads", "tiny", "--horizon", str(horizon),
                      "--gemm-size", "64", "--repeats", "2", "--json", str(out)])
    (r,) = res["results"]
    measured = {k: r[k] for k in ("step", "step_vjp", "step_and_vjp", "window",
                                  "ensemble_window", "vjp_over_step", "ensemble_speedup")}
    measured["dgemm"] = {k: v for k, v in res["dgemm"].items() if v is not None}
    values = list(_numbers(measured))
    assert len(values) >= 30
    for path, value in values:
        assert math.isfinite(value) and value > 0, f"{path} = {value}"

    # flop bookkeeping: step + vjp, horizon steps per window, S models per ensemble
    w = r["workload"]
    assert r["step_and_vjp"]["flops"] == r["step"]["flops"] + r["step_vjp"]["flops"]
    assert r["window"]["flops"] == horizon * r["step_and_vjp"]["flops"]
    assert r["ensemble_window"]["flops"] == w["ensemble"] * r["window"]["flops"]
    assert r["ensemble_window"]["models"] == w["ensemble"] == 2

    assert json.loads(out.read_text()) == json.loads(json.dumps(res))

    # main called fast.configure(): its result is reported, with the threads in effect
    configured = res["blas"]["configure"]
    assert configured["blas_threads"] == 1
    assert set(configured) == {"blas_threads", "blas_libraries", "malloc_tuned"}
    if configured["blas_libraries"]:       # it reached a loaded OpenBLAS
        assert res["blas"]["threads"] == 1
    assert "youla_ref.fast.configure()" in bench.format_report(res)


def test_bench_rollout_quick_doyle(tmp_path):
    bench = _load_bench("bench_rollout")
    out = tmp_path / "rollout.json"
    horizon = 3
    res = bench.main(["--quick", "--workloads", "doyle", "--horizon", str(horizon),
                      "--gemm-size", "64", "--repeats", "1", "--json", str(out)])
    r = res["results"]["doyle"]
    single, ens = r["single"], r["ensemble"]
    timings = [t for s in (single, ens) for t in s["paths"].values()]
    assert single["path"] in single["paths"] and ens["models"] == 10
    for t in timings:   # backward is a difference of medians: its sign is not asserted
        for key in ("window", "forward", "gflops_window", "gflops_forward", "fraction_of_dgemm"):
            assert math.isfinite(t[key]) and t[key] > 0, f"{key} = {t[key]}"
        assert t["backward"] == t["window"] - t["forward"]
        assert math.isclose(t["backward_over_forward"], t["backward"] / t["forward"])

    # flop bookkeeping: forward + backward, S models per ensemble, REN part inside
    f1, fS = single["flops"], ens["flops"]
    assert f1["window"] == f1["forward"] + f1["backward"]
    assert all(fS[k] == 10 * f1[k] for k in f1)
    assert 0 < f1["ren"] < f1["window"]

    # projection: Doyle has no test rollouts; 2 runs x 4000 windows scaled to T = 200
    p = r["projection"]
    assert p["tests"] == 0 and p["test_seconds"] == 0.0
    assert math.isclose(p["train_seconds"], 2 * 4000 * ens["window"] * 200 / horizon)
    assert p["total_seconds"] == p["train_seconds"] + p["test_seconds"]

    assert json.loads(out.read_text()) == json.loads(json.dumps(res))
    assert res["blas"]["configure"]["blas_threads"] == 1     # main called fast.configure()


def test_bench_cartpole_quick(tmp_path):
    bench = _load_bench("bench_cartpole")
    out = tmp_path / "cartpole.json"
    res = bench.main(["--quick", "--architectures", "yr", "fl", "bb_mlp", "--reference",
                      "--repeats", "2", "--json", str(out)])
    assert set(res["architectures"]) == {"yr", "fl", "bb_mlp"}
    assert res["machine"]["cpu"] and res["machine"]["cpus"] >= 1    # timings name the CPU
    assert res["machine"]["cpu"] in bench.format_report(res)
    for path, value in _numbers(res["architectures"]):
        assert math.isfinite(value) and value > 0, path
    r = res["architectures"]["yr"]
    s = res["settings"]
    expected = (s["epochs"] * r["window_seconds"]
                + (s["epochs"] // s["test_every"] + 1) * r["test_seconds"]) / 3600
    assert math.isclose(r["run_hours"], expected, rel_tol=1e-12)
    # the floor (matrix products and tanh alone) beside the LSTM and MLP windows only
    assert "floor_seconds" not in r and "reference_seconds" in r
    for name in ("fl", "bb_mlp"):
        r = res["architectures"][name]
        assert r["floor_min"] <= r["floor_seconds"] and r["window_min"] <= r["window_seconds"]
        assert math.isclose(r["window_over_floor"], r["window_min"] / r["floor_min"])
        assert math.isclose(r["reference_run_hours"], r["run_hours"] + s["epochs"] * (
            r["reference_seconds"] - r["window_seconds"]) / 3600, rel_tol=1e-9)
    assert "window/floor" in bench.format_report(res)
    assert math.isclose(res["fig_13_hours"], 5 * res["architectures"]["bb_mlp"]["run_hours"])
    assert json.loads(out.read_text())["architectures"].keys() == res["architectures"].keys()
    assert res["blas"]["configure"]["blas_threads"] == 1     # main called fast.configure()


def _malloc_tunable() -> bool:
    """Whether fast.configure(keep_freed_memory=True) can tune malloc in a worker: glibc,
    and no MALLOC_*_THRESHOLD_ set by the user (configure then leaves malloc alone)."""
    return (platform.libc_ver()[0] == "glibc"
            and not any(v in os.environ for v in ("MALLOC_MMAP_THRESHOLD_",
                                                  "MALLOC_TRIM_THRESHOLD_")))


def test_bench_training_quick(tmp_path):
    bench = _load_bench("bench_training")
    out = tmp_path / "bench.json"
    res = bench.main(["--quick", "--epochs", "2", "--runs", "lr", "yr",
                      "--json", str(out)])
    assert set(res["modes"]) == {"tuned", "system"}
    assert res["machine"]["cpu"] in bench.format_report(res)          # timings name the CPU
    for mode, m in res["modes"].items():
        assert m["malloc_tuned"] == (mode == "tuned" and _malloc_tunable())
        assert m["blas_threads"] in (1, None)       # None: OpenBLAS could not be queried
        assert set(m["alone"]) == set(m["together"]) == {"lr", "yr"}
        for path, value in _numbers(m):
            assert math.isfinite(value) and value > 0, f"{mode}{path} = {value}"
    assert json.loads(out.read_text()) == res


def test_bench_fast_quick_tiny():
    """bench_fast: every fast path agrees with its reference (it checks to 1e-12 before
    timing) and every time is a positive finite number."""
    bench = _load_bench("bench_fast")
    rows = bench.main(["--workloads", "tiny", "--quick", "--horizon", "5", "--repeats", "1"])
    assert {(r["models"], r["what"]) for r in rows} == {(1, "equilibrium"), (1, "window"),
                                                        (2, "equilibrium"), (2, "window")}
    for r in rows:
        assert math.isfinite(r["reference"]) and r["reference"] > 0
        assert math.isfinite(r["fast"]) and r["fast"] > 0
