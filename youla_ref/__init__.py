"""youla-ref: a plain NumPy/SciPy reference implementation of the Youla-REN.

Barbara, Wang, Megretski & Manchester, *React to Surprises: Stable-by-Design Neural
Feedback Control and the Youla-REN*. Data flows one way,

    direct parameters -> explicit model -> blocks -> closed-loop step -> rollout -> loss

and cotangents flow back along the same path (hand-written VJPs, no autodiff).

Modules: :mod:`~youla_ref.ren` (REN maps, equilibrium layer, step, certificates),
:mod:`~youla_ref.tree` (parameter trees), :mod:`~youla_ref.optim` (Adam, clipping,
learning-rate drops), :mod:`~youla_ref.gradcheck` (central-difference checks),
:mod:`~youla_ref.closed_loop` and :mod:`~youla_ref.systems` (the paper's loops).
"""
import os as _os

# The REN workloads are chains of small, dependent BLAS calls (one per neuron). On an
# idle 2-core machine one or two OpenBLAS threads give the same step times, but while
# another process kept the second core busy a 128-neuron step_vjp took 3.6 ms with two
# threads against 0.5 ms with one (threaded BLAS spins waiting for a busy core). One
# thread loses nothing on these sizes and avoids that. This default only takes effect
# if NumPy has not been imported yet, and an explicit user setting always wins.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.1.0"
