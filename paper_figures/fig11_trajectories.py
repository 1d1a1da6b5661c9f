"""Fig. 11: cart-pole trajectories under three pole masses (docs/experiments.md).

Cart position x_c (top) and control u (bottom) of the seed-2 Youla-γREN (left) and
Residual-LSTM (right) for m_p = 0.145, 0.2 and 0.345 kg, from x0 = x0_max over 8
training horizons. The y-limits come from the base controller's (unplotted) rollout.

    python -m paper_figures fig11 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from youla_ref import fast

from . import cartpole_runs as runs
from .common import figure_main, figure_runner
from .fig10_cartpole import horizon_axis
from .style import (CARTPOLE_COLUMN_WIDTH_UNITS, CARTPOLE_FONT_SIZE_UNITS, apply_style,
                    figsize, save_figure, units)

NAME = "fig11_trajectories"
COLUMNS = (("yr", "Youla-$\\gamma$REN"), ("fl", "Residual-LSTM"))
MASS_STYLE = ((("black"), 1.0), ("red", 0.9), ("grey", 0.8))   # (colour, alpha) per mass


def compute(scale: str, cache: Path) -> dict:
    t0 = time.perf_counter()
    out = runs.trajectories(scale, [key for key, _ in COLUMNS], cache)
    s = runs.settings(scale)
    # the y-limits, from the base controller's rollout: max over samples and times (as
    # the authors do); the base's trajectories themselves are not plotted
    out["xc_limit"] = 0.75 * out.pop("xc_base").max()
    out["u_limit"] = 0.4 * out.pop("u_base").max()
    return {**out, "wall_seconds": np.array(time.perf_counter() - t0),
            "config": dict(scale=scale, trajectory_episodes=s["trajectory_episodes"],
                           episode=s["episode"])}


def plot(results: dict, out_dir: Path) -> list[Path]:
    """Two columns (Youla-γREN | Residual-LSTM), x_c above u, the shared x label and the
    legend of the masses below. Text at the cart-pole figures' one size
    (``style.CARTPOLE_FONT_SIZE_UNITS``), on a figure wide enough
    (``style.CARTPOLE_COLUMN_WIDTH_UNITS``) to print it at Fig 10's size."""
    apply_style(font_size_units=CARTPOLE_FONT_SIZE_UNITS)
    import matplotlib.pyplot as plt

    cfg = results["config"]
    width = CARTPOLE_COLUMN_WIDTH_UNITS
    fig = plt.figure(figsize=figsize(width, width * 370 / 550))   # the authors' 550 x 370 shape
    # room between the columns: the left's last x tick and the right's first stay apart
    fig.get_layout_engine().set(wspace=0.08)
    grid = fig.add_gridspec(3, 2, height_ratios=[1, 1, 0.32])
    xc_lim, u_lim = float(results["xc_limit"]), float(results["u_limit"])
    n_h = cfg["trajectory_episodes"]
    handles = []
    for j, (key, title) in enumerate(COLUMNS):
        ax_x = fig.add_subplot(grid[0, j])
        ax_u = fig.add_subplot(grid[1, j], sharex=ax_x)
        x = horizon_axis(results[f"xc_{key}"].shape[0], n_h)
        for b, (m, (colour, alpha)) in enumerate(zip(results["m_p"], MASS_STYLE)):
            kw = dict(color=colour, alpha=alpha, linewidth=units(1.2))
            line, = ax_x.plot(x, results[f"xc_{key}"][:, b], label=f"$m_p = {m:g}$ kg", **kw)
            ax_u.plot(x, results[f"u_{key}"][:, b], **kw)
            if j == 0:
                handles.append(line)
        ax_x.set_title(title, fontweight="normal")
        ax_x.set_ylim(-xc_lim, xc_lim)
        ax_u.set_ylim(-u_lim, u_lim)
        ax_x.set_xlim(0, n_h)
        ax_x.tick_params(labelbottom=False)
        for ax in (ax_x, ax_u):
            ax.xaxis.set_major_locator(plt.MaxNLocator(5))
            ax.yaxis.set_major_locator(plt.MaxNLocator(3))
            if j == 1:
                ax.tick_params(labelleft=False)
        if j == 0:
            ax_x.set_ylabel("$x_c$ (m)")
            ax_u.set_ylabel("$u$ (N)")
    foot = fig.add_subplot(grid[2, :])
    foot.axis("off")
    foot.text(0.5, 1.0, "Test horizon/Train horizon", ha="center", va="top",
              transform=foot.transAxes)
    legend = foot.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.6),
                         ncol=3, frameon=False,
                         handlelength=1.2, columnspacing=1.2, handletextpad=0.4)
    for line in legend.get_lines():
        line.set_linewidth(units(3))
        line.set_alpha(1.0)
    return save_figure(fig, out_dir, NAME, description=description(results))


def description(results: dict) -> str:
    """The figure's caption (PNG/PDF metadata), saying which masses it shows and why."""
    cfg = results["config"]
    masses = ", ".join(f"{m:g}" for m in results["m_p"])
    return (f"Fig. 11 ({cfg['scale']} scale): cart-pole rollouts of the seed-2 Youla-gammaREN "
            f"(left) and Residual-LSTM (right) from the same initial state x0 = x0_max, over "
            f"{cfg['trajectory_episodes']} x the training horizon: cart position x_c (top) and "
            f"control u (bottom) for the pole masses m_p = {masses} kg. Departure from the "
            f"paper's figure (docs/experiments.md): the paper shows the nominal mass and the "
            f"two end points of the range [0.14, 0.35] kg; the end masses drawn here lie just "
            f"inside the range. The y-limits come from the base controller's (unplotted) "
            f"rollout.")


def reference(results: dict) -> dict:
    """The committed copy of the paper-scale results: the masses, the y-limits and the
    settings; :func:`expand` recomputes the trajectories (seconds) from the seed-2 models
    of the run summaries (``cartpole_runs.write_run_summary``)."""
    return {k: v for k, v in results.items() if not k.startswith(("xc_", "u_")) or
            k.endswith("_limit")}


def expand(copy: dict) -> dict:
    """A committed copy with the trajectories of the run summaries' seed-2 models, which
    are single-precision roundings of the trained ones (``cartpole_runs.model_record``)."""
    controllers = {}
    for key, _ in COLUMNS:
        policy, theta = runs.summary_model(runs.read_run_summary("paper", key))
        controllers[key] = (policy, fast.prepare_forward(theta)[0])
    cfg = copy["config"]
    return {**copy, **runs.trajectories_of(controllers, cfg["trajectory_episodes"] * cfg["episode"])}


run = figure_runner(NAME, compute, plot, trains=True, reference=reference, expand=expand)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
