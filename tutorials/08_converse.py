# %% [markdown]
# # Tutorial 8: The converse, which controllers the Youla parameterisation contains
#
# Tutorial 3 showed that on an LTI plant every contracting and Lipschitz Q gives a
# stable Youla loop. The converse (Sec. VI, "Converse Results": Theorem 6 and
# Corollaries 2 and 3) asks which controllers K are Youla controllers of the *given*
# base controller and observer. Theorem 6 (with Assumption A4): if (a) the base
# controller is contracting and Lipschitz and (b) K stabilises the observer (made
# precise in section 3), then K is the Youla controller with some contracting and
# Lipschitz Q = Q_K. By Corollary 3, (b) holds for every K that gives a contracting and
# Lipschitz closed loop with the plant whenever the base controller and observer have
# the certainty-equivalence form of eq. (35), as an LQG does; for LTI plants this gives
# the converse, part 2 of Theorem 1. So searching over contracting and Lipschitz Q loses
# none of these K, and RENs, which approximate such systems (Sec. VII-A, item 2), can
# get close to any of them.
#
# The construction (Fig. 5, from the proof of Theorem 6): Q_K reads the innovation
# ytilde and runs, inside itself,
#
# - a **copy of the observer**, whose prediction rebuilds the measurement
#   y' = C xhat' + ytilde;
# - a **copy of K**, fed y', giving u = K(y');
# - a **copy of the base controller**, giving uhat' from the copy's state;
#
# and outputs utilde = u - uhat'. If the copy starts where the Youla loop's observer
# starts (xhat'_0 = xhat_0), it stays equal to it, so y' = y, uhat' = u_b, and the Youla
# control u_b + utilde is exactly K's u. In this library the base controller is static
# and reads the observer state, so the two copies coincide and Q_K's state is
# q = [xhat'; phi], phi being K's state (`youla_ref/theory/converse.py`).
#
# **What you will see:** Q_K built by hand and in the library; the Youla loop with
# Q = Q_K reproducing K's trajectories to round-off, and only a decaying transient when
# the copy starts wrong; a certificate that Q_K contracts; and a destabilising K whose
# Q_K does not.
# Run from the repository root: `python tutorials/08_converse.py`.

# %%
from pathlib import Path

import control
import numpy as np
import scipy.linalg

from paper_figures import style                   # before pyplot: selects the Agg backend
from youla_ref import blocks, fast, loop, models
from youla_ref.theory import converse

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. The loop and a nonlinear controller K
#
# The plant and base LQG controller of Tutorial 3 (unstable, eigenvalues 1.2 and 0.8).
# K is a different, nonlinear, dynamic controller: its own observer (gain L_K) and a
# feedback that is 1.5 times an LQR gain near the origin and falls back to 1 times it
# far away (Corollary 3 puts no condition on K's form; the certainty-equivalence form
# it asks for is the base LQG's),
#
#     phi+ = A phi + B u + L_K (y - C phi),     u = k(phi) = -K_K phi - 0.5 tanh(K_K phi).

# %%
A = np.array([[1.2, 1.0], [0.0, 0.8]])
B = np.array([[0.0], [1.0]])
C = np.array([[1.0, 0.0]])
K_b = np.asarray(control.dlqr(A, B, np.eye(2), np.eye(1))[0])                    # base
L_b = np.asarray(control.dlqe(A, np.eye(2), C, 0.1 * np.eye(2), np.eye(1))[0])
K_K = np.asarray(control.dlqr(A, B, 10 * np.eye(2), np.eye(1))[0])              # K's own
L_K = np.asarray(control.dlqe(A, np.eye(2), C, np.eye(2), 0.1 * np.eye(1))[0])
task = loop.Task(blocks.LinearPlant(A, B, np.eye(2), C), blocks.LinearObserver(A, B, C, L_b),
                 blocks.BaseController(-K_b, np.zeros((1, 1))),
                 blocks.QuadraticCost(np.eye(2), np.eye(1)))


def k(phi):
    """K's static feedback and its cache (the tanh slope, for the VJP)."""
    h = np.tanh(K_K @ phi)
    return -K_K @ phi - 0.5 * h, 1.0 - h ** 2


def k_vjp(u_bar, slope):                            # needed to train through Q_K
    return -K_K.T @ u_bar - 0.5 * K_K.T @ (slope * u_bar)


K = converse.certainty_equivalence_controller(blocks.LinearObserver(A, B, C, L_K), k, k_vjp, 1)
qk = converse.QK.for_task(K, task)                  # Q_K: (ytilde) -> utilde
print(f"K_b = {K_b}, K_K = {K_K}; Q_K sizes (in, state, out) = {qk.sizes}")

