"""Training windows of two source trees, timed interleaved: before / after a change.

    git worktree add ../before <commit>        # or: git archive <commit> | tar -x -C ../before
    python benchmarks/compare_trees.py ../before . --rounds 5

For each workload of ``bench_rollout.py`` (paper sizes, T = 200, one seed and the paper's
ensemble) it times ``youla_ref.fast.loss_and_grad`` as training calls it, in a fresh
process per tree and round (``PYTHONPATH`` set to the tree), alternating the trees round
after round, so that a shared machine's drifting speed touches both alike. It prints the
best time of each tree over the rounds (each round's own time is the best of
``--repeats`` calls after a warm-up) and their ratio, after / before. Both trees must
have ``benchmarks/bench_rollout.py`` with ``build`` and ``draw``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

WORKLOADS = ("nonlinear:1", "nonlinear:10", "cartpole:1", "cartpole:6", "doyle:1", "doyle:10")

_CHILD = r'''
import json, sys, time
sys.path.insert(0, "benchmarks")
import numpy as np
import bench_rollout as br
from youla_ref import fast, models, loop
fast.configure()
out = {}
for spec in SPECS:
    name, n = spec.split(":")
    ens = None if int(n) == 1 else int(n)
    w = br.WORKLOADS[name]
    rngs = [np.random.default_rng(br.SEED + s) for s in range(int(n))]
    task, policy, theta = br.build(w, rngs[0] if ens is None else rngs, ens)
    x0, W, V = br.draw(w, rngs, ens, w.batch, 200)
    s0 = loop.initial_state(task, policy, models.prepare(theta)[0], x0)
    fast.loss_and_grad(task, policy, theta, s0, W, V)
    best = float("inf")
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        fast.loss_and_grad(task, policy, theta, s0, W, V)
        best = min(best, time.perf_counter() - t0)
    out[spec] = best
print(json.dumps(out))
'''


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("before", type=Path, help="source tree before the change")
    parser.add_argument("after", type=Path, help="source tree after the change")
    parser.add_argument("--rounds", type=int, default=3, help="rounds per tree (default 3)")
    parser.add_argument("--repeats", type=int, default=5, help="calls per round (default 5)")
    parser.add_argument("--workloads", nargs="+", default=list(WORKLOADS),
                        help="name:seeds, e.g. nonlinear:10 (default: all six)")
    args = parser.parse_args(argv)
    if args.rounds < 1 or args.repeats < 1:
        parser.error("--rounds and --repeats must be >= 1")
    trees = [args.before.resolve(), args.after.resolve()]
    for tree in trees:
        if not (tree / "benchmarks" / "bench_rollout.py").exists():
            parser.error(f"{tree} has no benchmarks/bench_rollout.py")
    code = _CHILD.replace("SPECS", repr(args.workloads)).replace("REPEATS", str(args.repeats))
    times: dict = {str(t): {} for t in trees}
    for r in range(args.rounds):
        for tree in trees:
            print(f"round {r + 1}/{args.rounds}: {tree}", file=sys.stderr, flush=True)
            done = subprocess.run([sys.executable, "-c", code], cwd=tree, capture_output=True,
                                  text=True, env={**os.environ, "PYTHONPATH": str(tree)})
            if done.returncode:
                sys.exit(f"{tree}: the timing process failed:\n{done.stderr}")
            for spec, t in json.loads(done.stdout.strip().splitlines()[-1]).items():
                times[str(tree)].setdefault(spec, []).append(t)
    print(f"{'workload':<14} {'before ms':>10} {'after ms':>10} {'after/before':>13}")
    result = {}
    for spec in args.workloads:
        a, b = (min(times[str(t)][spec]) for t in trees)
        result[spec] = dict(before=a, after=b, ratio=b / a)
        print(f"{spec:<14} {1e3 * a:>10.1f} {1e3 * b:>10.1f} {b / a:>13.2f}")
    return result


if __name__ == "__main__":
    main()
