"""Fig. 7: economic cost on the nonlinear system (settings: docs/experiments.md).

(a) Test cost during training of the Youla-REN: min-max band over seeds and the mean,
with the base controller's cost (dashed). (b) u and x2 rollouts of a trained
Youla-REN (seed 0, final parameters) against the base controller, with the +-u_max
lines. All seeds train together as one ensemble; the base cost and every rollout are
computed in the same run.

    python -m paper_figures fig7 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from youla_ref import loop as cl
from youla_ref import fast, models, runs, train, tree
from youla_ref.systems import nonlinear as nl

from .common import band, figure_main, figure_runner
from .style import (METHOD_COLOURS, REFERENCE_LINESTYLE, apply_style, figsize, save_figure,
                    units)

NAME = "fig07_nonlinear"

# docs/experiments.md (paper) and a reduced scale with the same structure (quick)
SETTINGS = {
    "paper": dict(seeds=10, epochs=2500, batch=32, test_batch=64, learning_rate=3e-4,
                  drop_fractions=(0.5, 0.75), test_every=1, plot_epochs=2000),
    "quick": dict(seeds=2, epochs=40, batch=8, test_batch=16, learning_rate=3e-4,
                  drop_fractions=(0.5, 0.75), test_every=4, plot_epochs=32),
}
HORIZON = nl.HORIZON                  # 200 steps = 10 s, one window per episode
FIG7B_BATCH = 64


SAVE_EVERY = 50          # epochs between saves of the resumable run file


def compute(scale: str, cache: Path) -> dict:
    """Train the Youla-REN ensemble, evaluate the base cost and the (b) rollouts.

    The training run is resumable: it is saved to ``<cache>/fig07_runs/<scale>.npz`` every
    ``SAVE_EVERY`` epochs, and an interrupted command continues from the last save, with
    the numbers of one uninterrupted run."""
    s = SETTINGS[scale]
    S = s["seeds"]
    t0 = time.perf_counter()
    task, policy = nl.task(), cl.Policy("youla")
    rngs = [np.random.default_rng(seed) for seed in range(S)]      # one training generator per seed
    theta0 = nl.policy_model(rngs, ensemble=S)                      # drawn first from each generator
    test = _test_set(s)
    config = train.TrainConfig(epochs=s["epochs"], batch=s["batch"], window=HORIZON,
                               episode=HORIZON, learning_rate=s["learning_rate"],
                               drop_fractions=s["drop_fractions"], test_every=s["test_every"])
    state = runs.train_resumable(Path(cache) / "fig07_runs" / f"{scale}.npz", task, policy,
                                 theta0, rngs, config, test, save_every=SAVE_EVERY,
                                 label="[fig7] ", **fast.TRAINING)
    # the base controller: the same closed-loop code with a zero policy (zero-output init,
    # docs/experiments.md)
    zero = models.zero_map(2, 1)
    J_base = _test_cost_of(task, zero, test)
    return {
        "test_epochs": np.array(state.test_epochs), "test_cost": np.array(state.test_cost),
        "train_loss": np.array(state.train_loss), "J_base": np.array(J_base),
        **rollouts_b(train.select_seed(state.theta, 0)),
        "wall_seconds": np.array(time.perf_counter() - t0),
        "theta_seed0": tree.flatten(train.select_seed(state.theta, 0)),
        # after the last update (the last in-training test comes before it)
        "final_test_cost": train.test_cost(task, policy, state.theta, test, S,
                                           prepare=fast.prepare_forward),
        "config": dict(scale=scale, **{k: v for k, v in s.items()}, horizon=HORIZON),
    }


def _test_set(s: dict) -> train.TestSet:
    return train.TestSet(*nl.test_set(batch=s["test_batch"], horizon=HORIZON))


ROLLOUT_KEYS = ("t", "u_youla", "x2_youla", "u_base", "x2_base", "u_max")


def rollouts_b(theta_seed0) -> dict:
    """(b): seed 0's final model and the base controller on the same ICs and noise
    (``FIG7B_BATCH`` rollouts of ``HORIZON`` steps): ``u_*``, ``x2_*`` (T, B), ``t``, ``u_max``."""
    task, policy = nl.task(), cl.Policy("youla")
    fig_b = nl.fig7b_set(batch=FIG7B_BATCH, horizon=HORIZON)
    youla = _rollout(task, policy, theta_seed0, fig_b, prepared=False)
    base = _rollout(task, policy, models.zero_map(2, 1), fig_b, prepared=True)
    return {"t": np.arange(HORIZON) * nl.DT,
            "u_youla": youla.u[:, 0, :], "x2_youla": youla.x[:-1, 1, :],
            "u_base": base.u[:, 0, :], "x2_base": base.x[:-1, 1, :],
            "u_max": np.array(nl.U_MAX)}


def reference(results: dict) -> dict:
    """The committed copy of the paper-scale results (about 380 kB): the curves in single
    precision; seed 0's final parameters, from which :func:`reproduce` recomputes its final
    test cost and :func:`expand` the (b) rollouts (a fraction of a second); every seed's
    final test cost (``final_test_cost``, after the last update) in double precision."""
    out = {k: v for k, v in results.items() if k not in ROLLOUT_KEYS}
    for key in ("test_cost", "train_loss"):
        out[key] = results[key].astype(np.float32)
    return out


def expand(copy: dict) -> dict:
    """A committed copy with its (b) rollouts recomputed from seed 0's stored parameters."""
    return {**copy, **rollouts_b(_seed0(copy))}


