# %% [markdown]
# # Tutorial 4: Beyond LTI, when the Youla guarantee needs more
#
# For a linear plant (Theorem 1) or a fully measured one (Theorem 2), *every*
# contracting and Lipschitz Youla parameter Q gives a contracting and Lipschitz closed
# loop. For a nonlinear plant seen through an observer this fails: Example 1 of the
# paper (Fig. 3) is a scalar loop whose parts all contract, yet two trajectories under
# the same disturbance never meet. What survives is weaker, the *d-tube* property
# (Definition 5, Theorem 4): trajectories converge to a tube whose radius is set by the
# unknown disturbance d, and they contract when there is no uncertainty (Corollary 1).
#
# **What you will see:** Example 1 rebuilt in NumPy; finite-gain stability kept while
# incremental stability is lost; the d-tube bound of Theorem 4 computed for Example 1
# and checked on trajectories; and the transient the bound allows on the nonlinear plant
# of Sec. VII-B.
# Run from the repository root: `python tutorials/04_beyond_lti.py`.

# %%
import dataclasses
from pathlib import Path

import numpy as np

from paper_figures import style           # before pyplot: selects the Agg backend
from youla_ref import fast, loop, models, ren
from youla_ref.systems import example1, nonlinear
from youla_ref.theory import analysis

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. Example 1 in six lines
#
# Plant x⁺ = ½|x| + u + w with y = x; observer x̂⁺ = ½|x̂| + u, a disturbance-free copy;
# base controller K_b = 0; and a memoryless Youla parameter acting on the innovation
# ỹ = y − x̂, Q(ỹ) = min(2.5 − 5ỹ, 0). The map ξ ↦ ½|ξ| + μ contracts at rate ½, so
# plant and observer are contracting; Q has no state at all and slope at most 5, so it
# is contracting and 5-Lipschitz. Fig. 3 runs two initial conditions (x₀, x̂₀) = (−1, 0)
# (a) and (0, −1) (b) under a constant w = 2 and w = 0.

# %%
def example1_numpy(x, xhat, W, gain=5.0):
    """Example 1 by hand; x, xhat (B,), W (T, B). Returns X, XHAT (T+1, B), U (T, B)."""
    X, XHAT, U = [x], [xhat], []
    for w in W:
        u = np.minimum(gain * (0.5 - (x - xhat)), 0.0)       # Q(ytilde), ytilde = x - xhat
        x, xhat = 0.5 * np.abs(x) + u + w, 0.5 * np.abs(xhat) + u
        X.append(x), XHAT.append(xhat), U.append(u)
    return np.array(X), np.array(XHAT), np.array(U)


ics = np.array([example1.IC_A, example1.IC_B])               # rows (x0, xhat0)
T3 = example1.N_SAMPLES - 1                                  # Fig. 3: 24 updates
fig3 = {}
for w in example1.DISTURBANCES:                              # (2.0, 0.0)
    X, XH, _ = example1_numpy(ics[:, 0], ics[:, 1], np.full((T3, 2), w))
    lib = example1.simulate(w)                               # the library's closed loop
    err = max(np.abs(X - lib.x[:, 0]).max(), np.abs(XH - lib.xhat[:, 0]).max())
    assert err <= 1e-12, f"NumPy and youla_ref disagree by {err:.1e} (w = {w})"
    fig3[w] = X
    print(f"w = {w:g}: last three x of a {X[-3:, 0]}, of b {X[-3:, 1]}")

cycle, fixed = np.array([309, -45, -457]) / 49, -13 / 9      # the exact limits for w = 2
assert np.max(np.abs(fig3[0.0][-1])) < 1e-5, f"w = 0 does not reach 0: {fig3[0.0][-1]}"
assert any(np.allclose(fig3[2.0][-3:, 0], np.roll(cycle, k), atol=1e-3) for k in range(3)), \
    f"a is not on the period-3 cycle {cycle}: {fig3[2.0][-3:, 0]}"
assert abs(fig3[2.0][-1, 1] - fixed) < 1e-3, f"b is not at -13/9: {fig3[2.0][-1, 1]}"
gap = np.abs(fig3[2.0][-3:, 0] - fig3[2.0][-3:, 1]).max()
assert gap > 1.0, f"same w = 2, yet a and b should stay apart; gap {gap:.3f}"
print(f"w = 2: a cycles through {cycle}, b sits at {fixed:.4f}; gap {gap:.2f}: not contracting")

