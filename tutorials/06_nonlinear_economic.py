# %% [markdown]
# # Tutorial 6: A Youla-REN with an economic cost on a nonlinear plant
#
# Sec. VII-B, "Nonlinear System with Economic Cost", and Fig. 7. The cost rewards small
# controls and says nothing about the state, so an unconstrained learner is free to
# destabilise the loop. A Youla-REN is built not to: whatever its parameters, Q is a
# contracting and Lipschitz REN, and around a base controller and observer that meet
# Assumptions A1-A4 that is all Theorem 4 asks. So every iterate of training gives a
# d-tube contracting and Lipschitz loop (Tutorial 4), while the cost drops below the
# base controller's. Settings of the full experiment: `docs/experiments.md`.
#
# **What you will see:** the cost, and the instability it invites, in NumPy; a
# zero-output REN that *is* the base controller; a small Youla-REN trained with the
# library's training loop (Fig. 7a in miniature); and rollouts of the trained policy
# against the base (Fig. 7b).
# Run from the repository root: `python tutorials/06_nonlinear_economic.py`.

# %%
import time
from pathlib import Path

import numpy as np

from paper_figures import style           # before pyplot: selects the Agg backend
from paper_figures import fig07_nonlinear
from youla_ref import fast, loop, models, ren, train
from youla_ref.systems import nonlinear as nl

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. Plant, cost and the trap in the cost
#
# The plant (eq. (37)), Euler-discretised with dt = 0.05 s, noise added after the step:
#
#     ẋ₁ = −x₁ + x₃,   ẋ₂ = x₁² − x₂ − 2x₁x₃ + x₃,   ẋ₃ = −x₂ + u,   y = [x₂; x₃] + v.
#
# The economic stage cost (eq. (39)) is g = |u| + 500 max(|u| − u_max, 0): pay for every
# unit of control, and heavily for going beyond the soft limits ±u_max (the paper gives
# no value; `docs/experiments.md` explains the 15 used here). The state does not enter,
# so u ≡ 0 costs nothing. But the plant is only *locally* stable: the x₁² term lets
# large states escape. Without control, most test initial states overflow (or leave
# |x| < 1000) within the 10 s horizon.

# %%
def cost_numpy(u, u_max=nl.U_MAX, weight=nl.OVERSHOOT_WEIGHT):
    return np.abs(u) + weight * np.maximum(np.abs(u) - u_max, 0.0)


u = np.linspace(-30, 30, 13)[None, :]                     # (nu, B) = (1, 13)
g_lib, _ = nl.EconomicCost().stage(np.zeros((3, 13)), u)
assert np.array_equal(cost_numpy(u[0]), g_lib), "NumPy cost and nl.EconomicCost differ"
print("g(u) at u =", u[0, ::3], ":", g_lib[::3])

QUICK = fig07_nonlinear.SETTINGS["quick"]                  # Fig. 7's quick scale
test = train.TestSet(*nl.test_set(batch=QUICK["test_batch"], horizon=nl.HORIZON))
x = test.x0.copy()
with np.errstate(over="ignore", invalid="ignore"):
    for _ in range(nl.HORIZON):                            # u = 0, no noise, by hand
        x = x + nl.DT * nl.f(x, np.zeros((1, x.shape[1])))[0]
escaped = ~(np.isfinite(x).all(0) & (np.abs(x).max(0) < 1e3))
assert escaped.mean() > 0.5, f"u = 0 should lose most test states, lost {escaped.sum()}"
print(f"u = 0 (zero cost): {escaped.sum()} of {escaped.size} test initial states escape in 10 s")

