"""Argument checks shared by the public API.

Every check raises ``ValueError`` (wrong shape or value) or ``TypeError`` (wrong kind
of object) with a message that names the argument and says what was expected.
"""

from __future__ import annotations

import numbers

import numpy as np


def as_finite_array(name: str, value, shape_hint: str = "") -> np.ndarray:
    """Return ``value`` as a float array, rejecting non-numeric and non-finite entries."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as error:
        raise TypeError(f"{name} must be numeric{shape_hint}, got {type(value).__name__}") from error
    if not np.isfinite(array).all():  # the method: 1 us less per check than np.all
        raise ValueError(f"{name} must be finite, got non-finite entries at {_bad_index(array)}")
    return array


def _bad_index(array: np.ndarray) -> str:
    index = np.argwhere(~np.isfinite(array))[0]
    return str(tuple(int(i) for i in index))


def as_vector(name: str, value, size: int) -> np.ndarray:
    """A finite vector of exactly ``size`` entries (a column or row is accepted)."""
    array = as_finite_array(name, value, f" of length {size}")
    if array.size != size or (array.ndim > 1 and max(array.shape) != array.size):
        raise ValueError(f"{name} must have length {size}, got shape {array.shape}")
    return array.reshape(size)


def as_batch(name: str, value, size: int) -> tuple[np.ndarray, bool]:
    """A ``(size,)`` vector or a ``(B, size)`` batch; returns (B, size) and whether batched."""
    array = as_finite_array(name, value, f" of shape ({size},) or (B, {size})")
    if array.ndim == 1 and array.shape[0] == size:
        return array[None, :], False
    if array.ndim == 2 and array.shape[1] == size and array.shape[0] >= 1:
        return array, True
    raise ValueError(f"{name} must have shape ({size},) or (B, {size}), got {array.shape}")


def as_positive_float(name: str, value) -> float:
    """A finite real number > 0 (an int, float or numpy scalar; not a bool or a string)."""
    if isinstance(value, (bool, np.bool_, str, bytes)) or not (
            isinstance(value, (numbers.Real, np.integer, np.floating))
            or (isinstance(value, np.ndarray) and value.ndim == 0
                and value.dtype.kind in "iuf")):
        raise TypeError(f"{name} must be a real number, got {type(value).__name__} {value!r}")
    number = float(value)
    if not np.isfinite(number) or number <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return number


def as_count(name: str, value, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value}")
    return int(value)


def as_index(name: str, value, stop: int) -> int:
    """An integer ``0 <= value < stop`` (negative indices are refused, not wrapped)."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer in [0, {stop}), got {value!r}")
    if not 0 <= value < stop:
        raise ValueError(f"{name} must lie in [0, {stop}), got {value}")
    return int(value)


#: Relative tolerance of the checks that a matrix is symmetric and PSD.
_PSD_TOLERANCE = 1e-10


def as_weights(name: str, value, m: int) -> np.ndarray:
    """``W``: a length-``m`` vector of entries >= 0 (a diagonal), or an ``(m, m)``
    symmetric positive semi-definite matrix (to a relative ``1e-10``)."""
    W = as_finite_array(name, value)
    if W.ndim == 1:
        if W.shape[0] != m:
            raise ValueError(f"{name} must have length m = {m} (columns of G), got {W.shape[0]}")
        if np.any(W < 0):
            raise ValueError(f"{name} must be >= 0 (squared maximum deviations), "
                             f"got {float(W.min())!r} at index {int(np.argmin(W))}")
        return W
    if W.shape != (m, m):
        raise ValueError(f"{name} must be a length-{m} vector or an ({m}, {m}) matrix, "
                         f"got shape {W.shape}")
    scale = max(1.0, float(np.abs(W).max(initial=0.0)))
    if not np.allclose(W, W.T, rtol=_PSD_TOLERANCE, atol=1e-14 * scale):
        raise ValueError(f"{name} must be symmetric, got an asymmetry of "
                         f"{np.abs(W - W.T).max():.3g}")
    eigenvalues = np.linalg.eigvalsh(W)
    if eigenvalues[0] < -_PSD_TOLERANCE * max(1.0, eigenvalues[-1]):
        raise ValueError(f"{name} must be positive semi-definite, got smallest eigenvalue "
                         f"{eigenvalues[0]:.3g}")
    return W


def as_nonnegative_vector(name: str, value, size: int) -> np.ndarray:
    vector = as_vector(name, value, size)
    if np.any(vector < 0.0):
        raise ValueError(f"{name} must be >= 0 everywhere, got {vector[vector < 0.0][0]!r} "
                         f"at index {int(np.argmax(vector < 0.0))}")
    return vector


def check_names(name: str, names, size: int, default_prefix: str) -> tuple[str, ...]:
    """Signal names: ``None`` gives ``prefix[i]``; otherwise exactly ``size`` strings."""
    if names is None:
        return tuple(f"{default_prefix}[{i}]" for i in range(size))
    names = tuple(names)
    if len(names) != size or not all(isinstance(n, str) for n in names):
        raise ValueError(f"{name} must be {size} strings, got {names!r}")
    return names


def as_order(order) -> int:
    """The order of the sensitivities or tubes asked for: 1 or 2 (a ValueError otherwise)."""
    if isinstance(order, bool) or order not in (1, 2):
        raise ValueError(f"order must be 1 or 2, got {order!r}")
    return int(order)
