"""The speed layer (:mod:`youla_ref.fast`) equals the reference core to rounding.

- ``fast.equilibrium``: the in-place row loops of the equilibrium layer and its VJP
  equal :func:`youla_ref.ren.equilibrium` and its back substitution (1e-12), alone and
  inside a REN rollout and its adjoint; ``fast.prepare`` gives a FastREN.
- ``fast.fused``: the fused LTI closed loop equals the generic block-by-block loop
  (losses 1e-12, gradients 1e-9), and is refused where it does not apply (nonlinear
  plants, the known input eta).
- ``fast.window``: a REN stepping through window buffers equals the reference window
  (loss, every gradient array, final state; 1e-12) in the nonlinear, cart-pole and
  Doyle loops, for every REN kind and activation, one model and an ensemble; its
  gradient passes central differences; misuse is refused.
- ``fast.nonlinear``: the nonlinear example's window loop equals the reference window
  (1e-12) for every REN kind and activation, one model and an ensemble, short horizons;
  its gradient passes central differences.
- ``fast.recurrent``: the LSTM and MLP windows in buffers equal the reference window
  (loss, every gradient array, final state; 1e-12), one model and an ensemble, for
  every architecture, with and without filters, per-sample and shared plants, short
  horizons and reused buffers; their gradient passes central differences, and they
  are refused where they do not apply.
"""
from __future__ import annotations

import dataclasses
from functools import partial

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from _models import KINDS, make, ren_rollout_case
from _profiles import examples
from youla_ref import loop as cl
from youla_ref import blocks, fast, gradcheck, lstm, models, ren, train, tree
from youla_ref.fast import equilibrium as feq
from youla_ref.fast import fused, recurrent, window
from youla_ref.fast import nonlinear as fnl
from youla_ref.systems import cartpole, doyle, nonlinear


def _close(a, b, tol=1e-12):
    scale = max(1.0, float(np.max(np.abs(b), initial=0.0)))
    assert np.max(np.abs(np.asarray(a) - np.asarray(b)), initial=0.0) <= tol * scale


# ---------------------------------------------------------------------------------
# fast.equilibrium: the row loops of the equilibrium layer
# ---------------------------------------------------------------------------------

@settings(max_examples=examples(40), deadline=None)
@given(nv=st.integers(0, 40), batch=st.integers(1, 6), ensemble=st.sampled_from([None, 1, 3]),
       activation=st.sampled_from(ren.ACTIVATIONS), block=st.sampled_from([1, 3, 7, 32]),
       seed=st.integers(0, 2**31 - 1))
def test_row_loop_equals_reference(nv, batch, ensemble, activation, block, seed):
    """The blocked loops (blocks of 1, 3, 7 and the default 32 neurons), for one D11, an
    ensemble of one (its own 1-D views) and of three, equal the reference loops to 1e-12;
    a plan is reused call after call."""
    rng = np.random.default_rng(seed)
    lead = () if ensemble is None else (ensemble,)
    D11 = np.tril(rng.standard_normal(lead + (nv, nv)) / max(nv, 1) ** 0.5, -1)
    D11 = D11 + np.triu(rng.standard_normal(lead + (nv, nv)), 0)     # never read
    b = rng.standard_normal(lead + (nv, batch))
    w_ref, c_ref = ren.equilibrium(D11, b, activation)
    plan = feq.substitution(D11, block)
    w_fast, c_fast = feq.equilibrium(D11, b, activation, plan)
    _close(w_fast, w_ref)
    _close(c_fast.v, c_ref.v)
    w_bar = rng.standard_normal(w_ref.shape)
    _close(feq.equilibrium_input_vjp(w_bar, c_fast, plan), ren.equilibrium_input_vjp(w_bar, c_ref))
    w_again, _ = feq.equilibrium(D11, 2.0 * b, activation, plan)      # the plan, reused
    _close(w_again, ren.equilibrium(D11, 2.0 * b, activation)[0])
    _close(w_fast, w_ref)                                              # results are not views
    layer = feq.layer(D11)
    w_l, c_l = layer.solve(D11, b, activation)
    _close(w_l, w_ref)
    _close(layer.input_vjp(w_bar, c_l), ren.equilibrium_input_vjp(w_bar, c_ref))


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("ensemble", [None, 2])
def test_fast_ren_rollout_and_its_adjoint_equal_the_reference(kind, ensemble):
    """A REN rollout stepping with the row loops (``feq.layer``), and its folded adjoint,
    equal the reference rollout and adjoint to 1e-12."""
    e, x0, U = ren_rollout_case(kind, ensemble)
    rng = np.random.default_rng(7)
    X, Y, cache = ren.rollout(e, x0, U)
    Xf, Yf, cache_f = ren.rollout(e, x0, U, feq.layer(e.D11))
    _close(Xf, X)
    _close(Yf, Y)
    X_bar, Y_bar = rng.standard_normal(X.shape), rng.standard_normal(Y.shape)
    ref = ren.rollout_vjp(X_bar, Y_bar, cache)
    got = ren.rollout_vjp(X_bar, Y_bar, cache_f)                      # fast loops, folded
    _close(tree.flatten(got[0]), tree.flatten(ref[0]))
    _close(got[1], ref[1])
    _close(got[2], ref[2])


