"""Fig. 12: cart-pole ablation (Table 3; settings: docs/experiments.md).

(a) Test cost during training (min-max band over seeds and mean) of Youla-γREN and
its three ablations: linear (nv = 0), no filter, and Residual-γREN. (b) Running
time-averaged test cost of the seed-2 models over 12 training horizons. Base and the
time-varying LQG with known mass are dashed in both.

    python -m paper_figures fig12 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import cartpole_runs as runs
from .common import band, figure_main, figure_runner
from .fig10_cartpole import (LQG_LABEL, SWEEP_STYLE, epochs_axis, long_axis, reference,
                            reference_lines)
from .style import (CARTPOLE_COLUMN_WIDTH_UNITS, CARTPOLE_FONT_SIZE_UNITS, METHOD_COLOURS,
                    apply_style, figsize, save_figure, units)

NAME = "fig12_ablation"
KEYS = ("yr", "lr", "nf", "fr")
# the methods' colours (style.METHOD_COLOURS): Youla orange, Residual green, and two the
# other figures do not use for the ablations: black (linear; not the vermillion, hard to
# tell from Youla's orange) and sky blue (no filter)
COLOURS = {"yr": METHOD_COLOURS["youla"], "lr": METHOD_COLOURS["youla_linear"],
           "nf": METHOD_COLOURS["youla_no_filter"], "fr": METHOD_COLOURS["residual"]}


def compute(scale: str, cache: Path) -> dict:
    t0 = time.perf_counter()
    s = runs.settings(scale)
    curves = runs.test_curves(scale, KEYS, cache)
    refs = runs.test_references(scale)
    long = runs.long_rollouts(scale, KEYS, cache)
    return {"test_epochs": curves["test_epochs"], **{f"test_{k}": curves[k] for k in KEYS},
            "J_base": refs["J_base"], "J_opt": refs["J_opt"],
            **{f"long_{k}": v for k, v in long.items()},
            "wall_seconds": np.array(time.perf_counter() - t0),
            "config": dict(scale=scale, **{k: v for k, v in s.items()})}


def plot(results: dict, out_dir: Path) -> list[Path]:
    """(a) training curves | (b) long rollouts, the legend below. Text at the cart-pole
    figures' one size, on a figure wide enough to print it at Fig 10's size (as Fig 11)."""
    apply_style(font_size_units=CARTPOLE_FONT_SIZE_UNITS)
    import matplotlib.pyplot as plt

    cfg = results["config"]
    J_base, J_opt = float(results["J_base"]), float(results["J_opt"])
    width = CARTPOLE_COLUMN_WIDTH_UNITS
    fig = plt.figure(figsize=figsize(width, width * 370 / 550))   # the authors' 550 x 370 shape
    # room between the panels: (a)'s last x tick (1600) and (b)'s first (0) stay apart
    fig.get_layout_engine().set(wspace=0.08)
    grid = fig.add_gridspec(2, 2, height_ratios=[1, 0.42])
    ax_l, ax_r = fig.add_subplot(grid[0, 0]), fig.add_subplot(grid[0, 1])
    ylim = (-2.0, 1.2 * J_base)
    x = epochs_axis(results["test_epochs"])
    for key in KEYS:
        band(ax_l, x, results[f"test_{key}"], COLOURS[key], label=runs.LABELS[key],
             linewidth=units(2))
    reference_lines(ax_l, J_base, J_opt)
    ax_l.set_xlim(0, cfg["epochs"])
    ax_l.set_ylim(*ylim)
    ax_l.xaxis.set_major_locator(plt.MaxNLocator(4))
    ax_l.set_xlabel("Training epochs")
    ax_l.set_ylabel("Time-averaged test cost")
    ax_l.set_title("(a) Training curves")
    n_h = cfg["long_episodes"]
    x = long_axis(results)
    for key in KEYS:
        ax_r.plot(x, results[f"long_{key}"], color=COLOURS[key], linewidth=units(2))
    for key in ("base", "tv_lqg"):
        style = SWEEP_STYLE[key]
        ax_r.plot(x, results[f"long_{key}"], color=style["color"],
                  linestyle=style["linestyle"], linewidth=units(2))
    ax_r.set_xlim(0, n_h)
    ax_r.set_ylim(*ylim)
    ax_r.tick_params(labelleft=False)
    ax_r.set_xlabel("Test horizon/Train horizon")
    ax_r.set_title("(b) Test cost rollouts")
    foot = fig.add_subplot(grid[1, :])
    foot.axis("off")
    handles, labels = ax_l.get_legend_handles_labels()
    foot.legend(handles, labels, loc="center", ncol=2, frameon=False)
    assert LQG_LABEL in labels
    return save_figure(fig, out_dir, NAME, description=description(cfg))


def description(cfg: dict) -> str:
    """The figure's caption (PNG/PDF metadata)."""
    return (f"Fig. 12 ({cfg['scale']} scale): ablation study on the Youla-gammaREN. (a) Test "
            f"cost during training, mean and min-max band over seeds "
            f"{', '.join(str(k) for k in cfg['seeds'])}, of the Youla-gammaREN and its linear, "
            f"no-filter and Residual variants; (b) running time-averaged test cost of the seed-2 "
            f"policies over {cfg['long_episodes']} x the training horizon. Base and the "
            f"time-varying LQG with known mass dashed.")


run = figure_runner(NAME, compute, plot, trains=True, reference=reference)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
