"""Cart-pole runs and Figs 10-13 end to end at a tiny scale: the shared runs (parallel =
sequential, resumed = uninterrupted), the chunked mass sweep, and every figure trained,
saved and re-plotted from its cache."""
from __future__ import annotations

import numpy as np
import pytest

from paper_figures import (cartpole_runs, common, fig10_cartpole, fig11_trajectories,
                           fig12_ablation, fig13_blackbox)
from youla_ref import loop as cl
from youla_ref import fast, train, tree
from youla_ref.systems import cartpole as cp

from _cartpole import TINY_CARTPOLE as TINY


@pytest.fixture
def tiny(monkeypatch):
    monkeypatch.setitem(cartpole_runs.SETTINGS, "quick", TINY)
    return "quick"


def _silent(_line):
    pass


def test_architectures_train_as_if_sequential_with_one_continuing_generator(tiny, tmp_path):
    """The cart-pole protocol (docs/experiments.md): yr, lr, nf, fr, fl are created
    from one generator per seed, then trained in that order continuing it. The runs
    here start from advanced generators; lr must equal lr trained right after yr with
    the generator yr left behind."""
    _, yr = cartpole_runs.trained(tiny, "yr", tmp_path, _silent)
    _, lr = cartpole_runs.trained(tiny, "lr", tmp_path, _silent)
    policy, theta0, _ = cartpole_runs.initial(tiny, "lr")
    sequential = train.train(cartpole_runs.task(tiny), policy, theta0,
                             train.generators(yr.rng_states), cartpole_runs.config(tiny, "lr"),
                             cartpole_runs.test_set(tiny), **fast.TRAINING)   # as the runs train
    np.testing.assert_array_equal(tree.flatten(lr.theta), tree.flatten(sequential.theta))
    np.testing.assert_array_equal(np.array(lr.test_cost), np.array(sequential.test_cost))


def test_parallel_workers_give_the_same_runs_and_finished_runs_are_not_redone(tiny, tmp_path):
    keys = ["yr", "fl"]
    cartpole_runs.train_all(tiny, keys, tmp_path / "one", workers=1)
    cartpole_runs.train_all(tiny, keys, tmp_path / "two", workers=2)
    for key in keys:
        a = np.load(cartpole_runs.run_path(tiny, key, tmp_path / "one"))
        b = np.load(cartpole_runs.run_path(tiny, key, tmp_path / "two"))
        np.testing.assert_array_equal(a["theta"], b["theta"])
        np.testing.assert_array_equal(a["test_cost"], b["test_cost"])
    path = cartpole_runs.run_path(tiny, "yr", tmp_path / "one")
    stamp = path.stat().st_mtime_ns
    cartpole_runs.trained(tiny, "yr", tmp_path / "one", _silent)
    assert path.stat().st_mtime_ns == stamp


def test_bad_run_names_are_rejected():
    with pytest.raises(ValueError, match="unknown cart-pole run"):
        cartpole_runs.parse_key("bb_rnn_lr0.1")
    with pytest.raises(ValueError, match="unknown cart-pole run"):
        cartpole_runs.train_all("quick", ["yr", "zz"])


def test_mass_sweep_chunks_do_not_change_the_costs(tiny, tmp_path):
    """The blocked and chunked sweep (tiled noise per chunk) equals one batch of all
    masses, and one plain rollout per mass."""
    small = cartpole_runs.mass_sweep(tiny, ("base", "tv_lqg", "yr"), tmp_path, _silent, chunk=7,
                                     block_columns=4)          # 2 masses per block, 3 blocks
    big = cartpole_runs.mass_sweep(tiny, ("base", "tv_lqg", "yr"), tmp_path, _silent,
                                   chunk=10_000, block_columns=10_000)    # one block
    assert small["m_p"].size == 6
    for name in ("base", "tv_lqg", "yr"):
        np.testing.assert_allclose(small[name], big[name], rtol=1e-12)
    # one mass on its own, through the plain (unbatched) rollout
    s = cartpole_runs.settings(tiny)
    horizon = s["sweep_episodes"] * s["episode"]
    data = cp.sweep_set(s["sweep_batch"], horizon)
    m0 = small["m_p"][0]
    one = data._replace(m_p=np.full(s["sweep_batch"], m0))
    policy, model = cartpole_runs.best_controller(tiny, "yr", tmp_path, _silent)
    np.testing.assert_allclose(cartpole_runs.rollout_costs(policy, model, one).mean(),
                               small["yr"][0], rtol=1e-12)
    np.testing.assert_allclose(cartpole_runs.reference_costs("base", one).mean(),
                               small["base"][0], rtol=1e-12)


