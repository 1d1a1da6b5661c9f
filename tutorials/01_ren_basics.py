# %% [markdown]
# # Tutorial 1: RENs from scratch
#
# The Youla parameter Q of the paper's Youla-REN (Sec. VII-A, "The Youla-REN Policy
# Class") is a recurrent equilibrium network (REN), eq. (36). In the code's names
# (`docs/notation.md`; the REN's own input u and output y are the loop's ỹ and ũ):
#
#     v_in_t  = C1 x_t + D12 u_t + bv                neuron input
#     w_t     = sigma(D11 w_t + v_in_t)              the equilibrium layer
#     x_{t+1} = A x_t + B1 w_t + B2 u_t + bx
#     y_t     = C2 x_t + D21 w_t + D22 u_t + by
#
# We never train these matrices. We train unconstrained *direct* parameters theta, and a
# smooth map theta -> (A, ..., by) (Revay et al., cited in Sec. VII-A, item 3) makes every
# theta a contracting REN (Definition 1), or a Lipschitz one (Definition 3), or one
# satisfying an incremental IQC (Definition 2). The derivations are in `docs/ren.md`.
#
# **What you will see:** the direct-to-explicit map, the equilibrium layer solved neuron
# by neuron, the contraction LMI built by hand, and the contraction, Lipschitz and
# passivity bounds checked on random trajectories.
# Run from the repository root: `python tutorials/01_ren_basics.py`.

# %%
from pathlib import Path

import numpy as np
from scipy.linalg import block_diag

from paper_figures import style  # before pyplot: selects the Agg backend
from youla_ref import fast, ren, tree

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)

# %% [markdown]
# ## 1. Direct parameters -> explicit model
#
# `ContractingREN.init` draws direct parameters, and `direct_to_explicit` maps them to the
# explicit model (and a cache for its VJP, used in Tutorial 2). We ask for the rate bound
# `alpha_bar = 0.9`. The "long_memory" initialisation starts with A close to the slowest
# rate the certificate allows (spectral radius near alpha_bar). We then add noise to
# *every* direct parameter. That makes the draw generic (at that initialisation B1 = 0,
# so the neurons would not feed the state), and the guarantees hold for any theta.

# %%
nu, nx, nv, ny = 2, 4, 8, 2
alpha_bar = 0.9
rng = np.random.default_rng(1)
p0 = ren.ContractingREN.init(nu, nx, nv, ny, rng, alpha_bar=alpha_bar, init="long_memory")
e0, _ = ren.direct_to_explicit(p0)
rho_A0, max_B1 = np.abs(np.linalg.eigvals(e0.A)).max(), np.abs(e0.B1).max()
print(f"long_memory init: spectral radius of A {rho_A0:.3f}, max|B1| {max_B1:.1e}")
assert rho_A0 > 0.85 and max_B1 < 1e-12, "long_memory init: expected slow A and B1 = 0"

p = tree.tree_map(lambda a: a + 0.1 * rng.standard_normal(a.shape), p0)
e, cache = ren.direct_to_explicit(p)

print("direct  :", ", ".join(f"{k}{a.shape}" for k, a in tree.leaves(p)))
print("explicit:", ", ".join(f"{k}{a.shape}" for k, a in tree.leaves(e)))
print(f"scalars : direct {tree.size(p)}, explicit {tree.size(e)}")
assert np.all(np.triu(e.D11) == 0.0), "D11 must be strictly lower triangular"
assert np.abs(e.B1).max() > 0.1, f"B1 should be generic, max|B1| = {np.abs(e.B1).max():.3g}"

# %% [markdown]
# X is (n, n) with n = 2 nx + nv. It builds a positive definite H, and E, P, Lambda,
# A, B1, C1 and D11 are read off H's blocks (`docs/ren.md`, "The direct
# parameterisation"). Note `D11 = -Lambda^-1 tril_{-1}(H22)`: the map only ever produces
# a strictly lower-triangular D11.
#
# ## 2. The equilibrium layer, and why it is well posed
#
# `w = sigma(D11 w + v_in)` is an implicit equation in w. For a full D11 it could have
# no solution or several. Here D11 is strictly lower triangular, so neuron i reads only
# neurons j < i. Solving neuron by neuron gives the one solution in a single pass, so the
# equilibrium exists, is unique and costs one sweep. That sweep, in five lines (for
# sigma = tanh, the default activation):