# %% [markdown]
# **Why.** The observer error x̃ = x − x̂ obeys x̃⁺ = ½|x̃ + x̂| − ½|x̂| + w: it depends on
# x̂, hence on u = Q(x̃). So Q sits in a feedback loop with its own input, and a high
# enough gain breaks contraction. Replace |·| by the identity and x̂ cancels,
# x̃⁺ = ½x̃ + w, whatever u does: the linear loop is the cascade of Theorem 1 and
# contracts. The same two initial conditions, w = 2, linear plant and observer:

# %%
xl, xhl = ics[:, 0].copy(), ics[:, 1].copy()
for _ in range(60):
    u = np.minimum(2.5 - 5 * (xl - xhl), 0.0)
    xl, xhl = 0.5 * xl + u + 2.0, 0.5 * xhl + u
gap_lin = abs(xl[0] - xl[1]) + abs(xhl[0] - xhl[1])
assert gap_lin < 1e-9, f"the linear version should contract, gap {gap_lin:.2e}"
print(f"linear version, w = 2, after 60 steps: |dx| + |dxhat| = {gap_lin:.1e}")

# %% [markdown]
# ## 2. Finite gain is kept, incremental stability is lost
#
# *Finite-gain stability* (Definition 4) bounds the size of a response,
# ‖z‖_T ≤ γ‖d‖_T + κ(x₀); *contraction* (Definition 1) and *Lipschitzness*
# (Definition 3) bound the *difference* of two responses. Theorem 3 keeps the first for
# any finite-gain Q (under Assumptions A1′–A4). In Example 1 it is a few lines:
# ||a + b| − |b|| ≤ |a| gives |x̃⁺| ≤ ½|x̃| + |w|, a bound free of u (the observer-error
# bound after Theorem 4 with α_o = ½, β_o = 1, and √(γ_o² + 1) = 1 because the observer
# ignores y, so the measurement noise cannot enter). From x = x̂ = 0 it gives ‖x̃‖ ≤ 2‖w‖,
# then ‖u‖ ≤ 5‖x̃‖ ≤ 10‖w‖ and, from |x⁺| ≤ ½|x| + |u| + |w|, ‖x‖ ≤ 22‖w‖: so z = [x; u]
# has ‖z‖_T ≤ √(22² + 10²)‖w‖_T ≈ 24.2‖w‖_T. We check both on random disturbances over
# five decades of size, and the observer bound for a ten times larger gain too.

# %%
rng = np.random.default_rng(0)
T, B = 200, 40
amp = np.logspace(-2, 3, B)                                     # |w| from 0.01 to 1000
W = amp * rng.standard_normal((T, B)) + amp * (rng.random(B) < 0.5)   # half get a bias
gamma_fg = np.sqrt(22 ** 2 + 10 ** 2)
X, XH, U = example1_numpy(np.zeros(B), np.zeros(B), W)
ratio_fg = np.sqrt(np.sum(X[:-1] ** 2 + U ** 2, 0) / np.sum(W ** 2, 0))
assert ratio_fg.max() <= gamma_fg, f"||z||/||w|| = {ratio_fg.max():.2f} > {gamma_fg:.2f}"
print(f"finite gain: max ||z||/||w|| = {ratio_fg.max():.2f} <= {gamma_fg:.2f} over "
      f"|w| in [{amp[0]:g}, {amp[-1]:g}]")
x0 = 5 * rng.standard_normal((2, B))                            # now with observer errors
for gain in (5.0, 50.0):
    X, XH, _ = example1_numpy(x0[0], x0[1], W, gain)
    bound = analysis.observer_error_bound(np.arange(T + 1), np.abs(x0[0] - x0[1]),
                                          analysis.running_sup(np.abs(W)), 0.5, 1.0, 0.0)
    r = np.max(np.abs(X - XH) / bound)
    assert r <= 1 + 1e-12, f"gain {gain}: |xtilde_t| exceeds its bound, ratio {r:.3f}"
    print(f"Q gain {gain:4g}: max |xtilde_t| / (0.5^t |xtilde_0| + 2 ||w||_inf) = {r:.3f}")

# %% [markdown]
# Lipschitzness fails outright. From x = x̂ = 0, Q(0) = 0, so x₁ = w₀ and x̂₁ = 0; with
# w = 2 afterwards, some first values w₀ lead to the cycle and others to the fixed
# point. Bisecting between two such values gives two disturbances that differ by about
# 1e-8 at a single step, and responses that end up on different attractors: the ratio
# ‖Δz‖/‖Δw‖ has no bound.

