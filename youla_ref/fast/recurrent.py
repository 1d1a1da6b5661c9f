"""Training windows of the LSTM, MLP and REN policies in a linear loop: window buffers.

The reference window (:func:`youla_ref.loop.loss_and_grad` with an :mod:`youla_ref.lstm`
or :mod:`youla_ref.mlp` model) runs the generic closed-loop step and keeps one cache of
fresh arrays per step, which ``params_vjp`` stacks afterwards. The cart-pole's
Residual-LSTM and black-box LSTM and MLP (Figs 10-13) spend their time in the model's
matrix products and ``tanh`` evaluations, so here everything else is cut down to what
those need:

* **the model** (:class:`LSTMWindow`, :class:`MLPWindow`) writes each step's signals
  into buffers allocated once per window shape and reused, laid out so that one step's
  slice of each model is contiguous. The gate pre-activations of the LSTM are one
  product ``[A B bx] [h; r; 1]`` per step, with the rows of the sigmoid gates scaled by
  1/2 (exactly), so that one ``tanh`` over all four gates gives them all, sigmoid(z) =
  (1 + tanh(z / 2)) / 2; the derivatives of the gates come from the stored gate
  values; the parameter cotangent ``[A_bar B_bar bx_bar]`` (the bias from the
  constant row 1) is accumulated by a BLAS ``dgemm`` with beta = 1 while each step's
  cotangent is still in cache. The MLP keeps its signals and cotangents batch by
  feature, so that each parameter cotangent is one product over the whole window. A
  REN is :class:`youla_ref.fast.window.LoopWindow` (the window of
  :mod:`youla_ref.fast.window` with its state kept in its buffers);
* **the loop** (:func:`port`) is the linear closed loop around the model, composed as
  the fused REN loop of :mod:`.fused` composes it, one product per step on the models of
  an ensemble side by side (the loop's matrices are theirs alike), the noise terms of
  the whole window formed in one product each, and the stage costs and their cotangents
  evaluated for the whole window at once; a per-sample plant (one pole mass per batch
  column) is one ``einsum`` per step.

The results are those of the reference to rounding (``tests/unit/test_fast.py``: loss,
every gradient array and the final state to 1e-12, one model and an ensemble).
Measured with ``python benchmarks/bench_cartpole.py --architectures fl bb_mlp bb_lstm
--reference --repeats 7`` (shared 2-core Intel(R) Xeon(R) Processor @ 2.00GHz, BLAS 1
thread, 6-seed ensemble, batch 64, 200 steps, medians of 7 interleaved rounds), a window
takes 1.55x (fl, 3.32 s against 5.13 s), 1.68x (bb_mlp, 3.18 s against 5.34 s) and
1.64x (bb_lstm, 3.73 s against 6.12 s) less time than the reference's, 1.03-1.14 times
the time of its matrix products and tanh evaluations alone, against 1.67-1.78 times for
the reference (medians of the rounds' own ratios).

:func:`youla_ref.fast.loss_and_grad` takes this path whenever :func:`supports` says so.
"""
from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
from scipy.linalg.blas import dgemm

from .. import blocks, loop, lstm, mlp, models, ren, tree
from .window import LoopWindow, buffers
from ..arrays import T

__all__ = ["supports", "Port", "port", "LSTMWindow", "MLPWindow", "loss_and_grad", "columns",
           "per_model", "check_inputs"]


def supports(task: Any, policy: Any, theta: Any) -> bool:
    """True for LSTM, MLP or REN parameters (one model or one ensemble axis) in a loop of
    a LinearPlant (shared or per sample), a LinearObserver (unless black-box), a
    QuadraticCost and linear filters, without the known input eta."""
    return ((isinstance(theta, ren.DirectREN)            # one ensemble axis at most
             or isinstance(theta, (lstm.LSTM, mlp.MLP)) and len(theta.lead) <= 1)
            and not task.n_eta and not policy.eta_to_model
            and isinstance(task.plant, blocks.LinearPlant)
            and isinstance(task.cost, blocks.QuadraticCost)
            and (policy.architecture == "blackbox"
                 or isinstance(task.observer, blocks.LinearObserver)))


