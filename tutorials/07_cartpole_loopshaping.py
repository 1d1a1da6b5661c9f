# %% [markdown]
# # Tutorial 7: Loop shaping and robustness on the cart-pole
#
# Sec. VII-D, "Robust Stability with Model Uncertainty" (settings in
# `docs/experiments.md`): a linearised cart-pole whose pole mass m_p is only known to
# lie in [0.14, 0.35] kg, an LQG base controller designed at 0.2 kg, and a learned
# Youla parameter. With the wrong mass the observer is wrong, so the innovation ytilde
# now depends on what the policy does: Q sits inside a feedback loop, and Theorem 1 no
# longer applies. Proposition 2 (Fig. 4) keeps that loop contracting by an IQC condition
# on filtered signals, Q = W1 o Qbar o W2; with a Lipschitz bound it is the incremental
# small-gain theorem (Remark 3).
#
# **What you will see:** the base-controlled loop G_Delta built by hand; the bound on
# gamma of Table II computed by a frequency sweep; Fig. 9a in miniature; a zero-output
# policy that is the base controller; a small Youla-gammaREN trained for a few epochs
# and tested at every mass with the same initial states and noise.
# Run from the repository root: `python tutorials/07_cartpole_loopshaping.py`.

# %%
from pathlib import Path

import control
import numpy as np

from paper_figures import style                    # before pyplot: selects the Agg backend
from youla_ref import fast
from youla_ref import loop as cl
from youla_ref import models, train
from youla_ref.systems import cartpole as cp
from youla_ref.systems import loopshaping

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True, linewidth=100)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. The base-controlled loop G_Delta
#
# Plant x+ = A(m_p) x + B u + w, y = x_c + v (forward Euler, dt = 0.02 s). The base LQG
# runs its observer on the nominal model A_nom = A(0.2): u = -K xhat + utilde,
# xhat+ = A_nom xhat + B u + L ytilde. With state [x; xhat] and input utilde, this is
#
#     A_g = [[A(m_p), -B K], [L C, A_nom - B K - L C]],  B_g = [B; B],
#     G: utilde -> y = [C, 0] [x; xhat],  G_d: utilde -> ytilde = [C, -C] [x; xhat].
#
# G_d is what the Youla parameter feeds back through. At m_p = 0.2 the observer error
# x - xhat does not see utilde (it enters plant and observer alike), so G_d = 0.
# Proposition 2 needs G_Delta contracting: for a linear loop, A_g Schur stable.

# %%
K, L = cp.base_lqg()
A_g = lambda m: np.block([[cp.A_matrix(m), -cp.B @ K],                  # noqa: E731
                          [L @ cp.C, cp.A_NOM - cp.B @ K - L @ cp.C]])
grid = np.linspace(cp.M_P_MIN, cp.M_P_MAX, 43)                            # contains 0.2
rho = np.array([np.abs(np.linalg.eigvals(A_g(m))).max() for m in grid])
for m in (0.14, 0.35):
    assert np.array_equal(A_g(m), cp.base_loop(m).A), "hand-built A_g differs from base_loop"
f_check = np.logspace(-3, np.log10(25.0), 200)
Gd_nom = np.abs(loopshaping.frequency_response(cp.base_loop(0.2)[1, 0], f_check)).max()
print(f"largest |eig A_g| over {grid.size} masses: {rho.max():.5f}; "
      f"max |G_d| at 0.2 kg: {Gd_nom:.1e}")
assert rho.max() < 1.0, f"base loop unstable somewhere: spectral radius {rho.max()}"
assert Gd_nom < 1e-12, f"G_d should vanish at the design mass, got {Gd_nom:.2e}"

