"""Fig. 10: cart-pole costs (settings: docs/experiments.md).

(a) Test cost during training (min-max band over seeds and mean) of Youla-γREN and
Residual-LSTM, with the base controller and the time-varying LQG with known mass
(dashed). (b) Running time-average of the test cost of the seed-2 models over 12
training horizons, and of Fig 13's best black-box LSTM (the paper's Fig 13 caption
shows its rollouts here; the authors' code draws none). (c) Long-horizon (8 training
horizons) test cost against the pole mass for Youla-γREN, Residual-LSTM and the four
reference controllers (``cartpole.REFERENCES``; the six that the figure plots; the sweep
of docs/experiments.md also lists the three ablations, which no figure shows), all
masses batched (in blocks of whole masses). (a) and (b) have log cost axes (ours; on the
paper's linear axes the LQG line lies on the axis), and one legend serves all panels.

The models are the shared cart-pole runs (:mod:`paper_figures.cartpole_runs`), trained
or resumed here if needed.

    python -m paper_figures fig10 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import cartpole_runs as runs
from .cartpole_runs import BEST_SEED
from .common import band, figure_main, figure_runner, kept_steps, thinned
from .style import (CARTPOLE_FONT_SIZE_UNITS, CARTPOLE_FULL_WIDTH_UNITS, METHOD_COLOURS,
                    REFERENCE_LINESTYLE, apply_style, figsize, save_figure, units)

NAME = "fig10_cartpole"
LQG_LABEL = "LQG (known $m_p$)"
C = METHOD_COLOURS
SWEEP_STYLE = {     # panel (c): the six plotted controllers; (a) and (b) use the first four
    "yr": dict(color=C["youla"], label="Youla-$\\gamma$REN"),
    "fl": dict(color=C["residual"], label="Residual-LSTM"),
    "base": dict(color=C["base"], linestyle=REFERENCE_LINESTYLE, label="Base"),
    "tv_lqg": dict(color=C["lqg"], linestyle=REFERENCE_LINESTYLE, label=LQG_LABEL),
    "lti_lqg_known": dict(color=C["lti_lqg_known"], linestyle=REFERENCE_LINESTYLE, alpha=0.8,
                          label="LTI LQG (known $m_p$)"),
    "lti_lqg_nominal": dict(color=C["lti_lqg_nominal"], linestyle=REFERENCE_LINESTYLE,
                            label="LTI LQG (nominal $m_p$)"),
}
BLACK_BOX_STYLE = dict(color=C["black_box"], label="best black-box LSTM")   # (b) only
Y_TOP_C = 10 ** 4.5
# the labelled masses of (c), the range ends 0.14 and 0.35 kg included; the vertical
# grid lines are these ticks (the logit axis spaces them unevenly, stretching both ends)
MASS_TICKS = (0.14, 0.15, 0.2, 0.25, 0.3, 0.34, 0.35)
LONG_STRIDE = 10       # the committed copy keeps every 10th step of the (b) running averages


def compute(scale: str, cache: Path) -> dict:
    t0 = time.perf_counter()
    s = runs.settings(scale)
    curves = runs.test_curves(scale, ("yr", "fl"), cache)
    refs = runs.test_references(scale)
    # the best black-box LSTM of Fig 13's sweep (the paper's Fig 13 caption: its rollouts are
    # in Fig 10b), trained by Fig 13's protocol if it is missing
    states, chosen = runs.black_box_sweep(scale, cache, architectures=("bb_lstm",))
    bb = runs.bb_key("bb_lstm", chosen["bb_lstm"])
    long = runs.long_rollouts(scale, ("yr", "fl", bb), cache)
    long["bb_lstm"] = long.pop(bb)
    bb_index = runs.rolled_out_index(scale, bb, states[bb])
    bb_cost = np.array(states[bb].test_cost)[-1]
    # the six plotted controllers; docs/experiments.md lists three more (lr, nf, fr),
    # not plotted
    sweep = runs.mass_sweep(scale, tuple(SWEEP_STYLE), cache=cache)
    return {
        "test_epochs": curves["test_epochs"], "test_yr": curves["yr"], "test_fl": curves["fl"],
        "J_base": refs["J_base"], "J_opt": refs["J_opt"],
        **{f"long_{k}": v for k, v in long.items()},
        **{f"sweep_{k}": v for k, v in sweep.items()},
        "wall_seconds": np.array(time.perf_counter() - t0),
        "config": dict(scale=scale, **{k: v for k, v in s.items()},
                       controllers=list(SWEEP_STYLE),
                       black_box=dict(key=bb, learning_rate=chosen["bb_lstm"],
                                      seed=s["seeds"][bb_index],
                                      final_test_cost=float(bb_cost[bb_index]),
                                      below_base=int((bb_cost < refs["J_base"]).sum()))),
    }


def epochs_axis(test_epochs: np.ndarray) -> np.ndarray:
    """Tests at epochs [0, 5, 10, ...] are plotted at x = [1, 5, 10, ...], as the
    authors plot them."""
    return np.maximum(test_epochs, 1)


def horizon_axis(n_steps: int, n_horizons: float, index: np.ndarray | None = None) -> np.ndarray:
    """x = n_horizons k / (n_steps - 1) for the steps k = 0 .. n_steps - 1 (or those in
    ``index``, of a thinned copy): 'Test horizon/Train horizon'."""
    k = np.arange(n_steps) if index is None else np.asarray(index)
    return n_horizons * k / (n_steps - 1)


def long_axis(results: dict) -> np.ndarray:
    """The x of the (b) running averages ``long_*``, all steps or a committed copy's."""
    index, T = kept_steps(results, "long", results["long_base"].shape[-1])
    return horizon_axis(T, results["config"]["long_episodes"], index)


