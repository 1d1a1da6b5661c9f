"""Fig 3: Example 1, loss of contraction under a nonlinear Youla controller.

Settings in docs/experiments.md. Plant state x of Example 1
(``youla_ref.systems.example1``) for two initial conditions, a = (x0, xhat0) =
(-1, 0) solid and b = (0, -1) dashed, under the constant disturbances w = 2 (green,
drawn first) and w = 0 (orange). With w = 2, a settles on a period-3 cycle while b converges to a
fixed point: the closed loop is neither contracting nor Lipschitz.

There is no training and no randomness, so ``--scale`` changes nothing here. The
trajectories are still cached as ``fig03_example1.npz`` so that ``--plot-only``
works as for every other figure.

Run with ``python -m paper_figures fig3`` (or ``python -m paper_figures.fig03_example1``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from paper_figures.common import figure_main, figure_runner
from paper_figures.style import WONG, new_figure, save_figure, units
from youla_ref.systems import example1

NAME = "fig03_example1"

# The authors' figure size, in their units (0.75 pt): 400 x 200 units = 300 x 150 pt.
SIZE_UNITS = (400, 200)
LINE_WIDTH_UNITS = 1.5
COLOURS = {2.0: WONG[3], 0.0: WONG[2]}  # w = 2 bluish green, w = 0 orange
DESCRIPTION = (
    "Fig. 3: plant state x of Example 1 from the initial conditions (x0, xhat0) = (-1, 0) "
    "(solid) and (0, -1) (dashed), under the constant disturbances w = 2 (green) and "
    "w = 0 (orange; the paper's caption calls it yellow). With w = 0 both converge; with "
    "w = 2 one settles on a period-3 cycle and the other on a fixed point: the closed loop "
    "is neither contracting nor Lipschitz.")


def compute() -> dict[str, np.ndarray]:
    """Simulate Example 1 for every disturbance of Fig 3.

    Returns
    -------
    dict
        ``w`` of shape (n_cases,), the constant disturbances in drawing order;
        ``x`` and ``xhat`` of shape (n_cases, n_samples, 2), the plant and
        observer states, last axis (trajectory a, trajectory b);
        ``ics`` of shape (2, 2), rows (x0, xhat0) of a and b.
    """
    ics = (example1.IC_A, example1.IC_B)
    trajectories = [example1.simulate(w, ics) for w in example1.DISTURBANCES]
    return {
        "w": np.array(example1.DISTURBANCES),
        "x": np.stack([tr.x[:, 0, :] for tr in trajectories]),        # (cases, 25, 2)
        "xhat": np.stack([tr.xhat[:, 0, :] for tr in trajectories]),  # (cases, 25, 2)
        "ics": np.array(ics),
    }


def plot(results: dict[str, np.ndarray], out_dir: Path) -> list[Path]:
    """Draw Fig 3 from ``compute()``'s results and save it as PDF and PNG.

    Two one-row legends sit in the two strips the trajectories leave free (above
    x = 6.4 and below x = -9.4, the limits of the period-3 cycle): the colours
    (the disturbance w) at the bottom, the line styles (the initial condition) at
    the top, so that neither covers a line."""
    from matplotlib.lines import Line2D

    fig, ax = new_figure(*SIZE_UNITS)
    n_samples = results["x"].shape[1]
    samples = np.arange(1, n_samples + 1)  # the authors' 1-based sample index
    line_width = units(LINE_WIDTH_UNITS)
    for w, x in zip(results["w"], results["x"]):
        colour = COLOURS[float(w)]
        label = rf"$w = {w:g}$"
        ax.plot(samples, x[:, 0], color=colour, linewidth=line_width, linestyle="-",
                label=label)
        ax.plot(samples, x[:, 1], color=colour, linewidth=line_width, linestyle="--")
    ax.set_xlabel("Time samples")
    ax.set_ylabel("States")
    ax.set_xlim(1, n_samples)
    ax.set_ylim(-14, 10)
    ax.grid(True)
    compact = dict(ncol=2, fontsize="small", frameon=False, borderaxespad=0.2,
                   handlelength=1.8, columnspacing=1.2, borderpad=0.1)
    colours = ax.legend(loc="lower right", **compact)   # one entry per w: the solid line
    ax.add_artist(colours)
    ics = results["ics"]
    styles = [Line2D([], [], color="black", linewidth=line_width, linestyle=style,
                     label=rf"$(x_0, \hat{{x}}_0) = ({x0:g}, {xh0:g})$")
              for style, (x0, xh0) in zip(("-", "--"), ics)]
    ax.legend(handles=styles, loc="upper right", **compact)
    return save_figure(fig, out_dir, NAME, description=DESCRIPTION)


def _compute(scale: str) -> dict[str, np.ndarray]:
    return compute()              # no training: the same at every scale


run = figure_runner(NAME, _compute, plot, per_scale=False)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
