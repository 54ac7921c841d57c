r"""Second-order sensitivities in C: the traced closed loop's second derivatives by pairs.

:class:`PairKernel` propagates, for the tracked columns :math:`a, b` of
:math:`\gamma`, the nominal state, the first-order columns
:math:`S_a = \partial x/\partial\gamma_a` and the second-order columns
:math:`S_{ab} = \partial^2 x/\partial\gamma_a\partial\gamma_b` of the closed loop
through the same instruction list (:class:`~sensitube._engine.program.StageProgram`)
and the same scheme (RK4 stages, or a one-step map) as the first-order kernels. For an
instruction :math:`v = \mathrm{op}(x, y)` the chain rule to second order reads

.. math::

    v_a = \mathrm{op}_x x_a + \mathrm{op}_y y_a, \qquad
    v_{ab} = \mathrm{op}_x x_{ab} + \mathrm{op}_y y_{ab} + \mathrm{op}_{xx} x_a x_b
    + \mathrm{op}_{xy} (x_a y_b + x_b y_a) + \mathrm{op}_{yy} y_a y_b

(first partials :data:`~sensitube._engine.program.PARTIALS`, second ones
:data:`SECOND`). Seeds: the state's parts are :math:`(S_a, S_{ab})`, the plant
parameters' :math:`(E_a, 0)`; the reference and the controller's (nominal) parameters
have none. The RK4 stages :math:`x + c\,k` and the step :math:`x + \tfrac{h}{6}(k_1 +
2k_2 + 2k_3 + k_4)` are linear, so every part takes them as they are: the result is the
exact second derivative of the discrete scheme, as :mod:`sensitube.core.second_order`
derives through the variational loop.

Each stage runs in two passes, so that what all pairs share is computed once:

1. the *first pass* (``st_first``, then ``st_tangent`` for the other vectors of columns)
   evaluates the nominal and the first-order parts :math:`v_a` of every column, one GNU C
   vector of columns at a time. It stores the partials the second pass multiplies by
   (``cf``) and the first-order parts of every operand of a second-order term (``F``,
   one row of columns each).
2. the *second pass* (``st_second``) evaluates the second-order parts alone, for one
   *pair vector*: row :math:`a` and the columns :math:`b_0 .. b_0 + L - 1` (``L`` lanes,
   :math:`b \ge a`), reading :math:`x_a` as a number and :math:`x_{b_0..}` as a vector
   from ``F`` and the partials from ``cf``.

Its cost is that of the program's second-order part per pair vector (about
:math:`m^2 / 2L` of them), plus one first-order propagation. The code is as long as the
program whatever the number of columns, so it builds in seconds for big closed loops
(URDF arms); long programs are split into functions of :data:`_CHUNK` instructions,
values read across functions spilled to work arrays, as in
:mod:`~sensitube._engine.tangents`. The pairs come out packed (the upper triangle,
:func:`pair_layout`), which :func:`~sensitube._engine.spectral.symmetric_bounds`
reduces to the tubes' bounds without unpacking them.
"""

from __future__ import annotations

import ctypes
import hashlib

import casadi as ca
import numpy as np

from .cache import load_library
from .errors import KernelUnavailable
from .program import FLAT, PARTIALS, SCALAR, StageProgram
from .tangents import _literal
from .toolchain import lanes, second_order_flags

__all__ = ["PairKernel", "SECOND", "pair_layout", "pair_vectors", "unpack_pairs"]

