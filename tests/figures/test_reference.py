"""The committed paper-scale results (``paper_figures/reference/``) and ``--from-reference``.

A figure that trains writes a shrunken copy of its paper-scale results to
``paper_figures/reference/results/<name>_paper.npz``; ``--from-reference`` draws from it
without training. Each committed copy must load, and the parameters it stores must
reproduce the costs it stores to 1e-9; the whole folder stays within its size budget.
"""
from __future__ import annotations

import importlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from paper_figures import common, fig07_nonlinear, fig08_doyle

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "paper_figures" / "reference"
COMMITTED = sorted((REFERENCE / "results").glob("*_paper.npz"))
BUDGET_BYTES = 3_000_000          # runs/ + results/: about 3 MB in all

TINY8 = dict(fig08_doyle.SETTINGS["quick"], epochs=8, batch=4, window=50, episode=100,
             checkpoints=(2, 4), panel_epochs=(2, 4, 8), ref_batch=4, test_batch=3, average=2)


def _assert_reproduced(module, results, epochs=None):
    pairs = module.reproduce(results, epochs)
    assert pairs, "nothing to reproduce"
    for label, recomputed, stored in pairs:
        np.testing.assert_allclose(recomputed, stored, rtol=1e-9, atol=0, err_msg=label)


def test_paper_scale_writes_a_reference_that_redraws_and_reproduces(monkeypatch, tmp_path):
    monkeypatch.setitem(fig08_doyle.SETTINGS, "paper", TINY8)
    monkeypatch.setattr(common, "REFERENCE_RESULTS", tmp_path / "reference")
    written = fig08_doyle.run("paper", tmp_path / "figs", cache=tmp_path / "cache")
    ref = tmp_path / "reference" / "fig08_doyle_paper.npz"
    assert ref in written
    results = common.load_results(ref)
    T = 3 * TINY8["episode"]
    assert int(results["panel_length"]) == T and results["panel_index"][-1] == T - 1
    assert results["panel_youla"].shape == (3, len(results["panel_index"]))
    _assert_reproduced(fig08_doyle, results)                      # every panel epoch
    drawn = fig08_doyle.run("paper", tmp_path / "redrawn", cache=tmp_path / "empty",
                            from_reference=True)
    assert [p.suffix for p in drawn] == [".pdf", ".png"]          # drawn, nothing computed


def test_fig7_reference_reproduces_seed_0s_final_test_cost(monkeypatch, tmp_path):
    tiny = dict(fig07_nonlinear.SETTINGS["quick"], seeds=2, epochs=4, batch=4, test_batch=4,
                test_every=2, plot_epochs=4)
    monkeypatch.setitem(fig07_nonlinear.SETTINGS, "paper", tiny)
    monkeypatch.setattr(common, "REFERENCE_RESULTS", tmp_path / "reference")
    fig07_nonlinear.run("paper", tmp_path / "figs", cache=tmp_path / "cache")
    results = common.load_results(tmp_path / "reference" / "fig07_nonlinear_paper.npz")
    assert results["test_cost"].dtype == np.float32                # the shrunken copy
    _assert_reproduced(fig07_nonlinear, results)
    assert (tmp_path / "cache" / "fig07_runs" / "paper.npz").exists()   # resumable run file


def test_from_reference_needs_the_paper_scale():
    with pytest.raises(ValueError, match="paper scale"):
        fig08_doyle.run("quick", from_reference=True)


@pytest.mark.parametrize("path", COMMITTED, ids=[p.name for p in COMMITTED])
def test_committed_reference_reproduces_its_final_costs(path):
    module = importlib.import_module(f"paper_figures.{path.name.removesuffix('_paper.npz')}")
    results = common.load_results(path)
    final = results["config"]["panel_epochs"][-1]
    _assert_reproduced(module, results, epochs=(final,))


def test_reference_folder_is_within_its_budget():
    files = [p for d in ("runs", "results") for p in (REFERENCE / d).glob("*") if p.is_file()]
    total = sum(p.stat().st_size for p in files)
    assert total < BUDGET_BYTES, f"paper_figures/reference/ runs and results: {total / 1e6:.2f} MB"


def test_cli_from_reference_without_a_reference_is_one_line(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "paper_figures", "fig7", "--from-reference", "--out", str(tmp_path)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
        env={**os.environ, "MPLBACKEND": "Agg"})
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "python -m paper_figures fig7 --scale paper" in lines[0], result.stderr