def reference(results: dict) -> dict:
    """The committed copy of the paper-scale results: the (a) curves in single precision
    and the (b) running averages at every ``LONG_STRIDE``-th step. The seed-2 models they
    come from are in the run summaries (``cartpole_runs.write_run_summary``)."""
    return thinned(runs.single_curves(results), [k for k in results if k.startswith("long_")],
                   LONG_STRIDE, "long")


def reference_lines(ax, J_base: float, J_opt: float) -> None:
    for key, level in (("base", J_base), ("tv_lqg", J_opt)):
        style = SWEEP_STYLE[key]
        ax.axhline(level, color=style["color"], linestyle=style["linestyle"],
                   linewidth=units(2), label=style["label"])


def cost_limits(J_base: float, lowest: float) -> tuple[float, float]:
    """Log y-limits of (a) and (b): from half the lowest LQG cost to 1.2 J_base, so the
    LQG line, two orders of magnitude below the base, stands clear of the axis."""
    return 0.5 * lowest, 1.2 * J_base


def plot(results: dict, out_dir: Path) -> list[Path]:
    """Paper layout: (a), (b), (c) side by side, widths 0.27 : 0.27 : 0.44
    (docs/experiments.md), one legend for the three panels below them."""
    apply_style(font_size_units=CARTPOLE_FONT_SIZE_UNITS)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullFormatter, NullLocator

    cfg = results["config"]
    J_base, J_opt = float(results["J_base"]), float(results["J_opt"])
    fig = plt.figure(figsize=figsize(CARTPOLE_FULL_WIDTH_UNITS, 470))
    # room between (a) and (b), so that (a)'s last x tick and (b)'s first stay apart
    fig.get_layout_engine().set(wspace=0.05)
    grid = fig.add_gridspec(1, 3, width_ratios=[0.27, 0.27, 0.44])
    ax_a, ax_b, ax_c = (fig.add_subplot(grid[i]) for i in range(3))
    ylim = cost_limits(J_base, min(J_opt, float(np.min(results["long_tv_lqg"]))))
    # (a) training curves
    x = epochs_axis(results["test_epochs"])
    band(ax_a, x, results["test_yr"], SWEEP_STYLE["yr"]["color"],
         label=SWEEP_STYLE["yr"]["label"], linewidth=units(2))
    band(ax_a, x, results["test_fl"], SWEEP_STYLE["fl"]["color"],
         label=SWEEP_STYLE["fl"]["label"], linewidth=units(2))
    reference_lines(ax_a, J_base, J_opt)
    ax_a.set_xlim(0, cfg["epochs"])
    ax_a.set_yscale("log")
    ax_a.set_ylim(*ylim)
    ax_a.xaxis.set_major_locator(plt.MaxNLocator(4))
    ax_a.set_xlabel("Training epochs")
    ax_a.set_ylabel("Time-averaged test cost")
    ax_a.set_title("(a) Training curves")
    # (b) long rollouts of the seed-2 models
    n_h = cfg["long_episodes"]
    for key in ("yr", "fl", "base", "tv_lqg"):
        ax_b.plot(long_axis(results), results[f"long_{key}"], linewidth=units(2),
                  **SWEEP_STYLE[key])
    # the best black-box LSTM (unstable costs leave the axis at the top)
    black_box_line, = ax_b.plot(long_axis(results), clipped(results["long_bb_lstm"], ylim[1]),
                                linewidth=units(2), **BLACK_BOX_STYLE)
    ax_b.set_xlim(0, n_h)
    ax_b.set_yscale("log")
    ax_b.set_ylim(*ylim)
    ax_b.tick_params(which="both", labelleft=False)
    ax_b.set_xlabel("Test horizon/Train horizon")
    ax_b.set_title("(b) Test cost rollouts")
    # (c) mass sweep, normalised mass on a logit axis, log cost
    m = results["sweep_m_p"]
    xn = normalised_mass(m)
    for key, style in SWEEP_STYLE.items():
        ax_c.plot(xn, clipped(results[f"sweep_{key}"], Y_TOP_C), linewidth=units(2), **style)
    ax_c.set_xscale("logit")
    ax_c.set_yscale("log")
    ax_c.xaxis.set_major_locator(FixedLocator(normalised_mass(np.array(MASS_TICKS))))
    ax_c.set_xticklabels([f"{t:g}" for t in MASS_TICKS])
    ax_c.xaxis.set_minor_locator(NullLocator())
    ax_c.xaxis.set_minor_formatter(NullFormatter())
    ax_c.grid(True, which="major", axis="x")
    ax_c.set_xlim(xn.min(), xn.max())
    ax_c.set_ylim(0.6, Y_TOP_C)
    ax_c.set_xlabel("Pole mass $m_p$ (kg), axis stretched at both ends")
    ax_c.set_ylabel("Test cost")
    ax_c.set_title("(c) Sensitivity to model uncertainty "
                   f"({cfg['sweep_episodes']}$\\times$ horizon)")
    ax_c.yaxis.set_minor_locator(plt.NullLocator())
    # one legend for all three panels: (a) and (b) draw the first four entries, (b) the last
    handles, labels = ax_c.get_legend_handles_labels()
    handles.append(black_box_line)
    labels.append(BLACK_BOX_STYLE["label"])
    fig.legend(handles, labels, loc="outside lower center", ncol=(len(labels) + 1) // 2,
               frameon=False)
    return save_figure(fig, out_dir, NAME, description=description(cfg))