# %%
def equilibrium_by_hand(D11, v_in):
    w = np.zeros_like(v_in)                          # (nv, batch)
    for i in range(D11.shape[0]):                    # neuron i needs w_0 .. w_{i-1} only
        w[i] = np.tanh(D11[i, :i] @ w[:i] + v_in[i])
    return w


x, u = rng.standard_normal((nx, 5)), rng.standard_normal((nu, 5))
v_in = e.C1 @ x + e.D12 @ u + e.bv
w_hand = equilibrium_by_hand(e.D11, v_in)
w_lib, _ = ren.equilibrium(e.D11, v_in)
residual = np.abs(w_hand - np.tanh(e.D11 @ w_hand + v_in)).max()
print(f"max|w_hand - w_lib| = {np.abs(w_hand - w_lib).max():.1e}, residual {residual:.1e}")
assert np.abs(w_hand - w_lib).max() <= 1e-15, "hand loop and ren.equilibrium differ"
assert residual <= 1e-15, f"w does not solve the equilibrium: residual {residual:.2e}"

# %% [markdown]
# ## 3. The contraction LMI
#
# `certificate(p)` returns the storage matrix P (so that V(x) = |x|_P^2 = x^T P x) and
# the neuron multiplier Lambda (diagonal, positive). The contraction LMI is
#
#     L_c = [A B1]^T P [A B1] - diag(alpha_bar^2 P, 0) + [C1 D11; 0 I]^T Mw [C1 D11; 0 I],
#     Mw  = [[0, Lambda], [Lambda, -2 Lambda]].
#
# Take two trajectories with the same input, and let Delta be their difference. With
# xi = (Delta x, Delta w), the quadratic form is
#
#     xi^T L_c xi = |Delta x+|_P^2 - alpha_bar^2 |Delta x|_P^2 + 2 Delta w^T Lambda (Delta v - Delta w).
#
# tanh has slope in [0, 1], so Delta w_i = k_i Delta v_i with k_i in [0, 1]. Each term
# of the last sum is then Lambda_ii k_i (1 - k_i) Delta v_i^2 >= 0. So L_c <= 0 gives
# |Delta x+|_P <= alpha_bar |Delta x|_P at every step. We build L_c by hand, compare it
# with `ren.contraction_lmi`, and check the identity on a pair of states.

# %%
P, Lam = ren.certificate(p, cache)
AB = np.hstack([e.A, e.B1])
Cw = np.block([[e.C1, e.D11], [np.zeros((nv, nx)), np.eye(nv)]])
Mw = np.block([[np.zeros((nv, nv)), Lam], [Lam, -2.0 * Lam]])
L_hand = AB.T @ P @ AB - block_diag(alpha_bar ** 2 * P, np.zeros((nv, nv))) + Cw.T @ Mw @ Cw
L_c = ren.contraction_lmi(e, P, Lam, alpha_bar=alpha_bar)
lam_max, tol = ren.lmi_max_eig(L_c)
print(f"lambda_min(P) = {np.linalg.eigvalsh(P)[0]:.3f}, lambda_max(L_c) = {lam_max:.3e}")
assert np.abs(L_hand - L_c).max() <= 1e-12 * np.abs(L_c).max(), "hand L_c != library L_c"
assert np.linalg.eigvalsh(P)[0] > 0, "P must be positive definite"
assert np.all(Lam == np.diag(np.diag(Lam))) and np.all(np.diag(Lam) > 0), "Lambda not diag > 0"
assert lam_max <= tol, f"contraction LMI fails: lambda_max {lam_max:.3e} > {tol:.1e}"

