"""The committed paper-scale results (``paper_figures/reference/``) and ``--from-reference``.

A figure that trains writes a shrunken copy of its paper-scale results to
``paper_figures/reference/results/<name>_paper.npz``; ``--from-reference`` draws from it
without training. Each committed copy must load, and the parameters it stores must
reproduce the costs it stores to 1e-9; the whole folder stays within its size budget.
"""
from __future__ import annotations

import importlib
from pathlib import Path

import numpy as np
import pytest

from _cartpole import TINY_CARTPOLE
from paper_figures import (cartpole_runs, common, fig07_nonlinear, fig08_doyle, fig10_cartpole,
                           fig11_trajectories, fig12_ablation)

REPO = Path(__file__).resolve().parents[2]
REFERENCE = REPO / "paper_figures" / "reference"
COMMITTED = sorted((REFERENCE / "results").glob("*_paper.npz"))
SUMMARIES = sorted((REFERENCE / "runs").glob("paper_*.npz"))
# runs/ + results/: about 3.6 MB when every paper-scale run is in, 2.2 MB of it the six
# rolled-out cart-pole models in single precision (docs/reproduction.md, the folder's budget)
BUDGET_BYTES = 3_800_000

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
    assert "u_youla" not in results                                # (b) left out ...
    _assert_reproduced(fig07_nonlinear, results)
    full = common.load_results(tmp_path / "cache" / "figures" / "fig07_nonlinear_paper.npz")
    expanded = fig07_nonlinear.expand(results)                     # ... and recomputed
    for key in fig07_nonlinear.ROLLOUT_KEYS:
        np.testing.assert_allclose(expanded[key], full[key], rtol=0, atol=1e-12, err_msg=key)
    assert (tmp_path / "cache" / "fig07_runs" / "paper.npz").exists()   # resumable run file


def test_from_reference_needs_the_paper_scale():
    with pytest.raises(ValueError, match="paper scale"):
        fig08_doyle.run("quick", from_reference=True)


def test_cartpole_paper_scale_writes_summaries_and_copies_that_redraw(monkeypatch, tmp_path):
    """At a tiny 'paper' scale: Figs 10-12 train the five runs and the black-box LSTM, each
    finished run writes its summary with the model the figures roll out (seed 2; the
    black-box LSTM's best run), whose stored test cost that model reproduces; each figure
    writes a committed copy, and --from-reference redraws it with an empty cache."""
    monkeypatch.setitem(cartpole_runs.SETTINGS, "paper", TINY_CARTPOLE)
    monkeypatch.setattr(common, "REFERENCE_RESULTS", tmp_path / "results")
    monkeypatch.setattr(cartpole_runs, "REFERENCE_RUNS", tmp_path / "runs")
    for module in (fig10_cartpole, fig11_trajectories, fig12_ablation):
        written = module.run("paper", tmp_path / "figs", cache=tmp_path / "cache")
        assert tmp_path / "results" / f"{module.NAME}_paper.npz" in written
    bb = cartpole_runs.bb_key("bb_lstm", TINY_CARTPOLE["bb_learning_rates"][0])
    for key in cartpole_runs.MAIN_ARCHITECTURES + (bb,):           # Fig 10b rolls out all six
        summary = cartpole_runs.read_run_summary("paper", key)
        assert summary["config"]["epochs_done"] == TINY_CARTPOLE["epochs"]
        assert summary["model_theta"].dtype == np.float32
        _assert_summary_reproduced(summary)
        # the rounded model is the trained one to single precision
        np.testing.assert_allclose(summary["model_test_cost"], summary["model_test_cost_trained"],
                                   rtol=1e-5)
        if key != bb:
            assert int(summary["model_seed"]) == cartpole_runs.BEST_SEED
    # the black-box LSTM's stored model is its best run (Fig 13's highlighted run)
    summary = cartpole_runs.read_run_summary("paper", bb)
    best = cartpole_runs.best_run(summary["test_cost"])[0]
    assert int(summary["model_seed"]) == TINY_CARTPOLE["seeds"][best]
    # Fig 11's copy keeps no trajectories: they are rolled out again from the summaries'
    # (rounded) seed-2 models, and agree with the trained models' to rounding
    copy = common.load_results(tmp_path / "results" / "fig11_trajectories_paper.npz")
    assert not any(k.startswith(("xc_yr", "u_yr")) for k in copy)
    full = common.load_results(tmp_path / "cache" / "figures" / "fig11_trajectories_paper.npz")
    again = fig11_trajectories.expand(copy)
    for key in ("xc_yr", "u_yr", "xc_fl", "u_fl"):
        scale = np.abs(full[key]).max()
        np.testing.assert_allclose(again[key], full[key], rtol=0, atol=1e-5 * scale, err_msg=key)
    long = common.load_results(tmp_path / "results" / "fig10_cartpole_paper.npz")
    assert long["long_yr"].shape == long["long_index"].shape and long["long_index"][0] == 0
    assert long["long_index"][-1] == int(long["long_length"]) - 1
    for module in (fig10_cartpole, fig11_trajectories, fig12_ablation):
        drawn = module.run("paper", tmp_path / "redrawn", cache=tmp_path / "empty",
                           from_reference=True)
        assert [p.suffix for p in drawn] == [".pdf", ".png"]
    assert not (tmp_path / "empty").exists()                      # nothing computed


