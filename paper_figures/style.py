"""The one plotting style shared by every paper figure (plot conventions: docs/experiments.md).

- Colours: the Wong palette, 1-based as in the authors' code: ``WONG[3]`` is
  bluish green. ``wong(i)`` is the same as a function. ``METHOD_COLOURS`` gives
  every method (Youla, Residual, Base, LQG, ...) one colour, used by every figure.
- Fonts: Computer-Modern-like serif text and mathematics through matplotlib's
  mathtext (``mathtext.fontset = 'cm'``); no LaTeX installation is needed.
- Sizes: the authors give figure sizes, font sizes and line widths in units of
  0.75 pt. :func:`units` converts them to points and :func:`figsize` to the inches
  matplotlib wants, so a figure script can copy the authors' numbers verbatim.
- Output: :func:`save_figure` writes a vector PDF and a light PNG preview.

Importing this module selects the non-interactive Agg backend, so figures render
on machines without a screen (CI).
"""
from __future__ import annotations

import logging
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # before pyplot is imported anywhere: no screen needed

import matplotlib.pyplot as plt  # noqa: E402

# Embedding the bundled cmr10 as TrueType (pdf.fonttype 42, which publishers
# accept, unlike Type 3) makes fontTools warn that the font's 'head' timestamps
# predate 1970. The font is fine; keep the figure log readable.
logging.getLogger("fontTools.ttLib.tables._h_e_a_d").setLevel(logging.ERROR)

__all__ = [
    "WONG", "wong", "METHOD_COLOURS", "REFERENCE_LINESTYLE",
    "CARTPOLE_FONT_SIZE_UNITS", "CARTPOLE_FULL_WIDTH_UNITS", "CARTPOLE_COLUMN_WIDTH_UNITS",
    "UNIT_PT", "units", "figsize", "FONT_SIZE_UNITS",
    "apply_style", "new_figure", "save_figure", "PNG_DPI",
]

# Wong (2011), "Points of view: Color blindness", Nature Methods 8, 441.
# 1-based like the authors' palette; RGB 0..255 as in docs/experiments.md.
_WONG_RGB = {
    1: (0, 114, 178),    # blue
    2: (230, 159, 0),    # orange (the paper's Fig 3 caption calls it "yellow")
    3: (0, 158, 115),    # bluish green
    4: (204, 121, 167),  # reddish purple
    5: (86, 180, 233),   # sky blue
    6: (213, 94, 0),     # vermillion
    7: (240, 228, 66),   # yellow
}
WONG: dict[int, tuple[float, float, float]] = {
    i: (r / 255, g / 255, b / 255) for i, (r, g, b) in _WONG_RGB.items()
}


def wong(i: int) -> tuple[float, float, float]:
    """Wong colour number ``i`` (1..7) as an RGB triple in [0, 1]."""
    if i not in WONG:
        raise KeyError(f"Wong palette index must be 1..7, got {i!r}")
    return WONG[i]


# One colour per method, the same in every figure (docs/experiments.md, "Plot
# conventions"): a reader who learns "Youla is orange" in one figure can rely on it in
# all of them. Every Youla policy (Youla-REN, Youla-gammaREN) is orange and every
# Residual policy (Residual-REN, Residual-LSTM, Residual-gammaREN) bluish green; the
# base controller and the (optimal or time-varying) LQG are drawn dashed
# (REFERENCE_LINESTYLE). The ablation variants of Fig 12, the LTI LQGs of Fig 10c and
# the best black-box run (Figs 10b, 13) get colours that no other method uses; the
# vermillion WONG[6] and the yellow WONG[7] are left out, too close to the orange of Youla.
METHOD_COLOURS: dict[str, tuple[float, float, float]] = {
    "youla": WONG[2],                  # orange
    "residual": WONG[3],               # bluish green
    "base": WONG[4],                   # reddish purple, dashed
    "lqg": WONG[1],                    # blue, dashed: optimal / time-varying LQG
    "youla_linear": (0.0, 0.0, 0.0),   # black (Fig 12)
    "youla_no_filter": WONG[5],        # sky blue (Fig 12)
    "lti_lqg_known": (0.5, 0.0, 0.5),      # purple, dashed (Fig 10c)
    "lti_lqg_nominal": (0.64, 0.64, 0.64),  # grey, dashed (Fig 10c)
    "black_box": (0.3, 0.3, 0.3),      # dark grey: the best black-box run (Figs 10b, 13)
}
REFERENCE_LINESTYLE = "--"             # base controller and LQG references