#: Second partial derivatives ``(d2/d{0}2, d2/d{0}d{1}, d2/d{1}2)`` as scalar C (``None``:
#: zero), ``{z}`` the result; the first partials are :data:`~sensitube._engine.program.PARTIALS`
#: (with the product rule's and the quotient's written out below). Operations absent
#: here and from :data:`~sensitube._engine.program.FLAT` have no C second derivative.
SECOND = {
    ca.OP_ASSIGN: (None,), ca.OP_NEG: (None,), ca.OP_TWICE: (None,),
    ca.OP_ADD: (None, None, None), ca.OP_SUB: (None, None, None),
    ca.OP_MUL: (None, "1.0", None),
    ca.OP_DIV: (None, "-1.0 / ({1} * {1})", "2.0 * {z} / ({1} * {1})"),
    ca.OP_SQ: ("2.0",),
    ca.OP_EXP: ("{z}",), ca.OP_LOG: ("-1.0 / ({0} * {0})",),
    ca.OP_SQRT: ("-0.25 / ({z} * {0})",),
    ca.OP_SIN: ("-{z}",), ca.OP_COS: ("-{z}",), ca.OP_TAN: ("2.0 * {z} * (1.0 + {z} * {z})",),
    ca.OP_ASIN: ("{0} / ((1.0 - {0} * {0}) * sqrt(1.0 - {0} * {0}))",),
    ca.OP_ACOS: ("-{0} / ((1.0 - {0} * {0}) * sqrt(1.0 - {0} * {0}))",),
    ca.OP_ATAN: ("-2.0 * {0} / ((1.0 + {0} * {0}) * (1.0 + {0} * {0}))",),
    ca.OP_FABS: (None,), ca.OP_INV: ("2.0 * {z} * {z} * {z}",),
    ca.OP_SINH: ("{z}",), ca.OP_COSH: ("{z}",),
    ca.OP_TANH: ("-2.0 * {z} * (1.0 - {z} * {z})",),
    ca.OP_ASINH: ("-{0} / ((1.0 + {0} * {0}) * sqrt(1.0 + {0} * {0}))",),
    ca.OP_ACOSH: ("-{0} / (({0} * {0} - 1.0) * sqrt({0} * {0} - 1.0))",),
    ca.OP_ATANH: ("2.0 * {0} / ((1.0 - {0} * {0}) * (1.0 - {0} * {0}))",),
    ca.OP_ERF: ("-2.2567583341910252 * {0} * exp(-{0} * {0})",),
    ca.OP_LOG1P: ("-1.0 / ((1.0 + {0}) * (1.0 + {0}))",), ca.OP_EXPM1: ("{z} + 1.0",),
    ca.OP_CONSTPOW: ("{1} * ({1} - 1.0) * pow({0}, {1} - 2.0)", None, None),
    ca.OP_POW: ("{1} * ({1} - 1.0) * pow({0}, {1} - 2.0)",
                "pow({0}, {1} - 1.0) * (1.0 + {1} * log({0}))", "{z} * log({0}) * log({0})"),
    ca.OP_ATAN2: ("-2.0 * {0} * {1} / (({0} * {0} + {1} * {1}) * ({0} * {0} + {1} * {1}))",
                  "({0} * {0} - {1} * {1}) / (({0} * {0} + {1} * {1}) * ({0} * {0} + {1} * {1}))",
                  "2.0 * {0} * {1} / (({0} * {0} + {1} * {1}) * ({0} * {0} + {1} * {1}))"),
    ca.OP_HYPOT: ("{1} * {1} / ({z} * {z} * {z})", "-{0} * {1} / ({z} * {z} * {z})",
                  "{0} * {0} / ({z} * {z} * {z})"),
    ca.OP_FMIN: (None, None, None), ca.OP_FMAX: (None, None, None),
    ca.OP_IF_ELSE_ZERO: (None, None, None),
}

#: Instructions per C function (the compiler's time grows faster than a function's size).
_CHUNK = 1500

_PRELUDE = """#include <math.h>
#include <stdlib.h>
#include <string.h>
#define LANES %(lanes)d
#define NX %(n_x)d
#define NU %(n_u)d
#define NR %(n_r)d
#define NP %(n_p)d
#define NO (NX + NU)
#define NCF %(n_cf)d
#define NF %(n_f)d
typedef double vec __attribute__((vector_size(8 * LANES)));
typedef double uvec __attribute__((vector_size(8 * LANES), aligned(8)));
static inline double st_sign(double a) { return a < 0.0 ? -1.0 : (a > 0.0 ? 1.0 : a); }
/* Work arrays: values read by a later chunk of a pass (doubles, and vectors). */
typedef struct { double* m; vec* mv; } work_t;
/* The first-order parts of stored value s: column a (a double), and columns b0 .. b0 +
   LANES - 1 (a vector, unaligned). */
#define FA(s) (F[(size_t)(s) * mpad + a])
#define FB(s) (*(const uvec*)(F + (size_t)(s) * mpad + b0))
"""