# %% [markdown]
# ## 2. The filter W2 and the small-gain choice of gamma
#
# W2(s) = (s + 3)^4 / (nu (s + 50)^4), nu = 5e-4 (eq. (43)): (3/50)^4 / nu = 0.026 at
# low frequency, rising (50/3)^4 = 77 000-fold to 1/nu = 2000 above 50 rad/s. Qbar is
# a gammaREN (Lipschitz bound gamma), so Q = Qbar o W2 has gain at most gamma |W2|: held
# back at low frequency and allowed far more at high frequency, which (the paper notes)
# helps it correct displacements of the pole angle quickly. The loop
# utilde -> ytilde -> W2 -> Qbar -> utilde is contracting if gamma ||W2 G_d||_inf < 1
# (Remark 3): |G_d| must stay below 1/(gamma |W2|), and 1/|W2| is the paper's template
# for G_d over the mass range. The paper takes gamma as the inverse of ||W2 G_d||_inf;
# the authors' code uses 0.95 / ||W2 G_d||_inf, the norm taken at the worse of the two
# end masses.
#
# The filter used in training is the zero-order-hold (ZOH) discretisation of W2(s), as
# the authors' 5-digit matrices. ZOH maps poles exactly, not zeros: below a few hertz
# its gain is far above |W2(j omega)| (`docs/experiments.md`), though it still grows
# with frequency. The bound, and so the guarantee, is computed for the discrete filter
# actually used.

# %%
def mag(sys, f_hz):
    """|H| at the frequencies f_hz, continuous (H(j w)) or discrete (H(e^{j w dt}))."""
    return np.abs(control.frequency_response(sys, 2 * np.pi * f_hz).complex).ravel()


W2 = cp.w2_youla()
f_show = np.array([0.01, 0.1, 1.0, 10.0])
hard = np.abs(loopshaping.frequency_response(W2, f_show))
zoh = np.abs(loopshaping.frequency_response(cp.w2_continuous_zoh(cp.NU_YOULA), f_show))
cont = mag(cp.w2_continuous(cp.NU_YOULA), f_show)
print(f"|W2| at {f_show} Hz: hard-coded {hard}, exact ZOH {zoh}, continuous {cont}")
assert np.allclose(hard, zoh, rtol=1e-3), "hard-coded W2 is not the ZOH of W2(s)"
assert abs(cont[0] / ((3 / 50) ** 4 / cp.NU_YOULA) - 1) < 0.01 and np.all(hard[:3] > 10 * cont[:3])
assert np.all(np.diff(hard) > 0) and np.all(np.diff(cont) > 0), "|W2| should grow with frequency"

# %% [markdown]
# **The H-infinity norm by a frequency sweep.** For a stable discrete SISO system,
# ||H||_inf = max over 0 <= f <= 1/(2 dt) of |C (e^{j 2 pi f dt} I - A)^-1 B + D|. We
# evaluate W2 G_d on a log grid, refine around the peak, and compare with
# python-control's `system_norm` and with `loopshaping.gain_bounds()`.

# %%
def weighted(m):
    return control.series(cp.base_loop(m)[1, 0], control.ss(W2.A, W2.B, W2.C, W2.D, cp.DT))


def sweep_norm(H, n=4000):
    f = np.logspace(-4, np.log10(0.5 / cp.DT * (1 - 1e-9)), n)       # up to Nyquist, 25 Hz
    k = np.argmax(mag(H, f))
    fine = np.linspace(f[max(k - 1, 0)], f[min(k + 1, n - 1)], 2001)  # between the neighbours
    return float(mag(H, fine).max()), float(fine[np.argmax(mag(H, fine))])


sweeps = {m: sweep_norm(weighted(m)) for m in (cp.M_P_MIN, cp.M_P_MAX)}
norm_sweep = max(v[0] for v in sweeps.values())
norm_ctrl = max(float(control.system_norm(weighted(m), p="inf"))
                for m in (cp.M_P_MIN, cp.M_P_MAX))
