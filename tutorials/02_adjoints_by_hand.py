# %% [markdown]
# # Tutorial 2: Adjoints by hand
#
# youla-ref has no automatic differentiation. Every function has its vector-Jacobian
# product (VJP) written below it, and training backpropagates through time (BPTT) with
# one plain loop. The model is the REN of Tutorial 1 (Sec. VII-A, eq. (36)); item 3 of
# Sec. VII-A is why this works: the direct parameterisation is smooth and unconstrained,
# so plain gradient steps never leave the certified set. Conventions: `docs/notation.md`;
# full derivations: `docs/ren.md`.
#
# Notation: `z_bar` is the cotangent dl/dz of a scalar loss l, with the shape of z.
# (The paper's v-bar and w-bar are the neuron signals, called `v` and `w` here.)
#
# **What you will see:** the VJP of one REN step derived (the equilibrium layer by the
# implicit function theorem) and coded in about 30 lines; checks against the library,
# against central differences (and how to choose their step h), inside BPTT through a
# rollout and through the direct parameterisation; then a few Adam steps.
# Run from the repository root: `python tutorials/02_adjoints_by_hand.py`.

# %%
import dataclasses
from pathlib import Path

import numpy as np

from paper_figures import style  # before pyplot: selects the Agg backend
from youla_ref import bptt, fast, gradcheck, optim, ren, tree

import matplotlib.pyplot as plt

fast.configure()  # one BLAS thread (docs/architecture.md); works after NumPy is imported
np.set_printoptions(precision=4, suppress=True)
OUT = Path(__file__).resolve().parent / "output"
OUT.mkdir(exist_ok=True)


def worst_rel(a, b):
    """The largest relative error over the arrays of two trees (gradcheck.relative_error)."""
    return max(gradcheck.relative_error(x, y) for (_, x), (_, y) in
               zip(tree.leaves(a), tree.leaves(b)))


def as_tree(vjp):
    """(e_bar, x_bar, u_bar) as one parameter tree."""
    return {"e": vjp[0], "x": vjp[1], "u": vjp[2]}


# %% [markdown]
# ## 1. The VJP of one step, derived
#
# One step (x, u) -> (x+, y) of the explicit model is
#
#     v_in = C1 x + D12 u + bv,     v = D11 w + v_in,     w = sigma(v),
#     x+   = A x + B1 w + B2 u + bx,    y = C2 x + D21 w + D22 u + by.
#
# Given x+_bar and y_bar, we undo the step in reverse order.
#
# **Outputs.** w feeds both x+ and y, so its two cotangents add:
# w_bar = B1^T x+_bar + D21^T y_bar.
#
# **The equilibrium layer (implicit function theorem).** Let J = diag(sigma'(v)), with
# sigma' = 1 - w^2 for tanh. Differentiating w = sigma(D11 w + v_in) gives
# dw = J (dD11 w + D11 dw + dv_in), so (I - J D11) dw = J (dD11 w + dv_in).
# I - J D11 is unit lower triangular and hence always invertible: that is the
# well-posedness of Tutorial 1, again. Pair with w_bar and transpose:
#
#     <w_bar, dw> = <J g, dD11 w + dv_in>,    where   (I - D11^T J) g = w_bar.
#
# So v_in_bar = v_bar = J g, and D11_bar = tril_{-1}(v_bar w^T): only the strict lower
# triangle of D11 is a parameter, so the rest of its cotangent is masked to 0.
# I - D11^T J is unit *upper* triangular. Back substitution, from the last neuron
# down, gives g_i = w_bar_i + sum_{k>i} D11[k, i] v_bar_k, and then v_bar_i = sigma'(v_i) g_i.
#
# **Inputs.** x and u feed v_in, x+ and y: x_bar = A^T x+_bar + C2^T y_bar + C1^T v_bar,
# and u_bar = B2^T x+_bar + D22^T y_bar + D12^T v_bar.
#
# **Parameters.** Each matrix M in "out = M in" gets M_bar = out_bar in^T, summed over
# the batch columns. For example A_bar = x+_bar x^T, D21_bar = y_bar w^T and
# C1_bar = v_bar x^T. A bias gets the row sums of its output's cotangent.

