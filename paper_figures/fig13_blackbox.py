"""Fig. 13 (reconstruction): black-box MLP and LSTM policies on the cart-pole.

RECONSTRUCTION: no reference code exists; architecture and sweep chosen by us
(docs/experiments.md). The paper shows black-box policies (u = pi(y): no base
controller, no observer) trained over a learning-rate sweep and many initialisations;
neither the models nor the sweep are specified. We train the choices of
docs/experiments.md: an LSTM of 154 hidden units and an MLP on a tapped delay line of
10 measurements and 10 controls (2 x 300 relu), each over the learning rates of the
sweep x the cart-pole seeds, with the cart-pole training loop (non-finite updates
skipped and recorded). At the paper scale the sweep follows a reduced protocol
(``bb_screen_epochs`` of the cart-pole settings; docs/experiments.md): every learning rate
is trained to epoch 400, and the rate whose best seed scores lowest there
(``cartpole_runs.screening_choice``) is trained on to 1600.

Panels (MLP | LSTM), shared log y: every run's test cost during training as a thin line
coloured by learning rate, the chosen rate's best run (lowest mean of its last 5 tests)
thick and dark grey (the LSTM's is rolled out in Fig 10b), the Youla-γREN band, Base and
LQG (known m_p) dashed. Values above the top (or not finite) are drawn at the top and
marked; a panel whose every run stays above the top at every test says so.

    python -m paper_figures fig13 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import cartpole_runs as runs
from .common import band, figure_main, figure_runner
from .fig10_cartpole import LQG_LABEL, epochs_axis, reference_lines
from .style import (CARTPOLE_FONT_SIZE_UNITS, METHOD_COLOURS, apply_style, figsize,
                    save_figure, units)

NAME = "fig13_blackbox"
NOTICE = "reconstruction: no reference code exists; architecture and sweep chosen by us"
Y_LIMITS = (1.0, 1e6)
LEGEND_COLUMNS = 4
RATE_COLOURMAP = "viridis"   # learning rates are ordered: the larger the rate, the darker


def compute(scale: str, cache: Path) -> dict:
    """Train (or read) the sweep by the scale's protocol (``cartpole_runs.black_box_sweep``)."""
    t0 = time.perf_counter()
    s = runs.settings(scale)
    states, chosen = runs.black_box_sweep(scale, cache)
    yr = runs.test_curves(scale, ["yr"], cache)
    refs = runs.test_references(scale)
    out = {"test_epochs": yr["test_epochs"], "test_yr": yr["yr"],
           "J_base": refs["J_base"], "J_opt": refs["J_opt"]}
    for key, state in states.items():
        out[f"test_{key}"] = np.array(state.test_cost)
        out[f"epochs_{key}"] = np.array(state.test_epochs)
        out[f"skipped_{key}"] = np.array(state.skipped, dtype=np.int64).reshape(-1, 2)
    return {**out, "wall_seconds": np.array(time.perf_counter() - t0),
            "config": dict(scale=scale, notice=NOTICE, keys=list(states), chosen=chosen,
                           **{k: v for k, v in s.items()})}


def reference(results: dict) -> dict:
    """The committed copy of the paper-scale results: every curve, in single precision
    where its values fit (``cartpole_runs.single_curves``)."""
    return runs.single_curves(results)


def rate_colours(n: int) -> list[tuple]:
    """n colours of ``RATE_COLOURMAP`` for the learning rates in increasing order, the largest
    darkest (its runs are the ones that get below base), none as light as the map's yellow end."""
    import matplotlib
    return [tuple(c) for c in matplotlib.colormaps[RATE_COLOURMAP](np.linspace(0.8, 0.0, n))]


def above_top_note(lowest: float, top: float) -> str:
    """The note in a panel whose every run stays above the top at every test."""
    exponent = int(round(np.log10(top)))
    mantissa, power = f"{lowest:.1e}".split("e")
    return (f"every run above $10^{{{exponent}}}$ at every test\n"
            f"(lowest ${mantissa} \\times 10^{{{int(power)}}}$), drawn on the top edge")


