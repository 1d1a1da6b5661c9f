"""Fig. 9: Bode magnitude of the base-controlled cart-pole loop (docs/experiments.md).

(a) G_d: utilde -> ytilde and (b) G: utilde -> y of the base LQG loop (Sec. VII-D), for
20 pole masses evenly spaced from 0.14 to 0.36 kg, drawn in grey that darkens as m_p
grows, with the scaled "inverse filters" in orange: the ZOH discretisation of the
zero/pole/gain model zeros -50 (x4), poles -3 (x4), gain nu, divided by 100 in (a)
(nu = 5e-4) and by 10 in (b) (nu = 1e-2), as in the authors' code (docs/experiments.md; the
paper's caption does not mention the scaling, ours does). Magnitude in dB against
frequency in Hz, up to the Nyquist frequency 25 Hz, where the discrete responses stop.
The masses go to 0.36 kg, beyond the paper's 0.35 kg (the authors' code; the caption
says so). No training and no randomness: ``--scale`` changes nothing.

    python -m paper_figures fig9 [--scale quick|paper] [--plot-only]
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from youla_ref.systems import loopshaping
from youla_ref.systems import cartpole

from .common import check_scale, figure_main, figure_runner
from .style import WONG, apply_style, figsize, save_figure, units

NAME = "fig09_bode"

# the authors' code: 20 masses up to 0.36 (not 0.35; 0.2 is not on this grid)
MASSES = np.linspace(0.14, 0.36, 20)
NYQUIST_HZ = 0.5 / cartpole.DT          # 25 Hz: where the discrete responses end
# the x-range: up to Nyquist (the authors' plot went on to an empty 100 Hz)
F_MIN_HZ, F_MAX_HZ = 5e-3, NYQUIST_HZ
# Log grid fine enough for the sharpest resonance (m_p = 0.36, pole radius 0.99988:
# half-power width ~0.55 % of 0.35 Hz); 4000 points over 3.7 decades step 0.21 %.
N_FREQ = 4000

CAPTION = (
    "Fig. 9: Bode magnitude plots for the discrete-time linear cart-pole under the base LQG "
    "controller, for 20 pole masses m_p from 0.14 to 0.36 kg (grey darkens as m_p "
    "increases; the bar on the right): (a) utilde -> ytilde, (b) utilde -> y. Orange: the "
    "ZOH-discretised inverse weighting filter nu (s + 50)^4 / (s + 3)^4, scaled by 1/100 in "
    "(a) (nu = 5e-4) and by 1/10 in (b) (nu = 1e-2). The frequency axis ends at the Nyquist "
    "frequency, 25 Hz. Departures from the paper's figure, as in the authors' code: the 20 "
    "masses are evenly spaced up to 0.36 kg, just beyond the paper's range [0.14, 0.35] kg, "
    "and the inverse filters are scaled (the paper's caption does not say so).")


def grey_levels(n: int = MASSES.size) -> np.ndarray:
    """g_k = 0.75 - (k - 1) 0.65 / (n - 1), k = 1..n: light (0.75) to dark (0.1)."""
    return 0.75 - np.arange(n) * 0.65 / (n - 1)


def frequencies() -> np.ndarray:
    """(N_FREQ,) log grid from 5e-3 Hz to exactly Nyquist (25 Hz)."""
    f = np.logspace(np.log10(F_MIN_HZ), np.log10(NYQUIST_HZ), N_FREQ)
    f[-1] = NYQUIST_HZ
    return f


def compute(scale: str) -> dict:
    """The curves in dB: G_d and G for each mass, the two inverse filters."""
    check_scale(scale)
    f = frequencies()
    Gd_db = np.stack([loopshaping.bode_magnitude_db(loopshaping.loop_channel(m, "ytilde"), f)
                      for m in MASSES])                                    # (20, K)
    G_db = np.stack([loopshaping.bode_magnitude_db(loopshaping.loop_channel(m, "y"), f)
                     for m in MASSES])                                     # (20, K)
    inverse_db = np.stack([
        loopshaping.bode_magnitude_db(loopshaping.inverse_filter(gain, divisor), f)
        for gain, divisor in (loopshaping.INVERSE_FILTER_DIVISORS[p] for p in "ab")])  # (2, K)
    return {
        "freqs_hz": f, "masses": MASSES.copy(), "grey": grey_levels(),
        "Gd_db": Gd_db, "G_db": G_db, "inverse_db": inverse_db,
        "config": dict(scale=scale, nyquist_hz=NYQUIST_HZ, x_range_hz=[F_MIN_HZ, F_MAX_HZ],
                       inverse_filters={p: list(v) for p, v in
                                        loopshaping.INVERSE_FILTER_DIVISORS.items()},
                       caption=CAPTION),
    }


def _inverse_label(panel: str) -> str:
    """The text beside panel ``panel``'s orange curve: its nu and its scaling."""
    gain, divisor = loopshaping.INVERSE_FILTER_DIVISORS[panel]
    nu = {5e-4: r"5\times 10^{-4}", 1e-2: r"10^{-2}"}.get(gain, f"{gain:g}")
    return rf"$\nu = {nu}$, scaled by $1/{divisor:g}$"