_DRIVER = """
/* The nominal X (N+1, NX), U (N+1, NU) and first-order columns dX (N+1, NX, M), dU (N+1,
   NU, M) (written when write_first is 1), and the second-order columns ddX (N+1, NX, P),
   ddU (N+1, NU, P), P = M (M + 1) / 2 pairs a <= b row by row, of the npv pair vectors
   (pa[j], pb[j] .. pb[j] + LANES - 1), seeded with S0 (NX, M) and pseed (NP, M).
   scheme 0: RK4 stages of the closed loop's derivative, 1: a one-step map (x_{k+1}, u_k)
   with step input (r, dt). Each step runs the first pass (nominal, first-order parts,
   the coefficients and parts the second pass reads) for its stages, then the second pass
   of every pair vector. Returns the first grid point with a non-finite value, -1 if
   none, -2 without memory. */
int sensitube_pairs(const double* x0, const double* S0, const double* RR, const double* p,
    const double* pseed, double dt, int N, int M, int npv, const int* pa, const int* pb,
    int scheme, int write_first, double* X, double* U, double* dX, double* dU, double* ddX,
    double* ddU) {
  /* NV vectors of columns, one at least: the first pass also gives the nominal */
  const int NV = M > 0 ? (M + LANES - 1) / LANES : 1, mpad = (NV + 1) * LANES;
  const int P = M * (M + 1) / 2;
  const int stages = scheme == 1 ? 1 : 4;
  work_t w = {NULL, NULL};
  double *cf = NULL, *F = NULL;
  vec *sa = NULL, *xa = NULL, *ka = NULL, *qa = NULL, *sab = NULL;
  int bad = -1;
  size_t nF = (size_t)4 * NF * mpad;
  if (posix_memalign((void**)&w.m, 64, sizeof(double) * %(n_spill)d) != 0
      || posix_memalign((void**)&w.mv, sizeof(vec), sizeof(vec) * %(n_spill)d) != 0
      || posix_memalign((void**)&cf, 64, sizeof(double) * 4 * NCF) != 0
      || posix_memalign((void**)&F, sizeof(vec), sizeof(double) * nF) != 0
      || posix_memalign((void**)&sa, sizeof(vec), sizeof(vec) * NV * NX) != 0
      || posix_memalign((void**)&xa, sizeof(vec), sizeof(vec) * NV * NX) != 0
      || posix_memalign((void**)&ka, sizeof(vec), sizeof(vec) * 4 * NV * NO) != 0
      || posix_memalign((void**)&qa, sizeof(vec), sizeof(vec) * NV * NP) != 0
      || posix_memalign((void**)&sab, sizeof(vec), sizeof(vec) * (size_t)(npv > 0 ? npv : 1) * NX) != 0) {
    bad = -2;
    goto done;
  }
  memset(F, 0, sizeof(double) * nF);
  const double h2 = 0.5 * dt, h6 = dt / 6.0;
  const double cs[4] = {0.0, h2, h2, dt};
  double x[NX], xs[NX], k[4][NO], step_input[NR + 1];
  vec d[NX], kab[4][NO];
  for (int i = 0; i < NX; i++) {
    x[i] = x0[i];
    for (int v = 0; v < NV; v++)
      for (int l = 0; l < LANES; l++) {
        int c = v * LANES + l;
        sa[v * NX + i][l] = c < M ? S0[i * M + c] : 0.0;
      }
  }
  for (int i = 0; i < NP; i++)
    for (int v = 0; v < NV; v++)
      for (int l = 0; l < LANES; l++) {
        int c = v * LANES + l;
        qa[v * NP + i][l] = c < M ? pseed[i * M + c] : 0.0;
      }
  memset(sab, 0, sizeof(vec) * (size_t)npv * NX);
  for (int n = 0; n <= N; n++) {
    /* The stage references of step n; the last grid point reads r(t_N), the third
       stage value of the last step. */
    const double* r0 = n < N ? RR + (size_t)n * 3 * NR
                             : (N > 0 ? RR + (size_t)(N - 1) * 3 * NR + 2 * NR : RR);
    const double* rs[4] = {r0, r0 + NR, r0 + NR, r0 + 2 * NR};
    if (scheme == 1) {
      for (int i = 0; i < NR; i++) step_input[i] = r0[i];
      step_input[NR] = dt;
      rs[0] = step_input;
    }
    const int used = n < N ? stages : 1;  /* the last grid point: its inputs only */
    for (int s = 0; s < used; s++) {  /* first pass: stage s of every column vector */
      for (int i = 0; i < NX; i++) xs[i] = s == 0 ? x[i] : x[i] + cs[s] * k[s - 1][i];
      for (int v = 0; v < NV; v++) {
        const vec* in = sa + v * NX;
        if (s > 0) {
          const vec* prev = ka + ((size_t)(s - 1) * NV + v) * NO;
          for (int i = 0; i < NX; i++) xa[v * NX + i] = sa[v * NX + i] + cs[s] * prev[i];
          in = xa + v * NX;
        }
        if (v == 0)
          st_first(xs, in, rs[s], p, p, qa, k[s], ka + (size_t)s * NV * NO, cf + s * NCF,
                   F + (size_t)s * NF * mpad, 0, mpad, &w);
        else
          st_tangent(in, qa + v * NP, cf + s * NCF, F + (size_t)s * NF * mpad, v * LANES, mpad,
                     ka + ((size_t)s * NV + v) * NO, &w);
      }
    }
    if (write_first) {
      for (int i = 0; i < NX; i++) {
        X[(size_t)n * NX + i] = x[i];
        for (int c = 0; c < M; c++) dX[((size_t)n * NX + i) * M + c] = sa[(c / LANES) * NX + i][c %% LANES];
      }
      for (int i = 0; i < NU; i++) {
        U[(size_t)n * NU + i] = k[0][NX + i];
        for (int c = 0; c < M; c++)
          dU[((size_t)n * NU + i) * M + c] = ka[(size_t)(c / LANES) * NO + NX + i][c %% LANES];
      }
    }
    int finite = 1;
    for (int i = 0; i < NX && finite; i++) finite = isfinite(x[i]);
    for (int i = 0; i < NU && finite; i++) finite = isfinite(k[0][NX + i]);
    {
      vec zero = {0};
      for (int v = 0; v < NV; v++) {
        for (int i = 0; i < NX; i++) zero += 0.0 * sa[v * NX + i];
        for (int i = 0; i < NU; i++) zero += 0.0 * ka[(size_t)v * NO + NX + i];
      }
      for (int l = 0; l < LANES; l++) finite = finite && zero[l] == 0.0;
    }
    /* second pass: every pair vector through the stages of step n */
    vec zero = {0};
    for (int j = 0; j < npv && finite; j++) {
      const int a = pa[j], b0 = pb[j], row = a * M - a * (a - 1) / 2 - a;
      vec* st = sab + (size_t)j * NX;
      for (int s = 0; s < used; s++) {
        const vec* in = st;
        if (s > 0) {
          for (int i = 0; i < NX; i++) d[i] = st[i] + cs[s] * kab[s - 1][i];
          in = d;
        }
        st_second(in, cf + s * NCF, F + (size_t)s * NF * mpad, a, b0, mpad, kab[s], &w);
      }
      for (int i = 0; i < NX; i++) zero += 0.0 * st[i];
      for (int i = 0; i < NU; i++) zero += 0.0 * kab[0][NX + i];
      {
        const size_t at = (size_t)row + b0;
        if (b0 + LANES <= M) {  /* a whole vector of pairs: one store per row */
          for (int i = 0; i < NX; i++) *(uvec*)(ddX + ((size_t)n * NX + i) * P + at) = st[i];
          for (int i = 0; i < NU; i++)
            *(uvec*)(ddU + ((size_t)n * NU + i) * P + at) = kab[0][NX + i];
        } else {
          for (int l = 0; b0 + l < M; l++) {
            for (int i = 0; i < NX; i++) ddX[((size_t)n * NX + i) * P + at + l] = st[i][l];
            for (int i = 0; i < NU; i++) ddU[((size_t)n * NU + i) * P + at + l] = kab[0][NX + i][l];
          }
        }
      }
      if (n == N) continue;
      if (scheme == 1) {
        memcpy(st, kab[0], sizeof(vec) * NX);
        continue;
      }
      for (int i = 0; i < NX; i++)
        st[i] = st[i] + h6 * (((kab[0][i] + 2.0 * kab[1][i]) + 2.0 * kab[2][i]) + kab[3][i]);
    }
    for (int l = 0; l < LANES; l++) finite = finite && zero[l] == 0.0;
    if (!finite) {
      bad = n;
      break;
    }
    if (n == N) break;
    if (scheme == 1) {
      memcpy(x, k[0], sizeof(double) * NX);
      for (int v = 0; v < NV; v++) memcpy(sa + v * NX, ka + (size_t)v * NO, sizeof(vec) * NX);
      continue;
    }
    for (int i = 0; i < NX; i++)
      x[i] = x[i] + h6 * (((k[0][i] + 2.0 * k[1][i]) + 2.0 * k[2][i]) + k[3][i]);
    for (int v = 0; v < NV; v++)
      for (int i = 0; i < NX; i++) {
        const vec* k1 = ka + (size_t)v * NO;
        const vec* k2 = ka + ((size_t)NV + v) * NO;
        const vec* k3 = ka + ((size_t)2 * NV + v) * NO;
        const vec* k4 = ka + ((size_t)3 * NV + v) * NO;
        sa[v * NX + i] = sa[v * NX + i] + h6 * (((k1[i] + 2.0 * k2[i]) + 2.0 * k3[i]) + k4[i]);
      }
  }
done:
  free(w.m); free(w.mv); free(cf); free(F); free(sa); free(xa); free(ka); free(qa); free(sab);
  return bad;
}
"""


