"""Fig. 8: long-term stability from short-horizon training, Doyle's LQG example
(settings: docs/experiments.md).

(a) Moving-average training cost (seed band and mean) of the Youla-REN and the
Residual-REN, with the base and optimal LQG costs. (b) Running time-averaged test cost
over three episode lengths for one seed at three training epochs (Youla, Residual,
base, optimal). Per seed the Residual-REN is trained first and the Youla-REN second,
from identical initial parameters and one continuing training generator; every
reference line comes from rollouts in the same run.

    python -m paper_figures fig8 --scale quick|paper [--plot-only]
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from youla_ref import loop as cl
from youla_ref import fast, models, train, tree
from youla_ref.runs import Progress
from youla_ref.systems import doyle

from .common import (band, figure_main, figure_runner, kept_steps, moving_average,
                     running_average, thinned)
from .style import (METHOD_COLOURS, REFERENCE_LINESTYLE, apply_style, figsize, save_figure,
                    units)

NAME = "fig08_doyle"

# docs/experiments.md (paper); quick keeps the structure with checkpoints, drops and the
# moving-average window at the same fractions of training
SETTINGS = {
    "paper": dict(seeds=10, epochs=4000, batch=50, window=200, episode=10_000,
                  lr_residual=3e-4, lr_youla=1e-2, drop_fractions=(0.25, 0.75),
                  checkpoints=(500, 687, 747, 1500), panel_epochs=(687, 1500, 4000),
                  panel_seed=7, ref_batch=100, test_batch=100, average=100),
    "quick": dict(seeds=2, epochs=200, batch=10, window=100, episode=1000,
                  lr_residual=3e-4, lr_youla=1e-2, drop_fractions=(0.25, 0.75),
                  checkpoints=(25, 34, 37, 75), panel_epochs=(34, 75, 200),
                  panel_seed=1, ref_batch=20, test_batch=20, average=5),
}


def compute(scale: str) -> dict:
    s = SETTINGS[scale]
    S, t0 = s["seeds"], time.perf_counter()
    task, task_opt = doyle.task(), doyle.task(doyle.optimal_lqg())
    rngs = [np.random.default_rng(seed) for seed in range(S)]
    theta0 = doyle.policy_model(rngs, ensemble=S)          # the same start for both policies
    runs = {}
    for arch, lr in (("residual", s["lr_residual"]), ("youla", s["lr_youla"])):   # residual first
        config = train.TrainConfig(epochs=s["epochs"], batch=s["batch"], window=s["window"],
                                   episode=s["episode"], learning_rate=lr,
                                   drop_fractions=s["drop_fractions"],
                                   checkpoints=s["checkpoints"])
        runs[arch] = train.train(task, cl.Policy(arch), theta0, rngs, config, None,
                                 label=f"[fig8 {arch}] ", **fast.TRAINING,
                                 callback=Progress(config.epochs, f"[fig8 {arch}] "))
        rngs = train.generators(runs[arch].rng_states)      # the training generators continue
    # reference costs per seed (docs/experiments.md), continuing each training generator
    draws = [doyle.sample_reference_draw(r, s["ref_batch"], s["episode"]) for r in rngs]
    x0 = np.stack([d.x0 for d in draws])                    # (S, 2, B)
    W = np.stack([d.W for d in draws], axis=1)              # (T, S, 1, B)
    V = np.stack([d.V for d in draws], axis=1)
    zero = models.zero_output(theta0)
    J_base = _rollout(task, "youla", zero, x0, W, V).g.mean(axis=(0, -1))        # (S,)
    J_opt = _rollout(task_opt, "youla", zero, x0, W, V).g.mean(axis=(0, -1))
    # (b): one seed, three epochs, 3x the episode
    k = s["panel_seed"]
    test = doyle.fig8b_test_draw(batch=s["test_batch"], horizon=3 * s["episode"])
    one_zero = train.select_seed(zero, k)
    curve = lambda tk, arch, theta: _panel_curve(tk, arch, theta, test)            # noqa: E731
    panels = {"youla": [], "residual": []}
    panel_theta = {"youla": [], "residual": []}         # seed k's parameters, flattened
    for epoch in s["panel_epochs"]:
        for arch in panels:
            st = runs[arch]
            theta = train.select_seed(st.theta if epoch == st.epoch else st.checkpoints[epoch], k)
            panels[arch].append(curve(task, arch, theta))
            panel_theta[arch].append(tree.flatten(theta))
    return {
        "train_loss_youla": np.array(runs["youla"].train_loss),
        "train_loss_residual": np.array(runs["residual"].train_loss),
        "J_base": J_base, "J_opt": J_opt,
        "panel_youla": np.array(panels["youla"]), "panel_residual": np.array(panels["residual"]),
        "panel_theta_youla": np.array(panel_theta["youla"]),
        "panel_theta_residual": np.array(panel_theta["residual"]),
        "panel_base": curve(task, "youla", one_zero),
        "panel_opt": curve(task_opt, "youla", one_zero),
        "wall_seconds": np.array(time.perf_counter() - t0),
        "config": dict(scale=scale, **s),
    }


PANEL_STRIDE = 10        # the committed copy keeps every 10th step of the (b) curves


def reference(results: dict) -> dict:
    """The committed copy of the paper-scale results (about 0.5 MB): the (b) curves at every
    ``PANEL_STRIDE``-th step (and the last), the training losses in single precision, and
    seed ``panel_seed``'s parameters at each panel epoch, from which :func:`reproduce`
    recomputes the curves."""
    out = thinned(results, ("panel_youla", "panel_residual", "panel_base", "panel_opt"),
                  PANEL_STRIDE, "panel")
    for key in ("train_loss_youla", "train_loss_residual"):
        out[key] = results[key].astype(np.float32)
    return out


def reproduce(results: dict, epochs: tuple[int, ...] | None = None) -> list[tuple]:
    """Recompute the (b) curves from the stored parameters of seed ``panel_seed``:
    ``[(label, recomputed, stored), ...]`` for the panel ``epochs`` (default: all) of both
    policies, at the stored steps (``panel_index`` of a :func:`reference` copy, else all)."""
    cfg = results["config"]
    task = doyle.task()
    index, T = kept_steps(results, "panel", results["panel_base"].shape[-1])
    test = doyle.fig8b_test_draw(batch=cfg["test_batch"], horizon=T)
    like = doyle.policy_model(np.random.default_rng(0))          # one model's tree shape
    out = []
    for i, epoch in enumerate(cfg["panel_epochs"]):
        if epochs is not None and epoch not in epochs:
            continue
        for arch in ("youla", "residual"):
            theta = tree.unflatten(like, results[f"panel_theta_{arch}"][i])
            out.append((f"{arch}, epoch {epoch}", _panel_curve(task, arch, theta, test)[index],
                        results[f"panel_{arch}"][i]))
    return out


def _panel_curve(task, arch, theta, test) -> np.ndarray:
    """One (b) curve: the running time-average of the batch-mean stage cost on ``test``."""
    return running_average(_rollout(task, arch, theta, test.x0, test.W, test.V).g.mean(axis=-1))


def _rollout(task, arch, theta, x0, W, V):
    policy = cl.Policy(arch)
    m, _ = models.prepare(theta)
    with np.errstate(over="ignore", invalid="ignore"):   # an unstable policy may overflow
        return fast.simulate(task, policy, theta, cl.initial_state(task, policy, m, x0), W, V)


def plot(results: dict, out_dir: Path) -> list[Path]:
    """Paper layout (single column): (a) above the three stacked panels of (b), and one
    legend for all four panels below them (the same four lines in every panel; inside
    (a) it covered the Residual band)."""
    apply_style(font_size_units=12)
    import matplotlib.pyplot as plt

    cfg = results["config"]
    fig = plt.figure(figsize=figsize(336, 520))
    grid = fig.add_gridspec(4, 1, height_ratios=[1.6, 0.7, 0.7, 0.7])
    ax = fig.add_subplot(grid[0])
    n = cfg["average"]
    epochs = np.arange(1, results["train_loss_youla"].shape[0] + 1)
    lw = units(2)
    youla, residual = METHOD_COLOURS["youla"], METHOD_COLOURS["residual"]
    base, optimal = METHOD_COLOURS["base"], METHOD_COLOURS["lqg"]
    dashed = REFERENCE_LINESTYLE
    band(ax, epochs, moving_average(results["train_loss_youla"], n), youla, "Youla-REN",
         alpha=0.2, linewidth=lw)
    band(ax, epochs, moving_average(results["train_loss_residual"], n), residual,
         "Residual-REN", alpha=0.2, linewidth=lw)
    ax.axhline(np.mean(results["J_base"]), color=base, linestyle=dashed, linewidth=lw,
               label="Base")
    ax.axhline(np.mean(results["J_opt"]), color=optimal, linestyle=dashed, linewidth=lw,
               label="Optimal LQG")
    ax.set_yscale("log")
    ax.set_ylim(10 ** 3.5, 10 ** 5.5)
    ax.set_xlim(0, cfg["epochs"])
    ax.set_xlabel("Training epochs")
    ax.set_ylabel("Training cost")
    ax.set_title("(a) Mean training cost based on short-horizon rollouts", fontsize="small")
    index, T = kept_steps(results, "panel", results["panel_base"].shape[0])
    x = 3.0 * index / (T - 1)                                       # test / train horizon
    axes = [fig.add_subplot(grid[1 + i]) for i in range(3)]
    for i, (axb, epoch) in enumerate(zip(axes, cfg["panel_epochs"])):
        axb.plot(x, results["panel_youla"][i], color=youla, linewidth=lw)
        axb.plot(x, results["panel_residual"][i], color=residual, linewidth=lw)
        axb.plot(x, results["panel_base"], color=base, linestyle=dashed, linewidth=lw)
        axb.plot(x, results["panel_opt"], color=optimal, linestyle=dashed, linewidth=lw)
        axb.set_yscale("log")
        axb.set_ylim(10 ** 3.5, 10 ** 4.5)
        axb.set_xlim(0, 3)
        title = f"Training epoch: {epoch}"
        if i == 0:
            title = (f"(b) Mean test cost for long-term policy rollouts (seed "
                     f"{cfg['panel_seed']})\n" + title)
        axb.set_title(title, fontsize="small", fontweight="normal")
        if i < 2:
            axb.tick_params(labelbottom=False)
    axes[1].set_ylabel("Time-averaged test cost")
    axes[-1].set_xlabel("Test horizon/Train horizon")
    handles, labels = ax.get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=4, frameon=False,
               fontsize="small", handlelength=1.6, columnspacing=1.0, handletextpad=0.4)
    return save_figure(fig, out_dir, NAME, description=description(cfg))


def description(cfg: dict) -> str:
    """The figure's caption (PNG/PDF metadata)."""
    return (f"Fig. 8 ({cfg['scale']} scale): Doyle's LQG example. (a) Moving-average "
            f"({cfg['average']} epochs) training cost of the Youla-REN (orange) and the "
            f"Residual-REN (green), mean and min-max band over {cfg['seeds']} seeds, with the "
            f"base (purple, dashed) and optimal LQG (blue, dashed) costs. (b) Running "
            f"time-averaged test cost over 3 episodes of seed {cfg['panel_seed']}'s policies "
            f"after {', '.join(str(e) for e in cfg['panel_epochs'])} training epochs. One "
            f"legend for all panels.")


run = figure_runner(NAME, compute, plot, trains=True, reference=reference)


def main(argv: list[str] | None = None) -> None:
    figure_main(run, __doc__.splitlines()[0], argv)


if __name__ == "__main__":
    main()