def plot(results: dict, out_dir: Path) -> list[Path]:
    """Paper layout: the two panels side by side (each 0.46 of the line width), a grey
    scale bar of the masses on the right, the key of the orange curves below.

    The x axis ends at the Nyquist frequency (25 Hz), where the discrete responses
    end; a grey bar (one shade per mass) replaces two legend entries for the lightest
    and darkest curves; one legend entry covers both orange curves, each panel saying
    its nu and scaling beside its curve."""
    apply_style(font_size_units=11)
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import BoundaryNorm, ListedColormap
    from matplotlib.ticker import AutoMinorLocator

    f, grey, masses = results["freqs_hz"], results["grey"], results["masses"]
    nyquist = float(results["config"]["nyquist_hz"])
    lw = units(2)
    fig, axes = plt.subplots(1, 2, figsize=figsize(700, 300))
    panels = (("a", results["Gd_db"], r"(a) $\tilde{u} \mapsto \tilde{y}$"),
              ("b", results["G_db"], r"(b) $\tilde{u} \mapsto y$"))
    for i, (ax, (panel, curves, title)) in enumerate(zip(axes, panels)):
        for k in range(curves.shape[0]):
            ax.semilogx(f, curves[k], color=(grey[k],) * 3, linewidth=lw)
        inverse = results["inverse_db"][i]
        # orange: the paper's caption calls the inverse filters "yellow"
        (filter_line,) = ax.semilogx(f, inverse, color=WONG[2], linewidth=lw)
        # nu and scaling just below the flat low-frequency part of the orange curve
        ax.text(1.4 * f[0], inverse[0] - 3, _inverse_label(panel).replace(", ", ",\n"),
                ha="left", va="top", fontsize="small")
        ax.set_xlim(*results["config"]["x_range_hz"])
        ax.yaxis.set_minor_locator(AutoMinorLocator())
        ax.grid(True, which="major")
        ax.grid(True, which="minor", alpha=0.05)
        ax.set_xlabel(f"Frequency (Hz), up to Nyquist ({nyquist:g} Hz)")
        ax.set_ylabel("Magnitude (dB)")
        ax.set_title(title)
    # one shade per mass, in the drawing order (light = lightest mass)
    edges = np.concatenate([[1.5 * masses[0] - 0.5 * masses[1]],
                            0.5 * (masses[1:] + masses[:-1]),
                            [1.5 * masses[-1] - 0.5 * masses[-2]]])
    shades = ScalarMappable(norm=BoundaryNorm(edges, grey.size),
                            cmap=ListedColormap([(g,) * 3 for g in grey]))
    bar = fig.colorbar(shades, ax=list(axes), location="right", fraction=0.025, pad=0.01,
                       ticks=MASS_TICKS + [float(masses[-1])])
    bar.ax.set_yticklabels([f"{m:g}" for m in MASS_TICKS] + [f"{masses[-1]:.2f}"])
    bar.ax.minorticks_off()
    bar.set_label("Pole mass $m_p$ (kg)")
    fig.legend([filter_line], [r"Inverse weighting filter: ZOH of $\mathcal{W}_2^{-1}$, scaled"
                               r" ($\nu$ and scaling beside each curve)"],
               loc="outside lower center", frameon=False, fontsize="small")
    return save_figure(fig, out_dir, NAME, description=CAPTION)


MASS_TICKS = [0.14, 0.2, 0.25, 0.3]     # and the heaviest mass, 0.36 kg


run = figure_runner(NAME, compute, plot, per_scale=False)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