# %%
def lands_on_fixed_point(w0, T=80):
    W = np.full((T, 1), 2.0)
    W[0] = w0
    return abs(example1_numpy(np.zeros(1), np.zeros(1), W)[0][-1, 0] - fixed) < 1e-6


lo, hi = 0.70, 0.77
assert lands_on_fixed_point(lo) != lands_on_fixed_point(hi), "no basin boundary in [lo, hi]"
while hi - lo > 1e-8:
    mid = 0.5 * (lo + hi)
    lo, hi = (mid, hi) if lands_on_fixed_point(mid) == lands_on_fixed_point(lo) else (lo, mid)
W = np.full((80, 2), 2.0)
W[0] = lo, hi
X, _, U = example1_numpy(np.zeros(2), np.zeros(2), W)
ratio_lip = np.sqrt(np.sum(np.diff(X[:-1], axis=1) ** 2 + np.diff(U, axis=1) ** 2)) / (hi - lo)
assert ratio_lip > 1e6, f"||dz||/||dw|| = {ratio_lip:.2e}: expected no Lipschitz bound"
print(f"|dw_0| = {hi - lo:.1e}: final x {X[-1]}, ||dz||/||dw|| = {ratio_lip:.1e}")

# %% [markdown]
# ## 3. The d-tube bound of Theorem 4 for Example 1
#
# Definition 5 asks, for two trajectories under the same (η, d), with closed-loop state
# χ = [x̄; x̃] (here x̄ = x: K_b and Q have no state),
#
#     |Δχ_t| ≤ κ₁ α^t + γ₁ ‖d‖_{t−1,∞},   κ₁ = κ̄ |Δx̄₀| + κ̃ (|x̃ᵃ₀| + |x̃ᵇ₀|).
#
# The proof of Theorem 4 builds the constants from the parts. Observer: α_o = ½,
# β_o = 1, √(γ_o² + 1) = 1 (as in section 2), σ_o = β_o/(1 − α_o) = 2, output map h(x) = x
# with γ_h = 1, so σ̃_o = 2(γ_h σ_o + 1) = 6 bounds |Δỹ| per unit ‖d‖_∞. Base loop with Q:
# x⁺ = ½|x| + Q(ỹ) + w contracts with α_c = ½, β_c = 1 (σ_c = 2) and is γ̃_c = 5
# Lipschitz in ỹ. The two rates are equal, so the proof's lemma (Lemma 1) needs some
# ρ in (½, 1); with ρ = ¾, τ = max_t t 2^(1−t) / (¾)^t. Then α = ρ,
# γ₁ = 2σ_o + γ̃_c σ̃_o σ_c = 4 + 60 = 64, κ̄ = β_c = 1 and κ̃ = β_o + γ̃_c β_c τ = 1 + 5τ.

# %%
alpha, tau = analysis.lemma1_constants(0.5, 0.5, rho=0.75)
gamma1, kappa_bar, kappa_tilde = 2 * 2.0 + 5.0 * 6.0 * 2.0, 1.0, 1.0 + 5.0 * tau
print(f"alpha = {alpha}, tau = {tau:.4f}, gamma1 = {gamma1:g}, kappa_tilde = {kappa_tilde:.3f}")

T = 120
pairs = np.concatenate([ics, 6 * rng.standard_normal((30, 2))])       # Fig. 3's + 30 random
tube, tails = {}, {}
for w in (2.0, 0.2, 0.02, 0.0):
    Xa, XHa, _ = example1_numpy(pairs[:, 0], pairs[:, 1], np.full((T, len(pairs)), w))
    other = np.roll(pairs, -1, axis=0)                                # column 0: a against b
    Xb, XHb, _ = example1_numpy(other[:, 0], other[:, 1], np.full((T, len(pairs)), w))
    xt_a, xt_b = Xa - XHa, Xb - XHb
    dist = np.hypot(Xa - Xb, xt_a - xt_b)                             # |dchi_t|, (T+1, 32)
    kappa1 = kappa_bar * np.abs(Xa[0] - Xb[0]) + kappa_tilde * (np.abs(xt_a[0]) + np.abs(xt_b[0]))
    check = analysis.dtube_check(dist, np.full((T, len(pairs)), w), kappa1, alpha, gamma1)
    assert check.ratio <= 1.0, f"w = {w}: the d-tube bound fails, ratio {check.ratio:.3f}"
    tails[w] = dist[-20:].max()                                       # over all 32 pairs
    print(f"w = {w:4g}: max |dchi_t| / bound = {check.ratio:.3f}, tail distance "
          f"{tails[w]:.2e}, tube radius bound gamma1 |w| = {gamma1 * w:g}")
    tube[w] = (dist[:, 0], check.bound[:, 0])                         # Fig. 3's pair a, b