# %% [markdown]
# ## 2. The base controller and the Youla architecture
#
# The base controller is static, u_b = y₁ − 1.5 y₂ (eq. (9) with Kx = 0,
# Ky = [1, −1.5]). Near the origin the loop is stable with or without it (the danger of
# u ≡ 0 is global, not local); the base controller speeds up the slowest mode and,
# unlike u ≡ 0, holds every test initial state. The paper states, citing a contraction
# analysis, that Assumptions A1–A4 hold for it and the observer (eq. (38)): a
# noise-free copy of the plant with the correction (y₂ − x̂₃) − (y₁ − x̂₂) on ẋ̂₃. The
# Youla controller (eq. (13)) adds ũ = Q(ỹ), where Q reads the innovations
# ỹ = y − [x̂₂; x̂₃]. Q is a contracting REN started with output exactly 0, so training
# starts *at* the base controller.

# %%
J = np.array([[-1.0, 0, 1], [0, -1, 1], [0, -1, 0]])     # df/dx at 0 (x1^2, x1 x3 vanish)
Kb = np.array([[0.0, 1.0, -1.5]])                          # u_b = x2 - 1.5 x3 without noise
rho_open = np.abs(np.linalg.eigvals(np.eye(3) + nl.DT * J)).max()
rho_base = np.abs(np.linalg.eigvals(np.eye(3) + nl.DT * (J + np.outer([0, 0, 1], Kb)))).max()
assert rho_base < rho_open < 1, f"spectral radii: open {rho_open:.4f}, base {rho_base:.4f}"
print(f"linearised at 0: spectral radius {rho_open:.4f} (u = 0), {rho_base:.4f} (base)")

task, policy = nl.task(), loop.Policy("youla")
zero = models.zero_map(2, 1)                               # Q = 0: the base controller alone
base = loop.simulate(task, policy, zero, loop.initial_state(task, policy, zero, test.x0),
                     test.W, test.V, prepared=True)
J_base = float(base.g.mean())
assert np.isfinite(base.x).all() and np.abs(base.x).max() < 100, "the base loop should hold"
print(f"base controller: test cost J_base = {J_base:.2f}, max |x| = {np.abs(base.x).max():.1f}, "
      f"|u| > u_max in {np.mean(np.abs(base.u) > nl.U_MAX):.1%} of the steps")

# %% [markdown]
# ## 3. Training, Fig. 7 at a small scale
#
# `train.train` is the loop of `paper_figures/fig07_nonlinear.py`: each epoch draws
# x₀ ~ U[−10, 10)³ and fresh noise, rolls out one window, backpropagates its cost
# through the REN, observer, base controller and plant, clips each gradient array and
# takes one Adam step; the seeds train side by side as an ensemble. We start from the
# figure's quick settings and shrink further to fit in seconds: a REN with 8 states and
# 16 neurons instead of 16 and 128, 100-step (5 s) windows instead of 200, 24 epochs
# (the full experiment: 2500) and so a ten times larger learning rate, dropped ×0.1 at
# half and ×0.01 at three quarters of the run as in the full experiment. The test cost
# is always the full 10 s on the fixed test set.

# %%
s = dict(QUICK, seeds=3, epochs=24, learning_rate=3e-3,
         test_every=2, window=100)
S = s["seeds"]
rngs = [np.random.default_rng(seed) for seed in range(S)]   # one generator per seed
theta0 = ren.ContractingREN.init(2, 8, 16, 1, rng=rngs, activation="tanh", init="long_memory",
                                 zero_output=True, ensemble=S)   # nl.policy_model, smaller
replay = train.generators([r.bit_generator.state for r in rngs])   # copies, for section 4
config = train.TrainConfig(epochs=s["epochs"], batch=s["batch"], window=s["window"],
                           episode=s["window"], learning_rate=s["learning_rate"],
                           drop_fractions=s["drop_fractions"], test_every=s["test_every"])
t0 = time.perf_counter()
state = train.train(task, policy, theta0, rngs, config, test, **fast.TRAINING)
print(f"trained {S} seeds x {config.epochs} epochs in {time.perf_counter() - t0:.1f} s")

