r"""Spectral radii of many small symmetric matrices in C: the ellipsoid's second-order bound.

:func:`symmetric_bounds` returns, for each symmetric :math:`A` of a stack given by its
upper triangles, an upper bound on :math:`\rho(A) = \max_i |\lambda_i(A)|` tight to a
relative :data:`RELATIVE_TOLERANCE`, and :math:`\sum_{ij} |A_{ij}|`: what
:meth:`~sensitube.core.sets.Ellipsoid.quadratic_bound` and the box's bound are made of.

How
---
``LANES`` matrices at a time, one per lane of a GNU C vector, so that every operation
serves them all and nothing branches on one matrix's values:

1. :math:`A` is scaled by its largest entry (no overflow or underflow below) and reduced
   to a symmetric tridiagonal :math:`T = Q^T A Q` by :math:`n - 2` Householder
   reflections :math:`P = I - \beta v v^T`, each applied to the trailing block
   :math:`B` as :math:`B - v q^T - q v^T` with :math:`p = \beta B v`,
   :math:`q = p - \tfrac{\beta}{2} (v^T p)\, v` (Golub and Van Loan, *Matrix
   Computations*, 4th ed., Sect. 8.3.1). :math:`T` has the eigenvalues of :math:`A`.
2. :math:`\rho(T) \le t` exactly when no eigenvalue lies below :math:`-t` and all lie
   below :math:`t`. The number below :math:`\sigma` is the number of negative pivots of
   :math:`T - \sigma I = L D L^T` (Sylvester's law of inertia; the pivots are
   :math:`d_1 - \sigma` and :math:`(d_i - \sigma) - e_{i-1}^2 / q_{i-1}`, ibid. Sect.
   8.4.1). Bisection on :math:`t` from :math:`[l, g]`, :math:`l = \max_{ij} |T_{ij}|
   \le \rho` and :math:`g` the largest Gershgorin radius of :math:`T` (:math:`\ge \rho`,
   and :math:`\le 3 l`), keeps the upper end, which bounds :math:`\rho` from above;
   :data:`BISECTIONS` halvings leave it within :math:`(g - l)\,2^{-k} \le 2 \rho\,
   2^{-k}` of :math:`\rho`.
3. A margin of :math:`10^{-12} g` covers the rounding of the reduction (backward stable:
   the eigenvalues of :math:`T` are those of :math:`A + E`, :math:`\|E\|_2 = O(n\,
   \epsilon\, \|A\|)`).

The same bound as ``numpy.linalg.eigvalsh`` gives, to that tolerance and never below it,
at a fraction of its cost for matrices of 25 rows (the lanes share the work; LAPACK
computes every eigenvalue, one matrix at a time).
"""

from __future__ import annotations

import ctypes
import hashlib

import numpy as np

from . import environment
from .cache import load_library
from .toolchain import lanes, second_order_flags

__all__ = ["BISECTIONS", "NEWTON", "RELATIVE_TOLERANCE", "symmetric_bounds"]

#: Halvings of the bisection: the bound is at most :math:`2 \cdot 2^{-16}\rho` above ρ.
BISECTIONS = 16
#: Newton steps from each end of the bisection's bracket.
NEWTON = 4
#: The relative excess of the bound over ρ at most (the bisection's and the margin's).
RELATIVE_TOLERANCE = 2.0 * 2.0 ** -BISECTIONS + 3e-12

