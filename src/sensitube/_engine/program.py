r"""The traced closed loop as an instruction list, the input of the kernel emitter.

:class:`StageProgram` is the instruction list of what the kernels evaluate per stage,
traced with CasADi's SX after common-subexpression elimination, in one of two schemes:

``"rk4"``
    :math:`G(x, r, p, p_c) = (F(x, r, p, p_c),\ h(x, r, p_c))`, the closed loop of
    eq. (3) with its control law, integrated by the kernels stage by stage (RK4).
``"map"``
    :math:`G(x, w, p, p_c) = (x_{k+1},\ u_k)`, a one-step map with its step input
    :math:`w = (r(t_k), \Delta t)`, applied once per step (Euler, sampled-data loops).

The tables say how each operation is written in C (:data:`SCALAR`) and differentiated
(:data:`PARTIALS`).
"""

from __future__ import annotations

import hashlib

import casadi as ca

from .errors import KernelUnavailable

__all__ = ["C", "FLAT", "NATIVE", "P", "PARTIALS", "R", "SCALAR", "SCHEMES", "StageProgram",
           "X"]

#: Dependency flags of a value: bits for the inputs ``x, r, p, p_c``.
X, R, P, C = 1, 2, 4, 8
_INPUT_FLAGS = (X, R, P, C)

#: Scalar C of each supported operation (``{0}``, ``{1}``: operands).
SCALAR = {
    ca.OP_ASSIGN: "{0}", ca.OP_ADD: "{0} + {1}", ca.OP_SUB: "{0} - {1}",
    ca.OP_MUL: "{0} * {1}", ca.OP_DIV: "{0} / {1}", ca.OP_NEG: "-{0}",
    ca.OP_EXP: "exp({0})", ca.OP_LOG: "log({0})", ca.OP_POW: "pow({0}, {1})",
    ca.OP_CONSTPOW: "pow({0}, {1})", ca.OP_SQRT: "sqrt({0})", ca.OP_SQ: "{0} * {0}",
    ca.OP_TWICE: "2.0 * {0}", ca.OP_SIN: "sin({0})", ca.OP_COS: "cos({0})",
    ca.OP_TAN: "tan({0})", ca.OP_ASIN: "asin({0})", ca.OP_ACOS: "acos({0})",
    ca.OP_ATAN: "atan({0})", ca.OP_LT: "(double)({0} < {1})", ca.OP_LE: "(double)({0} <= {1})",
    ca.OP_EQ: "(double)({0} == {1})", ca.OP_NE: "(double)({0} != {1})",
    ca.OP_NOT: "(double)(!{0})", ca.OP_AND: "(double)({0} && {1})",
    ca.OP_OR: "(double)({0} || {1})", ca.OP_FLOOR: "floor({0})", ca.OP_CEIL: "ceil({0})",
    ca.OP_FMOD: "fmod({0}, {1})", ca.OP_FABS: "fabs({0})", ca.OP_SIGN: "st_sign({0})",
    ca.OP_COPYSIGN: "copysign({0}, {1})", ca.OP_IF_ELSE_ZERO: "({0} ? {1} : 0.0)",
    ca.OP_ERF: "erf({0})", ca.OP_FMIN: "fmin({0}, {1})", ca.OP_FMAX: "fmax({0}, {1})",
    ca.OP_INV: "1.0 / {0}", ca.OP_SINH: "sinh({0})", ca.OP_COSH: "cosh({0})",
    ca.OP_TANH: "tanh({0})", ca.OP_ASINH: "asinh({0})", ca.OP_ACOSH: "acosh({0})",
    ca.OP_ATANH: "atanh({0})", ca.OP_ATAN2: "atan2({0}, {1})", ca.OP_LOG1P: "log1p({0})",
    ca.OP_EXPM1: "expm1({0})", ca.OP_HYPOT: "hypot({0}, {1})",
    ca.OP_REMAINDER: "remainder({0}, {1})",
}
#: Operations that GNU C vectors do natively (others run lane by lane).
NATIVE = {ca.OP_ASSIGN, ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_NEG, ca.OP_SQ,
           ca.OP_TWICE}
#: Operations whose derivative is zero almost everywhere.
FLAT = {ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_NOT, ca.OP_AND, ca.OP_OR,
         ca.OP_FLOOR, ca.OP_CEIL, ca.OP_SIGN}