bounds = loopshaping.gain_bounds()
lib = bounds["dy_filt"]
gamma = 0.95 / norm_sweep
print(f"||W2 G_d||_inf at (0.14, 0.35) kg: {[round(v[0], 6) for v in sweeps.values()]}, peak "
      f"{sweeps[cp.M_P_MAX][1]:.4f} Hz; control.system_norm {norm_ctrl:.6f}; library "
      f"{lib.value:.6f} (worst {lib.worst_mass} kg)")
print(f"gamma = 0.95 / {norm_sweep:.6f} = {gamma:.5f} (authors' hard-coded {cp.GAMMA_YOULA:.5f}; "
      f"Table II prints 1.7)")
assert abs(norm_sweep / lib.value - 1) < 1e-6 and abs(norm_ctrl / lib.value - 1) < 1e-6
assert lib.worst_mass == cp.M_P_MAX and abs(gamma / cp.GAMMA_YOULA - 1) < 1e-4
assert abs(sweeps[cp.M_P_MAX][1] - 0.34) < 0.01, f"peak at {sweeps[cp.M_P_MAX][1]:.3f} Hz"

# %% [markdown]
# Proposition 2 needs the bound for every mass of the range, not only the two ends.
# On a grid of 43 masses the norm grows monotonically away from 0.2 kg on both sides,
# so the ends are the worst and gamma ||W2 G_d(m_p)||_inf <= 0.95 everywhere in the grid.
#
# Table II's other policies close other loops. Without a filter, Qbar sees ytilde
# itself and gets one flat allowance at all frequencies. The Residual-gammaREN sees
# W2f(y), and G: utilde -> y does not vanish at the design mass: ||G||_inf is more than
# 100 times ||G_d||_inf, so even with a filter 20 times weaker (nu = 1e-2) its gamma is
# more than 10 times smaller. This is the Youla-versus-Residual gap of the ablation
# (Fig. 12).

# %%
norms = np.array([loopshaping.gain_bound("ytilde", W2, masses=[m], n_grid=1000).value
                  for m in grid])
i0 = np.argmin(np.abs(grid - cp.M_P_NOMINAL))                              # 0.2 kg
lo, hi = norms[:i0 + 1], norms[i0:]
print(f"max over the grid of gamma ||W2 G_d||: {gamma * norms.max():.4f}")
assert np.all(np.diff(lo) < 0) and np.all(np.diff(hi) > 0), "norm not monotone away from 0.2 kg"
assert gamma * norms.max() <= 0.95 * (1 + 1e-6), f"small-gain product {gamma * norms.max():.4f}"
gammas = loopshaping.lipschitz_bounds(bounds)
for key, code in (("dy_filt", "yr"), ("dy_nofilt", "nf"), ("y_filt", "fr")):
    print(f"  {code}: {key:9s} ||.||_inf = {bounds[key].value:.6g} -> gamma = {gammas[code]:.6g}")
assert bounds["y_nofilt"].value > 100 * bounds["dy_nofilt"].value, "||G|| vs ||G_d||"
assert gammas["fr"] < gammas["yr"] / 10, f"Residual gamma {gammas['fr']} vs Youla {gammas['yr']}"

# %% [markdown]
# ## 3. Zero output is the base controller
#
# Every policy starts with output exactly 0 (`docs/experiments.md`, "Zero-output
# initialisation"). A small Youla-gammaREN (8 states, 16 neurons instead of the full
# experiment's 84 and 128), then, *is* the base controller: the closed loop equals an
# independent rollout of the base LQG bit for bit.

# %%
rng = np.random.default_rng(0)
policy, theta0 = cp.architecture("yr", rng, nx=8, nv=16)
masses = np.linspace(cp.M_P_MIN, cp.M_P_MAX, 8)                    # the test masses
data = cp.sweep_set(batch=8, horizon=2400, seed=1)                # 8 columns of x0 and noise
tile = lambda a: np.tile(a, masses.size)                          # noqa: E731, same for each mass
x0, W, V, m_col = tile(data.x0), tile(data.W), tile(data.V), np.repeat(masses, 8)
task_test = cp.task(m_col)
m0 = models.prepare(theta0)[0]
short = cl.simulate(task_test, policy, m0, cl.initial_state(task_test, policy, m0, x0),
                    W[:400], V[:400], prepared=True)