def pair_layout(columns: int) -> tuple[np.ndarray, np.ndarray]:
    """``(a, b)``: the pairs ``a <= b`` of ``columns`` tracked columns, row by row (int32)."""
    a, b = np.triu_indices(columns)
    return a.astype(np.int32), b.astype(np.int32)


#: The weight 1 of a term of the second pass: ``(sign, cf slot or None)``.
_UNIT = (1.0, None)


def _sum(terms) -> str:
    """The C of a sum of second-pass terms ``((sign, slot), base)``: ``base`` a formed
    value ``("D", k)``, a state seed ``("x", index)`` or the product of two rows of
    first-order parts ``("P", i, j)`` (``x_a y_b + y_a x_b``, ``x_a x_b`` when
    ``i == j``)."""
    text = ""
    for (sign, slot), base in terms:
        factor = "" if slot is None else f"cf[{slot}] * "
        if base[0] == "P":
            _, i, j = base
            scaled = f"({factor}FA({i}))" if factor else f"FA({i})"
            if i == j:
                part = f"{scaled} * FB({i})"
            else:
                other = f"({factor}FA({j}))" if factor else f"FA({j})"
                part = f"({scaled} * FB({j}) + {other} * FB({i}))"
        else:
            part = f"{factor}{'D' + str(base[1]) if base[0] == 'D' else f'xab[{base[1]}]'}"
        if not text:
            text = part if sign > 0 else f"-{part}"
        else:
            text += f" + {part}" if sign > 0 else f" - {part}"
    return text or "(vec){0}"