def test_fast_prepare_gives_a_fast_ren_and_leaves_other_models_alone():
    p = make("contracting", 2, 3, 5, 2, seed=1)
    m, _ = fast.prepare(p)
    assert isinstance(m, fast.FastREN) and models.sizes(m) == models.sizes(models.prepare(p)[0])
    lstm_like = models.zero_map(2, 1)
    assert fast.prepare(lstm_like)[0] is lstm_like

# ---------------------------------------------------------------------------------
# fast.fused: the fused LTI closed loop
# ---------------------------------------------------------------------------------

def _both(task, policy, theta, x0, W, V):
    m, _ = models.prepare(theta)
    s0 = cl.initial_state(task, policy, m, x0)
    assert fused.supports(task, policy, theta)
    generic = cl.loss_and_grad(task, policy, theta, s0, W, V)
    fused_ = fused.loss_and_grad(task, policy, theta, s0, W, V)
    dispatched = fast.loss_and_grad(task, policy, theta, s0, W, V)
    for a, b in zip(tree.leaves(dispatched[1]), tree.leaves(fused_[1])):
        np.testing.assert_array_equal(a[1], b[1])            # fast takes the fused path
    return generic, fused_, s0


def _assert_equal(generic, other):
    (l1, g1, s1), (l2, g2, s2) = generic, other
    np.testing.assert_allclose(l2, l1, rtol=1e-12)
    for (name, a), (_, b) in zip(tree.leaves(g1), tree.leaves(g2)):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12 * max(1.0, np.max(np.abs(a), initial=0)),
                                   err_msg=name)
    for f in ("x", "xhat", "s2", "q", "s1"):
        np.testing.assert_allclose(getattr(s2, f), getattr(s1, f), rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("architecture", ["youla", "residual", "blackbox"])
def test_doyle_fused_equals_generic(architecture):
    rng = np.random.default_rng(0)
    theta = tree.tree_map(lambda a: a + 0.3 * rng.standard_normal(a.shape), doyle.policy_model(rng))
    x0 = doyle.sample_episode_x0(rng, 5)
    W, V = doyle.sample_window_noise(rng, 5, 40)
    generic, fused_, _ = _both(doyle.task(), cl.Policy(architecture), theta, x0, W, V)
    _assert_equal(generic, fused_)


@pytest.mark.parametrize("name", ["yr", "lr", "nf", "fr"])
def test_cartpole_single_mass_fused_equals_generic(name):
    rng = np.random.default_rng(1)
    policy, theta = cartpole.architecture(name, rng, nx=4, nv=6, nx_linear=5)
    theta = tree.tree_map(lambda a: a + 0.3 * rng.standard_normal(a.shape), theta)
    x0 = cartpole.sample_episode_x0(rng, 5)
    W, V = cartpole.sample_window_noise(rng, 5, 40)
    generic, fused_, _ = _both(cartpole.task(0.2), policy, theta, x0, W, V)
    _assert_equal(generic, fused_)


def test_ensemble_fused_equals_generic_and_simulate_matches():
    S = 3
    rng = np.random.default_rng(2)
    theta = doyle.policy_model([np.random.default_rng(s) for s in range(S)], ensemble=S)
    theta = tree.tree_map(lambda a: a + 0.3 * rng.standard_normal(a.shape), theta)
    x0 = rng.standard_normal((S, 2, 4))
    W, V = rng.standard_normal((30, S, 1, 4)), rng.standard_normal((30, S, 1, 4))
    generic, fused_, s0 = _both(doyle.task(), cl.Policy("youla"), theta, x0, W, V)
    _assert_equal(generic, fused_)
    a = cl.simulate(doyle.task(), cl.Policy("youla"), theta, s0, W, V)
    b = fast.simulate(doyle.task(), cl.Policy("youla"), theta, s0, W, V)
    for f in ("x", "xhat", "u", "y", "g"):
        np.testing.assert_allclose(getattr(b, f), getattr(a, f), rtol=1e-11, atol=1e-11)


def test_fused_is_refused_where_it_does_not_apply():
    rng = np.random.default_rng(3)
    theta = nonlinear.policy_model(rng)
    assert not fused.supports(nonlinear.task(), cl.Policy("youla"), theta)
    assert not fused.supports(cartpole.task(), *cartpole.architecture("yr", rng, nx=3, nv=2))
    m, _ = models.prepare(theta)
    s0 = cl.initial_state(nonlinear.task(), cl.Policy("youla"), m, np.zeros((3, 2)))
    W, V = np.zeros((3, 3, 2)), np.zeros((3, 2, 2))
    # where the fused path does not apply, fast.loss_and_grad is the reference loop with
    # the in-place equilibrium loops: equal to rounding
    _assert_equal(cl.loss_and_grad(nonlinear.task(), cl.Policy("youla"), theta, s0, W, V),
                  fast.loss_and_grad(nonlinear.task(), cl.Policy("youla"), theta, s0, W, V))


def test_eta_takes_the_generic_path():
    """A loop with the known input eta (task matrices, or eta into the REN) is not fused:
    supports() says no, and fast.loss_and_grad / fast.simulate equal the reference to
    rounding (the in-place equilibrium loops), with Eta given and without (eta = 0)."""
    rng = np.random.default_rng(4)
    task = doyle.task()
    nx, nu, nw, ny = task.plant.sizes
    B_eta = rng.standard_normal((nx, 2))
    eta_task = dataclasses.replace(task, eta_plant=B_eta, eta_observer=B_eta,
                                   eta_base=rng.standard_normal((nu, 2)))
    theta = tree.tree_map(lambda a: a + 0.3 * rng.standard_normal(a.shape), doyle.policy_model(rng))
    theta_q = ren.ContractingREN.init(ny + 2, 3, 4, nu, rng=rng)      # Q(eta, ytilde)
    x0 = doyle.sample_episode_x0(rng, 4)
    W, V = doyle.sample_window_noise(rng, 4, 20)
    Eta = rng.standard_normal((20, 2, 4))
    assert fused.supports(task, cl.Policy("youla"), theta)                   # the control
    for t, policy, th in [(eta_task, cl.Policy("youla"), theta),
                          (task, cl.Policy("youla", eta_to_model=True), theta_q),
                          (eta_task, cl.Policy("youla", eta_to_model=True), theta_q)]:
        assert not fused.supports(t, policy, th)
        s0 = cl.initial_state(t, policy, models.prepare(th)[0], x0)
        for e in (Eta, None):
            # not fused: the reference loop with the speed layer's equilibrium loops
            _assert_equal(cl.loss_and_grad(t, policy, th, s0, W, V, Eta=e),
                          fast.loss_and_grad(t, policy, th, s0, W, V, Eta=e))
            a = fast.simulate(t, policy, th, s0, W, V, Eta=e)
            b = cl.simulate(t, policy, th, s0, W, V, Eta=e)
            np.testing.assert_allclose(a.x, b.x, rtol=1e-12, atol=1e-12)
    # Eta on a loop that would be fused otherwise is refused by the fused path as well
    s0 = cl.initial_state(task, cl.Policy("youla"), models.prepare(theta)[0], x0)
    for grad_fn in (cl.loss_and_grad, fast.loss_and_grad):
        with pytest.raises(ValueError, match="nothing reads eta"):
            grad_fn(task, cl.Policy("youla"), theta, s0, W, V, Eta=Eta)


def test_equilibrium_shares_a_d11_over_an_ensemble_of_inputs():
    """A single D11 with inputs of an ensemble (a broadcast), and a plan of another lead."""
    rng = np.random.default_rng(11)
    D11 = np.tril(rng.standard_normal((9, 9)) / 3, -1)
    b = rng.standard_normal((2, 9, 4))
    w_ref, c_ref = ren.equilibrium(D11, b, "tanh")
    w, c = feq.equilibrium(D11, b, "tanh", feq.substitution(D11))
    _close(w, w_ref)
    w_bar = rng.standard_normal(w.shape)
    _close(feq.equilibrium_input_vjp(w_bar, c, feq.substitution(D11)),
           ren.equilibrium_input_vjp(w_bar, c_ref))
    with pytest.raises(ValueError, match="block must be >= 1"):
        feq.substitution(D11, 0)


# ---------------------------------------------------------------------------------
# fast.window: a REN's training window in buffers
# ---------------------------------------------------------------------------------

def _random_window(task, policy, theta, rng, lead, batch, horizon):
    """(state0, W, V): a random carried loop state (not the zero controller start) and
    small random noise, for windows of a loop."""
    nx, _, nw, ny = task.plant.sizes
    x0 = rng.standard_normal(lead + (nx, batch))
    state0 = cl.initial_state(task, policy, theta, x0)
    state0 = tree.tree_map(lambda a: a + 0.1 * rng.standard_normal(a.shape), state0)
    W = 0.1 * rng.standard_normal((horizon,) + lead + (nw, batch))
    V = 0.1 * rng.standard_normal((horizon,) + lead + (ny, batch))
    return state0, W, V


def _ren_window_case(system, kind, ensemble, *, activation="tanh", horizon=17, batch=4, seed=0):
    """(task, policy, theta, state0, W, V) of a small REN policy (random parameters, not the
    zero-output start, and a random carried state) in a system's loop."""
    rng = np.random.default_rng(seed)
    lead = () if ensemble is None else (ensemble,)
    if system == "cartpole":
        task = cartpole.task(cartpole.masses(batch))
        policy, _ = cartpole.architecture("yr", rng, nx=3, nv=2)      # with its filter W2
    else:
        task = {"nonlinear": nonlinear.task, "doyle": doyle.task}[system]()
        policy = cl.Policy("youla")
    _, nu, _, ny = task.plant.sizes
    n_in = cl.filter_or_identity(policy.W2, ny).sizes[2]
    kw = {} if ensemble is None else {"ensemble": ensemble}
    theta = make(kind, n_in, 3, 37, nu, seed=seed, perturb=0.3, activation=activation,
                 **kw)                                       # nv = 37: two blocks of neurons
    return (task, policy, theta) + _random_window(task, policy, theta, rng, lead, batch, horizon)


def _window_loss_and_grad(task, policy, theta, state0, W, V, **kw):
    return cl.loss_and_grad(task, policy, theta, state0, W, V, **kw, prepare=partial(
        window.prepare, horizon=W.shape[0], batch=W.shape[-1]))


@pytest.mark.parametrize("system", ["nonlinear", "cartpole", "doyle"])
@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("ensemble", [None, 2])
def test_ren_window_equals_the_reference(system, kind, ensemble):
    """A REN stepping through window buffers, in the nonlinear, the cart-pole (per-sample
    plants, with the filter W2) and Doyle's loop, equals the reference window (loss, every
    gradient array, final state) to 1e-12, and so do the paths fast.loss_and_grad takes
    (the nonlinear example's loop, the linear loop around a LoopWindow, the fused loop),
    with the last-window loss divisor too."""
    case = _ren_window_case(system, kind, ensemble)
    ref = cl.loss_and_grad(*case)
    got = _window_loss_and_grad(*case)
    _assert_window_equal(ref, got)
    # fast.loss_and_grad: the nonlinear example's own loop, the linear loop around a
    # LoopWindow (fast.recurrent) for the cart-pole's per-sample plants, the fused loop
    # for Doyle (which the linear loop supports too; the fused loop comes first)
    paths = {"nonlinear": fnl, "cartpole": recurrent, "doyle": fused}
    assert fnl.supports(*case[:3]) == (system == "nonlinear")
    assert fused.supports(*case[:3]) == (system == "doyle")
    taken = paths[system].loss_and_grad(*case)
    _assert_window_equal(ref, taken)
    dispatched = fast.loss_and_grad(*case)
    for (_, a), (_, b) in zip(tree.leaves(dispatched[1]), tree.leaves(taken[1])):
        np.testing.assert_array_equal(a, b)
    _assert_window_equal(cl.loss_and_grad(*case, loss_divisor=300),
                         _window_loss_and_grad(*case, loss_divisor=300))
    _assert_window_equal(cl.loss_and_grad(*case, loss_divisor=300),
                         fast.loss_and_grad(*case, loss_divisor=300))


@pytest.mark.parametrize("activation", ["relu", "identity"])
def test_ren_window_other_activations_and_horizons(activation):
    for horizon in (1, 2, 9):
        case = _ren_window_case("nonlinear", "contracting", 2, activation=activation,
                                horizon=horizon, batch=3)
        _assert_window_equal(cl.loss_and_grad(*case), _window_loss_and_grad(*case))
        _assert_window_equal(cl.loss_and_grad(*case), fnl.loss_and_grad(*case))
        case = _ren_window_case("nonlinear", "lipschitz", None, activation=activation,
                                horizon=horizon, batch=3)
        _assert_window_equal(cl.loss_and_grad(*case), fnl.loss_and_grad(*case))
        for ensemble in (None, 2):                          # the LoopWindow of fast.recurrent
            case = _ren_window_case("cartpole", "lipschitz", ensemble, activation=activation,
                                    horizon=horizon, batch=3)
            _assert_window_equal(cl.loss_and_grad(*case), recurrent.loss_and_grad(*case))


def test_nonlinear_loop_refuses_what_the_reference_refuses():
    """The nonlinear example's loop checks its inputs as the reference does: the state's
    shapes, finite noise of the loop's shapes."""
    task, policy, theta, s0, W, V = _ren_window_case("nonlinear", "contracting", 2)
    bad_state = dataclasses.replace(s0, x=s0.x[:, :2])
    for call in (cl.loss_and_grad, fnl.loss_and_grad):
        with pytest.raises(ValueError, match="state0.x must be an ndarray of shape"):
            call(task, policy, theta, bad_state, W, V)
        W_nan = W.copy()
        W_nan[3, 1, 0, 2] = np.nan
        with pytest.raises(ValueError, match="W has non-finite entries"):
            call(task, policy, theta, s0, W_nan, V)
        with pytest.raises(ValueError, match="V must have shape"):
            call(task, policy, theta, s0, W, V[:, :1])


def test_ren_window_gradient_central_differences():
    """The window's gradient itself against central differences of its loss."""
    for system in ("nonlinear", "cartpole"):                # fast.nonlinear, LoopWindow
        task, policy, theta, s0, W, V = _ren_window_case(system, "lipschitz", None,
                                                         horizon=6, batch=3)
        _, grad, _ = fast.loss_and_grad(task, policy, theta, s0, W, V)
        err, _, _ = gradcheck.directional_error(
            lambda th: float(fast.loss_and_grad(task, policy, th, s0, W, V)[0]), grad, theta,
            np.random.default_rng(4))
        assert err < 1e-6, system


@pytest.mark.parametrize("system", ["nonlinear", "cartpole"])
@pytest.mark.parametrize("ensemble", [None, 3])
def test_forward_window_simulates_as_the_reference(system, ensemble):
    """fast.simulate and the tests of training (fast.TRAINING's prepare) step a REN as a
    forward-only window: every signal equal to the reference to 1e-12, for two batch
    sizes one after the other with one prepared model (nonlinear); it has no adjoint."""
    task, policy, theta, s0, W, V = _ren_window_case(system, "lipschitz", ensemble)
    a = cl.simulate(task, policy, theta, s0, W, V)
    b = fast.simulate(task, policy, theta, s0, W, V)
    for f in ("x", "xhat", "u", "y", "g"):
        _close(getattr(b, f), getattr(a, f))
    m, _ = fast.TRAINING["prepare"](theta)
    assert isinstance(m, window.RENWindow) and not m.record
    for batch in (4, 2) if system == "nonlinear" else (4,):     # cart-pole: one mass per column
        sub = cl.LoopState(**{f: getattr(s0, f)[..., :batch] for f in ("x", "xhat", "s2", "q", "s1")})
        c = cl.simulate(task, policy, m, sub, W[..., :batch], V[..., :batch], prepared=True)
        _close(c.g, a.g[..., :batch])
    with pytest.raises(RuntimeError, match="no adjoint"):
        m.step_vjp(0, None, None)
    test = train.TestSet(*((s0.x, W, V) if ensemble is None else (s0.x[0], W[:, 0], V[:, 0])))
    _close(train.test_cost(task, policy, theta, test, ensemble, prepare=fast.prepare_forward),
           train.test_cost(task, policy, theta, test, ensemble))


def test_ren_window_buffers_and_misuse():
    """Buffers are reused between windows of one shape and nothing returned points into
    them; a window whose buffers a newer one took, a step past the end and a per-step
    parameter cotangent (fold=False) are refused with a message."""
    first = _ren_window_case("cartpole", "contracting", 2, seed=1)
    other_shape = _ren_window_case("cartpole", "contracting", 2, seed=2, batch=3)
    second = _ren_window_case("cartpole", "contracting", 2, seed=3)
    got_first = _window_loss_and_grad(*first)
    kept = tree.copy(got_first[1]), tree.copy(got_first[2])
    _window_loss_and_grad(*other_shape)
    _assert_window_equal(cl.loss_and_grad(*second), _window_loss_and_grad(*second))
    for a, b in zip(tree.leaves(kept[0]) + tree.leaves(kept[1]),
                    tree.leaves(got_first[1]) + tree.leaves(got_first[2])):
        np.testing.assert_array_equal(a[1], b[1])
    e, x0, U = ren_rollout_case("contracting", None)
    old = window.RENWindow(e, 2, x0.shape[-1])
    old.step(x0, U[0])
    new = window.RENWindow(e, 2, x0.shape[-1])
    with pytest.raises(RuntimeError, match="taken by a newer window"):
        old.step(x0, U[1])
    new.step(x0, U[0])
    new.step(x0, U[1])
    with pytest.raises(RuntimeError, match="past its end"):
        new.step(x0, U[1])
    task, policy, theta, s0, W, V = _ren_window_case("nonlinear", "contracting", None)
    with pytest.raises(ValueError, match="sums a whole window"):
        _window_loss_and_grad(task, policy, theta, s0, W, V, fold=False)
    with pytest.raises(ValueError, match="horizon >= 1"):
        window.RENWindow(e, 0, 3)


# ---------------------------------------------------------------------------------
# fast.recurrent: the LSTM / MLP windows in buffers
# ---------------------------------------------------------------------------------

def _recurrent_case(name, ensemble, *, task=None, policy=None, horizon=23, batch=5, seed=0):
    """(task, policy, theta, state0, W, V): a cart-pole LSTM or MLP policy of small
    sizes, its parameters and carried state made generic (random, not the zero-output
    start), per-sample masses unless ``task`` says otherwise."""
    rng = np.random.default_rng(seed)
    S = ensemble or 1
    rngs = [np.random.default_rng(seed + 1 + s) for s in range(S)]
    default_policy, theta = cartpole.architecture(
        name, rngs if ensemble else rngs[0], ensemble=ensemble, nh=7, widths=(9, 8),
        delays=3)
    theta = tree.tree_map(lambda a: a + 0.3 * rng.standard_normal(a.shape), theta)
    policy = policy or default_policy
    task = task or cartpole.task(cartpole.masses(batch))
    lead = () if ensemble is None else (ensemble,)
    return (task, policy, theta) + _random_window(task, policy, theta, rng, lead, batch, horizon)


def _assert_window_equal(ref, got):
    """Loss, every gradient array and every field of the final state to 1e-12."""
    (l1, g1, s1), (l2, g2, s2) = ref, got
    _close(l2, l1)
    assert [n for n, _ in tree.leaves(g1)] == [n for n, _ in tree.leaves(g2)]
    for (_, a), (_, b) in zip(tree.leaves(g1), tree.leaves(g2)):
        assert b.shape == a.shape
        _close(b, a)
    for f in ("x", "xhat", "s2", "q", "s1"):
        assert getattr(s2, f).shape == getattr(s1, f).shape
        _close(getattr(s2, f), getattr(s1, f))


@pytest.mark.parametrize("name", ["fl", "bb_lstm", "bb_mlp"])
@pytest.mark.parametrize("ensemble", [None, 3])
def test_recurrent_window_equals_the_reference(name, ensemble):
    """The window buffers of the Residual-LSTM and the black-box LSTM and MLP equal the
    reference window (loss, gradient, final state) to 1e-12, one model and an ensemble;
    fast.loss_and_grad takes them, and so does the last-window loss divisor."""
    task, policy, theta, s0, W, V = _recurrent_case(name, ensemble)
    assert recurrent.supports(task, policy, theta)
    ref = cl.loss_and_grad(task, policy, theta, s0, W, V)
    got = recurrent.loss_and_grad(task, policy, theta, s0, W, V)
    _assert_window_equal(ref, got)
    dispatched = fast.loss_and_grad(task, policy, theta, s0, W, V)
    for (_, a), (_, b) in zip(tree.leaves(dispatched[1]), tree.leaves(got[1])):
        np.testing.assert_array_equal(a, b)                  # fast takes this path
    _assert_window_equal(cl.loss_and_grad(task, policy, theta, s0, W, V, loss_divisor=800),
                         fast.loss_and_grad(task, policy, theta, s0, W, V, loss_divisor=800))


@pytest.mark.parametrize("name, architecture, filtered", [
    ("fl", "youla", True), ("fl", "residual", True), ("bb_mlp", "youla", True),
    ("bb_mlp", "residual", False), ("bb_lstm", "blackbox", True)])
@pytest.mark.parametrize("ensemble", [None, 2])
def test_recurrent_window_other_loops(name, architecture, filtered, ensemble):
    """Any architecture, with the cart-pole's W2 filters and a first-order W1 (states in
    both filters), and a shared plant (one mass) as well as one per sample."""
    W2 = cartpole.w2_youla() if architecture == "youla" else cartpole.w2_residual()
    W1 = blocks.LinearSS(np.array([[0.5]]), np.array([[1.0]]), np.array([[0.25]]),
                         np.array([[1.0]]))
    policy = cl.Policy(architecture, W2=W2 if filtered else None,
                       W1=W1 if filtered else None)
    for task in (cartpole.task(cartpole.masses(4)), cartpole.task(0.2)):
        case = _recurrent_case(name, ensemble, task=task, policy=policy, batch=4)
        assert recurrent.supports(*case[:3])
        _assert_window_equal(cl.loss_and_grad(*case), recurrent.loss_and_grad(*case))


@pytest.mark.parametrize("name", ["bb_lstm", "bb_mlp"])
@pytest.mark.parametrize("horizon", [1, 2, 5])
def test_recurrent_window_short_horizons(name, horizon):
    case = _recurrent_case(name, 2, horizon=horizon, batch=3)
    _assert_window_equal(cl.loss_and_grad(*case), recurrent.loss_and_grad(*case))


def test_recurrent_window_buffers_carry_nothing_between_windows():
    """The buffers are reused between windows of one shape: a window of other parameters
    and another state, after one of other shapes and before one of the same shapes, is
    still the reference's; and nothing returned points into the buffers."""
    first = _recurrent_case("bb_lstm", 2, seed=1)
    other_shape = _recurrent_case("bb_lstm", 2, seed=2, batch=3)
    second = _recurrent_case("bb_lstm", 2, seed=3)
    got_first = recurrent.loss_and_grad(*first)
    kept = tree.copy(got_first[1]), tree.copy(got_first[2])
    recurrent.loss_and_grad(*other_shape)
    _assert_window_equal(cl.loss_and_grad(*second), recurrent.loss_and_grad(*second))
    for a, b in zip(tree.leaves(kept[0]) + tree.leaves(kept[1]),
                    tree.leaves(got_first[1]) + tree.leaves(got_first[2])):
        np.testing.assert_array_equal(a[1], b[1])


def test_recurrent_gradient_central_differences():
    """The fast window's gradient itself against central differences of its loss."""
    task, policy, theta, s0, W, V = _recurrent_case("fl", None, horizon=8, batch=3)
    _, grad, _ = recurrent.loss_and_grad(task, policy, theta, s0, W, V)
    err, _, _ = gradcheck.directional_error(
        lambda th: float(recurrent.loss_and_grad(task, policy, th, s0, W, V)[0]), grad, theta,
        np.random.default_rng(4))
    assert err < 1e-6
    task, policy, theta, s0, W, V = _recurrent_case("bb_mlp", 2, horizon=8, batch=3)
    _, grad, _ = recurrent.loss_and_grad(task, policy, theta, s0, W, V)
    err, _, _ = gradcheck.directional_error(
        lambda th: float(recurrent.loss_and_grad(task, policy, th, s0, W, V)[0].sum()), grad,
        theta, np.random.default_rng(5))
    assert err < 1e-6


def test_recurrent_is_refused_where_it_does_not_apply_and_checks_its_inputs():
    task, policy, theta, s0, W, V = _recurrent_case("bb_lstm", None)
    ren_policy, ren_theta = cartpole.architecture("yr", np.random.default_rng(0), nx=3, nv=2)
    assert recurrent.supports(task, ren_policy, ren_theta)               # a REN: LoopWindow
    assert not recurrent.supports(nonlinear.task(), policy, theta)       # nonlinear plant
    assert not recurrent.supports(nonlinear.task(), cl.Policy("youla"),
                                  nonlinear.policy_model(np.random.default_rng(0)))
    assert not recurrent.supports(task, policy, models.zero_map(2, 1))   # not LSTM/MLP/REN
    assert not recurrent.supports(task, cl.Policy("blackbox", eta_to_model=True), theta)
    two_axes = tree.tree_map(lambda a: np.broadcast_to(a, (2, 2) + a.shape).copy(), theta)
    assert not recurrent.supports(task, policy, two_axes)
    # with the known input eta, fast.loss_and_grad is the reference loop
    eta_policy = cl.Policy("blackbox", eta_to_model=True)
    eta_theta = lstm.init(2, 7, 1, np.random.default_rng(1), zero_output=False)
    eta_s0 = cl.initial_state(task, eta_policy, eta_theta, s0.x)
    Eta = np.random.default_rng(2).standard_normal((W.shape[0], 1, W.shape[-1]))
    _assert_window_equal(cl.loss_and_grad(task, eta_policy, eta_theta, eta_s0, W, V, Eta=Eta),
                         fast.loss_and_grad(task, eta_policy, eta_theta, eta_s0, W, V, Eta=Eta))
    # the entry checks of the reference
    bad = cl.LoopState(**{**{f: getattr(s0, f) for f in ("x", "xhat", "s2", "q", "s1")},
                          "q": np.full_like(s0.q, np.nan)})
    for fn in (cl.loss_and_grad, recurrent.loss_and_grad):
        with pytest.raises(ValueError, match="state0.q has non-finite entries"):
            fn(task, policy, theta, bad, W, V)
        with pytest.raises(ValueError, match="W must have shape"):
            fn(task, policy, theta, s0, W[:, :2], V)
        with pytest.raises(ValueError, match="LSTM field A"):
            fn(task, policy, dataclasses.replace(theta, A=theta.A[:-1]), s0, W, V)
