# %% [markdown]
# # Tutorial 3: The Youla controller on an LTI plant
#
# The paper's Youla architecture (Fig. 1c and Fig. 2, Sec. III, "Nonlinear Youla
# Parameterization"; code map in `docs/closed_loop.md`) on the simplest plant it
# covers: a linear, unstable, partially observed one (Sec. IV-A, "Restricting to LTI
# Systems"). Five pieces:
#
# - the **plant** x+ = A x + B u + w, y = C x + v (eq. (14));
# - the **observer** xhat+ = A xhat + B u + L (y - C xhat) (eq. (15a)), a copy of the
#   plant corrected by the measurement;
# - the **base controller** u_b = -K xhat, stabilising (A - BK and A - LC are Schur);
# - the **innovation** ytilde = y - C xhat (eq. (11)): the part of y the observer did
#   not predict;
# - the **Youla parameter** Q, a dynamic system fed by ytilde whose output utilde is
#   added to the control, u = u_b + utilde (eq. (13)).
#
# Theorem 1 (part 1) says: for *every* contracting and Lipschitz Q the closed loop is
# contracting and the map (eta, d) -> z = [x; u] is Lipschitz (Theorem 2 is its
# analogue for nonlinear plants with full state feedback). The reason (Proposition 1)
# is that the observer error xtilde = x - xhat obeys xtilde+ = (A - LC) xtilde + w - L v
# whatever u is, so ytilde = C xtilde + v does not depend on Q: Q sits in an open chain
# ytilde -> Q -> base loop, never in a feedback loop. The Residual architecture
# (Fig. 1b) feeds Q the measurement y instead, which closes a loop through Q.
#
# **What you will see:** the loop built by hand and checked against `loop.simulate`;
# Q = 0 reproducing the base controller bit for bit; innovations that do not change when
# Q is scaled 100-fold; and 24 random contracting RENs, all stable in the Youla loop and
# mostly unstable in the Residual loop.
# Run from the repository root: `python tutorials/03_youla_lti.py`.

# %%
import dataclasses
from pathlib import Path

import control
import numpy as np

from paper_figures import style                   # before pyplot: selects the Agg backend
from youla_ref import blocks, fast, loop, models, ren

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. Plant, LQR gain, Kalman gain
#
# An unstable plant (eigenvalues 1.2 and 0.8) measured through its first state only.
# `control.dlqr` gives the state-feedback gain K and `control.dlqe` the Kalman gain L,
# in the predictor form the observer above uses (process noise w added to x, so G = I).

# %%
A = np.array([[1.2, 1.0], [0.0, 0.8]])
B = np.array([[0.0], [1.0]])
C = np.array([[1.0, 0.0]])
K = np.asarray(control.dlqr(A, B, np.eye(2), np.eye(1))[0])                  # (1, 2)
L = np.asarray(control.dlqe(A, np.eye(2), C, 0.1 * np.eye(2), np.eye(1))[0])  # (2, 1)
rho = lambda M: float(np.max(np.abs(np.linalg.eigvals(M))))  # noqa: E731  spectral radius
print(f"K = {K}, L^T = {L.T}")
print(f"spectral radii: A {rho(A):.3f}, A - BK {rho(A - B @ K):.3f}, A - LC {rho(A - L @ C):.3f}")
assert rho(A) > 1 > max(rho(A - B @ K), rho(A - L @ C)), "plant unstable, base loop stable"

# The same blocks for the library (docs/closed_loop.md): Kx = -K, Ky = 0, Bw = I.
task = loop.Task(blocks.LinearPlant(A, B, np.eye(2), C), blocks.LinearObserver(A, B, C, L),
                 blocks.BaseController(-K, np.zeros((1, 1))),
                 blocks.QuadraticCost(np.eye(2), np.eye(1)))

# %% [markdown]
# ## 2. One closed-loop step by hand
#
# Q is a contracting REN (`docs/ren.md`): its neurons w solve w = tanh(D11 w + v_in)
# with D11 strictly lower triangular, so one pass over the neurons solves it. The only
# difference between the two architectures is what Q reads.

