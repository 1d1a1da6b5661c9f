# %% [markdown]
# # Tutorial 5: Training with analytic policy gradients (Doyle's example)
#
# Sec. VII-C, "Long-Term Stability with Short-Term Training", and Fig. 8: Doyle's LQG
# example, whose optimal controller sits close to unstable ones. A Youla-REN and a
# Residual-REN (eq. (42)) are trained by backpropagating a window's cost through the
# known plant, the observer, the base controller and the REN (the analytic policy
# gradients of Sec. VII; protocol in `docs/experiments.md`, "The common protocol").
# Fig. 8's claim: the Youla-REN stays stable on long horizons, while a Residual-REN can
# look good over the training horizon and blow up later.
#
# **What you will see:** the training loop written by hand and checked bitwise against
# `train.train`; a check that the gradient ignores the carried state; clipping and Adam;
# a seed ensemble equal to separate runs; a resumed run equal to an uninterrupted one;
# and Youla against Residual tested on a horizon three times the training episode.
# Run from the repository root: `python tutorials/05_training_doyle.py`.

# %%
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from paper_figures import style                    # before pyplot: selects the Agg backend
from youla_ref import fast
from youla_ref import loop as cl
from youla_ref import models, optim, runs, train, tree
from youla_ref.systems import doyle

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. The task and the zero-output start
#
# Plant eq. (40) (forward Euler, dt = 0.01 s), cost g = 1000 (x1 + x2)^2 + u^2 (the
# authors' code weights (x1 + x2)^2 by q = 1000 where eq. (41) prints q^2;
# `docs/experiments.md`, departure 4), a de-tuned LQG as base controller, and a
# contracting REN (1 input, 2 states, 8 neurons, 1 output) whose output starts at
# exactly 0. `Policy("youla")` feeds it the innovation ytilde = y - C xhat,
# `Policy("residual")` the measurement y (eq. (42)). Both start as the base controller,
# from the same parameters. Every array of an ensemble of S seeds carries a leading axis
# of length S.

# %%
task = doyle.task()
S = 2
rngs = [np.random.default_rng(s) for s in range(S)]     # one training generator per seed,
theta0 = doyle.policy_model(rngs, ensemble=S)            # which first draws the seed's model
after_model = [r.bit_generator.state for r in rngs]
gens = lambda: train.generators(after_model)             # noqa: E731, fresh copies from here
print("base K =", doyle.base_lqg().K, "; leaves (S, ...):",
      [(k, a.shape) for k, a in tree.leaves(theta0)][:3], "...")

# %% [markdown]
# ## 2. One epoch by hand: a window of an episode, clipping, Adam
#
# An **episode** of T_ep steps is cut into **windows** of T_w steps; one window is one
# epoch, one gradient update. The loop state (plant, observer, REN) is carried from
# one window into the next, but the gradient is not: BPTT stops at the window start
# (truncated BPTT). The loss of a window is J = (1/T_w) sum_t mean_b g_t. Each gradient
# array of each seed is clipped to norm 1 (ClipNorm(1), per array: not one global
# norm), then Adam takes a step; the rate drops x0.1 and x0.01 at 1/4 and 3/4 of
# training. Here it is in plain NumPy, checked against `train.train`.