class _Value:
    """How the emitter names one value: its nominal, and whether its first-order parts
    (``first``) and its second-order part (``second``) may be non-zero."""

    __slots__ = ("first", "second")

    def __init__(self, first: bool, second: bool):
        self.first, self.second = first, second


def _flags(program: StageProgram) -> list[_Value]:
    """Which parts of each value may be non-zero: first-order parts flow from the state
    and the plant parameters, second-order ones from the state and from every nonlinear
    operation on first-order parts."""
    flags: list[_Value] = []
    for op, operands, _, _ in program.values:
        if op == ca.OP_INPUT:
            which = operands[0]
            flags.append(_Value(which in (0, 2), which == 0))
            continue
        if op == ca.OP_CONST or op in FLAT:
            flags.append(_Value(False, False))
            continue
        if op not in SECOND:
            if any(flags[i].first for i in operands):
                raise KernelUnavailable(f"operation {op} has no second derivative in C")
            flags.append(_Value(False, False))
            continue
        first_partials = PARTIALS[op]
        live = [flags[i].first and d is not None for i, d in zip(operands, first_partials)]
        first = any(live)
        second = any(flags[i].second and d is not None
                     for i, d in zip(operands, first_partials))
        seconds = SECOND[op]
        if len(seconds) == 1:
            second = second or (seconds[0] is not None and live[0])
        else:
            d_xx, d_xy, d_yy = seconds
            lx = live[0]
            ly = len(live) > 1 and live[1]
            second = second or (d_xx is not None and lx) or (d_xy is not None and lx and ly) \
                or (d_yy is not None and ly)
        flags.append(_Value(first, second))
    return flags