def description(cfg: dict) -> str:
    """The figure's caption (PNG/PDF metadata), with our departures from the paper's figure."""
    n_test = cfg["test_horizon"] / cfg["episode"]
    return (f"Fig. 10 ({cfg['scale']} scale): cart-pole test costs. (a) Test cost during "
            f"training (test horizon {n_test:g} x the training horizon), mean and min-max "
            f"band over seeds "
            f"{', '.join(str(k) for k in cfg['seeds'])}; (b) running time-averaged test cost "
            f"of the seed-{BEST_SEED} policies over {cfg['long_episodes']} x the training horizon, "
            f"with {black_box_words(cfg)}; "
            f"(c) test cost over {cfg['sweep_episodes']} x the training horizon against the pole "
            f"mass, 0.14 to 0.35 kg. Departures from the paper's figure: the cost axes of (a) "
            f"and (b) are logarithmic (ours: the paper's linear axes flatten the LQG line onto "
            f"the axis); (c)'s mass axis is the authors' logit of (m_p - 0.135)/0.22, which "
            f"stretches both ends of the range, where the swept masses cluster.")


def black_box_words(cfg: dict) -> str:
    """The caption's account of (b)'s black-box LSTM: which run, and whether it got below
    the base cost (the paper: "in cases where LSTM policies converge below the base cost")."""
    bb = cfg["black_box"]
    n = len(cfg["seeds"])
    verdict = (f"{bb['below_base']} of its {n} seeds end below the base cost" if bb["below_base"]
               else f"none of its {n} seeds ends below the base cost")
    return (f"the best black-box LSTM of Fig. 13 (learning rate {bb['learning_rate']:g}, seed "
            f"{bb['seed']}, final test cost {bb['final_test_cost']:.3g}; {verdict})")


def normalised_mass(m: np.ndarray) -> np.ndarray:
    """(m_p - 0.135) / (0.355 - 0.135): the logit x-axis of Fig 10c."""
    return (np.asarray(m) - 0.135) / (0.355 - 0.135)


def clipped(y: np.ndarray, top: float) -> np.ndarray:
    """Non-finite or huge costs (unstable loops) drawn just above the axis top."""
    y = np.asarray(y, dtype=np.float64)
    return np.where(np.isfinite(y), np.minimum(y, 10 * top), 10 * top)


run = figure_runner(NAME, compute, plot, trains=True, reference=reference)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