_SOURCE = r"""#include <math.h>
#include <stdlib.h>
#include <string.h>
#define LANES %(lanes)d
#define BISECTIONS %(bisections)d
#define NEWTON %(newton)d
typedef double vec __attribute__((vector_size(8 * LANES)));
typedef double uvec __attribute__((vector_size(8 * LANES), aligned(8)));
typedef __typeof__((vec){0} < (vec){0}) ivec;
typedef long long lvec __attribute__((vector_size(8 * LANES)));

/* r[i][j] <- r[j][i]: log2(LANES) stages of interleaving rows h apart. */
static inline void transpose(vec* r) {
%(transpose)s
}

static inline vec vsel(ivec m, vec x, vec y) { return (vec)(((ivec)x & m) | ((ivec)y & ~m)); }
static inline vec vabs(vec x) { return vsel(x < 0.0, -x, x); }
static inline vec vmax(vec x, vec y) { return vsel(x > y, x, y); }
static inline vec vsqrt(vec x) {
  vec r;
  for (int l = 0; l < LANES; l++) r[l] = sqrt(x[l]);
  return r;
}

/* The numbers of eigenvalues of the tridiagonal (d, e2 = e^2) below -t and below t, per
   lane: the two pivot sequences run together (their divisions overlap). */
static inline void below(const vec* d, const vec* e2, int n, vec t, vec* minus, vec* plus) {
  const double pivmin = 1e-280;
  const vec one = (vec){0} + 1.0, none = {0}, tiny = (vec){0} - pivmin;
  vec q = d[0] + t, r = d[0] - t;
  q = vsel(vabs(q) < pivmin, tiny, q);
  r = vsel(vabs(r) < pivmin, tiny, r);
  vec cq = vsel(q < 0.0, one, none), cr = vsel(r < 0.0, one, none);
  for (int i = 1; i < n; i++) {
    q = (d[i] + t) - e2[i - 1] / q;
    r = (d[i] - t) - e2[i - 1] / r;
    q = vsel(vabs(q) < pivmin, tiny, q);
    r = vsel(vabs(r) < pivmin, tiny, r);
    cq += vsel(q < 0.0, one, none);
    cr += vsel(r < 0.0, one, none);
  }
  *minus = cq;
  *plus = cr;
}

/* The Newton step 1 / (p'/p)(sigma) for p = det(T - sigma I): p'/p is the sum of q_i'/q_i
   over the pivots q_i and their derivatives q_i' = -1 + e2_{i-1} q_{i-1}' / q_{i-1}^2. */
static inline vec newton_step(const vec* d, const vec* e2, int n, vec sigma) {
  const double pivmin = 1e-280;
  const vec tiny = (vec){0} - pivmin;
  vec q = d[0] - sigma, dq = (vec){0} - 1.0;
  q = vsel(vabs(q) < pivmin, tiny, q);
  vec r = 1.0 / q, sum = dq * r;
  for (int i = 1; i < n; i++) {
    dq = -1.0 + e2[i - 1] * dq * r * r;
    q = (d[i] - sigma) - e2[i - 1] * r;
    q = vsel(vabs(q) < pivmin, tiny, q);
    r = 1.0 / q;
    sum += dq * r;
  }
  return 1.0 / sum;
}

/* rho[r] >= the spectral radius, entrywise[r] = sum |A_ij|, of the symmetric n x n
   matrices A = weights * H, H in packed (steps, stride, P) of which the first `rows` of
   every `stride` are wanted, P = n (n + 1) / 2 entries of the upper triangle row by row;
   matrices first .. last - 1 of the (steps * rows) wanted. Returns 0, or -2 without
   memory. */
int sensitube_spectral(const double* packed, const double* weights, long first, long last,
                       int rows, int stride, int n, double* rho, double* entrywise) {
  const long P = (long)n * (n + 1) / 2;
  vec *A = NULL, *T = NULL;
  double* zeros = NULL;
  vec *d = NULL, *e2 = NULL, *v = NULL, *p = NULL;
  if (posix_memalign((void**)&A, sizeof(vec), sizeof(vec) * (size_t)(n > 0 ? n * n : 1)) != 0
      || posix_memalign((void**)&T, sizeof(vec), sizeof(vec) * (size_t)(P > 0 ? P : 1)) != 0
      || (zeros = calloc((size_t)(P > 0 ? P : 1), sizeof(double))) == NULL
      || posix_memalign((void**)&d, sizeof(vec), sizeof(vec) * (size_t)(n + 1)) != 0
      || posix_memalign((void**)&e2, sizeof(vec), sizeof(vec) * (size_t)(n + 1)) != 0
      || posix_memalign((void**)&v, sizeof(vec), sizeof(vec) * (size_t)(n + 1)) != 0
      || posix_memalign((void**)&p, sizeof(vec), sizeof(vec) * (size_t)(n + 1)) != 0) {
    free(A); free(T); free(zeros); free(d); free(e2); free(v); free(p);
    return -2;
  }
  for (long g = first; g < last; g += LANES) {
    const double* src[LANES];  /* lane l's matrix (zeros past the end) */
    for (int l = 0; l < LANES; l++) {
      const long k = g + l;
      src[l] = k < last ? packed + ((k / rows) * stride + k %% rows) * P : zeros;
    }
    long at = 0;
    for (; at + LANES <= P; at += LANES) {  /* LANES entries of every lane: a transpose */
      vec r[LANES];
      for (int l = 0; l < LANES; l++) r[l] = *(const uvec*)(src[l] + at);
      transpose(r);
      for (int e = 0; e < LANES; e++) T[at + e] = r[e] * weights[at + e];
    }
    for (; at < P; at++) {
      vec t;
      for (int l = 0; l < LANES; l++) t[l] = src[l][at];
      T[at] = t * weights[at];
    }
    vec scale = {0}, total = {0};
    for (int a = 0, at = 0; a < n; a++)
      for (int b = a; b < n; b++, at++) {
        const vec x = vabs(T[at]);
        total += b == a ? x : 2.0 * x;
        scale = vmax(scale, x);
      }
    const ivec zero_matrix = scale == 0.0;
    const vec inverse = 1.0 / vsel(zero_matrix, (vec){0} + 1.0, scale);
    scale = vsel(zero_matrix, (vec){0} + 1.0, scale);
    for (int a = 0, at = 0; a < n; a++)  /* the lower triangle, scaled */
      for (int b = a; b < n; b++, at++) A[b * n + a] = T[at] * inverse;
    /* Householder reduction to tridiagonal: d (diagonal), e2 (squared off-diagonal). */
    for (int k = 0; k + 2 < n; k++) {
      const int s = n - k - 1;
      vec* B = A + (k + 1) * n + (k + 1);  /* trailing block, row stride n */
      vec sigma = {0};
      for (int i = 0; i < s; i++) {
        v[i] = A[(k + 1 + i) * n + k];
        sigma += v[i] * v[i];
      }
      const vec norm = vsqrt(sigma);
      const vec alpha = vsel(v[0] >= 0.0, -norm, norm);
      const vec vtv = sigma - v[0] * v[0] + (v[0] - alpha) * (v[0] - alpha);
      const ivec active = vtv > 0.0;
      const vec beta = vsel(active, 2.0 / vsel(active, vtv, (vec){0} + 1.0), (vec){0});
      v[0] = v[0] - alpha;
      d[k] = A[k * n + k];
      e2[k] = vsel(active, alpha * alpha, v[0] * v[0]);
      vec K = {0};
      for (int i = 0; i < s; i++) {  /* p = beta B v from B's lower triangle */
        vec sum = {0};
        for (int j = 0; j <= i; j++) sum += B[i * n + j] * v[j];
        for (int j = i + 1; j < s; j++) sum += B[j * n + i] * v[j];
        p[i] = beta * sum;
        K += v[i] * p[i];
      }
      K = 0.5 * beta * K;
      for (int i = 0; i < s; i++) p[i] = p[i] - K * v[i];  /* q */
      for (int i = 0; i < s; i++)
        for (int j = 0; j <= i; j++) B[i * n + j] -= v[i] * p[j] + p[i] * v[j];
    }
    if (n >= 2) {
      d[n - 2] = A[(n - 2) * n + (n - 2)];
      e2[n - 2] = A[(n - 1) * n + (n - 2)] * A[(n - 1) * n + (n - 2)];
    }
    if (n >= 1) d[n - 1] = A[(n - 1) * n + (n - 1)];
    /* rho lies in [lo, hi]: lo the largest |T_ij| (a Rayleigh quotient bounds each),
       hi the largest Gershgorin radius |d_i| + |e_{i-1}| + |e_i| (<= 3 lo). */
    vec lo = {0}, hi = {0};
    for (int i = 0; i < n; i++) {
      vec r = vabs(d[i]);
      lo = vmax(lo, r);
      if (i > 0) r += vsqrt(e2[i - 1]);
      if (i + 1 < n) {
        lo = vmax(lo, vsqrt(e2[i]));
        r += vsqrt(e2[i]);
      }
      hi = vmax(hi, r);
    }
    const vec reach = hi, all = (vec){0} + (double)n;
    for (int it = 0; it < BISECTIONS && n > 0; it++) {
      const vec t = 0.5 * (lo + hi);
      vec minus, plus;
      below(d, e2, n, t, &minus, &plus);
      const ivec inside = (minus == 0.0) & (plus == all);
      hi = vsel(inside, t, hi);
      lo = vsel(inside, lo, t);
    }
    /* Newton from the right of the largest eigenvalue and from the left of the smallest
       decreases (increases) to it monotonically (p has real roots only): each iterate
       bounds its end, and the larger of the two bounds rho, kept once certified. */
    vec top = hi, bottom = -hi;
    for (int it = 0; it < NEWTON && n > 0; it++) {
      top -= newton_step(d, e2, n, top);
      bottom -= newton_step(d, e2, n, bottom);
    }
    const vec margin = (8.0 * 2.220446049250313e-16 * n) * reach;
    vec refined = vmax(top, -bottom) + margin;
    refined = vsel(refined == refined, refined, hi);  /* a NaN step keeps the bisection's */
    {
      vec minus, plus;
      below(d, e2, n, refined, &minus, &plus);
      const ivec certified = (minus == 0.0) & (plus == all) & (refined < hi);
      hi = vsel(certified, refined, hi + margin);
    }
    const vec bound = vsel(zero_matrix, (vec){0}, hi * scale);
    for (int l = 0; l < LANES && g + l < last; l++) {
      rho[g + l] = bound[l];
      entrywise[g + l] = total[l];
    }
  }
  free(A); free(T); free(zeros); free(d); free(e2); free(v); free(p);
  return 0;
}
"""