# %% [markdown]
# ## 2. Q_K by hand, and the two loops
#
# One step of Q_K, then the Youla loop with Q = Q_K and K applied directly, all in
# NumPy. Noise on both the state (w) and the measurement (v).

# %%
def qk_step(q, ytilde):
    xh, phi = q[:2], q[2:]                          # observer copy, K's state
    y = C @ xh + ytilde                             # rebuilt measurement y'
    u, _ = k(phi)                                   # K's control
    utilde = u - (-K_b @ xh)                        # minus the base controller's copy
    xh = A @ xh + B @ u + L_b @ (y - C @ xh)        # the observer copy, driven by K's u
    phi = A @ phi + B @ u + L_K @ (y - C @ phi)     # K's own state update
    return np.vstack([xh, phi]), utilde


def youla_by_hand(x, xhat, q, W, V):
    X, U = [x], []
    for w, v in zip(W, V):
        y = C @ x + v
        ytilde = y - C @ xhat                       # innovation
        q, utilde = qk_step(q, ytilde)
        u = -K_b @ xhat + utilde                    # Youla controller, eq. (13)
        xhat = A @ xhat + B @ u + L_b @ ytilde
        x = A @ x + B @ u + w
        X.append(x)
        U.append(u)
    return np.stack(X), np.stack(U)


def k_by_hand(x, phi, W, V):
    X, U = [x], []
    for w, v in zip(W, V):
        y = C @ x + v
        u, _ = k(phi)
        phi = A @ phi + B @ u + L_K @ (y - C @ phi)
        x = A @ x + B @ u + w
        X.append(x)
        U.append(u)
    return np.stack(X), np.stack(U)


horizon, batch = 200, 3
rng = np.random.default_rng(0)
x0, xhat0, phi0 = (rng.standard_normal((2, batch)) for _ in range(3))   # all arbitrary
W = 0.3 * rng.standard_normal((horizon, 2, batch))            # process noise
V = 0.3 * rng.standard_normal((horizon, 1, batch))            # measurement noise
q0 = converse.initial_state(qk, xhat0, phi0)        # [xhat'_0; phi_0] = [xhat_0; phi_0]
state0 = loop.LoopState(x=x0, xhat=xhat0, s2=np.zeros((0, batch)), q=q0, s1=np.zeros((0, batch)))

youla = loop.simulate(task, loop.Policy("youla"), qk, state0, W, V, prepared=True)
direct = converse.rollout_controller(task.plant, K, x0, phi0, W, V)
X_y, U_y = youla_by_hand(x0, xhat0, q0, W, V)
X_k, U_k = k_by_hand(x0, phi0, W, V)


def rel(a, b):
    return float(np.abs(a - b).max() / max(1.0, np.abs(b).max()))


print(f"by hand vs library: Youla-Q_K {rel(X_y, youla.x):.1e}, K {rel(X_k, direct.x):.1e}")
assert max(rel(X_y, youla.x), rel(U_y, youla.u)) <= 1e-12, "hand-built Youla loop != library"
assert max(rel(X_k, direct.x), rel(U_k, direct.u)) <= 1e-12, "hand-built K loop != library"
err_u, err_x = rel(youla.u, direct.u), rel(youla.x, direct.x)
print(f"Youla with Q_K vs K itself: max |du| = {err_u:.1e}, max |dx| = {err_x:.1e} "
      f"(relative to max(1, |.|); max |u_K| = {np.abs(direct.u).max():.2f})")
assert err_u <= 1e-10 and err_x <= 1e-10, f"Q_K does not reproduce K: {err_u:.2e}, {err_x:.2e}"

# %% [markdown]
# The identity needs the copy to start at the loop's observer state. Started elsewhere,
# the mismatch e = xhat - xhat' obeys e+ = (A - B K_b) e (the innovations cancel) and
# dies out; meanwhile K's copy has read a wrong y' = y - C e, which it forgets because
# K's loop contracts. The controls then differ only by a decaying transient.

# %%
wrong = loop.simulate(task, loop.Policy("youla"), qk,
                      loop.LoopState(x0, xhat0, state0.s2, converse.initial_state(
                          qk, xhat0 + 1.0, phi0), state0.s1), W, V, prepared=True)
du_wrong = np.abs(wrong.u - direct.u).max(axis=(1, 2))                     # (T,)
print(f"copy started at xhat_0 + 1: |du| = {du_wrong[0]:.2f} at t = 0, "
      f"{du_wrong[-1]:.1e} at t = {horizon - 1}")
assert du_wrong[0] > 1e-3 and du_wrong[-20:].max() < 1e-10, du_wrong[[0, -1]]

