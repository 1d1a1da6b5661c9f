"""What every figure script shares: scales, the results cache, train/plot separation,
and the plot helpers (seed bands, moving and running averages).

A figure module defines ``compute(scale) -> dict`` (simulate / train, no plotting; or
``compute(scale, cache)`` when it keeps resumable runs in the cache folder) and
``plot(results, out_dir) -> list[Path]`` (no computing), then
``run = figure_runner(NAME, compute, plot)``. :func:`figure_runner` caches the results
as ``<cache>/figures/<NAME>_<scale>.npz`` so that ``--plot-only`` redraws without training.

Two folders: ``out_dir`` receives the figures (PDF and PNG; default
``paper_figures/output/``), the cache folder everything computed (results, resumable
training runs, sweep evaluations). The cache folder is, in order: the ``cache``
argument (``--cache``), ``$YOULA_REF_CACHE``, ``$XDG_CACHE_HOME/youla-ref``,
``~/.cache/youla-ref``: outside the source tree, so a fresh checkout or ``git clean``
keeps hours of training.
"""
from __future__ import annotations

import argparse
import inspect
import json
import os
import re
from pathlib import Path
from typing import Callable

import numpy as np

from youla_ref import fast

SCALES = ("quick", "paper")
DEFAULT_OUT = Path(__file__).resolve().parent / "output"
CACHE_ENV = "YOULA_REF_CACHE"
REFERENCE_RESULTS = Path(__file__).resolve().parent / "reference" / "results"   # committed

# Wall time of ``--scale paper`` on a 2-core Xeon @ 2.00GHz, one process
# (docs/reproduction.md); shown by ``--help``.
PAPER_TIME = ("Warning: --scale paper trains as in the paper, on a 2-core machine 1.5-3 h "
              "for Figs 7-8, 8 h for Figs 10-12 (shared cart-pole runs) and about 15 h more for "
              "Fig 13; --scale quick (the default) makes every figure in about 5 min.")