_LIBRARIES: dict = {}


def _transpose(width: int) -> str:
    """The C of ``transpose`` for ``width`` lanes: at the stage of distance ``h``, rows
    ``r`` and ``r + h`` (``r & h == 0``) become the lanes of the two with bit ``h`` of
    the lane index taken from the other row."""
    lines, h = [], 1
    while h < width:
        low = [width + e - h if e & h else e for e in range(width)]
        high = [width + e if e & h else e + h for e in range(width)]
        for r in range(width):
            if r & h:
                continue
            lines.append(f"  {{ const vec a = r[{r}], b = r[{r + h}];\n"
                         f"    r[{r}] = __builtin_shuffle(a, b, (lvec){{{', '.join(map(str, low))}}});\n"
                         f"    r[{r + h}] = __builtin_shuffle(a, b, (lvec){{{', '.join(map(str, high))}}}); }}")
        h *= 2
    return "\n".join(lines)


def _library():
    """``(entry point, lanes)``, built once per setting of the width and the flags."""
    setting = (environment.lanes_setting(), second_order_flags())
    if setting not in _LIBRARIES:
        width = lanes()
        source = _SOURCE % dict(lanes=width, bisections=BISECTIONS, newton=NEWTON,
                                transpose=_transpose(width))
        digest = hashlib.sha256(source.encode()).hexdigest()[:12]
        run = load_library(f"sensitube_spectral_{digest}", source, setting[1]) \
            .sensitube_spectral
        run.restype = ctypes.c_int
        run.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_long, ctypes.c_long,
                        ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p,
                        ctypes.c_void_p]
        _LIBRARIES[setting] = (run, width)
    return _LIBRARIES[setting]