# %%
def step_vjp_by_hand(e, x, u, x_next_bar, y_bar):
    """(e_bar, x_bar, u_bar) of one tanh REN step; x (nx, B), u (nu, B)."""
    nv = e.D11.shape[0]
    v_in = e.C1 @ x + e.D12 @ u + e.bv                  # forward again, keeping w
    w = np.zeros_like(v_in)
    for i in range(nv):
        w[i] = np.tanh(e.D11[i, :i] @ w[:i] + v_in[i])
    w_bar = e.B1.T @ x_next_bar + e.D21.T @ y_bar       # w feeds x+ and y
    J = 1.0 - w ** 2                                    # sigma'(v) for tanh
    v_bar = np.zeros_like(w)
    for i in reversed(range(nv)):                       # (I - D11^T J) g = w_bar
        v_bar[i] = J[i] * (w_bar[i] + e.D11[i + 1:, i] @ v_bar[i + 1:])
    x_bar = e.A.T @ x_next_bar + e.C2.T @ y_bar + e.C1.T @ v_bar
    u_bar = e.B2.T @ x_next_bar + e.D22.T @ y_bar + e.D12.T @ v_bar
    rows = lambda z: z.sum(axis=1, keepdims=True)       # noqa: E731, bias cotangents
    e_bar = ren.ExplicitREN(
        A=x_next_bar @ x.T, B1=x_next_bar @ w.T, B2=x_next_bar @ u.T, bx=rows(x_next_bar),
        C1=v_bar @ x.T, D11=np.tril(v_bar @ w.T, -1), D12=v_bar @ u.T, bv=rows(v_bar),
        C2=y_bar @ x.T, D21=y_bar @ w.T, D22=y_bar @ u.T, by=rows(y_bar))
    return e_bar, x_bar, u_bar


# %% [markdown]
# ## 2. Check it against the library
#
# A Lipschitz REN (the paper's gammaREN), with noise added to every direct parameter so
# that no entry is structurally special. The test loss l = <x+, Xw> + <y, Yw> has
# x+_bar = Xw and y_bar = Yw.

# %%
nu, nx, nv, ny, batch = 2, 3, 5, 2, 4
rng = np.random.default_rng(0)
p = ren.LipschitzREN.init(nu, nx, nv, ny, rng, gamma=2.0)
p = tree.tree_map(lambda a: a + 0.3 * rng.standard_normal(a.shape), p)
e, e_cache = ren.direct_to_explicit(p)
x, u = rng.standard_normal((nx, batch)), rng.standard_normal((nu, batch))
Xw, Yw = rng.standard_normal((nx, batch)), rng.standard_normal((ny, batch))

hand = step_vjp_by_hand(e, x, u, Xw, Yw)
x_next, y, step_cache = ren.step(e, x, u)
lib = ren.step_vjp(Xw, Yw, step_cache)
err_lib = worst_rel(as_tree(hand), as_tree(lib))
print(f"hand step VJP vs ren.step_vjp: worst relative error {err_lib:.1e}")
assert err_lib <= 1e-12, f"hand and library step VJPs differ: {err_lib:.2e}"

# the implicit-function formula with a dense solve: v_in_bar = J (I - D11^T J)^-1 w_bar
w, J = step_cache.eq.w, 1.0 - step_cache.eq.w ** 2
w_bar = e.B1.T @ Xw + e.D21.T @ Yw
v_in_bar = ren.equilibrium_input_vjp(w_bar, step_cache.eq)
dense = np.stack([J[:, k] * np.linalg.solve(np.eye(nv) - e.D11.T * J[:, k], w_bar[:, k])
                  for k in range(batch)], axis=1)
print(f"back substitution vs dense solve: {gradcheck.relative_error(v_in_bar, dense):.1e}")
assert gradcheck.relative_error(v_in_bar, dense) <= 1e-12, "IFT solve disagrees"

# %% [markdown]
# ## 3. Central differences, and how to choose h
#
# `gradcheck.entrywise_error` perturbs every scalar of (e, x, u) by +-h, forms
# (l(theta + h) - l(theta - h)) / 2h, and reports the worst error per array, relative to
# that array's largest entry. D11 is masked to its strict lower triangle inside the loss,
# as the model would do. Two errors compete. Truncation error is (h^2/6) l''', which falls
# with slope 2 on a log-log plot. Rounding error is about (machine epsilon) |l| / h, which
# grows as h shrinks. Their sum is a V with its minimum near h ~ 1e-5.

# %%
mask = np.tril(np.ones((nv, nv)), -1)


def step_loss(th):
    ee = dataclasses.replace(th["e"], D11=th["e"].D11 * mask)
    xn, yy, _ = ren.step(ee, th["x"], th["u"])
    return np.vdot(xn, Xw) + np.vdot(yy, Yw)