#: Partial derivatives ``(d/d{0}, d/d{1})`` as scalar C; ``{z}`` is the result.
PARTIALS = {
    ca.OP_ASSIGN: ("1.0", None), ca.OP_ADD: ("1.0", "1.0"), ca.OP_SUB: ("1.0", "-1.0"),
    ca.OP_NEG: ("-1.0", None), ca.OP_TWICE: ("2.0", None), ca.OP_SQ: ("2.0 * {0}", None),
    ca.OP_MUL: ("{1}", "{0}"), ca.OP_DIV: ("1.0 / {1}", "-{z} / {1}"), ca.OP_EXP: ("{z}", None), ca.OP_LOG: ("1.0 / {0}", None),
    ca.OP_SQRT: ("0.5 / {z}", None), ca.OP_SIN: ("cos({0})", None),
    ca.OP_COS: ("-sin({0})", None), ca.OP_TAN: ("1.0 + {z} * {z}", None),
    ca.OP_ASIN: ("1.0 / sqrt(1.0 - {0} * {0})", None),
    ca.OP_ACOS: ("-1.0 / sqrt(1.0 - {0} * {0})", None),
    ca.OP_ATAN: ("1.0 / (1.0 + {0} * {0})", None), ca.OP_FABS: ("st_sign({0})", None),
    ca.OP_INV: ("-({z} * {z})", None), ca.OP_SINH: ("cosh({0})", None),
    ca.OP_COSH: ("sinh({0})", None), ca.OP_TANH: ("1.0 - {z} * {z}", None),
    ca.OP_ASINH: ("1.0 / sqrt(1.0 + {0} * {0})", None),
    ca.OP_ACOSH: ("1.0 / sqrt({0} * {0} - 1.0)", None),
    ca.OP_ATANH: ("1.0 / (1.0 - {0} * {0})", None),
    ca.OP_ERF: ("1.1283791670955126 * exp(-{0} * {0})", None),
    ca.OP_LOG1P: ("1.0 / (1.0 + {0})", None), ca.OP_EXPM1: ("{z} + 1.0", None),
    ca.OP_POW: ("{1} * pow({0}, {1} - 1.0)", "log({0}) * {z}"),
    ca.OP_CONSTPOW: ("{1} * pow({0}, {1} - 1.0)", None),
    ca.OP_ATAN2: ("{1} / ({0} * {0} + {1} * {1})", "-{0} / ({0} * {0} + {1} * {1})"),
    ca.OP_HYPOT: ("{0} / {z}", "{1} / {z}"),
    # As CasADi differentiates them: ties share the derivative, the condition is 0/1.
    ca.OP_FMIN: ("(double)({0} <= {1}) / ((double)({0} <= {1}) + (double)({1} <= {0}))",
                 "(double)({1} <= {0}) / ((double)({0} <= {1}) + (double)({1} <= {0}))"),
    ca.OP_FMAX: ("(double)({1} <= {0}) / ((double)({0} <= {1}) + (double)({1} <= {0}))",
                 "(double)({0} <= {1}) / ((double)({0} <= {1}) + (double)({1} <= {0}))"),
    ca.OP_IF_ELSE_ZERO: (None, "({0} ? 1.0 : 0.0)"),
}
#: The schemes of a program (see the module docstring).
SCHEMES = ("rk4", "map")


class StageProgram:
    """The instruction list of ``G(x, r, p, p_c) -> [F; u]`` (an SX function).

    ``values[k] = (op, operands, constant, flags)`` in evaluation order, operands
    being earlier value indices; ``outputs[row]`` is the value of output row ``row``
    (absent rows are structural zeros). ``flags`` says on which inputs a value
    depends (bits for ``x, r, p, p_c``). ``scheme`` (:data:`SCHEMES`) says what ``G``
    is: ``"rk4"``, the closed loop's derivative and inputs (``r`` the reference,
    ``n_r`` entries), or ``"map"``, the next state and the inputs (``r`` the step input
    ``(r(t_k), dt)``, ``n_r + 1`` entries).
    """

    def __init__(self, function: ca.Function, n_x: int, n_u: int, scheme: str = "rk4"):
        if not function.is_a("SXFunction"):
            raise KernelUnavailable("the closed loop is not an SX function")
        if scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {scheme!r}")
        self.n_x, self.n_u, self.scheme = n_x, n_u, scheme
        #: The reference's size (the map's step input has one entry more, dt).
        self.n_r = function.size1_in(1) - (scheme == "map")
        self.n_p = function.size1_in(2)
        rows = function.sparsity_out(0).row()
        slots: dict[int, int] = {}
        values: list[tuple] = []
        outputs: dict[int, int] = {}
        for k in range(function.n_instructions()):
            op = function.instruction_id(k)
            inputs = function.instruction_input(k)
            result = function.instruction_output(k)
            if op == ca.OP_OUTPUT:
                outputs[rows[result[1]]] = slots[inputs[0]]
                continue
            if op == ca.OP_INPUT:
                entry = (op, (inputs[0], inputs[1]), 0.0, _INPUT_FLAGS[inputs[0]])
            elif op == ca.OP_CONST:
                entry = (op, (), float(function.instruction_constant(k)), 0)
            elif op in SCALAR:
                operands = tuple(slots[i] for i in inputs)
                flags = 0
                for i in operands:
                    flags |= values[i][3]
                entry = (op, operands, 0.0, flags)
            else:
                raise KernelUnavailable(f"operation {op} of the closed loop has no C kernel")
            slots[result[0]] = len(values)
            values.append(entry)
        self.values = values
        self.outputs = outputs

    @classmethod
    def from_closed_loop(cls, closed_loop: ca.Function, control_law: ca.Function,
                         n_x: int, n_r: int, n_p: int, n_u: int) -> "StageProgram":
        x, r = ca.SX.sym("x", n_x), ca.SX.sym("r", n_r)
        p, p_c = ca.SX.sym("p", n_p), ca.SX.sym("p_c", n_p)
        try:
            expression = ca.vertcat(closed_loop(x, r, p, p_c), control_law(x, r, p_c))
        except Exception as error:  # MX-only functions cannot take SX arguments
            raise KernelUnavailable(f"the closed loop cannot be traced with SX: {error}") \
                from None
        cse = getattr(ca, "cse", lambda e: e)  # common subexpressions (CasADi >= 3.6)
        function = ca.Function("stage", [x, r, p, p_c], [cse(expression)])
        return cls(function, n_x, n_u)

    def digest(self) -> str:
        """A short hash of the instruction list (names the generated files)."""
        layout = (self.n_x, self.n_u, self.n_r, self.n_p, self.values,
                  sorted(self.outputs.items()))
        # An RK4 program hashes as it always did (its kernels stay in the cache).
        text = repr(layout if self.scheme == "rk4" else (self.scheme,) + layout)
        return hashlib.sha256(text.encode()).hexdigest()[:12]


#: Edges per fused multiply-add chain, and chains per sum at most: long sums are split