__all__ = ["SCALES", "DEFAULT_OUT", "CACHE_ENV", "REFERENCE_RESULTS", "PAPER_TIME", "cache_dir", "MissingResults",
           "HelpFormatter", "check_scale", "save_results", "load_results", "figure_runner", "figure_main",
           "add_common_options", "cache_help", "drawn_figure", "band", "moving_average", "running_average",
           "thinned", "kept_steps"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each option's default, except the empty ones (None, False, [])."""

    def _get_help_string(self, action):
        if action.default is None or action.default is False or action.default == []:
            return action.help
        return super()._get_help_string(action)


class MissingResults(FileNotFoundError):
    """``--plot-only`` found no cached results; the message names the command that makes them."""


def cache_dir(cache: Path | str | None = None) -> Path:
    """The cache folder: ``cache`` if given, else ``$YOULA_REF_CACHE``, else
    ``$XDG_CACHE_HOME/youla-ref``, else ``~/.cache/youla-ref`` (not created here)."""
    if cache is not None:
        return Path(cache).expanduser()
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    if os.environ.get("XDG_CACHE_HOME"):
        return Path(os.environ["XDG_CACHE_HOME"]).expanduser() / "youla-ref"
    return Path.home() / ".cache" / "youla-ref"


def check_scale(scale: str) -> str:
    if scale not in SCALES:
        raise ValueError(f"scale must be one of {SCALES}, got {scale!r}")
    return scale


def save_results(path: Path, results: dict, compressed: bool = False) -> Path:
    """Write a flat dict of arrays (and JSON-able ``config``) to ``path`` atomically."""
    arrays = {k: np.asarray(v) for k, v in results.items() if k != "config"}
    arrays["config_json"] = np.array(json.dumps(results.get("config", {}), default=float))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
    tmp.replace(path)
    return path


def load_results(path: Path, remedy: str = "run without --plot-only first") -> dict:
    """Read a :func:`save_results` file; :class:`MissingResults` (naming ``remedy``) if absent."""
    if not path.exists():
        raise MissingResults(f"no results in {path}: {remedy}")
    with np.load(path, allow_pickle=False) as data:
        out = {k: data[k] for k in data.files if k != "config_json"}
        out["config"] = json.loads(str(data["config_json"])) if "config_json" in data.files else {}
    return out


def thinned(results: dict, keys, stride: int, name: str) -> dict:
    """A copy of ``results`` keeping every ``stride``-th step (and the last) of the last
    axis of each of ``keys`` (curves of one length T), for a committed copy; the kept
    steps are ``<name>_index`` and T is ``<name>_length`` (read back by :func:`kept_steps`)."""
    keys = list(keys)
    T = results[keys[0]].shape[-1]
    index = np.unique(np.r_[np.arange(0, T, stride), T - 1])
    out = dict(results)
    for key in keys:
        if results[key].shape[-1] != T:
            raise ValueError(f"{key} has {results[key].shape[-1]} steps, {keys[0]} has {T}")
        out[key] = results[key][..., index]
    out.update({f"{name}_index": index, f"{name}_length": np.array(T)})
    return out


def kept_steps(results: dict, name: str, n_steps: int) -> tuple[np.ndarray, int]:
    """(step indices, full length) of curves thinned by :func:`thinned` under ``name``,
    or (all ``n_steps`` steps, ``n_steps``) when they were not thinned."""
    if f"{name}_index" in results:
        return np.asarray(results[f"{name}_index"]), int(results[f"{name}_length"])
    return np.arange(n_steps), n_steps


def figure_runner(name: str, compute: Callable[[str], dict],
                  plot: Callable[[dict, Path], list[Path]], per_scale: bool = True, *,
                  trains: bool = False, reference: Callable[[dict], dict] | None = None,
                  expand: Callable[[dict], dict] | None = None):
    """``run(scale, out_dir, plot_only, cache, from_reference) -> list[Path]`` for one
    figure (see module doc).

    A figure that trains (``trains=True``) may ship its paper-scale results: ``reference``
    shrinks the results to the committed copy ``paper_figures/reference/results/
    <name>_paper.npz`` (written whenever the paper scale is computed), and
    ``from_reference=True`` draws from that copy without training. What takes seconds to
    recompute from the stored parameters (rollouts) may be left out of the copy and put
    back by ``expand(copy) -> results`` before drawing. A figure that does not train
    simply computes at the paper scale (seconds)."""
    short = re.sub(r"^fig0*(\d+).*", r"fig\1", name)            # fig03_example1 -> fig3

    def run(scale: str = "quick", out_dir: Path | str = DEFAULT_OUT, plot_only: bool = False,
            cache: Path | str | None = None, from_reference: bool = False) -> list[Path]:
        check_scale(scale)
        out_dir, cache = Path(out_dir), cache_dir(cache)
        results_path = cache / "figures" / (f"{name}_{scale}.npz" if per_scale else f"{name}.npz")
        written: list[Path] = []
        if from_reference and trains:
            if scale != "paper":
                raise ValueError(f"from_reference draws the paper scale, got scale={scale!r}")
            remedy = (f"make them with `python -m paper_figures {short} --scale paper` (hours "
                      "of training)" + ("" if reference else "; this figure ships none yet"))
            results = load_results(REFERENCE_RESULTS / f"{name}_paper.npz", remedy=remedy)
            return plot(results if expand is None else expand(results), out_dir)
        if plot_only:
            command = f"python -m paper_figures {short}" + (f" --scale {scale}" if per_scale else "")
            results = load_results(results_path, remedy=f"make them with `{command}`")
        else:
            if len(inspect.signature(compute).parameters) >= 2:
                results = compute(scale, cache)       # e.g. to find or resume saved runs
            else:
                results = compute(scale)
            written.append(save_results(results_path, results))
            if scale == "paper" and reference is not None:
                written.append(save_results(REFERENCE_RESULTS / f"{name}_paper.npz",
                                            reference(results), compressed=True))
        return written + plot(results, out_dir)

    run.__doc__ = f"Compute (or, with plot_only, load) the results of {name} and draw it."
    return run


def figure_main(run: Callable, description: str, argv: list[str] | None = None) -> None:
    """The per-script command line: ``python -m paper_figures.figNN_... [--scale] ...``."""
    parser = argparse.ArgumentParser(description=description, epilog=PAPER_TIME,
                                     formatter_class=HelpFormatter)
    add_common_options(parser)
    args = parser.parse_args(argv)
    fast.configure()
    try:
        written = run("paper" if args.from_reference else args.scale, args.out, args.plot_only,
                      args.cache, args.from_reference)
    except MissingResults as error:
        parser.exit(1, f"error: {error}\n")
    for path in written:
        print(path)


def add_common_options(parser: argparse.ArgumentParser) -> None:
    """``--scale``, ``--plot-only``, ``--out`` and ``--cache``, shared by both figure commands."""
    parser.add_argument("--scale", choices=SCALES, default="quick",
                        help="'quick' for a small run of every experiment; 'paper' for the "
                             "paper's settings (hours of training: see below)")
    parser.add_argument("--plot-only", action="store_true",
                        help="redraw from the cached results without computing")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT,
                        help="folder for the figures (PDF and PNG)")
    parser.add_argument("--from-reference", action="store_true",
                        help="draw the paper-scale figures from the results committed in "
                             "paper_figures/reference/results/ (minutes, no training; "
                             "implies --scale paper)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="folder for results and resumable training runs " + cache_help())


def cache_help() -> str:
    """The ``--cache`` default, as both figure commands' help texts state it."""
    return (f"(default: ${CACHE_ENV}, else $XDG_CACHE_HOME/youla-ref, else "
            f"~/.cache/youla-ref; now {cache_dir()})")


def drawn_figure(name: str, save: Callable[[Path], list[Path]], description: str):
    """(run, main) of a drawn figure (a diagram: nothing to compute, nothing to cache but a
    token, so that ``--plot-only`` behaves as for every other figure). ``save(out_dir)``
    draws it, runs the layout check and writes PDF and PNG."""
    def compute(scale: str) -> dict:
        return {"drawn": np.array(1)}

    def plot(results: dict, out_dir: Path) -> list[Path]:
        return save(out_dir)

    run = figure_runner(name, compute, plot, per_scale=False)
    return run, lambda argv=None: figure_main(run, description, argv)


def band(ax, x: np.ndarray, Y: np.ndarray, color, label: str | None = None,
         alpha: float = 0.3, linewidth: float = 2.0):
    """Min-max band over seeds (axis 1 of Y, shape (len(x), seeds)) and the mean line."""
    Y = np.asarray(Y, dtype=np.float64)
    ax.fill_between(x, Y.min(axis=1), Y.max(axis=1), color=color, alpha=alpha, linewidth=0)
    return ax.plot(x, Y.mean(axis=1), color=color, linewidth=linewidth, label=label)


def moving_average(y: np.ndarray, n: int) -> np.ndarray:
    """Trailing moving average along axis 0: entry i is the mean of y[max(0, i-n+1)..i]."""
    y = np.asarray(y, dtype=np.float64)
    c = np.cumsum(y, axis=0)
    out = np.empty_like(c)
    out[:n] = c[:n] / np.arange(1, min(n, len(y)) + 1).reshape((-1,) + (1,) * (y.ndim - 1))
    out[n:] = (c[n:] - c[:-n]) / n
    return out


def running_average(g: np.ndarray) -> np.ndarray:
    """J_k = (1/k) sum_{t<=k} g_t along axis 0 (cost normalisation: docs/experiments.md)."""
    g = np.asarray(g, dtype=np.float64)
    return np.cumsum(g, axis=0) / np.arange(1, len(g) + 1).reshape((-1,) + (1,) * (g.ndim - 1))