theta, grad = {"e": e, "x": x, "u": u}, as_tree(hand)
hs = 10.0 ** -np.arange(1.0, 10.01)                     # 1e-1 .. 1e-10
fd_err = np.array([gradcheck.entrywise_error(step_loss, grad, theta, h=h) for h in hs])
best = int(np.argmin(fd_err))
slope = np.polyfit(np.log10(hs[:3]), np.log10(fd_err[:3]), 1)[0]   # h in [1e-3, 1e-1]
slope_small = np.polyfit(np.log10(hs[-4:]), np.log10(fd_err[-4:]), 1)[0]  # [1e-10, 1e-7]
print("h      :", " ".join(f"{h:7.0e}" for h in hs))
print("rel err:", " ".join(f"{v:7.1e}" for v in fd_err))
print(f"best h = {hs[best]:.0e} with error {fd_err[best]:.1e}; slopes: {slope:.2f} for "
      f"large h, {slope_small:.2f} for small h")
assert fd_err[best] <= 1e-7, f"central differences disagree at the best h: {fd_err[best]:.2e}"
assert 0 < best < len(hs) - 1, f"the error minimum is at an end of the h range (h = {hs[best]})"
assert 1e-6 <= hs[best] <= 1e-4, f"best h = {hs[best]:.0e}, expected near 1e-5"
assert 1.7 < slope < 2.3, f"truncation slope {slope:.2f}, expected about 2"
assert -1.5 < slope_small < -0.5, f"rounding slope {slope_small:.2f}, expected about -1"
assert fd_err[-1] > 100 * fd_err[best], "rounding error should dominate at h = 1e-10"

# %% [markdown]
# ## 4. Backpropagation through time
#
# A rollout runs the step T times. Its adjoint runs the step VJP backwards in time and
# carries lam_t = x_t_bar, the cotangent of the state: lam_T = 0 (x_T is not in the loss)
# and lam_t = x_bar of step t given (lam_{t+1}, Y_bar_t). The parameter cotangent is the
# sum over steps. The loss tracks a reference: l = 0.5 mean((y_t - r_t)^2), so
# Y_bar_t = (y_t - r_t) / (number of entries).

# %%
horizon = 10
U = rng.standard_normal((horizon, nu, batch))
Ref = rng.standard_normal((horizon, ny, batch))
x0 = rng.standard_normal((nx, batch))
X, Y, roll_cache = ren.rollout(e, x0, U)
Y_bar = (Y - Ref) / Y.size

lam, e_bar, U_bar = np.zeros((nx, batch)), tree.zeros_like(e), np.zeros_like(U)
for t in reversed(range(horizon)):                      # the reverse loop, by hand
    e_t, lam, U_bar[t] = step_vjp_by_hand(e, X[t], U[t], lam, Y_bar[t])
    e_bar = tree.add(e_bar, e_t)
x0_bar = lam

e_lib, x0_lib, U_lib = ren.rollout_vjp(None, Y_bar, roll_cache)          # folded products
e_loop, x0_loop, U_loop = bptt.bptt(ren.step_vjp, roll_cache.steps, list(Y_bar),
                                    np.zeros((nx, batch)))              # the generic loop
err_roll = max(worst_rel(e_bar, e_lib), gradcheck.relative_error(x0_bar, x0_lib),
               gradcheck.relative_error(U_bar, U_lib))
err_loop = max(worst_rel(e_bar, e_loop), gradcheck.relative_error(x0_bar, x0_loop),
               gradcheck.relative_error(U_bar, np.stack(U_loop)))
print(f"hand BPTT vs ren.rollout_vjp {err_roll:.1e}, vs bptt.bptt(ren.step_vjp) {err_loop:.1e}")
assert err_roll <= 1e-12 and err_loop <= 1e-12, "hand BPTT disagrees with the library"

# %% [markdown]
# ## 5. Through the direct parameterisation
#
# Training moves the direct parameters theta, not the explicit model. The explicit
# model is fixed over the window, so `ren.direct_to_explicit_vjp` pulls the summed
# e_bar back to theta once (its derivation, solve by solve, is `docs/ren.md`, section 4.2).
# We check the whole chain theta -> e -> rollout -> loss entrywise with central
# differences (h = 1e-6).
#
# One property is exact: under the polar form, H0 depends on X only through
# X / |X|_F, so scaling X changes nothing, and the gradient is orthogonal to X.

# %%
def tracking_loss(q, U, Ref, x0):
    e, _ = ren.direct_to_explicit(q)
    _, Y, _ = ren.rollout(e, x0, U)
    return 0.5 * np.mean((Y - Ref) ** 2)


p_bar = ren.direct_to_explicit_vjp(e_bar, e_cache)
err_direct = gradcheck.entrywise_error(lambda q: tracking_loss(q, U, Ref, x0), p_bar, p)
cos_X = abs(np.vdot(p_bar.X, p.X)) / (np.linalg.norm(p_bar.X) * np.linalg.norm(p.X))
print(f"direct parameters ({tree.size(p)} scalars): worst entrywise error {err_direct:.1e}; "
      f"|cos(X_bar, X)| = {cos_X:.1e}")