def symmetric_bounds(packed: np.ndarray, n: int, rows: int | None = None, scales=None,
                     submit=None, parts: int = 1) -> tuple[np.ndarray, np.ndarray]:
    r"""``(rho, entrywise)`` of the symmetric ``n x n`` matrices :math:`A = S H S`,
    :math:`S = \mathrm{diag}(` ``scales`` :math:`)` (default the identity), :math:`H` in
    ``packed (..., R, n (n + 1) / 2)`` (upper triangles, row by row, as
    :func:`~sensitube._engine.pairs.pair_layout`): an upper bound on :math:`\rho(A)`
    within :data:`RELATIVE_TOLERANCE` of it, and :math:`\sum_{ij} |A_{ij}|`, each
    ``(..., rows)`` for the first ``rows`` (default all ``R``) matrices of the last axis
    but one. ``parts > 1`` splits the matrices into that many calls run by ``submit``
    (an executor's). Raises :class:`~sensitube._engine.errors.KernelUnavailable`
    without a compiler."""
    packed = np.ascontiguousarray(packed, dtype=float)
    if packed.shape[-1] != n * (n + 1) // 2:
        raise ValueError(f"packed must have n (n + 1) / 2 = {n * (n + 1) // 2} entries in its "
                         f"last axis, got {packed.shape}")
    stride = packed.shape[-2]
    rows = stride if rows is None else int(rows)
    lead = packed.shape[:-2]
    count = int(np.prod(lead, dtype=int)) * rows
    rho, entrywise = np.zeros(lead + (rows,)), np.zeros(lead + (rows,))
    if count == 0 or n == 0:
        return rho, entrywise
    a, b = np.triu_indices(n)
    scales = np.ones(n) if scales is None else np.asarray(scales, dtype=float)
    weights = np.ascontiguousarray(scales[a] * scales[b])
    run, width = _library()
    groups = -(-count // width)
    parts = max(min(int(parts), groups), 1)
    edges = [min(count, width * round(groups * i / parts)) for i in range(parts + 1)]

    def call(first, last):
        return run(packed.ctypes.data, weights.ctypes.data, first, last, rows, stride, n,
                   rho.ctypes.data, entrywise.ctypes.data)

    ranges = [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]
    if submit is None or len(ranges) < 2:
        results = [call(a, b) for a, b in ranges]
    else:
        results = [future.result() for future in [submit(call, a, b) for a, b in ranges]]
    if -2 in results:
        raise MemoryError("symmetric_bounds: no memory for the work space")
    if not (np.isfinite(entrywise).all() and np.isfinite(rho).all()):
        raise ValueError("packed must be finite (a NaN or an infinity in the Hessians)")
    return rho, entrywise