# %%
def step_by_hand(x, xhat, q, w, v, e, arch="youla"):
    """One step of plant + observer + base controller + REN Q; e an ExplicitREN or None (Q = 0)."""
    y = C @ x + v                                   # measurement
    ytilde = y - C @ xhat                           # innovation, eq. (11)
    utilde = np.zeros((1, x.shape[1]))
    if e is not None:
        r = ytilde if arch == "youla" else y        # Fig. 1c reads ytilde, Fig. 1b reads y
        v_in = e.C1 @ q + e.D12 @ r + e.bv
        wn = np.zeros_like(v_in)
        for i in range(wn.shape[0]):                # equilibrium, neuron by neuron
            wn[i] = np.tanh(v_in[i] + e.D11[i, :i] @ wn[:i])
        utilde = e.C2 @ q + e.D21 @ wn + e.D22 @ r + e.by
        q = e.A @ q + e.B1 @ wn + e.B2 @ r + e.bx
    u = -K @ xhat + utilde                          # eq. (13): base + Youla
    xhat = A @ xhat + B @ u + L @ ytilde            # observer, eq. (15a)
    x = A @ x + B @ u + w                           # plant, eq. (14)
    return x, xhat, q, u, ytilde


def run_by_hand(x0, xhat0, q0, W, V, e, arch="youla"):
    x, xhat, q, X, U = x0, xhat0, q0, [x0], []
    for t in range(len(W)):
        x, xhat, q, u, _ = step_by_hand(x, xhat, q, W[t], V[t], e, arch)
        X.append(x)
        U.append(u)
    return np.stack(X), np.stack(U)


# A random REN Q (3 states, 8 neurons, one input, one output), random noise and states.
nq, nv, horizon, batch = 3, 8, 150, 4
p = ren.ContractingREN.init(1, nq, nv, 1, rng=np.random.default_rng(0))
e = models.prepare(p)[0]                            # direct -> explicit (ren.direct_to_explicit)
rng = np.random.default_rng(1)
x0 = rng.standard_normal((2, batch))
W = 0.1 * rng.standard_normal((horizon, 2, batch))            # process noise
V = 0.1 * rng.standard_normal((horizon, 1, batch))            # measurement noise
for arch in ("youla", "residual"):
    policy = loop.Policy(arch)
    state0 = loop.initial_state(task, policy, e, x0)          # xhat0 = 0, q0 = 0
    lib = loop.simulate(task, policy, e, state0, W, V, prepared=True)
    X, U = run_by_hand(x0, state0.xhat, state0.q, W, V, e, arch)
    err = max(np.abs(lib.x - X).max() / np.abs(X).max(), np.abs(lib.u - U).max() / np.abs(U).max())
    print(f"{arch:8s}: by hand vs loop.simulate, max relative difference {err:.1e}")
    assert err <= 1e-13, f"{arch}: hand-built loop differs from the library by {err:.2e}"

# %% [markdown]
# ## 3. Q = 0 is the base controller, exactly
#
# `zero_output=True` gives a REN whose output is exactly zero (its state still moves).
# With it, both architectures reproduce the base LQG loop bit for bit, here against the
# hand-built loop with no Q at all. Every learned policy of the experiments starts
# this way, as in the authors' code (`docs/experiments.md`, "Zero-output initialisation").

# %%
p_zero = ren.ContractingREN.init(1, nq, nv, 1, rng=np.random.default_rng(0), zero_output=True)
X_base, U_base = run_by_hand(x0, np.zeros((2, batch)), None, W, V, None)
for arch in ("youla", "residual"):
    policy = loop.Policy(arch)
    tr = loop.simulate(task, policy, p_zero, loop.initial_state(task, policy, p_zero, x0), W, V)
    assert np.array_equal(tr.x, X_base) and np.array_equal(tr.u, U_base), \
        f"{arch} with Q = 0: max |x - x_base| = {np.abs(tr.x - X_base).max():.2e}"
print("Q = 0: Youla and Residual trajectories equal the base controller's bit for bit")