# ---------------------------------------------------------------------------------
# The loop around the model
# ---------------------------------------------------------------------------------

class Port(NamedTuple):
    """The linear loop seen from the model, z = [x; xhat; s2; s1], nu = [w; v]::

        r  = Er z + Fr nu                 (the model's input)
        u  = Eu z + Fu nu + Du out        (the control; out = the model's output)
        z+ = Ez z + Fz nu + Gz out  (+ A(column) x on the rows of x, per-sample plant)
    """

    Er: np.ndarray
    Fr: np.ndarray
    Eu: np.ndarray
    Fu: np.ndarray
    Du: np.ndarray
    Ez: np.ndarray
    Fz: np.ndarray
    Gz: np.ndarray
    A_cols: np.ndarray | None   # (nx, nx, B) per-sample plant matrices, or None
    parts: dict                 # name -> slice of z


def _row(items, widths, rows):
    """One block row of matrices (None = zeros) over the parts of z."""
    return np.concatenate([np.zeros((rows, w)) if M is None else M
                           for M, w in zip(items, widths)], axis=1)


def port(task: Any, policy: Any, n_out: int) -> Port:
    """The :class:`Port` of the loop of ``task`` and ``policy`` around a model with
    ``n_out`` outputs (the step order of :func:`youla_ref.loop.step`)."""
    arch = policy.architecture
    P = task.plant
    nx, nu, nw, ny = P.sizes
    W2 = loop.filter_or_identity(policy.W2, ny)
    W1 = loop.filter_or_identity(policy.W1, n_out)
    no = 0 if arch == "blackbox" else task.observer.nx
    widths = (nx, no, W2.sizes[0], W1.sizes[0])
    offsets = np.cumsum((0,) + widths)
    parts = {k: slice(int(offsets[i]), int(offsets[i + 1]))
             for i, k in enumerate(("x", "xhat", "s2", "s1"))}
    Fy = np.concatenate([np.zeros((ny, nw)), np.eye(ny)], axis=1)
    Ey = _row([P.C, None, None, None], widths, ny)                     # y = C x + v
    Ee = Ey - _row([None, task.observer.C, None, None], widths, ny) if arch == "youla" else Ey
    Er = W2.D @ Ee + _row([None, None, W2.C, None], widths, W2.C.shape[0])
    Fr = W2.D @ Fy
    Eut = _row([None, None, None, W1.C], widths, W1.C.shape[0])        # utilde = C1 s1 + D1 out
    if arch == "blackbox":
        Eu, Fu = Eut, np.zeros((nu, nw + ny))
    else:                                                              # u = Kx xhat + Ky y + utilde
        Eu = _row([None, task.base.Kx, None, None], widths, nu) + task.base.Ky @ Ey + Eut
        Fu = task.base.Ky @ Fy
    Du = W1.D
    rows_E = [_row([None if P.per_sample else P.A, None, None, None], widths, nx) + P.B @ Eu]
    rows_F = [P.B @ Fu + np.concatenate([P.Bw, np.zeros((nx, ny))], axis=1)]
    rows_G = [P.B @ Du]
    if no:
        O = task.observer
        rows_E.append(_row([None, O.A - O.L @ O.C, None, None], widths, no) + O.B @ Eu
                      + O.L @ Ey)
        rows_F.append(O.B @ Fu + O.L @ Fy)
        rows_G.append(O.B @ Du)
    rows_E.append(_row([None, None, W2.A, None], widths, W2.sizes[0]) + W2.B @ Ee)
    rows_F.append(W2.B @ Fy)
    rows_G.append(np.zeros((W2.sizes[0], n_out)))
    rows_E.append(_row([None, None, None, W1.A], widths, W1.sizes[0]))
    rows_F.append(np.zeros((W1.sizes[0], nw + ny)))
    rows_G.append(W1.B)
    A_cols = np.ascontiguousarray(np.moveaxis(P.A, 0, -1)) if P.per_sample else None
    return Port(Er=Er, Fr=Fr, Eu=Eu, Fu=Fu, Du=Du, Ez=np.concatenate(rows_E),
                Fz=np.concatenate(rows_F), Gz=np.concatenate(rows_G), A_cols=A_cols,
                parts=parts)