assert np.max(tube[2.0][0][-20:]) > 1.0, "w = 2: the tube should have a positive radius"
assert max(tails[0.2], tails[0.02], tails[0.0]) < 1e-9, f"w <= 0.2: pairs should meet, {tails}"

# %% [markdown]
# The bound holds at each size of w tried; its constants are existence constants built
# from products of overshoots, not tight ones. The tube is an upper bound: its actual
# radius may be 0, and here it is for w ≤ 0.2, where all 32 pairs still meet: of the
# four sizes tried, contraction is lost only at the largest, w = 2. With w = 0 the bound
# decays at rate ¾, yet this is not contraction in the sense of Definition 1: κ₁ keeps
# the term κ̃(|x̃ᵃ₀| + |x̃ᵇ₀|), which is not 0 even for two trajectories that start at
# the same point with the same observer error. The paper calls this "contracting and
# Lipschitz with transients".
#
# **Corollary 1.** With no uncertainty at all (d = 0 and x̂₀ = x₀) the innovations are
# exactly 0, Q(0) = 0, and x⁺ = ½|x| contracts: |Δx_t| ≤ 2^(−t)|Δx₀|.

# %%
Xa, XHa, _ = example1_numpy(pairs[:, 0], pairs[:, 0], np.zeros((40, len(pairs))))
Xb, XHb, _ = example1_numpy(pairs[:, 1], pairs[:, 1], np.zeros((40, len(pairs))))
assert np.all(Xa == XHa) and np.all(Xb == XHb), "x_hat_0 = x_0, d = 0: innovations must be 0"
r = np.max(np.abs(Xa - Xb)[1:] / (0.5 ** np.arange(1, 41)[:, None] * np.abs(Xa[0] - Xb[0])))
assert r <= 1 + 1e-12, f"Corollary 1: |dx_t| / (2^-t |dx_0|) = {r:.3f}"
print(f"Corollary 1 on Example 1: max |dx_t| / (2^-t |dx_0|) = {r:.3f}")

# %% [markdown]
# ## 4. The transient on the nonlinear plant of Sec. VII-B
#
# The nonlinear example (`youla_ref.systems.nonlinear`; plant, observer and base
# controller of Sec. VII-B) with a random contracting REN as Q, its output map scaled by
# 20 (still contracting; its Lipschitz bound grows twenty-fold). Theorem 4's constants
# would need a contraction certificate of this base loop (x₁² and x₁x₃ make it
# state-dependent; the paper cites one for Assumptions A1–A4, the library has none), but
# the structure of κ₁ shows. Two pairs share the plant states x₀ and the REN states q₀:
# one with observer errors x̃₀ ≠ 0, one with x̂₀ = x₀ (Corollary 1). d = 0 in both,
# over 40 s; |Δχ| is the distance of the stacked loop states [x; x̂; q].

# %%
task, policy = nonlinear.task(), loop.Policy("youla")
p = ren.ContractingREN.init(2, 8, 16, 1, rng=np.random.default_rng(1), activation="tanh")
p = dataclasses.replace(p, C2=20 * p.C2, D21=20 * p.D21, D22=20 * p.D22, by=20 * p.by)
m = models.prepare(p)[0]
rng = np.random.default_rng(2)
xa, xb, err_a, err_b = rng.uniform(-5, 5, (4, 3, 1))
qa, qb = rng.standard_normal((2, 8, 1))
empty = np.zeros((0, 2))                  # no filters; columns: (x~0 != 0, x~0 = 0)
sa = loop.LoopState(x=np.hstack([xa, xa]), xhat=np.hstack([xa + err_a, xa]), s2=empty,
                    q=np.hstack([qa, qa]), s1=empty)
sb = loop.LoopState(x=np.hstack([xb, xb]), xhat=np.hstack([xb + err_b, xb]), s2=empty,
                    q=np.hstack([qb, qb]), s1=empty)
T = 800
rec_a, rec_b = analysis.record_pair(task, policy, m, sa, sb, np.zeros((T, 3, 2)),
                                    np.zeros((T, 2, 2)), prepared=True)