# %% [markdown]
# ## 4. The innovations do not see Q
#
# Without noise and with the observer started at the plant state, the observer is an
# exact copy of the plant (observer correctness, A3), so ytilde is exactly 0 and a
# bias-free Q with q0 = 0 outputs exactly 0: the loop *is* the base loop, whatever Q is.
# With noise, ytilde is the output of the observer-error system alone (Proposition 1):
# the same sequence for Q = 0 and for a Q whose output is 100 times larger.

# %%
def bias_free(p, scale=1.0):
    """The REN with zero biases (so Q(0) = 0 from q = 0) and its output map times ``scale``.
    The output matrices are free parameters of a contracting REN: still contracting."""
    z = np.zeros_like
    return dataclasses.replace(p, bx=z(p.bx), bv=z(p.bv), by=z(p.by),
                               C2=scale * p.C2, D21=scale * p.D21, D22=scale * p.D22)


def innovations(m, x0, xhat0, W, V):
    state = dataclasses.replace(loop.initial_state(task, loop.Policy(), m, x0), xhat=xhat0)
    Yt, Xs = [], [state.x]
    for t in range(len(W)):
        state, sig, _ = loop.step(task, loop.Policy("youla"), m, state, W[t], V[t])
        Yt.append(sig.ytilde)
        Xs.append(state.x)
    return np.stack(Yt), np.stack(Xs)


e_big = models.prepare(bias_free(p, 100.0))[0]
Z2, Z1 = np.zeros_like(W), np.zeros_like(V)
Yt, Xs = innovations(e_big, x0, x0, Z2, Z1)                   # xhat0 = x0, no noise
print(f"no noise, xhat0 = x0: max |ytilde| = {np.abs(Yt).max()}")
assert np.all(Yt == 0.0), f"innovation not exactly zero: {np.abs(Yt).max():.2e}"
assert np.array_equal(Xs, run_by_hand(x0, x0, None, Z2, Z1, None)[0]), "loop is not the base loop"

Yt_big, X_big = innovations(e_big, x0, np.zeros((2, batch)), W, V)
Yt_0, _ = innovations(models.zero_map(), x0, np.zeros((2, batch)), W, V)
diff = np.abs(Yt_big - Yt_0).max() / np.abs(X_big).max()
print(f"with noise: max |ytilde(100 Q) - ytilde(0)| / max |x| = {diff:.1e}, "
      f"while max |x(100 Q) - x(0)| = {np.abs(X_big - X_base).max():.1f}")
assert diff <= 1e-13, f"innovations depend on Q: {diff:.2e}"
assert np.abs(X_big - X_base).max() > 1.0, "Q should change the state trajectory"

# %% [markdown]
# ## 5. Many random Qs: Youla stays stable, Residual does not
#
# 8 random contracting RENs, each with its output scaled by 1, 10 and 100: 24 models,
# run side by side as one ensemble (a leading axis of S = 24 models). Biases are zero,
# so the zero trajectory is a solution and contraction (Theorem 1) means every
# trajectory decays to it. Random initial plant, observer and REN states, no noise.
# Then the very same 24 models in the Residual architecture.

# %%
seeds, scales = range(8), (1.0, 10.0, 100.0)
S, batch, horizon = len(seeds) * len(scales), 3, 120
p_all = ren.ContractingREN.init(1, nq, nv, 1, rng=[np.random.default_rng(s) for s in seeds
                                                   for _ in scales], ensemble=S)
gain = np.array([c for _ in seeds for c in scales])[:, None, None]     # (S, 1, 1)
m_all = models.prepare(bias_free(p_all, gain))[0]
rng = np.random.default_rng(2)
z0 = loop.LoopState(x=rng.standard_normal((S, 2, batch)), xhat=rng.standard_normal((S, 2, batch)),
                    s2=np.zeros((S, 0, batch)), q=rng.standard_normal((S, nq, batch)),
                    s1=np.zeros((S, 0, batch)))
W0, V0 = np.zeros((horizon, S, 2, batch)), np.zeros((horizon, S, 1, batch))