# %%
def train_by_hand(policy, theta, rngs, cfg):
    m, v = tree.zeros_like(theta), tree.zeros_like(theta)
    drops = [int(np.floor(f * cfg.epochs + 0.5)) for f in cfg.drop_fractions]
    for k in range(1, cfg.epochs + 1):
        if (k - 1) % cfg.windows_per_episode == 0:          # episode start: fresh x0, zero states
            x0 = np.stack([doyle.sample_episode_x0(r, cfg.batch) for r in rngs])
            state = cl.initial_state(task, policy, models.prepare(theta)[0], x0)
        noise = [doyle.sample_window_noise(r, cfg.batch, cfg.window) for r in rngs]
        W, V = (np.stack([n[i] for n in noise], axis=1) for i in (0, 1))   # (T_w, S, 1, B)
        loss, g, state = fast.loss_and_grad(task, policy, theta, state, W, V)   # state: carried
        g = tree.tree_map(lambda a: a * (cfg.clip / np.maximum(cfg.clip, np.linalg.norm(
            a.reshape(S, -1), axis=1))).reshape((S,) + (1,) * (a.ndim - 1)), g)   # min(1, c/|a|)
        lr = cfg.learning_rate * 10.0 ** -sum(d < k for d in drops)
        m = tree.tree_map(lambda m_, g_: 0.9 * m_ + 0.1 * g_, m, g)
        v = tree.tree_map(lambda v_, g_: 0.999 * v_ + 0.001 * g_ ** 2, v, g)
        theta = tree.tree_map(lambda p, m_, v_: p - lr * (m_ / (1 - 0.9 ** k)) / (
            np.sqrt(v_ / (1 - 0.999 ** k)) + 1e-8), theta, m, v)
    return theta


small = train.TrainConfig(epochs=12, batch=10, window=50, episode=200, learning_rate=3e-2,
                          drop_fractions=(0.25, 0.75))
youla = cl.Policy("youla")
ref = train.train(task, youla, theta0, gens(), small, **fast.TRAINING)
hand = train_by_hand(youla, theta0, gens(), small)
diff = np.abs(tree.flatten(hand) - tree.flatten(ref.theta)).max()
print(f"{small.epochs} epochs ({small.windows_per_episode} windows per episode): "
      f"max |theta_hand - theta_train| = {diff:.1e}")
assert diff < 1e-12, f"hand-written training differs from train.train by {diff:.2e}"

# %% [markdown]
# **The gradient stops at the window start.** Take two consecutive windows. The second
# one's loss depends on theta directly and through the state s1(theta) carried in from
# the first. `loss_and_grad` returns the derivative with s1 held fixed: we check it
# against central differences, once with s1 fixed and once with s1 recomputed.
#
# **Why clip.** The cost is about 10^4 per step, so most raw gradient arrays have
# norms well above 1; near an unstable policy (section 5 below) they explode. Clipping each
# array to norm 1 bounds what one window can put into Adam's moments.

# %%
th, rng = train.select_seed(ref.theta, 0), np.random.default_rng(7)
s0 = cl.initial_state(task, youla, models.prepare(th)[0], doyle.sample_episode_x0(rng, 10))
(W1, V1), (W2, V2) = (doyle.sample_window_noise(rng, 10, 50) for _ in range(2))
carry = lambda p: fast.simulate(task, youla, p, s0, W1, V1).state_T            # noqa: E731
J2 = lambda p, s1: fast.simulate(task, youla, p, s1, W2, V2).g.mean()          # noqa: E731
s1 = carry(th)
_, grad2, _ = fast.loss_and_grad(task, youla, th, s1, W2, V2)
d = tree.unflatten(th, rng.standard_normal(tree.size(th)))
h = 1e-6
plus, minus = tree.add(th, tree.scale(d, h)), tree.sub(th, tree.scale(d, h))
fd_fixed = (J2(plus, s1) - J2(minus, s1)) / (2 * h)
fd_full = (J2(plus, carry(plus)) - J2(minus, carry(minus))) / (2 * h)
bptt = tree.vdot(grad2, d)
print(f"directional derivative: BPTT {bptt:.6g}, FD with s1 fixed {fd_fixed:.6g}, "
      f"FD through s1 {fd_full:.6g}")
assert abs(bptt - fd_fixed) < 1e-6 * abs(fd_fixed), "BPTT is not the fixed-state derivative"
assert abs(fd_full - fd_fixed) > 0.01 * abs(fd_fixed), "the carried state should matter here"
norms = optim.array_norms(grad2)
clipped = optim.clip_per_array(grad2, 1.0)
print("raw gradient norms per array:", {k: float(n.round(2)) for k, n in norms.items()})
for (k, a), (_, c) in zip(tree.leaves(grad2), tree.leaves(clipped)):
    assert np.allclose(c, a * min(1.0, 1.0 / norms[k]), rtol=1e-14, atol=0), k
