"""Figure plumbing: the shared averages, the results cache, and Figs 7/8 end to end at
a tiny scale (train, save, re-plot from the cache)."""
from __future__ import annotations

import numpy as np
import pytest

from paper_figures import common, fig07_nonlinear, fig08_doyle


def test_moving_average_is_trailing_with_a_growing_start():
    """experiments.md Sec. 3.9: entry i averages entries max(1, i-99)..i (here n = 3)."""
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
