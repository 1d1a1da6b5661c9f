"""Argument checks shared by the model modules (:mod:`ren`, :mod:`lstm`, :mod:`mlp`).

Not a paper object: two small validators that turn a wrong size or a wrong signal
shape into a ``ValueError`` naming the argument, so that a mistake fails at the call
that made it rather than as a broadcasting error deep inside a step.

============ =========================== ===============================================
function     checks                      message on failure
============ =========================== ===============================================
check_size   an integer size >= minimum  "nu must be an integer >= 1, got 0"
check_signal an array (*lead, n, batch)  "u must have shape (3, 'batch'), got (2, 5)"
============ =========================== ===============================================
"""
from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["check_size", "check_signal"]


def check_size(name: str, value: Any, minimum: int) -> int:
    """``int(value)`` if ``value`` is an integer >= ``minimum``, else ValueError.

    Booleans are refused although ``bool`` is an ``int`` subclass: ``nx=True`` is a
    mistake, not a size.
    """
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def check_signal(name: str, a: Any, n: int, lead: tuple[int, ...], batch: int | None) -> None:
    """ValueError unless ``a`` is an ndarray of shape (*lead, n, batch).

    Parameters
    ----------
    name : the argument's name, used in the message
    a : the signal, expected (*lead, n, batch)
    n : its row count (a size of the model)
    lead : the model's leading ensemble axes (``()`` for one model)
    batch : the required batch size, or None for any batch
    """
    if not isinstance(a, np.ndarray) or a.ndim != len(lead) + 2 or a.shape[:-1] != lead + (n,) \
            or (batch is not None and a.shape[-1] != batch):
        want = lead + (n, "batch" if batch is None else batch)
        got = getattr(a, "shape", type(a).__name__)
        raise ValueError(f"{name} must have shape {want}, got {got}")


def check_fields(kind: str, p: Any, shapes: dict) -> None:
    """Every array field ``name`` of ``p`` has ``shapes[name]``, is float64 and finite
    (fields holding None are absent and skipped); ValueError naming the field."""
    for name, shape in shapes.items():
        a = getattr(p, name)
        if a is None:
            continue
        if not isinstance(a, np.ndarray) or a.shape != shape:
            got = getattr(a, "shape", type(a).__name__)
            raise ValueError(f"{kind} field {name} must have shape {shape}, got {got}")
        if a.dtype != np.float64:
            raise ValueError(f"{kind} field {name} must be float64, got {a.dtype}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{kind} field {name} has non-finite entries")


def draw_models(draw_one, rng: Any, ensemble: int | None) -> dict:
    """Fields of one model, or of ``ensemble`` models stacked on a leading axis.

    ``draw_one(generator) -> dict of arrays (or None for absent fields)``. ``rng`` is one
    numpy Generator, or with an ensemble of S either one Generator (the S models drawn
    one after the other) or a sequence of S Generators (one per seed).
    """
    if ensemble is None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError("rng must be a numpy Generator (np.random.default_rng(seed))")
        return draw_one(rng)
    S = check_size("ensemble", ensemble, 1)
    rngs = [rng] * S if isinstance(rng, np.random.Generator) else \
        (list(rng) if isinstance(rng, (list, tuple)) else [])
    if len(rngs) != S or not all(isinstance(g, np.random.Generator) for g in rngs):
        raise ValueError(f"with ensemble={S}, rng must be a Generator or {S} Generators")
    draws = [draw_one(g) for g in rngs]
    return {k: (None if draws[0][k] is None else np.stack([d[k] for d in draws]))
            for k in draws[0]}