assert sum(n > 1 for n in norms.values()) > len(norms) / 2, "most arrays should be clipped"

# %% [markdown]
# ## 3. A seed ensemble is S separate runs
#
# Each seed has its own generator (its model first, then every x0 and noise draw), its
# own clipping factors and elementwise Adam moments, so training S seeds side by side
# on the leading axis gives each seed the run it would have had alone.

# %%
rng1 = np.random.default_rng(1)
alone = train.train(task, youla, doyle.policy_model(rng1), rng1, small, **fast.TRAINING)
gap = np.abs(tree.flatten(train.select_seed(ref.theta, 1)) - tree.flatten(alone.theta)).max()
print(f"seed 1 in the ensemble vs alone: max |difference| = {gap:.1e}")
assert gap < 1e-10, f"ensemble seed differs from its separate run by {gap:.2e}"

# %% [markdown]
# ## 4. Resuming a run from its file
#
# `runs.train_resumable(path, ...)` saves the whole `TrainState` (parameters, Adam
# moments, generator states, the carried loop state of a run stopped mid-episode) every
# `save_every` epochs and continues from the file. Stopped after epoch 6 (in the middle
# of the second episode) and resumed, the run ends bitwise where the uninterrupted one does.

# %%
with tempfile.TemporaryDirectory() as tmp:
    path = Path(tmp) / "doyle_youla.npz"
    runs.train_resumable(path, task, youla, theta0, gens(), small, until=6, save_every=4,
                         progress=None, **fast.TRAINING)           # "interrupted" after epoch 6
    saved = runs.load_state(path, theta0)
    done = runs.train_resumable(path, task, youla, theta0, gens(), small, save_every=4,
                                progress=print, **fast.TRAINING)   # continues from the file
print(f"stopped at epoch {saved.epoch} (state carried: {saved.loop_state is not None}), "
      f"resumed to {done.epoch}")
assert saved.epoch == 6 and saved.loop_state is not None
assert np.array_equal(tree.flatten(done.theta), tree.flatten(ref.theta)), "resume is not bitwise"
assert np.array_equal(np.array(done.train_loss), np.array(ref.train_loss))

# %% [markdown]
# ## 5. Youla-REN and Residual-REN in miniature
#
# The full experiment (`docs/experiments.md`) trains 10 seeds for 4000 epochs, with
# 200-step windows of 10 000-step episodes (the paper's 100 s training horizon), at the
# authors' rates 1e-2 (Youla) and 3e-4 (Residual). Here: 2 seeds, 100 epochs,
# 50-step windows of 500-step episodes (5 s), one rate 3e-2 for both, and the
# parameters kept every 10 epochs. As in `paper_figures/fig08_doyle.py` the Residual
# trains first and the Youla continues each seed's generator.

# %%
config = train.TrainConfig(epochs=100, batch=10, window=50, episode=500, learning_rate=3e-2,
                           drop_fractions=(0.25, 0.75), checkpoints=tuple(range(10, 100, 10)))
rngs, runs_ = gens(), {}
for arch in ("residual", "youla"):
    runs_[arch] = train.train(task, cl.Policy(arch), theta0, rngs, config, **fast.TRAINING)
    rngs = train.generators(runs_[arch].rng_states)
epochs = np.array([0, *sorted(runs_["youla"].checkpoints), config.epochs])

# %% [markdown]
# **Testing on a long horizon.** Fig. 8b's test draw in miniature: 10 runs of 3
# episodes (1500 steps), the same for every policy. Every kept parameter set of both
# seeds is stacked on the leading axis, so one rollout tests them all. The base
# controller is the zero-output policy: the epoch-0 entries (theta0) give exactly its
# costs, for both architectures. "Short" is the first episode, what training sees;
# "long" the whole draw.

