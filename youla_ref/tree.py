"""Parameter trees: dataclasses (and dicts) whose leaves are NumPy arrays.

Every learnable object in youla-ref (REN direct parameters, explicit REN models,
LSTM and MLP weights, whole policies) is a dataclass whose *array fields* are the
leaves of a tree. Fields declared with :func:`static` (activation names, sizes,
constants such as gamma or (Q, S, R)) are carried along unchanged and are never
touched by the optimiser, clipping or gradient checks. A field holding ``None``
is absent (for example D22 of a Lipschitz REN) and stays ``None``. Empty arrays
(size 0, such as D12 when nv = 0) are leaves, but :func:`leaves` with
``skip_empty=True`` drops them, as the optimiser and clipping do.

Cotangent trees (``p_bar``) have exactly the container type and shapes of their
primal tree, so the same utilities apply to both.

Containers: dataclass instances, dicts (in insertion order); a bare ndarray is a
single-leaf tree.
"""
from __future__ import annotations

import dataclasses
from typing import Any, Callable, Iterator

import numpy as np

__all__ = [
    "static", "leaves", "tree_map", "zeros_like", "add", "sub", "scale", "vdot",
    "flatten", "unflatten", "size", "all_finite", "copy",
]


def static(default: Any = dataclasses.MISSING, **kwargs: Any) -> Any:
    """Declare a dataclass field that is configuration, not a tree leaf."""
    metadata = dict(kwargs.pop("metadata", {}) or {}, static=True)
    if default is dataclasses.MISSING:
        return dataclasses.field(metadata=metadata, **kwargs)
    return dataclasses.field(default=default, metadata=metadata, **kwargs)


def _is_static(f: dataclasses.Field) -> bool:
    return bool(f.metadata.get("static", False))


def _children(tree: Any) -> Iterator[tuple[str, Any]]:
    """(name, child) pairs of a container's non-static entries."""
    if dataclasses.is_dataclass(tree) and not isinstance(tree, type):
        for f in dataclasses.fields(tree):
            if not _is_static(f):
                yield f.name, getattr(tree, f.name)
    elif isinstance(tree, dict):
        yield from tree.items()
    else:
        raise TypeError(f"not a parameter tree: {type(tree).__name__}")


def _rebuild(tree: Any, new: dict[str, Any]) -> Any:
    if isinstance(tree, dict):
        return dict(new)
    return dataclasses.replace(tree, **new)


def _is_leaf(x: Any) -> bool:
    return isinstance(x, np.ndarray)


def leaves(tree: Any, skip_empty: bool = False, prefix: str = "") -> list[tuple[str, np.ndarray]]:
    """All array leaves as (dotted path, array), in field order.

    Parameters
    ----------
    tree : dataclass, dict or ndarray
    skip_empty : bool
        Drop arrays of size 0 (they are not parameters).
    """
    if _is_leaf(tree):
        return [] if (skip_empty and tree.size == 0) else [(prefix or "<root>", tree)]
    out: list[tuple[str, np.ndarray]] = []
    for name, child in _children(tree):
        path = f"{prefix}.{name}" if prefix else name
        if child is None:
            continue
        if _is_leaf(child):
            if not (skip_empty and child.size == 0):
                out.append((path, child))
        else:
            out.extend(leaves(child, skip_empty, path))
    return out


def tree_map(fn: Callable[..., np.ndarray], tree: Any, *rest: Any) -> Any:
    """Apply ``fn(leaf, *matching_leaves)`` to every array leaf; keep static fields.

    All trees must have the same structure (same containers, same absent fields).
    """
    if _is_leaf(tree):
        out = fn(tree, *rest)
        # 0-d arithmetic returns NumPy scalars; keep leaves as arrays
        return out if isinstance(out, np.ndarray) else np.asarray(out)
    new: dict[str, Any] = {}
    others = [dict(_children(r)) for r in rest]
    for name, child in _children(tree):
        matching = [o[name] for o in others]
        if child is None:
            if any(m is not None for m in matching):
                raise ValueError(f"tree structure mismatch at field {name!r}: None vs array")
            new[name] = None
        else:
            if any(m is None for m in matching):
                raise ValueError(f"tree structure mismatch at field {name!r}: array vs None")
            new[name] = tree_map(fn, child, *matching)
    return _rebuild(tree, new)


def zeros_like(tree: Any) -> Any:
    """A tree of zeros with the shapes of ``tree`` (float64)."""
    return tree_map(lambda a: np.zeros(a.shape, dtype=np.float64), tree)


def copy(tree: Any) -> Any:
    """A deep copy of every array leaf."""
    return tree_map(lambda a: np.array(a, dtype=np.float64, copy=True), tree)


def add(a: Any, b: Any) -> Any:
    """Leafwise a + b."""
    return tree_map(np.add, a, b)


def sub(a: Any, b: Any) -> Any:
    """Leafwise a - b."""
    return tree_map(np.subtract, a, b)


def scale(a: Any, c: float) -> Any:
    """Leafwise c * a."""
    return tree_map(lambda x: c * x, a)


def vdot(a: Any, b: Any) -> float:
    """Sum over all leaves of <a_leaf, b_leaf> (all entries)."""
    la, lb = leaves(a), leaves(b)
    if [n for n, _ in la] != [n for n, _ in lb]:
        raise ValueError("vdot: trees have different structure")
    return float(sum(np.vdot(x, y) for (_, x), (_, y) in zip(la, lb)))


def size(tree: Any) -> int:
    """Number of scalars over all leaves."""
    return sum(a.size for _, a in leaves(tree))


def all_finite(tree: Any) -> bool:
    """True if every entry of every leaf is finite."""
    return all(np.all(np.isfinite(a)) for _, a in leaves(tree))


def flatten(tree: Any) -> np.ndarray:
    """Concatenate every leaf (C order) into one float64 vector of length size(tree)."""
    parts = [np.ravel(a) for _, a in leaves(tree)]
    return np.concatenate(parts).astype(np.float64) if parts else np.zeros(0)


def unflatten(tree_like: Any, vector: np.ndarray) -> Any:
    """Inverse of :func:`flatten`: a tree shaped like ``tree_like`` from ``vector``."""
    vector = np.asarray(vector, dtype=np.float64)
    n = size(tree_like)
    if vector.shape != (n,):
        raise ValueError(f"unflatten: expected a vector of shape ({n},), got {vector.shape}")
    offset = [0]

    def take(a: np.ndarray) -> np.ndarray:
        k = a.size
        out = vector[offset[0]:offset[0] + k].reshape(a.shape).copy()
        offset[0] += k
        return out

    return tree_map(take, tree_like)
