"""Fig. 13 (reconstruction): black-box MLP and LSTM policies on the cart-pole.

RECONSTRUCTION: no reference code exists; architecture and sweep chosen by us
(docs/experiments.md). The paper shows black-box policies (u = pi(y): no base
controller, no observer) trained over a learning-rate sweep and many initialisations;
neither the models nor the sweep are specified. We train the choices of
docs/experiments.md: an LSTM of 154 hidden units and an MLP on a tapped delay line of
10 measurements and 10 controls (2 x 300 relu), each over the learning rates of the
sweep x the cart-pole seeds, with the cart-pole training loop (non-finite updates
skipped and recorded).

Panels (MLP | LSTM), shared log y: every run's test cost during training as a thin line
coloured by learning rate, the best run (lowest mean of its last 5 tests) thick, the
Youla-γREN band, Base and LQG (known m_p) dashed. Values above the top (or not finite)
are drawn at the top and marked.

    python -m paper_figures fig13 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import cartpole_runs as runs
from .common import band, figure_main, figure_runner
from .fig10_cartpole import LQG_LABEL, epochs_axis, reference_lines
from .style import (CARTPOLE_FONT_SIZE_UNITS, METHOD_COLOURS, WONG, apply_style, figsize,
                    save_figure, units)

NAME = "fig13_blackbox"
NOTICE = "reconstruction: no reference code exists; architecture and sweep chosen by us"
Y_LIMITS = (1.0, 1e6)
RATE_COLOURS = (WONG[1], WONG[3], WONG[5], WONG[6], WONG[7])   # the palette without [2]
BEST_OF_LAST = 5


def compute(scale: str, cache: Path) -> dict:
    t0 = time.perf_counter()
    s = runs.settings(scale)
    keys = [runs.bb_key(a, lr) for a in runs.BLACK_BOX for lr in s["bb_learning_rates"]]
    curves = runs.test_curves(scale, ["yr"] + keys, cache)
    refs = runs.test_references(scale)
    skipped = {}
    for key in keys:
        _, state = runs.trained(scale, key, cache)
        skipped[key] = np.array(state.skipped, dtype=np.int64).reshape(-1, 2)
    return {"test_epochs": curves["test_epochs"], "test_yr": curves["yr"],
            **{f"test_{k}": curves[k] for k in keys},
            **{f"skipped_{k}": v for k, v in skipped.items()},
            "J_base": refs["J_base"], "J_opt": refs["J_opt"],
            "wall_seconds": np.array(time.perf_counter() - t0),
            "config": dict(scale=scale, notice=NOTICE, keys=keys,
                           **{k: v for k, v in s.items()})}


def best_run(curves: np.ndarray, last: int = BEST_OF_LAST) -> tuple[int, float]:
    """(seed index, score) of the lowest mean of the last ``last`` tests (our choice);
    non-finite tests count as +inf. ``curves`` is (n_tests, seeds)."""
    tail = np.where(np.isfinite(curves[-last:]), curves[-last:], np.inf)
    score = tail.mean(axis=0)
    s = int(np.argmin(score))
    return s, float(score[s])


def plot(results: dict, out_dir: Path) -> list[Path]:
    apply_style(font_size_units=CARTPOLE_FONT_SIZE_UNITS)
    import matplotlib.pyplot as plt

    cfg = results["config"]
    rates = cfg["bb_learning_rates"]
    J_base, J_opt = float(results["J_base"]), float(results["J_opt"])
    x = epochs_axis(results["test_epochs"])
    top = Y_LIMITS[1]
    fig = plt.figure(figsize=figsize(900, 470))
    grid = fig.add_gridspec(2, 2, height_ratios=[1, 0.45])
    axes = [fig.add_subplot(grid[0, 0])]
    axes.append(fig.add_subplot(grid[0, 1], sharey=axes[0]))
    for ax, arch in zip(axes, runs.BLACK_BOX):
        best = None
        for rate, colour in zip(rates, RATE_COLOURS):
            Y = results[f"test_{runs.bb_key(arch, rate)}"]
            for s in range(Y.shape[1]):
                y = Y[:, s]
                over = ~np.isfinite(y) | (y > top)
                ax.plot(x, np.where(over, top, y), color=colour, alpha=0.4,
                        linewidth=units(1), label=f"$\\eta_0$ = {rate:g}" if s == 0 else None)
                ax.plot(x[over], np.full(over.sum(), top), linestyle="none", marker="^",
                        markersize=units(4), color=colour, alpha=0.6)
            s_best, score = best_run(Y)
            if best is None or score < best[2]:
                best = (rate, s_best, score, colour)
        rate, s_best, score, colour = best
        y = results[f"test_{runs.bb_key(arch, rate)}"][:, s_best]
        ax.plot(x, np.where(np.isfinite(y), np.minimum(y, top), top), color=colour,
                linewidth=units(2.5), label="best run")
        band(ax, x, results["test_yr"], METHOD_COLOURS["youla"], label="Youla-$\\gamma$REN",
             linewidth=units(2))
        reference_lines(ax, J_base, J_opt)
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
    foot.legend(handles, labels, loc="upper center", ncol=4, frameon=False)
    foot.text(0.5, 0.0, f"Fig. 13, {NOTICE}.", ha="center", va="bottom", fontsize="small",
              style="italic", transform=foot.transAxes)
    assert LQG_LABEL in labels
    return save_figure(fig, out_dir, NAME, description=f"Fig. 13 ({NOTICE})")


run = figure_runner(NAME, compute, plot, trains=True)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