base_short = cp.reference_rollout("base", m_col, x0, W[:400], V[:400])
print("u of the zero-output Youla loop == u of the base LQG:",
      np.array_equal(short.u, base_short.u))
assert np.array_equal(short.u, base_short.u) and np.array_equal(short.x, base_short.x)

# %% [markdown]
# ## 4. A few epochs of training
#
# The training of `docs/experiments.md`: 16 evenly spaced masses (one per batch
# column), 200-step windows of 800-step episodes (16 s), per-array clipping, Adam at
# 1e-3. Eight epochs, two episodes. Each column has its own A(m_p), which rules out the
# fused fast path; the reference loop runs with the fast equilibrium layer.

# %%
config = train.TrainConfig(epochs=8, batch=16, window=200, episode=800, learning_rate=1e-3,
                           drop_fractions=(0.5, 0.875))
state = train.train(cp.task(cp.masses(16)), policy, theta0, rng, config, **fast.TRAINING)
print("training loss per window:", np.round(np.array(state.train_loss), 1))

# %% [markdown]
# ## 5. Robustness across masses, on equal terms
#
# Every test mass gets the same 8 initial states and the same noise (as Fig. 10c), over
# 3 episodes (2400 steps). Besides the base and the trained policy: the LTI LQG designed
# at the nominal mass with the true (small) noise covariances, and the LTI LQG that
# knows the mass.

# %%
m = fast.prepare(state.theta)[0]
trained = cl.simulate(task_test, policy, m, cl.initial_state(task_test, policy, m, x0), W, V,
                      prepared=True).g
g = {"trained": trained, **{k: cp.reference_rollout(k, m_col, x0, W, V, keep="cost").g
                            for k in ("base", "lti_lqg_nominal", "lti_lqg_known")}}


def per_mass(G, steps=slice(None)):
    """Time-averaged cost of each mass over ``steps``, mean over its 8 columns."""
    return G[steps].reshape(-1, masses.size, 8).mean(axis=(0, 2))


cost = {k: per_mass(G) for k, G in g.items()}
first = {k: per_mass(G, slice(0, 800)) for k, G in g.items()}       # episode 1
third = {k: per_mass(G, slice(1600, 2400)) for k, G in g.items()}   # episode 3
print("masses          ", masses)
for k in cost:
    print(f"{k:16s}", np.array2string(cost[k], precision=1, max_line_width=200))

# %% [markdown]
# The trained policy is stable at every mass, as the small-gain bound promises: each
# mass's cost is finite and falls from the first episode to the third (the initial
# transient dies out). With the same initial states and noise, the base cost changes by
# less than 5 % from 0.14 to 0.26 kg, then rises by more than half towards 0.35 kg,
# where the observer's model is most wrong. After eight epochs the trained policy is
# cheaper than the base at every mass, the heaviest mass still the most expensive, and
# still far above the LQG that knows the mass (in the full experiment, 1600 epochs bring
# the Youla-gammaREN close to it: Fig. 10c). The nominal LQG with the true noise is far
# cheaper at 0.2 kg but unstable at both ends of the range (its cost grows more than
# tenfold from the first episode to the third): that is why the base controller's
# Kalman filter was de-tuned, "to ensure closed-loop stability across the whole
# uncertain m_p range".

# %%
for k in ("trained", "base"):
    assert np.all(np.isfinite(cost[k])) and np.all(third[k] < first[k]), (k, first[k], third[k])