d_nl = np.linalg.norm(rec_a.chi - rec_b.chi, axis=1)                  # (T+1, 2)
growth = d_nl.max(0) / d_nl[0]
innov = max(np.abs(rec_a.ytilde[..., 1]).max(), np.abs(rec_b.ytilde[..., 1]).max())
for j, name in enumerate(("x~0 != 0", "x~0 = 0 ")):
    print(f"{name}: |dchi_0| = {d_nl[0, j]:.2f}, peak / |dchi_0| = {growth[j]:.3g}, "
          f"|dchi_T| / |dchi_0| = {d_nl[-1, j] / d_nl[0, j]:.1e}")
assert innov < 1e-12, f"x_hat_0 = x_0 and d = 0 should give zero innovations, got {innov:.1e}"
assert growth[0] > 50 and growth[1] < 3, f"transient growth {growth}: x~0 != 0 should dominate"
assert np.all(d_nl[-1] < 1e-6 * d_nl[0]), f"d = 0: both pairs should converge, {d_nl[-1]}"
x_peak = np.abs(rec_a.x).max(axis=(0, 1))                             # plant state size
assert x_peak[0] > 10 * x_peak[1], f"peak |x| {x_peak}: the surprises should drive x up"
print(f"peak |x| of trajectory a: {x_peak[0]:.3g} (x~0 != 0) against {x_peak[1]:.3g}")

# %% [markdown]
# Both pairs converge, as d = 0 demands, but the pair with observer errors first moves
# apart by orders of magnitude: Q reacts to large surprises, the plant state grows, and
# only once x̃ has decayed does the loop settle. Without observer errors the
# overshoot is small. That is the κ̃(|x̃ᵃ₀| + |x̃ᵇ₀|) term of Theorem 4.
#
# ## 5. The figure

# %%
style.apply_style(font_size_units=11)
fig, axs = plt.subplots(1, 3, figsize=(10.5, 3.0))
t3 = np.arange(1, T3 + 2)
for w, c in ((2.0, style.WONG[3]), (0.0, style.WONG[2])):
    axs[0].plot(t3, fig3[w][:, 0], color=c, label=f"$w = {w:g}$")
    axs[0].plot(t3, fig3[w][:, 1], color=c, linestyle="--")
axs[0].set(xlabel="time sample", ylabel="plant state $x$", ylim=(-14, 10),
           title="(a) Example 1 (Fig. 3): a solid, b dashed")
axs[0].legend(loc="lower left", ncol=2)
for w, c in ((2.0, style.WONG[3]), (0.0, style.WONG[2])):
    dist, bound = tube[w]
    axs[1].semilogy(dist, color=c)
    axs[1].semilogy(bound, color=c, linestyle=":")
axs[1].plot([], [], color="k", label=r"measured $|\Delta\chi_t|$")
axs[1].plot([], [], color="k", linestyle=":", label="Theorem 4 bound")
axs[1].set(xlabel="time sample", ylabel=r"$|\Delta\chi_t|$", xlim=(0, 60), ylim=(1e-10, 1e4),
           title="(b) d-tube: a against b (colours as in a)")
axs[1].legend(loc="lower right", fontsize="small")
t_nl = np.arange(T + 1) * nonlinear.DT
axs[2].semilogy(t_nl, d_nl[:, 0], color=style.WONG[1], label=r"$\tilde x_0 \neq 0$")
axs[2].semilogy(t_nl, d_nl[:, 1], color=style.WONG[6], label=r"$\tilde x_0 = 0$ (Cor. 1)")
axs[2].set(xlabel="time (s)", ylabel=r"$|\Delta\chi_t|$", ylim=(1e-14, 1e8),
           title="(c) nonlinear plant, $d = 0$")
axs[2].legend(loc="lower left")
fig.savefig(OUT / "04_beyond_lti.png", dpi=120)
print("saved", OUT / "04_beyond_lti.png")

# %% [markdown]
# ## Take-away
#
# With a nonlinear plant the innovations depend on Q, so a contracting Q can break
# contraction (Example 1). What the Youla structure still guarantees is the d-tube
# property of Theorem 4: a tube set by the unknown disturbance, plus transients from
# the initial observer error; with no uncertainty at all the loop contracts (Corollary 1).
# Tutorial 7 shows how a small-gain condition restores contraction (Proposition 2).
#
# **Next:** Tutorial 5 trains Youla-REN and Residual-REN policies by analytic policy
# gradients on Doyle's LQG example.