class _Emitter:
    """The C of the two passes, ``st_first`` and ``st_second``, of one
    :class:`StageProgram` (module docstring).

    The first pass is the program's nominal and first-order parts, one vector of columns
    at a time; it also stores the coefficients the second pass multiplies by (``cf``,
    doubles: partials at the nominal) and the first-order parts of every value that a
    second-order term reads (``F``, one row of columns each). The second pass is the
    second-order parts alone, for one pair vector ``(a, b0 .. b0 + LANES - 1)``, reading
    those two arrays.
    """

    def __init__(self, program: StageProgram):
        self.program = program
        self.flags = _flags(program)
        self.coefficients: dict[str, int] = {}  # stored coefficient -> its slot in cf
        self.stored: dict[int, int] = {}   # value -> its row of first-order parts in F
        self.first_lines: list[list[str]] = []
        self.tangent_lines: list[list[str]] = []
        local = []
        for k in range(len(program.values)):
            first, tangent, terms = self._statements(k)
            self.first_lines.append(first)
            self.tangent_lines.append(tangent)
            local.append(terms)
        self._second_pass(local)
        for i, row in self.stored.items():  # right after the value's first-order parts
            for lines in (self.first_lines, self.tangent_lines):
                lines[i].append(f"*(vec*)(F + {row} * mpad + col) = A{i};")

    def _coefficient(self, text: str, k: int, operands, lines: list[str]) -> str:
        """A named double for the partial ``text`` of value ``k`` (``'1.0'`` stays as it is)."""
        if text in ("1.0", "-1.0"):
            return text
        expression = text.format(*(f"v{i}" for i in operands), z=f"v{k}")
        name = f"c{k}_{len(lines)}"
        lines.append(f"const double {name} = {expression};")
        return name

    def _slot(self, name: str, lines: list[str]) -> int:
        """The slot of ``cf`` that the first pass sets to its double ``name`` (stored by
        ``lines`` the first time)."""
        if name not in self.coefficients:
            self.coefficients[name] = len(self.coefficients)
            lines.append(f"cf[{self.coefficients[name]}] = {name};")
        return self.coefficients[name]

    def _stored(self, name: str, lines: list[str]) -> str:
        """``cf[slot]``, the later passes' reading of the first pass's double ``name``."""
        if name in ("1.0", "-1.0"):
            return name
        return f"cf[{self._slot(name, lines)}]"

    def _weight(self, name: str, lines: list[str]) -> tuple[float, int | None]:
        """``(sign, slot)``: the coefficient ``name`` as a factor of the second pass,
        ``cf[slot]`` (``None``: 1) times the sign."""
        if name in ("1.0", "-1.0"):
            return (1.0 if name == "1.0" else -1.0), None
        return 1.0, self._slot(name, lines)

    def _second_pass(self, local: list) -> None:
        """The second pass's statements from each value's terms ``local[k]`` (``None``:
        no second-order part), and the values each reads."""
        self.formed = [terms is not None for terms in local]
        self.second_lines = [[] if terms is None else [f"const vec D{k} = {_sum(terms)};"]
                             for k, terms in enumerate(local)]
        self.second_reads = [{b[1] for _, b in terms or () if b[0] == "D"} for terms in local]

    def _row(self, i: int) -> int:
        if i not in self.stored:
            self.stored[i] = len(self.stored)
        return self.stored[i]

    @staticmethod
    def _term(coefficient: str, part: str) -> str:
        if coefficient == "1.0":
            return part
        if coefficient == "-1.0":
            return f"-{part}"
        return f"{coefficient} * {part}"

    def _statements(self, k: int) -> tuple[list[str], list[str], list[str]]:
        """The statements of value ``k`` in the first pass, in the tangent pass (the first
        pass's first-order parts for the other column vectors, its coefficients read from
        ``cf``) and in the second pass."""
        op, operands, constant, _ = self.program.values[k]
        flag = self.flags[k]
        v, A, D = f"v{k}", f"A{k}", f"D{k}"
        if op == ca.OP_INPUT:
            which, index = operands
            source = ("x", "r", "p", "pc")[which]
            first = [f"const double {v} = {source}[{index}];"]
            tangent = []
            if flag.first:
                tangent = [f"const vec {A} = {'xa' if which == 0 else 'qa'}[{index}];"]
            return first + tangent, tangent, ([(_UNIT, ("x", index))] if flag.second else None)
        if op == ca.OP_CONST:
            return [f"const double {v} = {_literal(constant)};"], [], None
        first = [f"const double {v} = {SCALAR[op].format(*(f'v{i}' for i in operands))};"]
        if not flag.first and not flag.second:
            return first, [], None
        d1 = PARTIALS[op]
        if op == ca.OP_MUL:
            d1 = ("{1}", "{0}")
        live = [self.flags[i].first and d is not None for i, d in zip(operands, d1)]
        coefficients = [self._coefficient(d, k, operands, first)
                        if d is not None and (self.flags[i].first or self.flags[i].second)
                        else None for i, d in zip(operands, d1)]
        tangent = []
        if flag.first:
            terms = [(c, f"A{i}") for i, c, on in zip(operands, coefficients, live) if on]
            first.append(f"const vec {A} = {' + '.join(self._term(*t) for t in terms)};")
            tangent.append(f"const vec {A} = "
                           f"{' + '.join(self._term(self._stored(c, first), a) for c, a in terms)};")
        if not flag.second:
            return first, tangent, None
        terms = [(self._weight(c, first), ("D", i))
                 for i, c in zip(operands, coefficients) if c is not None and self.flags[i].second]
        seconds = SECOND[op]
        x = operands[0]
        products = []  # (second partial, operand, operand)
        if len(seconds) == 1:
            if seconds[0] is not None and live[0]:
                products.append((seconds[0], x, x))
        else:
            y = operands[1]
            d_xx, d_xy, d_yy = seconds
            lx, ly = live[0], live[1]
            products += [(d, i, j) for d, i, j, on in ((d_xx, x, x, lx), (d_xy, x, y, lx and ly),
                                                       (d_yy, y, y, ly)) if d is not None and on]
        for d, i, j in products:
            weight = self._weight(self._coefficient(d, k, operands, first), first)
            terms.append((weight, ("P", self._row(i), self._row(j))))
        return first, tangent, terms

    def _operands(self, k: int) -> set:
        """The values the first and tangent passes read in value ``k``'s statements."""
        op, operands, _, _ = self.program.values[k]
        return set() if op in (ca.OP_INPUT, ca.OP_CONST) else set(operands)

    def _pass(self, name: str, arguments: str, lines: list[list[str]], reads, parts,
              outputs) -> tuple[str, int]:
        """``(C, values spilled)`` of one pass: functions of :data:`_CHUNK` values, the
        values that a later function reads (``reads(k)``: the values read in value
        ``k``'s statements) spilled to the work arrays. ``parts(i)`` names value ``i``'s
        ``(doubles, vectors)`` in this pass; ``outputs(row, k)`` are the statements of
        one output row."""
        values = self.program.values
        chunk_of = [k // _CHUNK for k in range(len(values))]
        last = chunk_of[-1] if values else 0
        needed = [set() for _ in range(last + 1)]
        for k in range(len(values)):
            needed[chunk_of[k]].update(i for i in reads(k) if chunk_of[i] != chunk_of[k])
        needed[last].update(k for k in self.program.outputs.values() if chunk_of[k] != last)
        spill = {i: n for n, i in enumerate(sorted(set().union(*needed)))}
        text = []
        for chunk in range(last + 1):
            body = [" ".join(f"(void){a.split()[-1].lstrip('*')};"
                             for a in arguments.split(", "))]
            for i in sorted(needed[chunk]):  # values of earlier chunks, read back
                doubles, vectors = parts(i)
                body += [f"const double {d} = w->m[{spill[i]}];" for d in doubles]
                body += [f"const vec {d} = w->mv[{spill[i]}];" for d in vectors]
            for k in range(chunk * _CHUNK, min((chunk + 1) * _CHUNK, len(values))):
                body += lines[k]
                if k in spill:
                    doubles, vectors = parts(k)
                    body += [f"w->m[{spill[k]}] = {d};" for d in doubles]
                    body += [f"w->mv[{spill[k]}] = {d};" for d in vectors]
            if chunk == last:
                for row in range(self.program.n_x + self.program.n_u):
                    body += outputs(row, self.program.outputs.get(row))
            text.append(f"static void {name}_{chunk}({arguments}) {{\n  "
                        + "\n  ".join(body) + "\n}")
        names = ", ".join(a.split()[-1].lstrip("*") for a in arguments.split(", "))
        calls = "".join(f"  {name}_{c}({names});\n" for c in range(last + 1))
        text.append(f"static void {name}({arguments}) {{\n{calls}}}")
        return "\n".join(text) + "\n", len(spill)

    def source(self) -> tuple[str, int]:
        """``(C of the three passes, values spilled at most)``."""
        zero = "(vec){0}"
        flags, formed = self.flags, self.formed

        def first_parts(i):
            return [f"v{i}"], ([f"A{i}"] if flags[i].first else [])

        def first_outputs(row, k):
            if k is None:
                return [f"o[{row}] = 0.0;", f"oa[{row}] = {zero};"]
            return [f"o[{row}] = v{k};", f"oa[{row}] = {f'A{k}' if flags[k].first else zero};"]

        def tangent_parts(i):
            return [], ([f"A{i}"] if flags[i].first else [])

        def tangent_outputs(row, k):
            return [f"oa[{row}] = {f'A{k}' if k is not None and flags[k].first else zero};"]

        def second_parts(i):
            return [], ([f"D{i}"] if formed[i] else [])

        def second_outputs(row, k):
            return [f"oab[{row}] = {f'D{k}' if k is not None and formed[k] else zero};"]

        first, n_first = self._pass(
            "st_first", "const double* restrict x, const vec* restrict xa, "
            "const double* restrict r, const double* restrict p, const double* restrict pc, "
            "const vec* restrict qa, double* restrict o, vec* restrict oa, "
            "double* restrict cf, double* restrict F, int col, int mpad, work_t* w",
            self.first_lines, self._operands, first_parts, first_outputs)
        tangent, n_tangent = self._pass(
            "st_tangent", "const vec* restrict xa, const vec* restrict qa, "
            "const double* restrict cf, double* restrict F, int col, int mpad, "
            "vec* restrict oa, work_t* w", self.tangent_lines, self._operands, tangent_parts,
            tangent_outputs)
        second, n_second = self._pass(
            "st_second", "const vec* restrict xab, const double* restrict cf, "
            "const double* restrict F, int a, int b0, int mpad, vec* restrict oab, work_t* w",
            self.second_lines, lambda k: self.second_reads[k], second_parts, second_outputs)
        return first + tangent + second, max(n_first, n_tangent, n_second, 1)


class PairKernel:
    """The second-order kernel of one :class:`StageProgram` (module docstring).

    Raises
    ------
    KernelUnavailable
        When an operation of the program has no second derivative in C, or no library
        can be built.
    """

    def __init__(self, program: StageProgram):
        self.program = program
        self.lanes = width = lanes()
        emitter = _Emitter(program)
        body, n_spill = emitter.source()
        # NR: the reference's size (a map's program reads (r, dt) from its step input).
        sizes = dict(lanes=width, n_x=program.n_x, n_u=program.n_u, n_r=program.n_r,
                     n_p=max(program.n_p, 1), n_spill=n_spill,
                     n_cf=max(len(emitter.coefficients), 1), n_f=max(len(emitter.stored), 1))
        source = _PRELUDE % sizes + body + _DRIVER % sizes
        digest = hashlib.sha256(source.encode()).hexdigest()[:12]
        self._library = load_library(f"sensitube_pairs_{digest}", source, second_order_flags())
        run = self._library.sensitube_pairs
        run.restype = ctypes.c_int
        run.argtypes = ([ctypes.c_void_p] * 5 + [ctypes.c_double] + [ctypes.c_int] * 3
                        + [ctypes.c_void_p] * 2 + [ctypes.c_int] * 2 + [ctypes.c_void_p] * 6)
        self._run = run
        self._scheme = 1 if program.scheme == "map" else 0

    def packed(self, x0, stages, p, dt, n_steps, S0, pseed, submit=None, parts: int = 1):
        """``(bad, (X, U, dX, dU, PX, PU))`` from ``x0 (n_x,)`` with the first-order seeds
        ``S0 (n_x, m)`` and ``pseed (n_p, m)`` (:class:`~sensitube._engine.kernels.Seeds`)
        and the stage references ``stages (N, 3 n_r)``: the nominal ``(N+1, n_x)``,
        ``(N+1, n_u)``, the first-order columns ``(N+1, rows, m)`` and the second-order
        ones packed, ``(N+1, rows, m (m + 1) / 2)``, in the order of :func:`pair_layout`.
        ``bad`` is the first grid point with a non-finite value (rows up to it are
        written), or -1. ``parts > 1`` splits the pair vectors into that many calls run by
        ``submit`` (an executor's; the C releases the GIL); each call runs the first pass
        itself."""
        program = self.program
        steps = int(n_steps) + 1
        S0 = np.ascontiguousarray(S0, dtype=float)
        m = S0.shape[1]
        pa, pb = pair_vectors(m, self.lanes)
        x0 = np.ascontiguousarray(x0, dtype=float)
        stages = np.ascontiguousarray(stages, dtype=float)
        p = np.ascontiguousarray(p, dtype=float)
        pseed = np.ascontiguousarray(pseed, dtype=float)
        if not p.size:
            p, pseed = np.zeros(1), np.zeros((1, m))
        if not stages.size:
            stages = np.zeros(1)
        X, U = np.empty((steps, program.n_x)), np.empty((steps, program.n_u))
        dX, dU = np.empty((steps, program.n_x, m)), np.empty((steps, program.n_u, m))
        pairs = m * (m + 1) // 2
        ddX = np.empty((steps, program.n_x, pairs))
        ddU = np.empty((steps, program.n_u, pairs))
        count = pa.size
        parts = max(min(parts, count), 1)
        edges = [round(count * i / parts) for i in range(parts + 1)]

        def call(first, last):
            return self._run(x0.ctypes.data, S0.ctypes.data, stages.ctypes.data, p.ctypes.data,
                             pseed.ctypes.data, float(dt), int(n_steps), m, last - first,
                             pa[first:].ctypes.data, pb[first:].ctypes.data, self._scheme,
                             int(first == 0), X.ctypes.data, U.ctypes.data, dX.ctypes.data,
                             dU.ctypes.data, ddX.ctypes.data, ddU.ctypes.data)

        ranges = [(first, last) for first, last in zip(edges[:-1], edges[1:])
                  if last > first or first == 0]
        if submit is None or len(ranges) < 2:
            results = [call(first, last) for first, last in ranges]
        else:
            results = [future.result() for future in
                       [submit(call, first, last) for first, last in ranges]]
        if -2 in results:
            raise MemoryError("the second-order kernel could not allocate its work space")
        failed = [r for r in results if r >= 0]
        bad = min(failed) if failed else -1
        return bad, (X, U, dX, dU, ddX, ddU)

    def run(self, x0, stages, p, dt, n_steps, S0, pseed, submit=None, parts: int = 1):
        """:meth:`packed` with the second-order columns unpacked, ``(N+1, rows, m, m)``,
        symmetric."""
        bad, (X, U, dX, dU, ddX, ddU) = self.packed(x0, stages, p, dt, n_steps, S0, pseed,
                                                    submit, parts)
        m = dX.shape[-1]
        return bad, (X, U, dX, dU, unpack_pairs(ddX, m), unpack_pairs(ddU, m))


def pair_vectors(columns: int, width: int) -> tuple[np.ndarray, np.ndarray]:
    """``(a, b0)``: the pair vectors of the second pass, ``(a, b0 .. b0 + width - 1)`` for
    every row ``a`` of the pairs ``a <= b`` (int32)."""
    rows = [(a, b0) for a in range(columns) for b0 in range(a, columns, width)]
    if not rows:
        return np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int32)
    a, b0 = np.array(rows, dtype=np.int32).T
    return np.ascontiguousarray(a), np.ascontiguousarray(b0)


def unpack_pairs(pairs: np.ndarray, m: int) -> np.ndarray:
    """The symmetric ``(..., m, m)`` of the pairs ``(..., m (m + 1) / 2)`` of
    :func:`pair_layout`."""
    a, b = pair_layout(m)
    full = np.empty(pairs.shape[:-1] + (m, m))
    full[..., a, b] = pairs
    full[..., b, a] = pairs
    return full