# %%
T_test, T_ep = 3 * config.episode, config.episode
test = doyle.fig8b_test_draw(batch=10, horizon=T_test)


def stack(thetas):
    big = tree.tree_map(lambda *a: np.concatenate(a), *thetas)
    n = S * len(thetas)                          # a new ensemble of S * len(thetas) models
    return dataclasses.replace(big, config=dataclasses.replace(big.config, ensemble=n))


def test_costs(arch, thetas, task=task):
    """Per-step batch-mean cost g (T_test, epoch, seed) of every parameter set."""
    big, pol = stack(thetas), cl.Policy(arch)
    n = models.ensemble_size(big)
    lead = lambda a: np.broadcast_to(a[:, None], (a.shape[0], n) + a.shape[1:])   # noqa: E731
    x0 = np.broadcast_to(test.x0, (n,) + test.x0.shape)
    state0 = cl.initial_state(task, pol, models.prepare(big)[0], x0)
    with np.errstate(over="ignore", invalid="ignore"):          # an unstable policy overflows
        g = fast.simulate(task, pol, big, state0, lead(test.W), lead(test.V)).g
    return g.mean(-1).reshape(T_test, len(thetas), S)


g_base = test_costs("youla", [models.zero_output(theta0)])[:, 0, 0]
optimal = doyle.task(doyle.optimal_lqg())                  # the LQG for the true noise and cost
g_opt = test_costs("youla", [models.zero_output(theta0)], optimal)[:, 0, 0]
g = {arch: test_costs(arch, [theta0] + [st.checkpoints[k] for k in epochs[1:-1]] + [st.theta])
     for arch, st in runs_.items()}
short = {a: gg[:T_ep].mean(0) for a, gg in g.items()}      # (epochs, S)
long = {a: gg.mean(0) for a, gg in g.items()}
last = {a: gg[-T_ep:].mean(0) for a, gg in g.items()}     # the third episode
base_short, base_long, opt_long = g_base[:T_ep].mean(), g_base.mean(), g_opt.mean()
print(f"base: short {base_short:.0f}, long {base_long:.0f}; optimal LQG: long {opt_long:.0f}")
for a in g:
    print(f"{a:8s} final short {short[a][-1]}, long {long[a][-1]}")
    assert np.array_equal(g[a][:, 0], np.stack([g_base] * S, axis=1)), "epoch 0 is not the base"

# %% [markdown]
# Training lowers both costs over the training horizon. The Youla-REN's closed loop is
# contracting for every parameter value (Theorem 1: the plant is LTI, so the innovation
# does not depend on Q), and its long-horizon cost is finite and below the base at every
# epoch tested, its third episode costing less than twice its first. The Residual-REN
# closes a loop y -> Q -> u -> y that nothing keeps stable. At some epochs its cost
# over the first episode is below the base, while its cost over the third episode is
# more than 10 times that of the first: the loop is unstable, and training on one
# episode did not see it (Fig. 8b's point). In this miniature the Residual's
# first-episode cost also ends lower than the Youla's, and the Youla's 3-episode cost is
# still more than twice the optimal LQG's; in the paper (Fig. 8a) 4000 epochs take the
# Youla-REN close to the optimum.

# %%
for a in g:
    assert np.all(short[a][-1] < base_short), f"{a}: final short cost {short[a][-1]} not below base"
assert np.all(np.isfinite(long["youla"][1:])) and np.all(long["youla"][1:] < base_long), \
    f"Youla long-horizon costs {long['youla']} not finite and below base {base_long:.0f}"
trap = (short["residual"] < base_short) & ~(last["residual"] < 10 * short["residual"])
print("Residual (epoch, seed) below base on episode 1, > 10x that on episode 3:",
      [(int(epochs[i]), int(s)) for i, s in zip(*np.nonzero(trap))])