# ---------------------------------------------------------------------------------
# Window buffers
# ---------------------------------------------------------------------------------

def _accumulate(acc: list, cotangent: np.ndarray, signal: np.ndarray) -> None:
    """acc[l] += cotangent[l] @ signal[l]^T for every model l (acc[l] Fortran-ordered),
    one BLAS call each, without temporaries."""
    for a, c, s in zip(acc, cotangent, signal):
        dgemm(1.0, c.T, s.T, beta=1.0, c=a, trans_a=1, overwrite_c=1)


def _product(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a b; of inner size 1 (the cotangent of a single output) an outer product,
    which a broadcast multiply forms faster than a matrix product."""
    if a.shape[-1] == 1:
        np.multiply(a, b, out=out)
    else:
        np.matmul(a, b, out=out)


def _accumulator(L: int, rows: int, cols: int) -> list:
    return [np.zeros((rows, cols), order="F") for _ in range(L)]


class LSTMWindow:
    """One window of an LSTM (lead (L,)) in buffers: :meth:`step` t = 0, 1, ..., T-1,
    then :meth:`step_vjp` t = T-1, ..., 0, then :meth:`params_vjp`.

    Buffers (time first): ``X[t] = [h_t; r_t; 1]`` (L, nh + nu + 1, B), ``gates[t] = [f;
    i; o; g]`` (L, 4 nh, B), ``c[t]`` (L, nh, B), ``tc[t] = tanh(c_{t+1})``. The loop
    writes r_t into :meth:`input` before step t.
    """

    def __init__(self, p: lstm.LSTM, q0: np.ndarray, horizon: int):
        L, n, nu = p.A.shape[0], p.nh, p.nu
        B, k = q0.shape[-1], p.nh + p.nu + 1
        self.n, self.nu, self.k = n, nu, k
        W = np.concatenate([p.A, p.B, p.bx], axis=-1)                  # z = W [h; r; 1]
        self.W_in = T(W[..., :n + nu])                          # [h_bar; r_bar] = W_in z_bar
        self.W_gates = W.copy()
        self.W_gates[:, :3 * n] *= 0.5                                  # exact: sigmoid via tanh
        self.C, self.by, self.C_T = p.C, p.by, np.ascontiguousarray(T(p.C))
        buf = buffers(dict(X=(horizon + 1, L, k, B), gates=(horizon, L, 4 * n, B),
                            c=(horizon + 1, L, n, B), tc=(horizon, L, n, B),
                            tmp=(L, n, B), sig=(L, 3 * n, B), z_bar=(L, 4 * n, B),
                            h_bar=(L, n, B), c_bar=(L, n, B), hr_bar=(L, n + nu, B)))
        self.X, self.gates, self.c, self.tc = buf["X"], buf["gates"], buf["c"], buf["tc"]
        self.tmp, self.sig, self.z_bar = buf["tmp"], buf["sig"], buf["z_bar"]
        self.h_bar, self.c_bar, self.hr_bar = buf["h_bar"], buf["c_bar"], buf["hr_bar"]
        self.X[:, :, k - 1, :] = 1.0
        self.X[horizon, :, n:n + nu, :] = 0.0                           # r_T: never an input
        self.X[0, :, :n] = q0[:, :n]
        self.c[0] = q0[:, n:]
        self.horizon = horizon
        self.acc_W = _accumulator(L, 4 * n, k)                          # [A_bar B_bar bx_bar]
        self.acc_C = _accumulator(L, p.ny, k)                           # [C_bar . by_bar]

    def input(self, t: int) -> np.ndarray:
        """The slot of r_t, (L, nu, B)."""
        return self.X[t, :, self.n:self.n + self.nu]

    def step(self, t: int, out: np.ndarray) -> None:
        """Step t (lstm.step): writes h_{t+1}, c_{t+1}, the gates, and out_t into ``out``."""
        n = self.n
        z = self.gates[t]
        np.matmul(self.W_gates, self.X[t], out=z)
        np.tanh(z, out=z)
        s = z[:, :3 * n]
        np.multiply(s, 0.5, out=s)
        np.add(s, 0.5, out=s)                                           # f, i, o
        f, i, o, g = z[:, :n], z[:, n:2 * n], z[:, 2 * n:3 * n], z[:, 3 * n:]
        c_next = self.c[t + 1]
        np.multiply(f, self.c[t], out=c_next)
        np.multiply(i, g, out=self.tmp)
        np.add(c_next, self.tmp, out=c_next)                            # c+ = f c + i g
        tc = self.tc[t]
        np.tanh(c_next, out=tc)
        h_next = self.X[t + 1, :, :n]
        np.multiply(o, tc, out=h_next)                                  # h+ = o tanh(c+)
        np.matmul(self.C, h_next, out=out)
        np.add(out, self.by, out=out)                                   # out = C h+ + by

    def state(self, t: int) -> np.ndarray:
        """q_t = [h_t; c_t], (L, 2 nh, B), a copy."""
        return np.concatenate([self.X[t, :, :self.n], self.c[t]], axis=-2)

    def step_vjp(self, t: int, out_bar: np.ndarray) -> np.ndarray:
        """Adjoint of step t (lstm.step_vjp_signals with the parameter products folded
        in); the cotangent of q_{t+1} is the one the previous call left (0 at t = T-1).
        Returns r_bar_t (L, nu, B), a view valid until the next call."""
        n = self.n
        if t == self.horizon - 1:
            self.hr_bar[:, :n] = 0.0
            self.c_bar[...] = 0.0
        f, i, o, g = (self.gates[t, :, j * n:(j + 1) * n] for j in range(4))
        tc, h_next, tmp = self.tc[t], self.X[t + 1, :, :n], self.tmp
        zb = self.z_bar
        zf, zi, zo, zg = (zb[:, j * n:(j + 1) * n] for j in range(4))
        hb, cb = self.h_bar, self.c_bar
        # h+ feeds out = C h+ + by and q+: cotangents add
        _product(self.C_T, out_bar, hb)
        np.add(hb, self.hr_bar[:, :n], out=hb)
        # h+ = o tanh(c+): o_bar, and c+'s cotangent gains h_bar o (1 - tanh(c+)^2)
        np.multiply(hb, tc, out=zo)
        np.multiply(h_next, tc, out=tmp)
        np.subtract(o, tmp, out=tmp)                                    # o (1 - tanh(c+)^2)
        np.multiply(tmp, hb, out=tmp)
        np.add(cb, tmp, out=cb)
        # c+ = f c + i g
        np.multiply(cb, self.c[t], out=zf)                              # f_bar
        np.multiply(cb, g, out=zi)                                      # i_bar
        np.multiply(g, g, out=zg)
        np.subtract(1.0, zg, out=zg)
        np.multiply(zg, i, out=zg)
        np.multiply(zg, cb, out=zg)                                     # g_bar (1 - g^2)
        # sigmoid'(z) = s (1 - s) from the stored gates
        s = self.gates[t, :, :3 * n]
        np.multiply(s, s, out=self.sig)
        np.subtract(s, self.sig, out=self.sig)
        np.multiply(zb[:, :3 * n], self.sig, out=zb[:, :3 * n])
        np.multiply(cb, f, out=cb)                                      # c_bar for step t-1
        # z = W [h; r; 1]: the input cotangents, and the parameter cotangents folded in
        np.matmul(self.W_in, zb, out=self.hr_bar)
        _accumulate(self.acc_W, zb, self.X[t])
        _accumulate(self.acc_C, out_bar, self.X[t + 1])
        return self.hr_bar[:, n:]

    def params_vjp(self) -> lstm.LSTM:
        n, nu, k = self.n, self.nu, self.k
        W = np.stack(self.acc_W)
        Cb = np.stack(self.acc_C)
        return lstm.LSTM(A=np.ascontiguousarray(W[..., :n]),
                         B=np.ascontiguousarray(W[..., n:n + nu]),
                         C=np.ascontiguousarray(Cb[..., :n]),
                         bx=np.ascontiguousarray(W[..., k - 1:]),
                         by=np.ascontiguousarray(Cb[..., k - 1:]))


class MLPWindow:
    """One window of a delay-line MLP (lead (L,)) in buffers, the same protocol as
    :class:`LSTMWindow`.

    The signals are kept transposed, batch by feature, model first: ``Z[l, t] = [z_t;
    1]^T`` (B, nz + 1) with z_t = [r_t; q_t], ``H1[l, t] = [h1; 1]^T``, ``H2[l, t] = [h2;
    1]^T``, and the pre-activation cotangents ``A1[l, t] = [a1_bar; 0]^T`` (B, n1 + 1),
    ``A2``, ``A3``. One step is then a contiguous block of each model's rows, and a model's
    whole window a contiguous (T B, .) matrix, so that each parameter cotangent is one
    product for the window, ``[W1_bar b1_bar] = A1^T Z`` (as in :func:`mlp.params_vjp`).
    relu'(a) is read from h = relu(a) > 0.
    """

    def __init__(self, p: mlp.MLP, q0: np.ndarray, horizon: int):
        L, B = p.W1.shape[0], q0.shape[-1]
        (n1, n2), nu, ny, d = p.widths, p.nu, p.ny, p.delays
        nz = d * (nu + ny)
        self.nu, self.ny, self.d, self.nz, self.n1, self.n2 = nu, ny, d, nz, n1, n2
        self.W1, self.W2, self.W3 = p.W1, p.W2, p.W3
        self.W1_in = T(np.concatenate([p.W1, p.b1], axis=-1))           # a1^T = [z; 1]^T W1_in
        self.W2_in = T(np.concatenate([p.W2, p.b2], axis=-1))
        self.W3_out = np.concatenate([p.W3, p.b3], axis=-1)             # out = W3_out [h2; 1]
        buf = buffers(dict(Z=(L, horizon, B, nz + 1), H1=(L, horizon, B, n1 + 1),
                            H2=(L, horizon, B, n2 + 1), A1=(L, horizon, B, n1 + 1),
                            A2=(L, horizon, B, n2 + 1), A3=(L, horizon, B, ny),
                            z_bar=(L, B, nz), q_bar=(L, B, nz - nu)))
        self.Z, self.H1, self.H2 = buf["Z"], buf["H1"], buf["H2"]
        self.A1, self.A2, self.A3 = buf["A1"], buf["A2"], buf["A3"]
        self.z_bar, self.q_bar = buf["z_bar"], buf["q_bar"]
        self.Z[..., nz] = 1.0                                           # the bias columns
        self.H1[..., n1] = 1.0
        self.H2[..., n2] = 1.0
        # A1, A2 get a last column of zeros, so that relu and relu' act on whole rows
        # (contiguous, twice as fast as the first n columns): relu(1) = 1, 0 * 1 = 0
        self.A1[..., n1] = 0.0
        self.A2[..., n2] = 0.0
        self.Z[:, 0, :, nu:nz] = T(q0)
        # np.maximum with an array of zeros is faster than with the scalar 0.0
        self.zeros1, self.zeros2 = np.zeros((L, B, n1 + 1)), np.zeros((L, B, n2 + 1))
        self.horizon, self.out_last = horizon, None

    def input(self, t: int) -> np.ndarray:
        """The slot of r_t, (L, nu, B)."""
        return T(self.Z[:, t, :, :self.nu])

    def _shift(self, t: int, out: np.ndarray, q: np.ndarray) -> None:
        """q_{t+1}^T (L, B, nq) from z_t and out_t (mlp.step's shift), written into ``q``."""
        nu, ny, k = self.nu, self.ny, (self.d - 1) * self.nu
        z = self.Z[:, t]
        q[..., :k] = z[..., :k]                                         # r_t .. r_{t-d+2}
        q[..., k:k + ny] = T(out)                                       # out_t
        q[..., k + ny:] = z[..., nu + k:nu + k + (self.d - 1) * ny]     # out_{t-1} ..

    def step(self, t: int, out: np.ndarray) -> None:
        """Step t (mlp.step): the network on z_t, then q_{t+1} into z_{t+1}."""
        H1, H2 = self.H1[:, t], self.H2[:, t]
        np.matmul(self.Z[:, t], self.W1_in, out=H1[..., :self.n1])
        np.maximum(H1, self.zeros1, out=H1)
        np.matmul(H1, self.W2_in, out=H2[..., :self.n2])
        np.maximum(H2, self.zeros2, out=H2)
        np.matmul(self.W3_out, T(H2), out=out)
        self.out_last = out
        if t + 1 < self.horizon:
            self._shift(t, out, self.Z[:, t + 1, :, self.nu:self.nz])

    def state(self, t: int) -> np.ndarray:
        """q_t (L, nq, B), a copy (t = T: shifted from the last step)."""
        if t < self.horizon:
            return np.ascontiguousarray(T(self.Z[:, t, :, self.nu:self.nz]))
        q = np.empty(self.q_bar.shape)
        self._shift(t - 1, self.out_last, q)
        return np.ascontiguousarray(T(q))

    def step_vjp(self, t: int, out_bar: np.ndarray) -> np.ndarray:
        """Adjoint of step t (mlp.step_vjp_signals, transposed); the cotangents are
        stored for :meth:`params_vjp`. Returns r_bar_t (L, nu, B), a view valid until the
        next call."""
        nu, ny, d = self.nu, self.ny, self.d
        k = (d - 1) * nu
        q_bar = self.q_bar                                              # q_{t+1}'s cotangent
        if t == self.horizon - 1:
            q_bar[...] = 0.0
        a3b, A2, A1, zb = self.A3[:, t], self.A2[:, t], self.A1[:, t], self.z_bar
        a2b, a1b = A2[..., :self.n2], A1[..., :self.n1]
        # out feeds the output and the delay line: cotangents add
        np.add(T(out_bar), q_bar[..., k:k + ny], out=a3b)
        _product(a3b, self.W3, a2b)                                     # h2_bar^T
        np.multiply(A2, self.H2[:, t] > 0.0, out=A2)                    # relu'
        np.matmul(a2b, self.W2, out=a1b)
        np.multiply(A1, self.H1[:, t] > 0.0, out=A1)
        np.matmul(a1b, self.W1, out=zb)
        zb[..., :k] += q_bar[..., :k]                                   # the shift's r rows
        zb[..., nu + k:nu + k + (d - 1) * ny] += q_bar[..., k + ny:]    # and its out rows
        q_bar[...] = zb[..., nu:]
        return T(zb[..., :nu])

    def params_vjp(self) -> mlp.MLP:
        """[W_bar b_bar] = A^T [signal; 1]^T for each layer, one product over the window."""
        def window(M):                                          # (L, T, B, n) -> (L, T B, n)
            return M.reshape(M.shape[0], -1, M.shape[-1])

        def split(A, S, rows):
            M = T(window(A)) @ window(S)
            return (np.ascontiguousarray(M[..., :rows, :-1]),
                    np.ascontiguousarray(M[..., :rows, -1:]))

        (W1, b1), (W2, b2), (W3, b3) = (split(self.A1, self.Z, self.n1),
                                        split(self.A2, self.H1, self.n2),
                                        split(self.A3, self.H2, self.ny))
        return mlp.MLP(W1=W1, b1=b1, W2=W2, b2=b2, W3=W3, b3=b3, delays=self.d)


# ---------------------------------------------------------------------------------
# The window loss and its gradient
# ---------------------------------------------------------------------------------

def check_inputs(task, theta, rows: dict, state0, W, V) -> None:
    """The reference's entry checks: valid parameters, a finite state0 whose fields have
    ``rows`` rows (q: the model's state) with the models' lead axes, finite noise."""
    models.validate(theta)
    if not isinstance(state0, loop.LoopState):
        raise TypeError(f"state0 must be a loop.LoopState (from loop.initial_state), got "
                        f"{type(state0).__name__}")
    lead = theta.lead
    B = state0.x.shape[-1] if isinstance(state0.x, np.ndarray) else None
    for field, n in {**rows, "q": models.sizes(theta)[1]}.items():
        a = getattr(state0, field)
        if not isinstance(a, np.ndarray) or a.shape != lead + (n, B):
            raise ValueError(f"state0.{field} must be an ndarray of shape "
                             f"{lead + (n, B)}, got {getattr(a, 'shape', type(a).__name__)}")
        loop.check_finite(f"state0.{field}", a)
    loop.check_noise(task, state0, W, V)


def columns(A: np.ndarray) -> np.ndarray:
    """(..., L, n, B) -> (..., n, L B): the models of the ensemble side by side, column
    l B + b for model l, batch column b (the loop's matrices are shared by the models)."""
    moved = np.swapaxes(A, -3, -2)
    return moved.reshape(moved.shape[:-2] + (moved.shape[-2] * moved.shape[-1],))


def per_model(A: np.ndarray, L: int) -> np.ndarray:
    """(n, L B) -> (L, n, B), a view: the inverse of :func:`columns`."""
    return np.swapaxes(A.reshape(A.shape[0], L, A.shape[1] // L), 0, 1)


def loss_and_grad(task: Any, policy: Any, theta: Any, state0: loop.LoopState,
                  W: np.ndarray, V: np.ndarray, loss_divisor: int | None = None):
    """:func:`youla_ref.loop.loss_and_grad` (same contract and results to rounding) for
    LSTM, MLP and REN parameters, through window buffers (see the module docstring; a
    REN's window is :class:`youla_ref.fast.window.LoopWindow`)."""
    is_ren = isinstance(theta, ren.DirectREN)
    prep_cache = None
    if is_ren:
        theta, prep_cache = ren.direct_to_explicit(theta)             # once per window
    n_in, _, n_out = models.sizes(theta)
    pt = port(task, policy, n_out)
    check_inputs(task, theta, {k: s.stop - s.start for k, s in pt.parts.items()}, state0, W, V)
    fields = ("x", "xhat", "s2", "q", "s1")
    single = theta.lead == ()
    if single:                                    # one model: an ensemble of one
        theta1 = tree.tree_map(lambda a: a[None], theta)
        state0 = loop.LoopState(**{k: getattr(state0, k)[None] for k in fields})
        W, V = W[:, None], V[:, None]
    else:
        theta1 = theta
    horizon, L, B = W.shape[0], W.shape[1], W.shape[-1]
    kind = LoopWindow if is_ren else LSTMWindow if isinstance(theta, lstm.LSTM) \
        else MLPWindow
    model_window = kind(theta1, state0.q, horizon)
    nz, xs = pt.Ez.shape[0], pt.parts["x"]
    # the loop signals, models side by side: Zo[t] = [z_t; out_t] (nz + n_out, L B)
    nu_all = columns(np.concatenate([W, V], axis=-2))                 # (T, nw + ny, L B)
    Nr, Nz, Nu = pt.Fr @ nu_all, pt.Fz @ nu_all, pt.Fu @ nu_all        # whole window
    A_cols = None if pt.A_cols is None else np.tile(pt.A_cols, (1, 1, L))
    EG = np.concatenate([pt.Ez, pt.Gz], axis=1)                         # z+ = EG [z; out]
    Zo = np.empty((horizon + 1, nz + n_out, L * B))
    Zo[0, :nz] = columns(np.concatenate([getattr(state0, k) for k in
                                          ("x", "xhat", "s2", "s1")], axis=-2))
    r, x_next = np.empty((n_in, L * B)), np.empty((xs.stop - xs.start, L * B))
    for t in range(horizon):
        np.matmul(pt.Er, Zo[t, :nz], out=r)
        np.add(r, Nr[t], out=r)
        np.copyto(model_window.input(t), per_model(r, L))
        model_window.step(t, per_model(Zo[t, nz:], L))
        z_next = Zo[t + 1, :nz]
        np.matmul(EG, Zo[t], out=z_next)
        np.add(z_next, Nz[t], out=z_next)
        if A_cols is not None:
            np.einsum("ijc,jc->ic", A_cols, Zo[t, xs], out=x_next)
            np.add(z_next[xs], x_next, out=z_next[xs])
    # stage costs of the whole window: g = x'Qx + u'Ru
    Qc, Rc = task.cost.Qc, task.cost.Rc
    X = Zo[:-1, xs]
    U = np.concatenate([pt.Eu, pt.Du], axis=1) @ Zo[:-1] + Nu
    G = np.sum(X * (Qc @ X), axis=-2) + np.sum(U * (Rc @ U), axis=-2)  # (T, L B)
    G = G.reshape(horizon, L, B)
    divisor = horizon if loss_divisor is None else loss_divisor
    loss = G.sum(axis=0).mean(axis=-1) / divisor
    gbar = 1.0 / (divisor * B)
    U_bar = gbar * ((Rc + Rc.T) @ U)
    Zd_bar = pt.Eu.T @ U_bar                                           # direct terms of z_t
    Zd_bar[:, xs] += gbar * ((Qc + Qc.T) @ X)
    Out_d_bar = pt.Du.T @ U_bar                                        # and of out_t
    # the reverse loop: LR = [lambda_{t+1}; r_bar_t], lambda_t = M LR + direct terms
    M = np.concatenate([pt.Ez.T, pt.Er.T], axis=1)
    LR, LR_prev = np.zeros((nz + n_in, L * B)), np.empty((nz + n_in, L * B))
    out_bar, GzT = np.empty((n_out, L * B)), np.ascontiguousarray(pt.Gz.T)
    for t in reversed(range(horizon)):
        lam = LR[:nz]                                                  # 0 at T: detached
        np.matmul(GzT, lam, out=out_bar)
        np.add(out_bar, Out_d_bar[t], out=out_bar)
        r_bar = model_window.step_vjp(t, per_model(out_bar, L))
        np.copyto(per_model(LR[nz:], L), r_bar)
        lam_prev = LR_prev[:nz]
        np.matmul(M, LR, out=lam_prev)
        if A_cols is not None:
            np.einsum("jic,jc->ic", A_cols, lam[xs], out=x_next)
            np.add(lam_prev[xs], x_next, out=lam_prev[xs])
        np.add(lam_prev, Zd_bar[t], out=lam_prev)
        LR, LR_prev = LR_prev, LR
    theta_bar = model_window.params_vjp()
    state_T = loop.LoopState(q=model_window.state(horizon), **{
        k: np.ascontiguousarray(per_model(Zo[horizon, s], L)) for k, s in pt.parts.items()})
    if single:
        theta_bar = tree.tree_map(lambda a: np.ascontiguousarray(a[0]), theta_bar)
        loss = loss[0]
        state_T = loop.LoopState(**{k: getattr(state_T, k)[0] for k in fields})
    if is_ren:
        theta_bar = ren.direct_to_explicit_vjp(theta_bar, prep_cache)
    return loss, theta_bar, state_T
