"""Tracing the user's callables of a closed loop with CasADi symbols, and the errors that
name a wrong size (``ClosedLoopSystem``'s ``n_*`` arguments)."""

from __future__ import annotations

import casadi as ca
import numpy as np

#: Each argument name of the callables, and the size argument of ClosedLoopSystem it has.
SIZE_NAMES = {"q": "n_q", "u": "n_u", "p": "n_p", "xi": "n_xi", "r": "n_r", "y": "n_y"}


def column(name: str, value, size: int, kind) -> ca.SX | ca.MX:
    """Check a user callable's return value and make it a column of ``size`` entries."""
    if isinstance(value, (list, tuple)):
        value = ca.vertcat(*value)
    if isinstance(value, np.ndarray) or isinstance(value, (int, float)):
        value = kind(ca.DM(value))
    if not isinstance(value, (ca.SX, ca.MX, ca.DM)):
        raise TypeError(f"{name} must return a CasADi column vector, got {type(value).__name__}")
    if value.numel() != size or (value.shape[1] != 1 and value.shape[0] != 1):
        raise ValueError(f"{name} must return a vector of length {size}, got shape {value.shape}")
    return ca.reshape(value, size, 1)


def call(function, *args):
    """Call a Python callable or a casadi.Function with CasADi arguments."""
    if isinstance(function, ca.Function):
        result = function(*args)
        return result[0] if isinstance(result, (list, tuple)) else result
    return function(*args)


def check_function_inputs(name: str, function, arguments: tuple[str, ...],
                          sizes: dict[str, int]) -> None:
    """For a ``casadi.Function``: a ValueError naming the size argument (``n_r``, ``n_y``,
    ...) whose value does not match the length of one of its inputs, or the count of
    inputs; nothing for a Python callable (its sizes show when it is traced)."""
    if not isinstance(function, ca.Function):
        return
    if function.n_in() != len(arguments):
        raise ValueError(f"{name} is a casadi.Function of {function.n_in()} inputs, but it is "
                         f"called as {name}({', '.join(arguments)}) ({len(arguments)} inputs)")
    for index, argument in enumerate(arguments):
        length, expected = function.numel_in(index), sizes[argument]
        if length != expected and not (length == 0 and expected == 0):
            size = SIZE_NAMES[argument]
            raise ValueError(
                f"{size} = {expected} does not match {name}: its input {index} "
                f"({function.name_in(index)}, the argument {argument}) has {length} entries, "
                f"so {size} must be {length}")


def size_error(callables, sizes: dict[str, int], error: Exception) -> Exception:
    """A ``ValueError`` naming the size that is too small for a callable that reads
    beyond one of its arguments (found by tracing it again with that argument
    enlarged); ``error`` itself when no single size explains the failure.

    ``callables`` are ``(name, function or None, argument names)``; ``sizes`` the length
    of each argument name."""
    for kind in (ca.SX, ca.MX):
        for name, function, arguments in callables:
            if function is None or isinstance(function, ca.Function):
                continue

            def traces(enlarged=None):
                symbols = [kind.sym(a, sizes[a] + (64 if a == enlarged else 0))
                           for a in arguments]
                try:
                    call(function, *symbols)
                except Exception:
                    return False
                return True

            if traces():
                continue
            for argument in arguments:
                if traces(argument):
                    size, value = SIZE_NAMES[argument], sizes[argument]
                    detail = str(error).strip().splitlines()[-1][:200]
                    return ValueError(
                        f"{size} = {value} is too small for {name}: it reads beyond its "
                        f"argument {argument} of length {value} ({detail})")
    return error