xa, xb = rng.standard_normal((nx, 1)), rng.standard_normal((nx, 1))
(xa1, _, ca), (xb1, _, cb) = ren.step(e, xa, u[:, :1]), ren.step(e, xb, u[:, :1])
dx, dw, dv = xa - xb, ca.eq.w - cb.eq.w, ca.eq.v - cb.eq.v
xi = np.vstack([dx, dw])
quad = lambda a, M, b: (a.T @ M @ b).item()                     # noqa: E731, a^T M b
sector = 2.0 * quad(dw, Lam, dv - dw)
rhs = quad(xa1 - xb1, P, xa1 - xb1) - alpha_bar ** 2 * quad(dx, P, dx) + sector
lhs = quad(xi, L_c, xi)
print(f"xi^T L_c xi = {lhs:.6f}, identity gives {rhs:.6f}, sector term {sector:.4f}")
assert abs(lhs - rhs) <= 1e-10 * (1 + abs(rhs)), f"identity fails: {lhs:.12f} vs {rhs:.12f}"
assert sector >= 0, f"the sector term must be >= 0, got {sector:.3e}"

# %% [markdown]
# ## 4. Two trajectories, one input
#
# Iterating the one-step bound gives Definition 1 in the P-norm,
# |x_t - x'_t|_P <= alpha_bar^t |x_0 - x'_0|_P. In the Euclidean norm, the same bound
# holds with the overshoot beta = sqrt(cond P) of Definition 1. We start six pairs of
# trajectories from random initial states, each pair under one random input sequence.

# %%
horizon, pairs = 60, 6
U = 2.0 * rng.standard_normal((horizon, nu, pairs))
Xa, _, _ = ren.rollout(e, 3.0 * rng.standard_normal((nx, pairs)), U)
Xb, _, _ = ren.rollout(e, 3.0 * rng.standard_normal((nx, pairs)), U)
dX = Xa - Xb                                                    # (T + 1, nx, pairs)
dist_P = np.sqrt(np.einsum("tip,ij,tjp->tp", dX, P, dX))        # |dx_t|_P
bound_P = alpha_bar ** np.arange(horizon + 1)[:, None] * dist_P[0]
dist_2 = np.linalg.norm(dX, axis=1)
beta = np.sqrt(np.linalg.cond(P))
ratio = (dist_P[1:] / bound_P[1:]).max()
rate = ((dist_P[-1] / dist_P[0]) ** (1.0 / horizon)).max()         # slowest pair
rho_A = np.abs(np.linalg.eigvals(e.A)).max()
print(f"max over t >= 1 and pairs of |dx_t|_P / (alpha_bar^t |dx_0|_P) = {ratio:.4f} (<= 1)")
print(f"observed rate {rate:.3f}, spectral radius of A {rho_A:.3f} (both <= alpha_bar), "
      f"beta = {beta:.3f}")
assert np.all(dist_P <= bound_P * (1 + 1e-9)), "contraction bound in the P-norm violated"
bound_2 = beta * alpha_bar ** np.arange(horizon + 1)[:, None] * dist_2[0]
assert np.all(dist_2 <= bound_2 * (1 + 1e-9)), "Euclidean bound with overshoot beta violated"
assert 0.75 < rate < alpha_bar, f"observed rate {rate:.3f} not in (0.75, alpha_bar)"
assert rho_A <= alpha_bar, f"spectral radius {rho_A:.4f} > alpha_bar"

# %% [markdown]
# The bound is a worst case over all inputs and states: this draw contracts at about
# 0.8 per step against the guaranteed 0.9 (panel (a) of the figure below). The top-left
# block of L_c is A^T P A - alpha_bar^2 P (the multiplier adds nothing there), so the
# linear part alone also contracts: the spectral radius of A is at most alpha_bar.
#
# ## 5. A Lipschitz REN (the paper's gammaREN)
#
# `LipschitzREN.init(..., gamma=2.0)` uses the supply (Q, S, R) = (-I/gamma, 0, gamma I)
# in the same kind of LMI (`ren.iqc_lmi`). Summed over time, it gives
# sum |Delta y|^2 <= gamma^2 sum |Delta u|^2 + gamma |Delta x_0|_P^2 for every horizon T,
# and taking square roots gives Definition 3 with kappa = sqrt(gamma) |Delta x_0|_P.
# From equal initial states, every input pair then has the empirical incremental gain
# ||Delta y||_T / ||Delta u||_T <= gamma. We test 300 random pairs, with input differences
# from 1e-3 (the linearisation) to 10 (deep into the tanh saturation). Then we scribble
# noise on every direct parameter and test again, since the bound holds for every theta.

