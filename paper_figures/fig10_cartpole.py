"""Fig. 10: cart-pole costs (settings: docs/experiments.md).

(a) Test cost during training (min-max band over seeds and mean) of Youla-γREN and
Residual-LSTM, with the base controller and the time-varying LQG with known mass
(dashed). (b) Running time-average of the test cost of the seed-2 models over 12
training horizons. (c) Long-horizon (8 training horizons) test cost against the pole
mass for Youla-γREN, Residual-LSTM and the four reference controllers
(``cartpole.REFERENCES``; the six that the figure plots; the sweep of
docs/experiments.md also lists the three ablations, which no figure shows), all
masses batched (in blocks of whole masses).

The models are the shared cart-pole runs (:mod:`paper_figures.cartpole_runs`), trained
or resumed here if needed.

    python -m paper_figures fig10 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from . import cartpole_runs as runs
from .common import band, figure_main, figure_runner
from .style import WONG, apply_style, figsize, save_figure, units

NAME = "fig10_cartpole"
LQG_LABEL = "LQG (known $m_p$)"
SWEEP_STYLE = {     # panel (c): the six plotted controllers
    "yr": dict(color=WONG[2], label="Youla-$\\gamma$REN"),
    "fl": dict(color=WONG[3], label="Residual-LSTM"),
    "base": dict(color=WONG[4], linestyle="--", label="Base"),
    "tv_lqg": dict(color=WONG[1], linestyle="--", label=LQG_LABEL),
    "lti_lqg_known": dict(color="purple", linestyle="--", alpha=0.8,
                          label="LTI LQG (known $m_p$)"),
    "lti_lqg_nominal": dict(color=(0.64, 0.64, 0.64), linestyle="--",
                            label="LTI LQG (nominal $m_p$)"),
}
Y_TOP_C = 10 ** 4.5


def compute(scale: str, cache: Path) -> dict:
    t0 = time.perf_counter()
    s = runs.settings(scale)
    curves = runs.test_curves(scale, ("yr", "fl"), cache)
    refs = runs.test_references(scale)
    long = runs.long_rollouts(scale, ("yr", "fl"), cache)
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
                       controllers=list(SWEEP_STYLE)),
    }


def epochs_axis(test_epochs: np.ndarray) -> np.ndarray:
    """Tests at epochs [0, 5, 10, ...] are plotted at x = [1, 5, 10, ...], as the
    authors plot them."""
    return np.maximum(test_epochs, 1)


def horizon_axis(n_steps: int, n_horizons: float) -> np.ndarray:
    """x for step k = n_horizons (k - 1) / (n_steps - 1): 'Test horizon/Train horizon'."""
    return np.linspace(0.0, n_horizons, n_steps)


def reference_lines(ax, J_base: float, J_opt: float) -> None:
    ax.axhline(J_base, color=WONG[4], linestyle="--", linewidth=units(2), label="Base")
    ax.axhline(J_opt, color=WONG[1], linestyle="--", linewidth=units(2), label=LQG_LABEL)


def plot(results: dict, out_dir: Path) -> list[Path]:
    """Paper layout: (a), (b), (c) side by side, widths 0.27 : 0.27 : 0.44 (docs/experiments.md)."""
    apply_style(font_size_units=19)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FixedLocator, NullFormatter

    cfg = results["config"]
    J_base, J_opt = float(results["J_base"]), float(results["J_opt"])
    fig = plt.figure(figsize=figsize(1500, 470))
    grid = fig.add_gridspec(1, 3, width_ratios=[0.27, 0.27, 0.44])
    ax_a, ax_b, ax_c = (fig.add_subplot(grid[i]) for i in range(3))
    ylim = (-4.0, 1.2 * J_base)
    # (a) training curves
    x = epochs_axis(results["test_epochs"])
    band(ax_a, x, results["test_yr"], WONG[2], label="Youla-$\\gamma$REN", linewidth=units(2))
    band(ax_a, x, results["test_fl"], WONG[3], label="Residual-LSTM", linewidth=units(2))
    reference_lines(ax_a, J_base, J_opt)
    ax_a.set_xlim(0, cfg["epochs"])
    ax_a.set_ylim(*ylim)
    ax_a.xaxis.set_major_locator(plt.MaxNLocator(4))
    ax_a.set_xlabel("Training epochs")
    ax_a.set_ylabel("Time-averaged test cost")
    ax_a.set_title("(a) Training curves", fontsize="medium")
    # (b) long rollouts of the seed-2 models
    n_h = cfg["long_episodes"]
    for key, style in (("yr", SWEEP_STYLE["yr"]), ("fl", SWEEP_STYLE["fl"]),
                       ("base", SWEEP_STYLE["base"]), ("tv_lqg", SWEEP_STYLE["tv_lqg"])):
        y = results[f"long_{key}"]
        ax_b.plot(horizon_axis(len(y), n_h), y, linewidth=units(2), **style)
    ax_b.set_xlim(0, n_h)
    ax_b.set_ylim(*ylim)
    ax_b.tick_params(labelleft=False)
    ax_b.set_xlabel("Test horizon/Train horizon")
    ax_b.set_title("(b) Test cost rollouts", fontsize="medium")
    ax_b.legend(loc="upper right")
    # (c) mass sweep, normalised mass on a logit axis, log cost
    m = results["sweep_m_p"]
    xn = normalised_mass(m)
    for key, style in SWEEP_STYLE.items():
        ax_c.plot(xn, clipped(results[f"sweep_{key}"], Y_TOP_C), linewidth=units(2), **style)
    ax_c.set_xscale("logit")
    ax_c.set_yscale("log")
    majors = normalised_mass(np.array([0.15, 0.2, 0.34]))
    ax_c.xaxis.set_major_locator(FixedLocator(majors))
    ax_c.set_xticklabels(["0.15", "0.2", "0.34"])
    ax_c.xaxis.set_minor_locator(FixedLocator(minor_ticks(majors, 4)))
    ax_c.xaxis.set_minor_formatter(NullFormatter())
    ax_c.grid(True, which="minor")
    ax_c.set_xlim(xn.min(), xn.max())
    ax_c.set_ylim(0.6, Y_TOP_C)
    ax_c.set_xlabel("Pole mass $m_p$ (kg)")
    ax_c.set_ylabel("Test cost")
    ax_c.set_title(f"(c) Sensitivity to model uncertainty ({cfg['sweep_episodes']}$\\times$ horizon)",
                   fontsize="medium")
    ax_c.legend(loc="upper center", bbox_to_anchor=(0.5, -0.22), ncol=2, frameon=False)
    ax_c.yaxis.set_minor_locator(plt.NullLocator())
    return save_figure(fig, out_dir, NAME)


def normalised_mass(m: np.ndarray) -> np.ndarray:
    """(m_p - 0.135) / (0.355 - 0.135): the logit x-axis of Fig 10c."""
    return (np.asarray(m) - 0.135) / (0.355 - 0.135)


def minor_ticks(majors: np.ndarray, intervals: int) -> np.ndarray:
    """``intervals`` equal intervals between consecutive major ticks (linear spacing)."""
    return np.concatenate([np.linspace(a, b, intervals + 1)[1:-1]
                           for a, b in zip(majors[:-1], majors[1:])])


def clipped(y: np.ndarray, top: float) -> np.ndarray:
    """Non-finite or huge costs (unstable loops) drawn just above the axis top."""
    y = np.asarray(y, dtype=np.float64)
    return np.where(np.isfinite(y), np.minimum(y, 10 * top), 10 * top)


run = figure_runner(NAME, compute, plot)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
