"""Smoke test of benchmarks/bench_ren.py: it runs end to end and its numbers make sense.

No timing thresholds (the machine may be shared); only that every time, flop count
and rate is a positive finite number, that the flop bookkeeping is consistent, and
that --json saves what main() returns.
"""
from __future__ import annotations

import importlib.util
import json
import math
import sys
from pathlib import Path

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_ren.py"


def _load_bench():
    """Import bench_ren.py from its path (benchmarks/ is not a package)."""
    spec = importlib.util.spec_from_file_location("bench_ren", BENCH)
    module = importlib.util.module_from_spec(spec)
    sys.modules["bench_ren"] = module   # dataclasses look their module up here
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