def test_mass_sweep_is_saved_per_controller_and_redone_for_a_retrained_model(tiny, tmp_path,
                                                                             monkeypatch):
    lines = []
    first = cartpole_runs.mass_sweep(tiny, ("base", "yr"), tmp_path, lines.append)
    assert sum("loaded" in line for line in lines) == 0
    lines.clear()
    again = cartpole_runs.mass_sweep(tiny, ("base", "yr"), tmp_path, lines.append)
    assert sum("loaded" in line and "_sweep_" in line for line in lines) == 2
    for name in ("base", "yr"):
        np.testing.assert_array_equal(again[name], first[name])
    # retrain yr with more epochs: its run file changes, so its sweep is redone
    cartpole_runs.run_path(tiny, "yr", tmp_path).unlink()
    monkeypatch.setitem(cartpole_runs.SETTINGS, "quick", dict(TINY, epochs=6))
    lines.clear()
    longer = cartpole_runs.mass_sweep(tiny, ("base", "yr"), tmp_path, lines.append)
    assert any("loaded" in line and "_sweep_base" in line for line in lines)
    assert not any("loaded" in line and "_sweep_yr" in line for line in lines)
    assert not np.array_equal(longer["yr"], first["yr"])
    np.testing.assert_array_equal(longer["base"], first["base"])


def test_summary_reads_the_saved_runs(tiny, tmp_path):
    _, state = cartpole_runs.trained(tiny, "yr", tmp_path, _silent)
    rows = cartpole_runs.summary(tiny, ["yr", "fl"], tmp_path)     # fl not trained: skipped
    assert [r["key"] for r in rows] == ["yr"]
    cost = np.array(state.test_cost)
    np.testing.assert_array_equal(rows[0]["final"], cost[-1])
    J_base = cartpole_runs.test_references(tiny)["J_base"]
    above = rows[0]["before_drop"]["above_base"] + rows[0]["after_drop"]["above_base"]
    assert above == int((cost > J_base).sum())
    assert rows[0]["before_drop"]["tests"] + rows[0]["after_drop"]["tests"] == cost.size
    lines = []
    cartpole_runs.print_summary(rows, lines.append)
    assert lines[2].startswith("| yr | 4 |")
    assert rows[0]["skipped"] == len(state.skipped) == 0 and lines[2].endswith("| 0 |")


def test_episode_costs_are_the_per_seed_rollout_costs(tiny, tmp_path):
    s = cartpole_runs.settings(tiny)
    costs = cartpole_runs.episode_costs(tiny, "yr", None, tmp_path)
    assert costs.shape == (len(s["seeds"]), s["long_episodes"])
    policy, model = cartpole_runs.best_controller(tiny, "yr", tmp_path, _silent)
    data = cp.test_set(cartpole_runs.TEST_SEED, s["batch"], s["long_episodes"] * s["episode"])
    g = cartpole_runs.rollout_costs(policy, model, data).mean(axis=-1)
    best = list(s["seeds"]).index(cartpole_runs.BEST_SEED)
    np.testing.assert_allclose(costs[best], g.reshape(-1, s["episode"]).mean(axis=1), rtol=1e-12)
    at_mass = cartpole_runs.episode_costs(tiny, "yr", 0.2, tmp_path)
    assert at_mass.shape == (len(s["seeds"]), s["sweep_episodes"])