# %% [markdown]
# ## 3. Why Q_K is contracting
#
# Theorem 6 asks for (a) a contracting, Lipschitz base controller (u, y) -> uhat: here an
# observer with A - L_b C Schur and a static gain; and (b) that K stabilises the
# *observer*: the loop observer + K driven by ytilde is contracting, and Lipschitz from
# ytilde to [xhat'; u]. Q_K is that loop in series with the base controller's copy,
# hence contracting and Lipschitz. For an LTI observer the loop of (b) is
# xhat'+ = A xhat' + B u + L_b ytilde, y' = C xhat' + ytilde: K in feedback with the
# noise-free plant, ytilde entering as a disturbance (w = L_b ytilde, v = ytilde). So K
# stabilising the plant contractively implies condition (b): that is the proof of
# Corollary 3.
#
# A certificate: for two states with the same ytilde, the difference obeys
# dq+ = M_j dq with M_j = [[A, B G_j], [L_K C, A + B G_j - L_K C]], G_j = -(1 + 0.5 j) K_K,
# and j in [0, 1] the mean slope of tanh between them (K_K phi is a scalar). The P-norm
# of M_j is convex in j, so if |M_0|_P and |M_1|_P are < 1 for one metric P, Q_K
# contracts at that rate. (The measured distance falls much faster, down to round-off.)

# %%
def M(j):
    G = -(1.0 + 0.5 * j) * K_K
    return np.block([[A, B @ G], [L_K @ C, A + B @ G - L_K @ C]])


sr = lambda Mx: float(np.max(np.abs(np.linalg.eigvals(Mx))))  # noqa: E731
a = sr(M(0.5)) + 0.2 * (1.0 - sr(M(0.5)))
P = scipy.linalg.solve_discrete_lyapunov((M(0.5) / a).T, np.eye(4))    # metric of the midpoint
Ph = np.real(scipy.linalg.sqrtm(P))
rate = max(np.linalg.norm(Ph @ M(j) @ np.linalg.inv(Ph), 2) for j in (0.0, 1.0))
print(f"A - L_b C: sr {sr(A - L_b @ C):.3f} (condition (a)); certified rate of Q_K: {rate:.3f}")
assert sr(A - L_b @ C) < 1 and rate < 1, f"no certificate: rate {rate:.3f}"

R = 2.0 * rng.standard_normal((horizon, 1, 1))                      # one ytilde, two states
dq = [models.rollout(qk, rng.standard_normal((4, 1)), R)[0] for _ in range(2)]
dq = dq[0] - dq[1]                                                  # (T + 1, 4, 1)
dist = np.sqrt(np.einsum("tib,ij,tjb->t", dq, P, dq))               # |dq_t|_P
bound = rate ** np.arange(horizon + 1) * dist[0]
print(f"Q_K from two states: |dq_50|_P = {dist[50]:.1e} <= {bound[50]:.1e}")
assert np.all(dist <= bound * (1 + 1e-9) + 1e-13 * dist[0]), "Q_K broke its certificate"
assert dist[50] < 1e-6 * bound[50], "the measured distance should fall far below the bound"
dist_e = np.linalg.norm(dq, axis=(1, 2))                            # Euclidean, for the plot
bound_e = np.sqrt(np.linalg.cond(P)) * rate ** np.arange(horizon + 1) * dist_e[0]

# %% [markdown]
# ## 4. A controller the theorem excludes
#
# With twice K_K's gain and no tanh, K_bad (u = -2 K_K phi) does not stabilise the plant:
# its loop matrix M(2) has spectral radius > 1. Its Q_K still reproduces it (the
# identity is algebra), but condition (b) fails and Q_K is not contracting: two of its
# trajectories under the same ytilde fly apart. No contracting and Lipschitz Q, hence no
# REN, gives K_bad: by Theorem 1 (part 1) its loop would then be contracting, and it
# is not stable.

# %%
lin_bad = blocks.LinearSS(A - 2.0 * B @ K_K - L_K @ C, L_K, -2.0 * K_K, np.zeros((1, 1)))
qk_bad = converse.QK.for_task(converse.linear_controller(lin_bad), task)
Aq = converse.linear_qk(lin_bad, task.observer, task.base).A      # Q_K's state matrix
dq_bad = [models.rollout(qk_bad, rng.standard_normal((4, 1)), R[:60])[0] for _ in range(2)]
dist_bad = np.linalg.norm(dq_bad[0] - dq_bad[1], axis=(1, 2))
W60, V60, x60 = W[:60, :, :1], V[:60, :, :1], x0[:, :1]
bad_direct = converse.rollout_controller(task.plant, qk_bad.controller, x60, phi0[:, :1], W60, V60)
bad_youla = loop.simulate(task, loop.Policy("youla"), qk_bad, loop.LoopState(
    x60, xhat0[:, :1], state0.s2[:, :1], converse.initial_state(qk_bad, xhat0[:, :1], phi0[:, :1]),
    state0.s1[:, :1]), W60, V60, prepared=True)