assert trap.any(), "expected a Residual policy that looks stable only over the training horizon"
assert np.all(last["youla"] < 2 * short["youla"]), f"Youla cost grows: {last['youla']}"
assert np.all(short["residual"][-1] < short["youla"][-1]), "Residual's final short cost not lower"
assert np.all(long["youla"][-1] > 2 * opt_long), "Youla unexpectedly close to the optimum"
growth = np.where(trap, last["residual"] / short["residual"], -np.inf)
i, s = np.unravel_index(np.argmax(growth), trap.shape)

# %% [markdown]
# ## 6. Figure
#
# (a) Test cost against epoch, relative to the base controller's on the same horizon:
# over 3 episodes (solid) and over the first (dotted), each seed, with the optimal LQG's
# 3-episode ratio; ratios above the axis are drawn as triangles at the top. (b) The
# running average cost of the Residual that grows most among those of the list above,
# and of the Youla of the same seed and epoch, with the base and the optimal LQG on the
# same draw.

# %%
style.apply_style()
colour, ref_ls = style.METHOD_COLOURS, style.REFERENCE_LINESTYLE
fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(8.4, 3.8))
top = 3.0                                                   # ratios above it: triangles
for a in ("youla", "residual"):
    for sd in range(S):
        for vals, ls, what in ((long[a][:, sd] / base_long, "-", "3 episodes"),
                               (short[a][:, sd] / base_short, ":", "episode 1")):
            ax_a.plot(epochs, np.minimum(np.nan_to_num(vals, nan=np.inf), top), ls,
                      color=colour[a], lw=1.2,
                      label=f"{a.capitalize()}-REN, {what}" if sd == 0 else None)
        over = ~(long[a][:, sd] / base_long < top)
        ax_a.plot(epochs[over], np.full(over.sum(), top), "^", color=colour[a], ms=5)
ax_a.axhline(1.0, color=colour["base"], ls=ref_ls, lw=1.2, label="Base")
ax_a.axhline(opt_long / base_long, color=colour["lqg"], ls=ref_ls, lw=1.2,
             label="Optimal LQG")
ax_a.set(yscale="log", ylim=(0.15, top * 1.2), xlabel="training epoch",
         ylabel="test cost / base cost (same horizon)",
         title="(a) test cost during training (2 seeds)")
ax_a.set_yticks([0.25, 0.5, 1, 2, 3], ["0.25", "0.5", "1", "2", "3"])
ax_a.minorticks_off()
t = np.arange(1, T_test + 1) / T_ep
run_avg = lambda x: np.cumsum(x) / np.arange(1, x.size + 1)   # noqa: E731
with np.errstate(over="ignore", invalid="ignore"):
    for a in ("youla", "residual"):
        ax_b.plot(t, run_avg(g[a][:, i, s]), color=colour[a], lw=1.2)
ax_b.plot(t, run_avg(g_base), color=colour["base"], ls=ref_ls, lw=1.2)
ax_b.plot(t, run_avg(g_opt), color=colour["lqg"], ls=ref_ls, lw=1.2)
ax_b.axvline(1.0, color="grey", lw=0.6)
ax_b.set(yscale="log", ylim=(1e3, 1e6), xlim=(0, 3),
         xlabel=f"time / training episode (1 = {T_ep * doyle.DT:g} s)",
         ylabel="running average cost",
         title=f"(b) one test rollout: epoch {epochs[i]}, seed {s}")
fig.legend(loc="outside lower center", ncol=3, fontsize="small", frameon=False)
fig.savefig(OUT / "05_training_doyle.png", dpi=110)
print("saved", OUT / "05_training_doyle.png")

# %% [markdown]
# ## Take-away
#
# Analytic policy gradients are BPTT through the whole known loop, one window at a time.
# They optimise what the training window shows; only the structure speaks for longer
# horizons. The Youla-REN's loop is stable for every parameter value, so its long-run
# cost stays bounded; a Residual-REN can beat the base over the training episode and
# still be unstable.
#
# **Next:** Tutorial 6 trains a Youla-REN on a nonlinear plant with a cost that does not
# ask for stability at all.