epochs = np.array(state.test_epochs)
test_cost = np.array(state.test_cost)                      # (tests, S)
train_loss = np.array(state.train_loss)                    # (epochs, S)
print("test cost per seed at epochs", epochs[[0, len(epochs) // 2, -1]], ":")
print(test_cost[[0, len(epochs) // 2, -1]])
rel = abs(test_cost[0] - J_base).max() / J_base
assert rel < 1e-12, f"epoch 0 (zero output) should be the base controller, rel. diff {rel:.1e}"
assert np.isfinite(test_cost).all() and np.isfinite(train_loss).all(), "an iterate diverged"
assert np.all(test_cost[-1] < J_base), f"final test costs {test_cost[-1]} vs J_base {J_base:.2f}"
print(f"final / base: {test_cost[-1] / J_base}; worst test cost of any iterate "
      f"{test_cost.max():.1f}")

# %% [markdown]
# Every training loss (one per iterate) and every test cost (every second iterate, on
# the full 10 s test set) is finite (asserted above; a non-finite training loss would
# also have stopped `train.train` with a `TrainingError`). Nothing in the cost asked
# for stability; it comes from the structure, a contracting Q around a stabilising base
# controller.
#
# The training loss is much noisier than the test cost: each epoch sees only 8 fresh
# initial states, over a 5 s window. To compare it with the base
# controller fairly we replay the training draws (they never depend on θ: x₀, then w,
# then v, from each seed's generator) and run the base controller on the very same
# windows. At epoch 1 the policy still has zero output, so the two must agree.

# %%
B, Tw = config.batch, config.window
draws = [[(task.sample_x0(r, B),) + task.sample_noise(r, B, Tw) for _ in range(config.epochs)]
         for r in replay]                                   # [seed][epoch] -> (x0, W, V)
x0_all, W_all, V_all = (np.concatenate([d[i] for seed in draws for d in seed], axis=-1)
                        for i in range(3))                  # columns: seed, epoch, batch
base_w = loop.simulate(task, policy, zero, loop.initial_state(task, policy, zero, x0_all),
                       W_all, V_all, prepared=True)
base_loss = base_w.g.reshape(Tw, S, config.epochs, B).mean(axis=(0, 3)).T   # (epochs, S)
rel1 = np.abs(train_loss[0] / base_loss[0] - 1).max()
assert rel1 < 1e-12, f"epoch 1: training loss and base on the same window differ by {rel1:.1e}"
late = (train_loss / base_loss)[-10:]                      # last 10 windows, (10, S)
assert np.all(np.median(late, axis=0) < 1), f"median late ratio per seed {np.median(late, 0)}"
print(f"training loss / base loss on the same windows, last 10 epochs: median per seed "
      f"{np.median(late, axis=0)}, largest {late.max():.2f}")

# %% [markdown]
# Window by window the picture is noisier than the test cost: on most late windows the
# policy beats the base controller, but not necessarily on all of them (the largest
# ratio is printed above). A few dozen epochs of eight initial states each is little
# data: the Youla structure makes learning from it safe, not sufficient.

# %% [markdown]
# ## 4. What the trained policy does (Fig. 7b)
#
# Seed 0's final policy against the base controller on the Fig. 7b initial states
# (x₁ ∈ [−10, 10), x₂ ∈ [8, 10), x₃ ∈ [−10, −8)), same noise, 6 s. Every base rollout
# goes beyond +u_max; the Youla-REN reacts to the surprises and pulls u back towards
# the limits, letting x₂ undershoot further below zero: the cost does not see the state.

# %%
fig_b = nl.fig7b_set(batch=16, horizon=120)
m0 = fast.prepare(train.select_seed(state.theta, 0))[0]
rolls = {}
for name, m in (("base", zero), ("Youla-REN", m0)):
    rolls[name] = loop.simulate(task, policy, m, loop.initial_state(task, policy, m, fig_b.x0),
                                fig_b.W, fig_b.V, prepared=True)
over = {k: float(np.mean(np.maximum(np.abs(r.u) - nl.U_MAX, 0))) for k, r in rolls.items()}
cost = {k: float(r.g.mean()) for k, r in rolls.items()}
print("rollout cost:", {k: round(v, 1) for k, v in cost.items()},
      "mean excess of |u| over u_max:", {k: round(v, 3) for k, v in over.items()})
assert cost["Youla-REN"] < cost["base"], f"rollout costs {cost}"
assert over["Youla-REN"] < over["base"], f"mean excess of |u| over u_max {over}"
assert np.all(rolls["base"].u.max(axis=0) > nl.U_MAX), "every base rollout should exceed u_max"
low = {k: float(r.x[:, 1].min()) for k, r in rolls.items()}       # deepest undershoot of x2
assert low["Youla-REN"] < low["base"], f"min x2: {low}"
print("min x2:", {k: round(v, 2) for k, v in low.items()})
assert np.abs(rolls["Youla-REN"].x).max() < 100, "the trained loop should stay bounded"

# %% [markdown]
# ## 5. The figure
#
# (a) Training loss (thin) and test cost (dots) relative to the base controller, each
# seed. (b) Fig. 7b in miniature: u and x₂ of the base (dashed) and the trained
# Youla-REN (solid), with the soft limits ±u_max (dotted). One legend for both panels.

# %%
style.apply_style(font_size_units=11)
colour, ref_ls = style.METHOD_COLOURS, style.REFERENCE_LINESTYLE
fig = plt.figure(figsize=(9.0, 4.2))
grid = fig.add_gridspec(2, 2, width_ratios=[1.1, 1])
ax_a = fig.add_subplot(grid[:, 0])
ratio = train_loss / base_loss
for j in range(S):
    ax_a.plot(np.arange(1, config.epochs + 1), ratio[:, j], color=colour["youla"], alpha=0.45,
              linewidth=0.8, label="Youla-REN: training loss / base, same window"
              if j == 0 else None)
    ax_a.plot(epochs, test_cost[:, j] / J_base, color=colour["youla"], marker=".",
              label="Youla-REN: test cost / base (10 s test set)" if j == 0 else None)
ax_a.axhline(1.0, color=colour["base"], linestyle=ref_ls, label="Base controller")
ax_a.set(xlabel="epoch", ylabel="cost relative to the base controller",
         ylim=(0, 1.05 * ratio.max()), title=f"(a) cost during training, {S} seeds")
t = np.arange(fig_b.W.shape[0]) * nl.DT
ax_u, ax_x = fig.add_subplot(grid[0, 1]), fig.add_subplot(grid[1, 1])
for r, key, ls in zip(rolls.values(), ("base", "youla"), (ref_ls, "-")):
    ax_u.plot(t, r.u[:, 0, :], color=colour[key], ls=ls, alpha=0.5, linewidth=0.8)
    ax_x.plot(t, r.x[:-1, 1, :], color=colour[key], ls=ls, alpha=0.5, linewidth=0.8)
for level in (nl.U_MAX, -nl.U_MAX):
    ax_u.axhline(level, color="k", linestyle=":", linewidth=1)
ax_u.plot([], [], color="k", linestyle=":", linewidth=1, label=r"$\pm u_{\max}$ (panel b)")
ax_u.set(ylabel="$u$", title="(b) rollouts from the Fig. 7b initial states")
ax_u.tick_params(labelbottom=False)
ax_x.set(xlabel="time (s)", ylabel="$x_2$")
handles = [h for ax in (ax_a, ax_u) for h in ax.get_legend_handles_labels()[0]]
fig.legend(handles=handles, loc="outside lower center", ncol=4, frameon=False)
fig.savefig(OUT / "06_nonlinear_economic.png", dpi=120)
print("saved", OUT / "06_nonlinear_economic.png")

# %% [markdown]
# ## Take-away
#
# The economic cost alone would pick u ≡ 0, which loses most initial states. The
# Youla-REN learns a cheaper control than the base controller's, and its structure, not
# its cost, keeps every iterate stable: no reward shaping was needed.
#
# **Next:** Tutorial 7 adds model uncertainty (the cart-pole), where the innovations
# depend on Q and a small-gain bound on a filtered Q restores the guarantee.