print(f"K_bad: |x_60| = {np.abs(bad_direct.x[-1]).max():.1e}, Youla-Q_K vs K_bad: "
      f"{rel(bad_youla.u, bad_direct.u):.1e} relative")
assert np.abs(bad_direct.x[-1]).max() > 1e6 and rel(bad_youla.u, bad_direct.u) <= 1e-10
print(f"K_bad: sr(M(2)) = {sr(M(2.0)):.2f}, sr(Q_K state matrix) = {sr(Aq):.2f}, "
      f"|dq_60| / |dq_0| = {dist_bad[-1] / dist_bad[0]:.1e}")
assert abs(sr(Aq) - sr(M(2.0))) < 1e-9 and sr(Aq) > 1, "Q_K's dynamics are K's loop"
assert dist_bad[-1] > 1e6 * dist_bad[0], "Q_K of a destabilising K should not contract"

# %% [markdown]
# ## 5. Figure
#
# (a) K applied directly and the Youla loop with Q = Q_K, two noise realisations.
# (b) Their control difference, with the observer copy started right and wrong.
# (c) Two trajectories of Q_K under the same ytilde, with the certified bound, and the
# same for K_bad.

# %%
style.apply_style()
fig, axes = plt.subplots(1, 3, figsize=(9.6, 3.1))
t = np.arange(horizon + 1)
for b in range(2):                                      # two of the columns, 80 steps
    axes[0].plot(t, direct.x[:, 0, b], color="0.6", lw=2.5,
                 label="K applied directly" if b == 0 else None)
    axes[0].plot(t, youla.x[:, 0, b], color=style.METHOD_COLOURS["youla"], lw=1.0, ls="--",
                 label=r"Youla loop, $\mathcal{Q} = \mathcal{Q}_K$" if b == 0 else None)
axes[0].set(xlabel="time step t", ylabel=r"plant state $x_1$", title="(a) trajectories",
            xlim=(0, 80))
axes[0].legend(loc="upper right", fontsize="small")
axes[0].set_ylim(top=1.6 * np.abs(direct.x[:, 0]).max())
floor = 1e-18                                           # exact zeros drawn at the floor
axes[1].semilogy(t[:-1], np.maximum(np.abs(youla.u - direct.u).max(axis=(1, 2)), floor),
                 color=style.wong(1), label=r"$\hat{x}'_0 = \hat{x}_0$")
axes[1].semilogy(t[:-1], np.maximum(du_wrong, floor), color=style.wong(6),
                 label=r"$\hat{x}'_0 = \hat{x}_0 + 1$")
axes[1].set(xlabel="time step t", ylabel=r"control difference $|u_Y - u_K|$",
            title="(b) Youla loop against K", ylim=(1e-19, 1e4))
axes[1].legend(loc="upper right", fontsize="small")
axes[2].semilogy(t, np.maximum(dist_e, floor), color=style.wong(1),
                 label=r"$\mathcal{Q}_K$, K stabilising")
axes[2].semilogy(t, bound_e, color=style.wong(1), ls=":", label=r"its certified bound")
axes[2].semilogy(t[:61], dist_bad, color=style.wong(6), label=r"$\mathcal{Q}_K$, $K_{bad}$")
axes[2].set(xlabel="time step t", ylabel=r"$|q^a_t - q^b_t|$ (same $\tilde{y}$)",
            title=r"(c) contraction of $\mathcal{Q}_K$", ylim=(1e-18, 1e14))
axes[2].legend(loc="upper right", fontsize="small")
for ax in axes:
    ax.grid(True)
fig.savefig(OUT / "08_converse.png", dpi=120)
print(f"saved {OUT / '08_converse.png'}")

# %% [markdown]
# ## Take-away
#
# The Youla parameterisation is not only safe but, under the conditions of Theorem 6, it
# misses nothing: a controller that stabilises the observer is a Youla controller, with
# its Q_K built from copies of the observer, of K and of the base controller. A
# destabilising controller has a Q_K too, but not a contracting one.
#
# That ends the course. For more: `docs/architecture.md` (how the package is laid out),
# `docs/notation.md` (every code name with its paper symbol), `docs/experiments.md` (the
# settings of every figure) and `python -m paper_figures` (the paper's figures).
