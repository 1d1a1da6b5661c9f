"""Figure plumbing: the shared averages, the results cache, Figs 7/8 end to end at
a tiny scale (train, save, re-plot from the cache), and Fig 9's curves."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from paper_figures import __main__ as registry
from paper_figures import common, fig07_nonlinear, fig08_doyle, fig09_bode


def test_moving_average_is_trailing_with_a_growing_start():
    """Fig 8a's moving average (docs/experiments.md): entry i averages entries
    max(1, i-99)..i (here n = 3)."""
    y = np.array([1.0, 2.0, 6.0, 3.0, 9.0])
    np.testing.assert_allclose(common.moving_average(y, 3), [1.0, 1.5, 3.0, 11 / 3, 6.0])
    Y = np.stack([y, 2 * y], axis=1)
    np.testing.assert_allclose(common.moving_average(Y, 3)[:, 1], 2 * common.moving_average(y, 3))


def test_running_average():
    g = np.array([4.0, 2.0, 0.0, 2.0])
    np.testing.assert_allclose(common.running_average(g), [4.0, 3.0, 2.0, 2.0])


def test_results_round_trip(tmp_path):
    path = common.save_results(tmp_path / "r.npz", {"a": np.arange(3.0), "config": {"k": 2}})
    back = common.load_results(path)
    np.testing.assert_array_equal(back["a"], np.arange(3.0))
    assert back["config"] == {"k": 2}
    with pytest.raises(FileNotFoundError, match="without --plot-only"):
        common.load_results(tmp_path / "missing.npz")


@pytest.mark.parametrize("module, tiny", [
    (fig07_nonlinear, dict(seeds=2, epochs=4, batch=3, test_batch=4, test_every=2,
                           plot_epochs=4)),
    (fig08_doyle, dict(seeds=2, epochs=8, batch=3, window=20, episode=40,
                       checkpoints=(1, 2, 3, 4), panel_epochs=(2, 4, 8), panel_seed=1,
                       ref_batch=3, test_batch=3, average=2)),
])
def test_figure_trains_saves_and_replots(module, tiny, tmp_path, monkeypatch):
    monkeypatch.setitem(module.SETTINGS, "quick", {**module.SETTINGS["quick"], **tiny})
    written = module.run("quick", tmp_path)
    assert [p.suffix for p in written] == [".npz", ".pdf", ".png"]
    assert all(p.stat().st_size > 0 for p in written)
    res = common.load_results(written[0])
    assert res["config"]["seeds"] == 2
    for key, value in res.items():
        if isinstance(value, np.ndarray) and value.dtype.kind == "f" and key.startswith(("J_", "test")):
            assert np.all(np.isfinite(value)), key
    replot = module.run("quick", tmp_path, plot_only=True)
    assert [p.suffix for p in replot] == [".pdf", ".png"]
    # the caption, in the PNG's metadata; Fig 7 says that (a) shows fewer epochs than trained
    from PIL import Image   # matplotlib's own dependency
    caption = Image.open(replot[1]).info["Description"]
    assert caption.startswith(f"Fig. {module.NAME[3:5].lstrip('0')} (quick scale)")
    if module is fig07_nonlinear:
        assert "Departure from the paper" in caption and "epochs 0-4" in caption


def test_every_method_has_one_colour_in_every_figure():
    """docs/experiments.md, plot conventions: the figures take the methods' colours from
    style.METHOD_COLOURS."""
    from paper_figures import fig10_cartpole, fig12_ablation, style
    C = style.METHOD_COLOURS
    assert len(set(C.values())) == len(C)                        # no two methods share one
    assert fig10_cartpole.SWEEP_STYLE["yr"]["color"] == fig12_ablation.COLOURS["yr"] == C["youla"]
    assert (fig10_cartpole.SWEEP_STYLE["fl"]["color"] == fig12_ablation.COLOURS["fr"]
            == C["residual"])
    assert fig10_cartpole.SWEEP_STYLE["base"]["color"] == C["base"]
    assert fig10_cartpole.SWEEP_STYLE["tv_lqg"]["color"] == C["lqg"]
    assert style.WONG[6] not in C.values()                       # too close to Youla's orange


REFERENCE_DIR = Path(common.__file__).resolve().parent / "reference"


@pytest.mark.parametrize("name", [n for n in registry.FIGURES if n != "tables"])
def test_every_figure_has_a_small_reference_png(name):
    """paper_figures/reference/ holds a PNG per figure: <module>.png for the diagrams and
    Fig 3, <module>_paper.png for Figs 7-13."""
    module = registry.FIGURES[name].rsplit(".", 1)[1]
    found = [p for p in (REFERENCE_DIR / f"{module}.png", REFERENCE_DIR / f"{module}_paper.png")
             if p.exists()]
    assert len(found) == 1, (name, found)
    limit = 150_000 if name == "fig3" else 400_000
    assert 0 < found[0].stat().st_size < limit


def test_fig9_bode_writes_files_and_shows_the_documented_features(tmp_path):
    """Fig 9 at quick scale: files written, re-plotted from the cache, and the curves'
    derivable features as docs/experiments.md states them. It prints levels to the dB
    (or 0.1 dB for the inverse filters and 14.5 dB), so levels are checked to half a
    unit of the printed digit; frequencies printed to 3 decimals to 1e-3 Hz (the log
    grid steps 0.21 %), "near 0.35 Hz" to 0.01 Hz."""
    written = fig09_bode.run("quick", tmp_path)
    assert [p.suffix for p in written] == [".npz", ".pdf", ".png"]
    assert all(p.stat().st_size > 0 for p in written)
    res = common.load_results(written[0])
    f, Gd, G, inv = res["freqs_hz"], res["Gd_db"], res["G_db"], res["inverse_db"]
    # masses, grey levels, frequency range (as the authors' figure draws them)
    np.testing.assert_allclose(res["masses"], np.linspace(0.14, 0.36, 20), rtol=1e-15)
    np.testing.assert_allclose(res["grey"], 0.75 - np.arange(20) * 0.65 / 19, rtol=1e-15)
    assert res["grey"][0] == pytest.approx(0.75) and res["grey"][-1] == pytest.approx(0.1)
    assert f[0] == pytest.approx(5e-3, rel=1e-12) and f[-1] == 25.0 and np.all(np.diff(f) > 0)
    # the x axis ends at Nyquist (where the discrete responses end), not at an empty 100 Hz
    assert res["config"]["x_range_hz"] == [5e-3, 25.0] and res["config"]["nyquist_hz"] == 25.0
    assert Gd.shape == G.shape == (20, f.size) and inv.shape == (2, f.size)
    assert np.all(np.isfinite(Gd)) and np.all(np.isfinite(G)) and np.all(np.isfinite(inv))

    def peak(curve):
        i = int(np.argmax(curve))
        return curve[i], f[i]

    # (a) G_d: heaviest mass -25 dB near 0.35 Hz, lightest -47 dB near 0.063 Hz
    level, where = peak(Gd[-1])
    assert abs(level + 25) < 0.5 and abs(where - 0.35) < 0.01
    level, where = peak(Gd[0])
    assert abs(level + 47) < 0.5 and abs(where - 0.063) < 1e-3
    # masses near nominal lie lowest (G_d = 0 at exactly 0.2, not on this grid)
    nearest = int(np.argmin(np.abs(res["masses"] - 0.2)))
    assert int(np.argmin(Gd.max(axis=1))) == nearest
    assert np.all((Gd[:, -1] > -190) & (Gd[:, -1] < -150))        # roll-off at Nyquist
    # (b) G: flat ~0 dB, resonance +21 dB (dark) / +14.5 dB (light), -80 dB at Nyquist
    assert np.all(np.abs(G[:, 0]) < 0.5)
    level, where = peak(G[-1])
    assert abs(level - 21) < 0.5 and abs(where - 0.35) < 0.01
    level, where = peak(G[0])
    assert abs(level - 14.5) < 0.05 and abs(where - 0.063) < 1e-3
    assert np.all(np.abs(G[:, -1] + 80) < 0.5)
    # the scaled inverse filters: -8.3 / +37.7 dB flat, -105...-110 / -62 dB at Nyquist
    assert abs(inv[0, 0] + 8.3) < 0.05 and -110 <= inv[0, -1] <= -105
    assert abs(inv[1, 0] - 37.7) < 0.05 and abs(inv[1, -1] + 62) < 0.5
    assert "1/100" in res["config"]["caption"] and "1/10 " in res["config"]["caption"]
    assert "1/100" in fig09_bode._inverse_label("a") and "1/10$" in fig09_bode._inverse_label("b")
    replot = fig09_bode.run("quick", tmp_path, plot_only=True)
    assert [p.suffix for p in replot] == [".pdf", ".png"]


def test_fig9_is_registered_in_paper_order():
    names = list(registry.FIGURES)
    assert registry.FIGURES["fig9"] == "paper_figures.fig09_bode"
    assert names.index("fig8") + 1 == names.index("fig9") < names.index("tables")
