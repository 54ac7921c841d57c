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


#: The argument names of each user callable of a closed loop, in call order.
ARGUMENTS = {"control": ("q", "xi", "r", "p"), "dynamics": ("q", "u", "p"),
             "controller_dynamics": ("q", "xi", "r", "p"),
             "controller_update": ("q", "xi", "u", "y", "r", "p"),
             "measurement": ("q", "u", "p")}


def signatures(callables: dict):
    """``(name, callable or None, argument names)`` of the user's callables."""
    return [(name, callables[name], arguments) for name, arguments in ARGUMENTS.items()]


def check_controller(sampled: bool, n_xi: int, n_y: int, callables: dict) -> None:
    """Which controller the keywords of ``ClosedLoopSystem`` describe: a ValueError for a
    combination that describes none (each message names the keywords)."""
    dynamics, update = callables["controller_dynamics"], callables["controller_update"]
    measurement = callables["measurement"]
    if dynamics is not None and update is not None:
        raise ValueError("controller_dynamics (a continuous controller state, dxi/dt) and "
                         "controller_update (a sampled-data one, xi[k+1]) are mutually "
                         "exclusive: give one")
    if not sampled:
        for name, value in (("controller_update", update), ("measurement", measurement)):
            if value is not None:
                raise ValueError(f"{name} belongs to a sampled-data loop: give "
                                 f"sample_period (seconds) too")
        if n_xi > 0 and dynamics is None:
            raise ValueError(f"controller_dynamics is required when n_xi = {n_xi} > 0 (or, "
                             "for a sampled-data controller, controller_update and "
                             "sample_period)")
    else:
        if dynamics is not None:
            raise ValueError("controller_dynamics is a continuous controller state; a "
                             "sampled-data loop (sample_period) updates its controller state "
                             "with controller_update")
        if n_xi > 0 and update is None:
            raise ValueError(f"controller_update is required when n_xi = {n_xi} > 0 in a "
                             "sampled-data loop")
        if n_xi == 0 and update is not None:
            raise ValueError("controller_update needs a controller state: give n_xi > 0")
    if (measurement is None) != (n_y == 0):
        raise ValueError(f"measurement and n_y go together: got n_y = {n_y} and measurement "
                         f"{'None' if measurement is None else 'given'}")
    if measurement is not None and update is None:
        raise ValueError("measurement is read by controller_update: give it too")


def trace_loop(callables: dict, sizes: dict[str, int], sampled: bool, kind) -> dict:
    """The CasADi functions of a closed loop from the user's callables, traced with
    ``kind`` symbols of ``sizes``: ``control_law (x, r, p_n) -> u``, ``plant (q, u, p)
    -> dq/dt``, and ``closed_loop (x, r, p, p_n) -> dx/dt`` of a continuous loop or, for a
    sampled-data loop with a controller state, ``measurement (q, u, p) -> y`` and
    ``controller_update (q, xi, u, y, r, p_n) -> xi_next`` (the others ``None``)."""
    q, xi = kind.sym("q", sizes["q"]), kind.sym("xi", sizes["xi"])
    r, p, p_n = kind.sym("r", sizes["r"]), kind.sym("p", sizes["p"]), kind.sym("p_n", sizes["p"])
    u_in, y_in = kind.sym("u", sizes["u"]), kind.sym("y", sizes["y"])
    x = ca.vertcat(q, xi)
    u = column("control", call(callables["control"], q, xi, r, p_n), sizes["u"], kind)
    f = column("dynamics", call(callables["dynamics"], q, u_in, p), sizes["q"], kind)
    traced = dict(control_law=ca.Function("control_law", [x, r, p_n], [u], ["x", "r", "p_n"],
                                          ["u"]),
                  plant=ca.Function("plant", [q, u_in, p], [f], ["q", "u", "p"], ["qdot"]),
                  closed_loop=None, measurement=None, controller_update=None)
    if sampled:
        if sizes["xi"]:
            measure = callables["measurement"]
            y = (column("measurement", call(measure, q, u_in, p), sizes["y"], kind)
                 if measure is not None else kind(0, 1))
            traced["measurement"] = ca.Function("measurement", [q, u_in, p], [y],
                                                ["q", "u", "p"], ["y"])
            xi_next = column("controller_update",
                             call(callables["controller_update"], q, xi, u_in, y_in, r, p_n),
                             sizes["xi"], kind)
            traced["controller_update"] = ca.Function(
                "controller_update", [q, xi, u_in, y_in, r, p_n], [xi_next],
                ["q", "xi", "u", "y", "r", "p_n"], ["xi_next"])
        return traced
    if sizes["xi"]:
        xidot = column("controller_dynamics",
                       call(callables["controller_dynamics"], q, xi, r, p_n), sizes["xi"], kind)
    else:
        xidot = kind(0, 1)
    # The plant traced on the law's expression (not through the plant's Function): the
    # closed loop's instruction list, hence its kernels, as they always were.
    qdot = column("dynamics", call(callables["dynamics"], q, u, p), sizes["q"], kind)
    traced["closed_loop"] = ca.Function("closed_loop", [x, r, p, p_n], [ca.vertcat(qdot, xidot)],
                                        ["x", "r", "p", "p_n"], ["xdot"])
    return traced