def plot(results: dict, out_dir: Path) -> list[Path]:
    apply_style(font_size_units=CARTPOLE_FONT_SIZE_UNITS)
    import matplotlib.pyplot as plt

    cfg = results["config"]
    rates = cfg["bb_learning_rates"]
    J_base, J_opt = float(results["J_base"]), float(results["J_opt"])
    x = epochs_axis(results["test_epochs"])
    top = Y_LIMITS[1]
    screen = cfg["bb_screen_epochs"]
    protocol = ("" if screen is None else f"\nEvery rate trained to epoch {screen} (its thin lines "
                f"end there); the best rate per model trained on to {cfg['epochs']}.")
    # below the panels: the legend (a line per rate, the best run, Youla, Base, LQG; four
    # columns) above the notice, the space sized to their rows (panels 324 units high; a
    # legend row takes 0.1 of it, a notice line 0.05, the margins 0.135: measured, so that
    # 1-4 legend rows leave the same few points between the legend and the notice)
    legend_rows = -(-(len(rates) + 4) // LEGEND_COLUMNS)
    foot_height = 0.135 + 0.1 * legend_rows + 0.05 * (1 + protocol.count("\n"))
    fig = plt.figure(figsize=figsize(900, 324 * (1 + foot_height)))
    grid = fig.add_gridspec(2, 2, height_ratios=[1, foot_height])
    axes = [fig.add_subplot(grid[0, 0])]
    axes.append(fig.add_subplot(grid[0, 1], sharey=axes[0]))
    for ax, arch in zip(axes, runs.BLACK_BOX):
        lowest = np.inf
        for rate, colour in zip(rates, rate_colours(len(rates))):
            key = runs.bb_key(arch, rate)
            Y, xk = results[f"test_{key}"], epochs_axis(results[f"epochs_{key}"])
            lowest = min(lowest, np.min(np.where(np.isfinite(Y), Y, np.inf)))
            for s in range(Y.shape[1]):
                y = Y[:, s]
                over = ~np.isfinite(y) | (y > top)
                ax.plot(xk, np.where(over, top, y), color=colour, alpha=0.6,
                        linewidth=units(1), label=f"$\\eta_0$ = {rate:g}" if s == 0 else None)
                ax.plot(xk[over], np.full(over.sum(), top), linestyle="none", marker="^",
                        markersize=units(4), color=colour, alpha=0.6)
        rate = cfg["chosen"][arch]
        key = runs.bb_key(arch, rate)
        s_best, _ = runs.best_run(results[f"test_{key}"])
        y = results[f"test_{key}"][:, s_best]
        ax.plot(epochs_axis(results[f"epochs_{key}"]), np.where(np.isfinite(y), np.minimum(y, top), top),
                color=METHOD_COLOURS["black_box"], linewidth=units(2.5), label="best run")
        band(ax, x, results["test_yr"], METHOD_COLOURS["youla"], label="Youla-$\\gamma$REN",
             linewidth=units(2))
        reference_lines(ax, J_base, J_opt)
        if lowest > top:   # an empty panel is a finding: say so where the reader looks
            ax.text(0.5, 0.9, above_top_note(lowest, top), ha="center", va="top",
                    fontsize="small", transform=ax.transAxes)
        ax.set_yscale("log")
        ax.set_ylim(*Y_LIMITS)
        ax.set_xlim(0, cfg["epochs"])
        ax.xaxis.set_major_locator(plt.MaxNLocator(4))
        ax.set_xlabel("Training epochs")
        ax.set_title(f"{runs.LABELS[arch]}\n(best: $\\eta_0$ = {rate:g}, seed "
                     f"{cfg['seeds'][s_best]})", fontsize="medium")
    axes[0].set_ylabel("Time-averaged test cost")
    axes[1].tick_params(labelleft=False)
    foot = fig.add_subplot(grid[1, :])
    foot.axis("off")
    handles, labels = axes[1].get_legend_handles_labels()
    foot.legend(handles, labels, loc="upper center", ncol=LEGEND_COLUMNS, frameon=False)
    foot.text(0.5, 0.0, f"Fig. 13, {NOTICE}.{protocol}", ha="center", va="bottom",
              fontsize="small", style="italic", transform=foot.transAxes)
    assert LQG_LABEL in labels
    return save_figure(fig, out_dir, NAME, description=description(cfg))


def description(cfg: dict) -> str:
    """The figure's caption (PNG/PDF metadata): the notice and the sweep's protocol."""
    rates = ", ".join(f"{r:g}" for r in cfg["bb_learning_rates"])
    chosen = "; ".join(f"{runs.LABELS[a]} {cfg['chosen'][a]:g}" for a in runs.BLACK_BOX)
    n = len(cfg["seeds"])
    if cfg["bb_screen_epochs"] is None:
        protocol = (f"every learning rate ({rates}) x {n} seeds trained for {cfg['epochs']} "
                    f"epochs")
    else:
        protocol = (f"reduced protocol: every learning rate ({rates}) x {n} seeds trained to "
                    f"epoch {cfg['bb_screen_epochs']} (its thin lines end there), then the rate "
                    f"whose best seed has the lowest mean of its last {runs.BEST_OF_LAST} tests up to "
                    f"that epoch trained on to {cfg['epochs']}")
    return (f"Fig. 13 ({cfg['scale']} scale; {NOTICE}): black-box policies on the cart-pole, "
            f"test cost during training; {protocol}. Best rates: {chosen}; the thick line is "
            f"that rate's best seed (lowest mean of its last {runs.BEST_OF_LAST} tests), dark grey; "
            f"the best LSTM's rollouts are in Fig. 10b.")


run = figure_runner(NAME, compute, plot, trains=True, reference=reference)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