assert np.all(cost["trained"] < cost["base"]), f"trained {cost['trained']} vs base {cost['base']}"
assert np.argmax(cost["trained"]) == masses.size - 1 and np.argmax(cost["base"]) == masses.size - 1
assert np.ptp(cost["base"][masses <= 0.26]) < 0.05 * cost["base"].min(), "base cost not flat"
assert cost["base"][-1] > 1.5 * cost["base"][0], f"base cost at 0.35 kg: {cost['base'][-1]:.1f}"
assert np.all(cost["lti_lqg_known"] < cost["trained"] / 2), "known-mass LQG should be far below"
nominal_blows = ~(third["lti_lqg_nominal"] < 10 * first["lti_lqg_nominal"])
print("nominal LQG growing (third episode > 10x first) at", masses[nominal_blows])
nom = np.isclose(masses, cp.M_P_NOMINAL)
assert nominal_blows[0] and nominal_blows[-1] and nom.sum() == 1 and not nominal_blows[nom][0]
assert cost["lti_lqg_nominal"][nom][0] < cost["base"][nom][0] / 2
print("trained / base:", (cost["trained"] / cost["base"]).round(3))

# %% [markdown]
# ## 6. Figure
#
# (a) Fig. 9a in miniature: |G_d| for masses across the range (darker = heavier) and the
# small-gain limit 1/(gamma |W2|), which the heaviest mass touches at 0.34 Hz (within
# the 0.95 margin). (b) The time-averaged cost against the mass.

# %%
style.apply_style()
fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(8.4, 3.3))
f = np.logspace(np.log10(5e-3), np.log10(25.0), 1500)
for k, mk in enumerate(np.linspace(0.14, 0.35, 12)):
    db = loopshaping.bode_magnitude_db(loopshaping.loop_channel(mk, "ytilde"), f)
    ax_a.semilogx(f, db, color=(0.75 - 0.65 * k / 11,) * 3, lw=0.8,
                  label=f"$m_p$ = {mk:.2f} kg" if k in (0, 11) else None)
limit_db = -20 * np.log10(gamma * np.abs(loopshaping.frequency_response(W2, f)))
ax_a.semilogx(f, limit_db, color=style.wong(2), lw=1.2,           # Fig. 9's "yellow"
              label=r"$1/(\gamma|W_2|)$")
ax_a.set(xlabel="frequency (Hz)", ylabel="magnitude (dB)", ylim=(-140, 10), xlim=(5e-3, 25),
         title=r"(a) $|G_d|: \tilde u \mapsto \tilde y$ and the limit")
ax_a.legend(fontsize="small", loc="upper right")
colour, ref_ls = style.METHOD_COLOURS, style.REFERENCE_LINESTYLE
for k, ls, lab in (("base", ref_ls, "Base"),
                   ("trained", "-", r"Youla-$\gamma$REN, 8 epochs"),
                   ("lti_lqg_known", ref_ls, "LTI LQG (known $m_p$)")):
    c = colour["youla" if k == "trained" else k]
    ax_b.plot(masses, cost[k], ls, marker="o", ms=3, color=c, lw=1.2, label=lab)
ax_b.set(xlabel="pole mass $m_p$ (kg)", ylabel="time-averaged cost",
         title="(b) cost over 3 episodes, same $x_0$ and noise")
ax_b.legend(fontsize="small", loc="upper left")
fig.savefig(OUT / "07_cartpole_loopshaping.png", dpi=110)
print("saved", OUT / "07_cartpole_loopshaping.png")

# %% [markdown]
# ## Take-away
#
# With model uncertainty the innovations depend on Q, as in Example 1; a filtered,
# Lipschitz-bounded Q restores a contracting closed loop at every mass (checked on a
# grid of 43), by the small-gain condition of Proposition 2 and Remark 3. Youla pays off
# here because G_d, the channel Q feeds back through, is far smaller than the Residual's
# G, so Q may have far more gain.
#
# **Next:** Tutorial 8 turns the question around: which controllers can the Youla
# parameterisation represent at all?