# %%
gamma = 2.0
p_lip = ren.LipschitzREN.init(nu, nx, nv, ny, rng, gamma=gamma)
p_scr = tree.tree_map(lambda a: a + 0.5 * rng.standard_normal(a.shape), p_lip)


def gains(p, rng, n_pairs=300, horizon=60):
    """Per pair: ||dy||_t / ||du||_t for every prefix t (equal x_0 = 0), and the size
    of du; plus the bound of Definition 3 from different initial states."""
    e, c = ren.direct_to_explicit(p)
    amp = 10.0 ** rng.uniform(-3, 1, n_pairs)
    Ua = 2.0 * rng.standard_normal((horizon, nu, n_pairs))
    Ub = Ua + amp * rng.standard_normal(Ua.shape)
    _, Ya, _ = ren.rollout(e, np.zeros((nx, n_pairs)), Ua)
    _, Yb, _ = ren.rollout(e, np.zeros((nx, n_pairs)), Ub)
    cum = lambda Z: np.cumsum(np.sum(Z ** 2, axis=1), axis=0)        # noqa: E731, (T, pairs)
    prefix_gain = np.sqrt(cum(Ya - Yb) / cum(Ua - Ub))
    # different initial states: sum |dy|^2 <= gamma^2 sum |du|^2 + gamma |dx_0|_P^2
    P, _ = ren.certificate(p, c)
    x0a, x0b = rng.standard_normal((nx, n_pairs)), rng.standard_normal((nx, n_pairs))
    _, Ya, _ = ren.rollout(e, x0a, Ua)
    _, Yb, _ = ren.rollout(e, x0b, Ub)
    kappa = gamma * np.einsum("ip,ij,jp->p", x0a - x0b, P, x0a - x0b)
    slack = gamma ** 2 * cum(Ua - Ub) + kappa - cum(Ya - Yb)
    return prefix_gain, amp, slack / (gamma ** 2 * cum(Ua - Ub) + kappa)


results = {}
for name, q in (("as drawn", p_lip), ("scribbled on", p_scr)):
    e_q, c_q = ren.direct_to_explicit(q)
    P_q, Lam_q = ren.certificate(q, c_q)
    lam_max, tol = ren.lmi_max_eig(ren.iqc_lmi(e_q, P_q, Lam_q, *ren.supply(q),
                                               alpha_bar=q.config.alpha_bar))
    g, amp, rel_slack = gains(q, rng)
    results[name] = (g.max(axis=0), amp)                       # sup over T, per pair
    print(f"{name:12s}: lambda_max(IQC LMI) = {lam_max:.2e}, empirical gain max "
          f"{g.max():.3f} <= gamma = {gamma}, min relative slack with x_0 != x'_0 "
          f"{rel_slack.min():.3f}")
    assert lam_max <= tol, f"{name}: IQC LMI fails, lambda_max {lam_max:.3e} > {tol:.1e}"
    assert g.max() <= gamma, f"{name}: empirical gain {g.max():.4f} > gamma {gamma}"
    assert rel_slack.min() >= -1e-12, f"{name}: Definition 3 bound violated ({rel_slack.min():.2e})"

# %% [markdown]
# Random pairs stay below gamma: the certificate is a worst case over all inputs
# (`tests/theory/test_ren_properties.py` also attacks it by gradient ascent).
#
# ## 6. A general (Q, S, R) REN: incremental passivity
#
# Definition 2 allows any supply sigma(du, dy) = dy^T Q dy + 2 du^T S dy + du^T R du
# with Q < 0. Take Q = -I/2, S = I, R = 0 (so nu = ny). Then sigma = 2 du^T dy - |dy|^2/2,
# and the REN is incrementally *output-strictly passive*. From different initial states,
# the IQC certificate gives sum_{t<=T} sigma_t >= -|x_0 - x'_0|_P^2 for every T.

