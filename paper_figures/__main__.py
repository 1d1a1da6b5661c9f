"""The one figure command: ``python -m paper_figures [names...] [options]``.

Examples
--------
``python -m paper_figures``                    every registered figure, quick scale
``python -m paper_figures fig10 --scale paper`` one figure at the paper's settings (hours)
``python -m paper_figures fig3 --plot-only``   redraw from the cached results
``python -m paper_figures --from-reference``   the paper-scale figures from committed results

Names are case-insensitive and leading zeros are ignored (``fig03`` = ``fig3``).
Exit code 2 for an unknown name (or any other usage error), 1 when ``--plot-only`` finds
no cached results (a one-line message names the command that makes them).
"""
from __future__ import annotations

import argparse
import importlib
import re
import sys
import time
from pathlib import Path

# name -> module with run(scale, out_dir, plot_only, cache) -> list[Path].
# A new figure or table is one line here, in paper order.
FIGURES: dict[str, str] = {
    "fig1": "paper_figures.fig01_architectures",
    "fig2": "paper_figures.fig02_youla",
    "fig3": "paper_figures.fig03_example1",
    "fig4": "paper_figures.fig04_loopshaping",
    "fig5": "paper_figures.fig05_converse",
    "fig6": "paper_figures.fig06_sets",
    "fig7": "paper_figures.fig07_nonlinear",
    "fig8": "paper_figures.fig08_doyle",
    "fig9": "paper_figures.fig09_bode",
    "fig10": "paper_figures.fig10_cartpole",
    "fig11": "paper_figures.fig11_trajectories",
    "fig12": "paper_figures.fig12_ablation",
    "fig13": "paper_figures.fig13_blackbox",
    "tables": "paper_figures.tables",
}

from paper_figures.common import (PAPER_TIME, HelpFormatter, MissingResults,  # noqa: E402
                                  add_common_options)
from youla_ref import fast  # noqa: E402


def canonical_name(name: str) -> str:
    """Normalise a figure name: lower case, no leading zeros (``Fig03`` -> ``fig3``)."""
    match = re.fullmatch(r"([a-z]+)0*(\d+)(.*)", name.strip().lower())
    if match is None:
        return name.strip().lower()
    prefix, number, rest = match.groups()
    return f"{prefix}{int(number)}{rest}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m paper_figures",
        description="Regenerate the paper's figures and tables.",
        epilog="Known figures: " + ", ".join(FIGURES) + ". " + PAPER_TIME,
        formatter_class=HelpFormatter,
    )
    parser.add_argument("names", nargs="*", default=[],
                        help="figures to make, e.g. fig3 or fig03 (none given: all)")
    add_common_options(parser)
    args = parser.parse_args(argv)

    names = [canonical_name(n) for n in args.names] or list(FIGURES)
    unknown = [raw for raw, n in zip(args.names, names) if n not in FIGURES]
    if unknown:
        parser.error(f"unknown figure name(s): {', '.join(unknown)}; "
                     f"known figures: {', '.join(FIGURES)}")  # exits with code 2

    args.out.mkdir(parents=True, exist_ok=True)
    fast.configure()                   # one BLAS thread, malloc reuse (youla_ref.fast)
    missing = 0
    for name in dict.fromkeys(names):  # drop duplicates, keep order
        module = importlib.import_module(FIGURES[name])
        scale = "paper" if args.from_reference else args.scale
        print(f"[{name}] {FIGURES[name]} (scale={scale}"
              f"{', plot only' if args.plot_only else ''}"
              f"{', from the reference results' if args.from_reference else ''}) ...", flush=True)
        start = time.perf_counter()
        try:
            written = module.run(scale, args.out,
                                 plot_only=args.plot_only, cache=args.cache,
                                 from_reference=args.from_reference)
        except MissingResults as error:  # one line; the other figures are still made
            print(f"error: {error}", file=sys.stderr)
            missing += 1
            continue
        elapsed = time.perf_counter() - start
        print(f"[{name}] done in {elapsed:.1f} s, wrote:", flush=True)
        for path in written:
            print(f"    {path}", flush=True)
    return 1 if missing else 0


if __name__ == "__main__":
    sys.exit(main())
