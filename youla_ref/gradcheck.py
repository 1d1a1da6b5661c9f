"""Central-difference checks of hand-written vector-Jacobian products.

Two checks, both in float64 (STYLE.md, "Tests"):

- :func:`directional_error`: for a scalar loss L(theta) with claimed gradient g,
  compares <g, v> with (L(theta + h v) - L(theta - h v)) / 2h for a random direction v
  (whole rollouts, whole parameter trees).
- :func:`entrywise_error`: compares every entry of g with its own central difference
  (small functions).

Both return a relative error |a - b| / max(|a|, |b|, floor) so that tests can assert a
stated tolerance.
"""
from __future__ import annotations

from typing import Any, Callable

import numpy as np

from . import tree

__all__ = ["directional_error", "entrywise_error", "relative_error"]


def relative_error(a: float | np.ndarray, b: float | np.ndarray, floor: float = 1e-12) -> float:
    """max |a - b| / max(max|a|, max|b|, floor)."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    scale = max(np.max(np.abs(a), initial=0.0), np.max(np.abs(b), initial=0.0), floor)
    return float(np.max(np.abs(a - b), initial=0.0) / scale)


def directional_error(loss: Callable[[Any], float], grad: Any, theta: Any,
                      rng: np.random.Generator, h: float = 1e-6,
                      direction: Any = None) -> tuple[float, float, float]:
    """Directional derivative check of a tree gradient.

    Parameters
    ----------
    loss : theta -> float
    grad : tree shaped like theta, the claimed dL/dtheta
    theta : parameter tree (or ndarray)
    direction : optional tree v; default a standard normal draw from ``rng``

    Returns
    -------
    rel_err, analytic <g, v>, numeric central difference
    """
    v = direction if direction is not None else tree.tree_map(
        lambda a: rng.standard_normal(a.shape), theta)
    plus = loss(tree.add(theta, tree.scale(v, h)))
    minus = loss(tree.add(theta, tree.scale(v, -h)))
    numeric = (plus - minus) / (2.0 * h)
    analytic = tree.vdot(grad, v)
    return relative_error(analytic, numeric), analytic, numeric


def entrywise_error(loss: Callable[[Any], float], grad: Any, theta: Any,
                    h: float = 1e-6) -> float:
    """Entrywise central differences over every scalar of theta; worst relative error.

    The error of each array is measured against that array's largest gradient entry
    (so tiny entries are not judged on their own noise).
    """
    flat = tree.flatten(theta)
    g = tree.flatten(grad)
    if g.shape != flat.shape:
        raise ValueError("grad and theta have different sizes")
    num = np.empty_like(flat)
    for k in range(flat.size):
        e = np.zeros_like(flat)
        e[k] = h
        num[k] = (loss(tree.unflatten(theta, flat + e)) - loss(tree.unflatten(theta, flat - e))) / (2 * h)
    worst = 0.0
    offset = 0
    for _, a in tree.leaves(theta):
        sl = slice(offset, offset + a.size)
        offset += a.size
        if a.size:
            worst = max(worst, relative_error(g[sl], num[sl], floor=1e-10))
    return worst
