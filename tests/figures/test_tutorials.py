"""Every tutorial (a literate ``# %%`` script) runs top to bottom with plain ``python``,
and its claims hold.

A tutorial asserts what its prose claims, so a failing claim is a non-zero exit code.
Each ``tutorials/NN_*.py`` is run in a fresh subprocess from the repository root with a
non-interactive Matplotlib backend, two at a time (one per core, each with one BLAS
thread); each must exit with code 0, print its results, save at least one figure to
``tutorials/output/`` and finish within its time budget.

The eight tutorials take a few minutes together, so they are out of the default run
(marker ``tutorial``); ``.ci/run`` selects them: ``python -m pytest -m tutorial``.
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest

pytestmark = pytest.mark.tutorial

ROOT = Path(__file__).resolve().parents[2]
TUTORIALS = sorted((ROOT / "tutorials").glob("[0-9][0-9]_*.py"))
OUTPUT = ROOT / "tutorials" / "output"
BUDGET = 60.0    # seconds per tutorial on a 2-core machine (tutorials/README.md)
TIMEOUT = 240    # hard stop: a loaded CI machine may be 2x slower than the budget


def _run(path: Path) -> tuple[subprocess.CompletedProcess, float, float]:
    env = dict(os.environ, MPLBACKEND="Agg")
    # the repository root first on the path, so the checkout is imported even without
    # an editable install
    env["PYTHONPATH"] = os.pathsep.join(
        [str(ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
    started = time.time()
    result = subprocess.run([sys.executable, str(path)], cwd=ROOT, env=env,
                            capture_output=True, text=True, timeout=TIMEOUT)
    return result, started, time.time() - started


@pytest.fixture(scope="module")
def runs() -> dict[str, tuple[subprocess.CompletedProcess, float, float]]:
    with ThreadPoolExecutor(max_workers=2) as pool:
        return dict(zip((p.name for p in TUTORIALS), pool.map(_run, TUTORIALS)))


def test_there_are_eight_tutorials():
    """Guard: an empty glob would make the parametrised test below vacuous."""
    assert len(TUTORIALS) == 8, [p.name for p in TUTORIALS]


@pytest.mark.parametrize("path", TUTORIALS, ids=[p.name for p in TUTORIALS])
def test_tutorial_runs_and_its_claims_hold(path: Path, runs):
    result, started, seconds = runs[path.name]
    assert result.returncode == 0, (
        f"{path.name} exited with code {result.returncode}\n"
        f"--- stdout (tail) ---\n{result.stdout[-2000:]}\n"
        f"--- stderr (tail) ---\n{result.stderr[-4000:]}")
    assert result.stdout.strip(), f"{path.name} printed nothing"
    figures = [f for f in OUTPUT.glob(f"{path.stem}*.png") if f.stat().st_mtime >= started - 1]
    assert figures, f"{path.name} saved no figure tutorials/output/{path.stem}*.png"
    # two tutorials share the machine's two cores; a loaded machine may be up to 2x slower
    assert seconds < 2 * BUDGET, f"{path.name} took {seconds:.0f} s (budget {BUDGET:.0f} s)"