assert err_direct <= 1e-6, f"direct-parameter gradient: central-difference error {err_direct:.2e}"
assert cos_X <= 1e-12, f"polar invariance: X_bar is not orthogonal to X ({cos_X:.2e})"

# %% [markdown]
# ## 6. A few Adam steps
#
# The gradient is all that training needs. The REN learns to imitate a stable linear
# system, r_{t+1} = 0.8 r_t + 0.5 M u_t, over 30-step rollouts of 8 sequences. Each update
# clips every gradient array to norm <= 1 (`optim.clip_per_array`, as in training) and
# takes one Adam step (`optim.adam_update`). The parameters are unconstrained, so the
# trained model is still a 2-Lipschitz REN: there is nothing to project.

# %%
U_tr = rng.standard_normal((30, nu, 8))
M = np.array([[1.0, -0.6], [0.3, 0.8]])
Ref_tr = np.zeros((30, ny, 8))
for t in range(29):
    Ref_tr[t + 1] = 0.8 * Ref_tr[t] + 0.5 * M @ U_tr[t]
x0_tr = np.zeros((nx, 8))


def loss_and_grad(q):
    e, c = ren.direct_to_explicit(q)
    _, Y, rc = ren.rollout(e, x0_tr, U_tr)
    e_bar, _, _ = ren.rollout_vjp(None, (Y - Ref_tr) / Y.size, rc)
    return 0.5 * np.mean((Y - Ref_tr) ** 2), ren.direct_to_explicit_vjp(e_bar, c)


q, adam, losses = p, optim.adam_init(p), []
for k in range(150):
    loss, g = loss_and_grad(q)
    losses.append(loss)
    q, adam = optim.adam_update(q, optim.clip_per_array(g, max_norm=1.0), adam,
                                learning_rate=1e-2)
e_q, c_q = ren.direct_to_explicit(q)
P_q, Lam_q = ren.certificate(q, c_q)
lam_max, tol = ren.lmi_max_eig(ren.iqc_lmi(e_q, P_q, Lam_q, *ren.supply(q), alpha_bar=1.0))
print(f"Adam: loss {losses[0]:.4f} -> {losses[-1]:.4f} in {len(losses)} steps; "
      f"IQC LMI after training lambda_max = {lam_max:.2e}")
assert losses[-1] < 0.2 * losses[0], f"loss did not fall enough: {losses[0]:.4f} -> {losses[-1]:.4f}"
assert lam_max <= tol, f"trained REN lost its certificate: {lam_max:.3e} > {tol:.1e}"

# %% [markdown]
# ## 7. Figure
#
# (a) The central-difference error of section 3 against h: the V of truncation (slope 2)
# and rounding (slope -1), with guide lines of both slopes drawn a decade above the data.
# (b) The Adam loss curve of section 6.

# %%
style.apply_style()
fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(8.0, 3.2))
ax_a.loglog(hs, fd_err, "o-", color=style.wong(1), ms=4, label="worst entrywise error")
ax_a.loglog(hs[:4], 10 * fd_err[0] * (hs[:4] / hs[0]) ** 2, "k--", lw=1.0,
            label=r"slope 2: truncation")
ax_a.loglog(hs[-4:], 10 * fd_err[-1] * (hs[-4:] / hs[-1]) ** -1, "k:", lw=1.2,
            label=r"slope $-1$: rounding")
ax_a.loglog(hs[best], fd_err[best], "o", color=style.wong(6), ms=7, mfc="none",
            label=f"best h = {hs[best]:.0e}")
ax_a.set(xlabel="finite-difference step h (dimensionless)", ylabel="relative error",
         title="(a) central differences of one REN step", ylim=(3e-11, 1e5))
ax_a.legend(loc="upper center", ncol=2, fontsize="small", columnspacing=1.0)
ax_a.grid(True)
ax_b.semilogy(np.arange(len(losses)), losses, color="k")
ax_b.set(xlabel="Adam step", ylabel=r"tracking loss $\frac{1}{2}\,$mean$(y - r)^2$",
         title=r"(b) training a $\gamma$REN, $\gamma$ = 2")
ax_b.grid(True)
fig.savefig(OUT / "02_adjoints_by_hand.png", dpi=120)
print("saved", OUT / "02_adjoints_by_hand.png")

# %% [markdown]
# ## Take-away
#
# Each block needs one step and one step VJP; BPTT is the step VJP run backwards in
# time, and the direct parameterisation's VJP is applied once per window. The same
# contract holds for every block of the closed loop (`docs/architecture.md`), and
# `youla_ref.bptt.bptt` is the one reverse loop.
#
# **Next:** Tutorial 3 puts a REN into the Youla architecture on an LTI plant.