# The cart-pole figures (Figs 10-13) share one text size, the authors' 19 units
# (14.25 pt), for every text element (no "small" or "medium" inside them). Fig 10 is
# the full-width composite: 1500 units print at the full text width (516 pt), a
# scale of 0.459. A figure printed at the column width (252 pt) prints its text at
# the same size as Fig 10's when it is CARTPOLE_COLUMN_WIDTH_UNITS wide.
CARTPOLE_FONT_SIZE_UNITS = 19.0
CARTPOLE_FULL_WIDTH_UNITS = 1500.0
CARTPOLE_COLUMN_WIDTH_UNITS = round(CARTPOLE_FULL_WIDTH_UNITS * 252 / 516)   # 733

UNIT_PT = 0.75  # one of the authors' figure units, in points (docs/experiments.md)
POINTS_PER_INCH = 72.0

# The authors' plotting library default text size (14 units = 10.5 pt). Used for
# every figure unless its settings (docs/experiments.md) say otherwise.
FONT_SIZE_UNITS = 14.0

PNG_DPI = 200


def units(value: float) -> float:
    """Convert the authors' figure units to points (1 unit = 0.75 pt).

    >>> units(400), units(18)
    (300.0, 13.5)
    """
    return UNIT_PT * value


def figsize(width_units: float, height_units: float) -> tuple[float, float]:
    """Figure size in inches from a size in the authors' units (for ``figsize=``)."""
    return (units(width_units) / POINTS_PER_INCH, units(height_units) / POINTS_PER_INCH)


def apply_style(font_size_units: float = FONT_SIZE_UNITS) -> None:
    """Set the shared rcParams: serif Computer-Modern-like fonts, Wong colour cycle.

    Parameters
    ----------
    font_size_units : float
        Base font size in the authors' units (converted to points).
    """
    size = units(font_size_units)
    plt.rcParams.update({
        # 'cm' gives Computer Modern for mathematics; for plain text 'serif' picks
        # the bundled Computer Modern Roman (cmr10) first, DejaVu Serif as fallback.
        "mathtext.fontset": "cm",
        "font.family": "serif",
        "font.serif": ["cmr10", "Computer Modern Roman", "CMU Serif", "DejaVu Serif"],
        # cmr10 has no minus sign glyph; draw tick labels with a hyphen-minus
        # from mathtext instead of warning and falling back.
        "axes.formatter.use_mathtext": True,
        "axes.unicode_minus": True,
        "font.size": size,
        "axes.labelsize": size,
        "axes.titlesize": size,
        "xtick.labelsize": size,
        "ytick.labelsize": size,
        "legend.fontsize": size,
        "axes.prop_cycle": matplotlib.cycler(color=[WONG[i] for i in range(1, 8)]),
        "figure.dpi": 100,
        "savefig.dpi": PNG_DPI,
        "pdf.fonttype": 42,  # embed TrueType (not Type 3), text stays selectable
        # A light grid like the authors' plotting library's default.
        "grid.color": "black",
        "grid.alpha": 0.12,
        "grid.linewidth": units(1.0),
        "figure.constrained_layout.use": True,
    })


def new_figure(width_units: float, height_units: float, **subplots_kw):
    """Apply the style and return ``(fig, ax)`` of the given size in authors' units."""
    apply_style()
    return plt.subplots(figsize=figsize(width_units, height_units), **subplots_kw)


def save_figure(fig, out_dir: Path | str, name: str, description: str | None = None) -> list[Path]:
    """Write ``<out_dir>/<name>.pdf`` and ``<out_dir>/<name>.png`` and close ``fig``.

    The PDF is the vector figure for the paper; the PNG (PNG_DPI dots per inch)
    is a small preview for reviews and CI artefacts. ``description``, if given, is
    stored in both files' metadata (PDF Subject, PNG Description).

    Returns
    -------
    list of Path
        The files written, PDF first.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = [out_dir / f"{name}.pdf", out_dir / f"{name}.png"]
    fig.savefig(paths[0], metadata={"Subject": description} if description else None)
    fig.savefig(paths[1], dpi=PNG_DPI,
                metadata={"Description": description} if description else None)
    plt.close(fig)
    return paths