# %%
Qs, Ss, Rs = -0.5 * np.eye(ny), np.eye(nu), np.zeros((nu, nu))
p_gen = ren.GeneralREN.init(nu, nx, nv, ny, rng, Q=Qs, S=Ss, R=Rs)
e_g, c_g = ren.direct_to_explicit(p_gen)
P_g, Lam_g = ren.certificate(p_gen, c_g)
lam_max, tol = ren.lmi_max_eig(ren.iqc_lmi(e_g, P_g, Lam_g, Qs, Ss, Rs, alpha_bar=1.0))
Ua = 2.0 * rng.standard_normal((horizon, nu, 50))
Ub = Ua + rng.standard_normal(Ua.shape)
x0a, x0b = rng.standard_normal((nx, 50)), rng.standard_normal((nx, 50))
(_, Ya, _), (_, Yb, _) = ren.rollout(e_g, x0a, Ua), ren.rollout(e_g, x0b, Ub)
dU, dY = Ua - Ub, Ya - Yb
supply_sum = np.cumsum(2 * np.sum(dU * dY, axis=1) - 0.5 * np.sum(dY ** 2, axis=1), axis=0)
kappa = np.einsum("ip,ij,jp->p", x0a - x0b, P_g, x0a - x0b)
margin = (supply_sum + kappa).min()
print(f"general REN: lambda_max(IQC LMI) = {lam_max:.2e}, "
      f"min_T,pairs (sum sigma + |dx_0|_P^2) = {margin:.3f} (>= 0)")
assert lam_max <= tol, f"IQC LMI of the general REN fails: {lam_max:.3e} > {tol:.1e}"
assert margin >= -1e-9 * np.abs(supply_sum).max(), f"Definition 2 violated: {margin:.3e}"

# %% [markdown]
# ## 7. Figure
#
# (a) The P-norm distance of the six pairs of section 4, divided by its initial value,
# against alpha_bar^t. (b) The empirical gains of section 5 (each pair's worst horizon T)
# against the size of the input difference, and gamma.

# %%
style.apply_style()
fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(8.0, 3.2))
t = np.arange(horizon + 1)
ax_a.semilogy(t, dist_P / dist_P[0], color=style.wong(1), lw=1.0, alpha=0.8)
ax_a.plot([], [], color=style.wong(1), label="six pairs, one input each")
ax_a.semilogy(t, alpha_bar ** t, "k--", lw=1.2, label=r"bound $\bar\alpha^t$")
ax_a.set(xlabel="time step t", ylabel=r"$|x_t - x'_t|_P\;/\;|x_0 - x'_0|_P$",
         title=rf"(a) contraction, $\bar\alpha$ = {alpha_bar}")
ax_a.legend(loc="lower left")
ax_a.grid(True)
for k, name in enumerate(results):
    g_end, amp = results[name]
    ax_b.semilogx(amp, g_end, ".", ms=3, color=style.wong((5, 1)[k]), label=name)
ax_b.axhline(gamma, color="k", ls="--", lw=1.2, label=r"$\gamma$")
ax_b.set(xlabel=r"input-difference scale (std of $\Delta u$)",
         ylabel=r"$\max_T\;\|\Delta y\|_T / \|\Delta u\|_T$", ylim=(0, 1.35 * gamma),
         title=r"(b) Lipschitz REN, $\gamma$ = 2, 300 pairs each")
ax_b.legend(loc="upper left", ncol=3)
ax_b.grid(True)
fig.savefig(OUT / "01_ren_basics.png", dpi=120)
print("saved", OUT / "01_ren_basics.png")

# %% [markdown]
# ## Take-away
#
# The direct parameterisation puts the certificate in the *structure*: the LMIs of
# Definitions 1-3 hold for every theta (checked here on a random draw and on one with
# noise added to every parameter), so training can move theta freely.
#
# **Next:** Tutorial 2 derives the REN's gradients by hand (the equilibrium layer through
# the implicit function theorem, then backpropagation through time) and takes Adam steps.