def test_evaluation_cache_recomputes_on_a_different_fingerprint(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return np.arange(3.0) * len(calls)

    path = tmp_path / "value.npz"
    a = cartpole_runs.evaluation_cache(path, {"k": 1}, compute, None)
    b = cartpole_runs.evaluation_cache(path, {"k": 1}, compute, None)
    c = cartpole_runs.evaluation_cache(path, {"k": 2}, compute, None)
    assert len(calls) == 2
    np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(c, 2 * a)


def test_cost_sums_rejects_empty_noise_chunks():
    task = cp.task(cp.masses(2))
    policy = cl.Policy("youla")
    from youla_ref import models
    zero = models.zero_map(1, 1)
    state0 = cl.initial_state(task, policy, zero, np.zeros((4, 2)))
    with pytest.raises(ValueError, match="at least one step"):
        cl.cost_sums(task, policy, zero, state0, lambda t0, t1: (np.zeros((0, 4, 2)),
                                                                 np.zeros((0, 1, 2))), 5,
                     prepared=True)


def test_best_run_counts_non_finite_tests_as_infinite():
    curves = np.array([[5.0, 1.0], [4.0, np.inf], [3.0, 1.0]])
    assert cartpole_runs.best_run(curves, last=2) == (0, 3.5)


def test_screening_choice_scores_each_rate_by_its_best_seed_up_to_the_screen():
    class State:                                   # the two fields screening_choice reads
        def __init__(self, cost):
            self.test_epochs, self.test_cost = [0, 2, 4, 6], cost
    states = {1e-3: State([[9, 9], [9, 2], [9, 2], [9, 9]]),      # best seed: 2, 2 up to 4
              1e-2: State([[9, 9], [3, 9], [3, 9], [0, 0]])}      # 3, 3 up to 4; 0 at 6
    assert cartpole_runs.screening_choice(states, screen=4) == 1e-3
    assert cartpole_runs.screening_choice(states, screen=None) == 1e-2


def test_fig13_reduced_protocol_continues_only_the_chosen_rates(monkeypatch, tmp_path):
    monkeypatch.setitem(cartpole_runs.SETTINGS, "quick",
                        dict(TINY, epochs=4, bb_learning_rates=(1e-3, 1e-2), bb_screen_epochs=2))
    results = fig13_blackbox.compute("quick", tmp_path)
    for arch in cartpole_runs.BLACK_BOX:
        chosen = results["config"]["chosen"][arch]
        states = {}
        for rate in (1e-3, 1e-2):
            key = cartpole_runs.bb_key(arch, rate)
            assert results[f"epochs_{key}"][-1] == (4 if rate == chosen else 2), key
            states[rate] = cartpole_runs.trained("quick", key, tmp_path, _silent)[1]
        assert cartpole_runs.screening_choice(states, screen=2) == chosen
    assert "reduced protocol" in fig13_blackbox.description(results["config"])
    drawn = fig13_blackbox.plot(results, tmp_path / "figs")          # runs of both lengths
    assert [p.suffix for p in drawn] == [".pdf", ".png"]


@pytest.mark.parametrize("module", [fig10_cartpole, fig11_trajectories, fig12_ablation,
                                    fig13_blackbox])
def test_cartpole_figure_trains_saves_and_replots(module, tiny, tmp_path):
    written = module.run(tiny, tmp_path)
    assert [p.suffix for p in written] == [".npz", ".pdf", ".png"]
    res = common.load_results(written[0])
    for key, value in res.items():
        if key.startswith(("J_", "test_yr", "long_", "xc_")):
            assert np.all(np.isfinite(value)), key
    replot = module.run(tiny, tmp_path, plot_only=True)
    assert [p.suffix for p in replot] == [".pdf", ".png"]
    if module is fig13_blackbox:
        from PIL import Image   # matplotlib's own dependency
        assert "reconstruction" in Image.open(replot[1]).info["Description"]
        assert "reconstruction" in res["config"]["notice"]


def test_fig10b_rolls_out_the_best_black_box_lstm_of_fig13(tiny, tmp_path):
    """Fig 10b's black-box line is the chosen LSTM rate's best run (the seed with the lowest
    mean of its last 5 tests), rolled out on the long test set like the other lines."""
    results = fig10_cartpole.compute(tiny, tmp_path)
    bb = results["config"]["black_box"]
    _, state = cartpole_runs.trained(tiny, bb["key"], tmp_path, _silent)
    cost = np.array(state.test_cost)
    tail = np.where(np.isfinite(cost[-5:]), cost[-5:], np.inf).mean(axis=0)
    index = int(np.argmin(tail))
    assert bb["seed"] == TINY["seeds"][index]
    assert bb["final_test_cost"] == cost[-1, index]
    policy, _, _ = cartpole_runs.initial(tiny, bb["key"])
    model = fast.prepare_forward(train.select_seed(state.theta, index))[0]
    data = cp.test_set(cartpole_runs.TEST_SEED, TINY["batch"], TINY["long_episodes"] * TINY["episode"])
    g = cartpole_runs.rollout_costs(policy, model, data).mean(axis=-1)
    np.testing.assert_allclose(results["long_bb_lstm"], np.cumsum(g) / np.arange(1, len(g) + 1),
                               rtol=1e-12)
    assert "black-box LSTM" in fig10_cartpole.description(results["config"])


def _fig13_results(rates, screen, curve, seeds=(0, 1, 2), epochs=40):
    """Fig 13's results with every run of both models on the test-cost curve curve(n_tests)."""
    test_epochs = np.arange(0, epochs + 1, 5)
    Y = curve(test_epochs.size)[:, None] * np.ones(len(seeds))
    results = {"test_epochs": test_epochs, "test_yr": np.geomspace(300.0, 10.0, test_epochs.size)[:, None]
               * np.ones(len(seeds)), "J_base": np.array(386.7), "J_opt": np.array(1.73)}
    for arch in cartpole_runs.BLACK_BOX:
        for rate in rates:
            key = cartpole_runs.bb_key(arch, rate)
            results[f"test_{key}"], results[f"epochs_{key}"] = Y, test_epochs
    results["config"] = dict(scale="paper", bb_learning_rates=rates, bb_screen_epochs=screen,
                             epochs=epochs, seeds=seeds,
                             chosen={arch: rates[-1] for arch in cartpole_runs.BLACK_BOX})
    return results


def _draw_fig13(monkeypatch, results, tmp_path, inspect):
    """Draw Fig 13 and return inspect(fig), called on the finished figure as it is saved."""
    seen = []
    real_save = fig13_blackbox.save_figure

    def keep(fig, *args, **kwargs):
        seen.append(inspect(fig))
        return real_save(fig, *args, **kwargs)

    monkeypatch.setattr(fig13_blackbox, "save_figure", keep)
    fig13_blackbox.plot(results, tmp_path)
    return seen[0]


def _panel_texts(monkeypatch, results, tmp_path):
    """The texts written inside each of Fig 13's two panels."""
    return _draw_fig13(monkeypatch, results, tmp_path,
                       lambda fig: [[t.get_text() for t in ax.texts] for ax in fig.axes[:2]])


def test_fig13_says_so_when_every_run_stays_above_the_top(monkeypatch, tmp_path):
    """A panel whose every run is above the y-range at every test (all drawn on the top edge)
    carries a note giving the lowest test cost; a panel with a run inside the range has none."""
    lowest = 2.345e7
    results = _fig13_results((1e-3, 1e-2), None, lambda n: np.geomspace(1e12, lowest, n))
    texts = _panel_texts(monkeypatch, results, tmp_path)
    assert all(len(t) == 1 and "every run above $10^{6}$" in t[0] for t in texts), texts
    assert all(r"$2.3 \times 10^{7}$" in t[0] for t in texts), texts
    results = _fig13_results((1e-3, 1e-2), None, lambda n: np.geomspace(1e12, 50.0, n))
    assert _panel_texts(monkeypatch, results, tmp_path / "b") == [[], []]


@pytest.mark.parametrize("rates, screen", [((1e-3, 1e-2), None),
                                           ((1e-4, 3e-4, 1e-3, 3e-3, 1e-2), 400)])
def test_fig13_legend_clears_the_notice_and_the_panels(monkeypatch, tmp_path, rates, screen):
    """The legend below the panels (a line per rate) never covers the notice or the
    panels' tick labels, with the quick scale's two rates and the paper's five, and leaves
    no blank band above the notice (less than one of its lines)."""
    results = _fig13_results(rates, screen, lambda n: np.geomspace(1e8, 20.0, n))

    def boxes(fig):
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        foot = fig.axes[-1]
        return (foot.get_legend().get_window_extent(renderer),
                foot.texts[0].get_window_extent(renderer),
                [ax.get_tightbbox(renderer) for ax in fig.axes[:-1]])

    legend, notice, panels = _draw_fig13(monkeypatch, results, tmp_path, boxes)
    assert legend.y0 > notice.y1, (legend, notice)
    notice_line = notice.height / (1 + (screen is not None))
    assert legend.y0 - notice.y1 < notice_line, (legend, notice)
    for panel in panels:
        assert panel.y0 > legend.y1, (panel, legend)