norms = {}
for arch in ("youla", "residual"):
    state, n = z0, [np.linalg.norm(loop.stack_state(z0), axis=-2)]
    for t in range(horizon):
        state, _, _ = loop.step(task, loop.Policy(arch), m_all, state, W0[t], V0[t])
        n.append(np.linalg.norm(loop.stack_state(state), axis=-2))
    norms[arch] = np.stack(n)                                          # (T + 1, S, batch)

ratio_y = norms["youla"][-1] / norms["youla"][0]
peak_y = norms["youla"].max(axis=0) / norms["youla"][0]
ratio_r = norms["residual"][-1] / norms["residual"][0]
print(f"Youla   : largest |z_T|/|z_0| = {ratio_y.max():.1e}, largest transient peak "
      f"max_t |z_t|/|z_0| = {peak_y.max():.0f}")
print(f"Residual: |z_T|/|z_0| > 1e6 for {np.sum(ratio_r.max(axis=1) > 1e6)} of {S} models; "
      f"largest {ratio_r.max():.1e}")
assert ratio_y.max() < 1e-10, f"a Youla loop did not decay: {ratio_y.max():.2e}"
peak_by_scale = [peak_y[gain[:, 0, 0] == c].max() for c in scales]
assert peak_by_scale[0] < peak_by_scale[-1], f"transient peaks per scale: {peak_by_scale}"
assert np.sum(ratio_r.max(axis=1) > 1e6) > S // 2, "most Residual loops should diverge"
k = list(seeds).index(6) * len(scales) + scales.index(1.0)   # seed 6, unscaled: fixed example
assert ratio_r[k].min() > 1e6, f"Residual (seed 6, scale 1) did not diverge: {ratio_r[k]}"
assert np.all(ratio_y[k] < 1e-10), "the same model is harmless in the Youla loop"

# %% [markdown]
# The Youla loops all decay (large transients when Q is large, since Q reacts to the
# initial surprise xtilde_0, but no instability). In the Residual loop most models, and
# already an unscaled one (seed 6), diverge: there the REN's output changes y, which it
# reads again, and a contracting Q in feedback with a stable loop need not be stable.
# Sec. VII-C (Fig. 8; Tutorial 5) shows the same contrast after training on Doyle's
# example.

# %% [markdown]
# The figure: the closed-loop state norm of each of the 24 models (first initial state),
# Youla (left, orange) against Residual (right, green); lighter lines are less scaled Qs.

# %%
style.apply_style()
fig, axes = plt.subplots(1, 2, figsize=(7.0, 3.2), sharey=True)
t = np.arange(horizon + 1)
shade = {1.0: 0.6, 10.0: 0.3, 100.0: 0.0}                       # mix with white: lighter = x1
for ax, arch in zip(axes, ("youla", "residual")):
    base_c = np.array(style.METHOD_COLOURS[arch])
    for j in range(S):
        c = gain[j, 0, 0]
        colour = base_c + shade[c] * (1.0 - base_c)
        label = rf"{arch.capitalize()}, Q output $\times${c:g}" if j < len(scales) else None
        ax.semilogy(t, norms[arch][:, j, 0], color=colour, lw=0.8, label=label)
    ax.set_title(f"{arch.capitalize()} (Fig. 1{'c' if arch == 'youla' else 'b'})")
    ax.set_xlabel("time step t")
    ax.set_ylim(1e-16, 1e12)
    ax.grid(True)
axes[0].set_ylabel(r"closed-loop state norm $|[x; \hat{x}; q]|$")
handles = [h for ax in axes for h in ax.get_legend_handles_labels()[0]]
fig.legend(handles=handles, loc="outside lower center", ncol=2, fontsize="small")
fig.savefig(OUT / "03_youla_lti.png", dpi=120)
print(f"saved {OUT / '03_youla_lti.png'}")

# %% [markdown]
# ## Take-away
#
# On an LTI plant the innovations are blind to Q, so the Youla loop is a cascade of
# stable systems: any contracting and Lipschitz Q is safe, however large (Theorem 1).
# The same Q reading y (Residual) closes a new feedback loop, and nothing keeps it stable.
#
# **Next:** Tutorial 4 shows what changes for a nonlinear plant, where the innovations
# do depend on Q (Example 1).