def _seed0(results: dict):
    return tree.unflatten(nl.policy_model(np.random.default_rng(0)), results["theta_seed0"])


def reproduce(results: dict, epochs=None) -> list[tuple]:
    """``[(label, recomputed, stored)]``: seed 0's final test cost from its stored parameters."""
    cfg = results["config"]
    J = train.test_cost(nl.task(), cl.Policy("youla"), _seed0(results), _test_set(cfg), None,
                        prepare=fast.prepare_forward)
    return [("seed 0, final test cost", np.atleast_1d(J),
             np.atleast_1d(results["final_test_cost"][0]))]


def _test_cost_of(task, model, test: train.TestSet) -> float:
    policy = cl.Policy("youla")
    state0 = cl.initial_state(task, policy, model, test.x0)
    return float(cl.simulate(task, policy, model, state0, test.W, test.V, prepared=True).g.mean())


def _rollout(task, policy, theta, data, prepared: bool):
    m = theta if prepared else fast.prepare_forward(theta)[0]
    state0 = cl.initial_state(task, policy, m, data.x0)
    return cl.simulate(task, policy, m, state0, data.W, data.V, prepared=True)


def plot(results: dict, out_dir: Path) -> list[Path]:
    """Paper layout (single column): (a) on top, (b) as two stacked axes below.

    Colours are the methods' (``style.METHOD_COLOURS``): Youla orange, Base purple.
    Each legend sits where no data go: (a)'s where matplotlib finds the least overlap
    (the centre right once the learning curve has dropped, the lower right while it has
    not); (b)'s in the top right of u, above the +u_max line after the transient."""
    apply_style(font_size_units=12)
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    cfg = results["config"]
    J_base = float(results["J_base"])
    youla, base = METHOD_COLOURS["youla"], METHOD_COLOURS["base"]
    fig = plt.figure(figsize=figsize(336, 420))
    grid = fig.add_gridspec(3, 1, height_ratios=[1.3, 0.8, 0.8])
    ax_a = fig.add_subplot(grid[0])
    x = results["test_epochs"] + 1                   # index of the test-cost array, 1-based
    band(ax_a, x, results["test_cost"], youla, label="Youla", linewidth=units(2))
    ax_a.axhline(J_base, color=base, linestyle=REFERENCE_LINESTYLE, linewidth=units(2),
                 label="Base")
    ax_a.set_xlim(0, cfg["plot_epochs"])
    ax_a.set_ylim(0, 1.1 * J_base)
    ax_a.set_xlabel("Training epochs")
    ax_a.set_ylabel("Test cost")
    ax_a.set_title("(a) Test cost during training", fontsize="medium")
    ax_a.legend(loc="best")
    ax_u = fig.add_subplot(grid[1])
    ax_x = fig.add_subplot(grid[2], sharex=ax_u)
    t = results["t"]
    for key, colour in (("base", base), ("youla", youla)):     # base drawn first
        ax_u.plot(t, results[f"u_{key}"], color=colour, alpha=0.3, linewidth=units(1))
        ax_x.plot(t, results[f"x2_{key}"], color=colour, alpha=0.3, linewidth=units(1))
    u_max = float(results["u_max"])
    for level in (u_max, -u_max):
        ax_u.axhline(level, color=U_MAX_COLOUR, linestyle=":", linewidth=units(2))
    ax_u.set_ylabel("$u$")
    ax_u.tick_params(labelbottom=False)
    ax_u.set_title("(b) Trajectory rollouts of $u$ and $x_2$", fontsize="medium")
    # (b)'s key: opaque handles for the faint (alpha 0.3) rollouts
    key = [Line2D([], [], color=base, linewidth=units(2), label="Base"),
           Line2D([], [], color=youla, linewidth=units(2), label="Youla (seed 0)"),
           Line2D([], [], color=U_MAX_COLOUR, linestyle=":", linewidth=units(2),
                  label=r"$\pm u_\mathrm{max}$")]
    ax_u.legend(handles=key, loc="upper right", ncol=3, fontsize="small", frameon=False,
                handlelength=1.4, columnspacing=0.9, handletextpad=0.4, borderaxespad=0.2)
    ax_x.set_ylabel("$x_2$")
    ax_x.set_xlabel("Time (s)")
    ax_x.set_xlim(0, 6)
    return save_figure(fig, out_dir, NAME, description=description(cfg))


U_MAX_COLOUR = "#8c564b"     # the dotted soft limits +-u_max of (b)


def description(cfg: dict) -> str:
    """The figure's caption (PNG/PDF metadata), with our departure from the paper's figure."""
    epochs, shown = cfg["epochs"], cfg["plot_epochs"]
    return (f"Fig. 7 ({cfg['scale']} scale): economic cost on the nonlinear system. (a) Test "
            f"cost during training of the Youla-REN, mean and min-max band over "
            f"{cfg['seeds']} seeds, and the base controller's cost (dashed). (b) u and x2 of "
            f"seed 0's trained Youla-REN and of the base controller on {FIG7B_BATCH} rollouts; "
            f"dotted: the soft limits +-u_max. Departure from the paper: training runs "
            f"{epochs} epochs but (a) shows epochs 0-{shown}, as the published figure does "
            f"(the authors' plot stops at 2000 of 2500 epochs).")


run = figure_runner(NAME, compute, plot, trains=True, reference=reference, expand=expand)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