def _assert_summary_reproduced(summary):
    for label, recomputed, stored in cartpole_runs.reproduce_seed(summary):
        np.testing.assert_allclose(recomputed, stored, rtol=1e-9, atol=0, err_msg=label)


def _assert_drawn_from_the_shipped_runs(results):
    """A cart-pole figure's copy holds the same test-cost curves (test_<key>, at the same
    epochs) as the committed summary of each run it draws, and Fig 10b's black-box line
    is the run whose model that summary stores."""
    keys = [k.removeprefix("test_") for k in results if k.startswith("test_") and k != "test_epochs"]
    for key in keys:
        summary = cartpole_runs.read_run_summary("paper", key)
        epochs = results.get(f"epochs_{key}", results["test_epochs"])
        np.testing.assert_array_equal(epochs, summary["test_epochs"], err_msg=key)
        np.testing.assert_array_equal(results[f"test_{key}"], summary["test_cost"], err_msg=key)
    black_box = results["config"].get("black_box")
    if black_box is not None:
        summary = cartpole_runs.read_run_summary("paper", black_box["key"])
        assert black_box["seed"] == summary["model_seed"]
        index = summary["config"]["seeds"].index(black_box["seed"])
        assert black_box["final_test_cost"] == summary["final_test_cost"][index]


@pytest.mark.parametrize("path", COMMITTED, ids=[p.name for p in COMMITTED])
def test_committed_reference_reproduces_its_final_costs(path):
    name = path.name.removesuffix("_paper.npz")
    module = importlib.import_module(f"paper_figures.{name}")
    results = common.load_results(path)
    if not hasattr(module, "reproduce"):         # Figs 10-13: their models are in runs/
        assert results["config"]["scale"] == "paper"
        _assert_drawn_from_the_shipped_runs(results)
        return
    # Fig 8: the last panel epoch only (every epoch: the tiny test above)
    epochs = (results["config"]["panel_epochs"][-1],) if name == "fig08_doyle" else None
    _assert_reproduced(module, results, epochs=epochs)


@pytest.mark.parametrize("path", SUMMARIES, ids=[p.name for p in SUMMARIES])
def test_committed_run_summary_loads_and_its_model_reproduces_its_test_cost(path):
    scale, key = path.stem.split("_", 1)
    summary = cartpole_runs.read_run_summary(scale, key)
    cfg = summary["config"]
    assert cfg["key"] == key and cfg["scale"] == scale == "paper"
    n_tests, seeds = summary["test_cost"].shape
    assert seeds == len(cfg["seeds"]) and summary["test_epochs"].shape == (n_tests,)
    assert summary["train_loss"].shape == (cfg["epochs_done"], seeds)
    assert summary["test_epochs"][-1] == cfg["epochs_done"]
    np.testing.assert_allclose(summary["test_cost"][-1], summary["final_test_cost"], rtol=1e-6)
    if "model_theta" in summary:
        _assert_summary_reproduced(summary)


def test_reference_folder_ships_results_and_run_summaries():
    """The committed copies and summaries are in the checkout (a fresh clone included: the
    parametrized tests above would otherwise be skipped without a word)."""
    assert COMMITTED, "no paper_figures/reference/results/*_paper.npz in this checkout"
    assert SUMMARIES, "no paper_figures/reference/runs/paper_*.npz in this checkout"


def test_reference_folder_is_within_its_budget():
    files = [p for d in ("runs", "results") for p in (REFERENCE / d).glob("*") if p.is_file()]
    total = sum(p.stat().st_size for p in files)
    assert total < BUDGET_BYTES, f"paper_figures/reference/ runs and results: {total / 1e6:.2f} MB"


def test_cli_from_reference_without_a_reference_is_one_line(monkeypatch, capsys, tmp_path):
    """The figure command, with no committed copy to draw from: exit 1, one line naming
    the command that makes it."""
    from paper_figures.__main__ import main
    monkeypatch.setattr(common, "REFERENCE_RESULTS", tmp_path / "none")
    assert main(["fig7", "--from-reference", "--out", str(tmp_path)]) == 1
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "python -m paper_figures fig7 --scale paper" in lines[0], lines


def test_summary_curves_keep_double_precision_only_where_single_overflows():
    small = np.array([[1.0, np.inf], [np.nan, 3.0e38]])
    assert cartpole_runs.single_if_it_fits(small).dtype == np.float32
    huge = np.array([1.0, 4.3e128])
    kept = cartpole_runs.single_if_it_fits(huge)
    assert kept.dtype == np.float64 and kept[1] == 4.3e128
