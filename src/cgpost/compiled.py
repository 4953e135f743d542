"""Compiled (numba) accumulators for Cartesian grids and the shipped kernels.

The reference path (:mod:`cgpost.weights` and the sparse products of
:mod:`cgpost.fields`) builds every kernel weight as a (grid index, item,
weight) triplet and multiplies them into the sums; on an x–z map that is
~150 weights per particle, and writing and reading them costs more than
computing them.  The loops here evaluate the same weights — the same
formulas in the same order of operations: the windows, periodic images and
pieces of :func:`cgpost.weights._path_pieces`, the chord clipping and short
segment quadrature of :func:`cgpost.weights._line_weights`, the closed-form
line integrals of :mod:`cgpost.kernels` — and add each one times its item's
columns straight into the grid-sized sums, so no weight is ever stored.

The results equal the reference to rounding (libm's erf and exp against
scipy's and numpy's, and a different order of summation: ~1e-15 relative).
A Gaussian on a grid with two resolved axes (the x–z map) takes its own
loop, :func:`cgpost._loops.plane_paths`: the candidates of a path are its
capsule's grid points, and its weights a loop that LLVM vectorises, with erf
as a polynomial (:func:`_erf_polynomial`, 4.5e-16) and exp by range
reduction (1 ulp); ~4× faster than the generic loop, to ~1e-15 of it.  A
finite path that the reference cuts into pieces (reaching more than
``weights._SPLIT`` cutoffs: the extended stress's lines, mostly) is taken
whole there, by its capsule's columns, in a cross-product form that stays
exact far along it (:func:`cgpost._loops.line_weights`): half the grid points
of its pieces' boxes, each weighed once; in runs of ``_loops.whole_run``
pieces, so that the buffers hold one run's capsule, not a ray's that runs
thousands of periods.
Only the exact classes :class:`~cgpost.kernels.Gaussian`,
:class:`~cgpost.kernels.Lucy` and :class:`~cgpost.kernels.Heaviside` are
compiled (:func:`kernel_code`); any other kernel, a subclass included, and any
other coordinate system, takes the reference path.

numba is imported on the first call, not with cgpost, and the compiled
functions are cached on disk (``cache=True``): the first call in a fresh
environment compiles them (see the README's benchmark section for the cost),
later processes load them.
"""
from __future__ import annotations

import functools
import math
import sys

import numpy as np

from . import _codes
from ._codes import group_from
from .weights import _path_pieces

#: the columns the plane loop adds at once (_simd.add_scaled4)
_LANES = 4

GAUSSIAN, LUCY, HEAVISIDE = 0, 1, 2
#: the quantities that the loops compute themselves (fields._shipped_codes): of contacts (gather_flow_flow)
#: −f ⊗ r (the contact stresses) and n ⊗ n (fabric), of particles (particle_columns) m, m v and m v ⊗ v
STRESS, FABRIC, MASS, MOMENTUM, MOMENTUM_FLUX = 0, 1, 2, 3, 4
#: columns of each, and those the loops compute: a symmetric tensor (fabric, m v ⊗ v) only its 6 entries
#: a ≤ b — a sixth of the kernel-weighted sums fewer; expand() restores the 9 (the same numbers: v_b v_a
#: is v_a v_b, bit for bit)
WIDTH = {STRESS: 9, FABRIC: 9, MASS: 1, MOMENTUM: 3, MOMENTUM_FLUX: 9}
STORED = {STRESS: 9, FABRIC: 6, MASS: 1, MOMENTUM: 3, MOMENTUM_FLUX: 6}
_SYMMETRIC = (0, 1, 2, 1, 3, 4, 2, 4, 5)  # [α, β] row-major -> its entry among the 6 with α ≤ β


def expansion(codes):
    """Column index (k,) from the loops' columns of ``codes`` to the fields'
    full columns: ``sums[:, expansion(codes)]`` is what the declared columns
    would have given."""
    index, o = [], 0
    for c in codes:
        c = int(c)
        index.extend(o + j for j in (_SYMMETRIC if STORED[c] == 6 else range(STORED[c])))
        o += STORED[c]
    return np.array(index, np.intp)


# Cephes' rational approximations of erf and erfc (ndtr.c, S. L. Moshier; the
# algorithm scipy.special uses): numba's own math.erf is a slow series, and a
# call into scipy or libm could not be cached.  Highest power first.
_ERF_T = (9.60497373987051638749E0, 9.00260197203842689217E1, 2.23200534594684319226E3,
          7.00332514112805075473E3, 5.55923013010394962768E4)
_ERF_U = (3.35617141647503099647E1, 5.21357949780152679795E2, 4.59432382970980127987E3,
          2.26290000613890934246E4, 4.92673942608635921086E4)  # leading 1 implied
_ERFC_P = (2.46196981473530512524E-10, 5.64189564831068821977E-1, 7.46321056442269912687E0,
           4.86371970985681366614E1, 1.96520832956077098242E2, 5.26445194995477358631E2,
           9.34528527171957607540E2, 1.02755188689515710272E3, 5.57535335369399327526E2)
_ERFC_Q = (1.32281951154744992508E1, 8.67072140885989742329E1, 3.54937778887819891062E2,
           9.75708501743205489753E2, 1.82390916687909736289E3, 2.24633760818710981792E3,
           1.65666309194161350182E3, 5.57535340817727675546E2)  # leading 1 implied
_ERFC_R = (5.64189583547755073984E-1, 1.27536670759978104416E0, 5.01905042251180477414E0,
           6.16021097993053585195E0, 7.40974269950448939160E0, 2.97886665372100240670E0)
_ERFC_S = (2.26052863220117276590E0, 9.39603524938001434673E0, 1.20489539808096656605E1,
           1.70814450747565897222E1, 9.60896809063285878198E0, 3.36907645100081516050E0)  # leading 1 implied
_MAXLOG = 7.09782712893383996843E2

_JIT = None  # the compiled functions, built on first use (a cache of code, not of data)


#: erf and erfc on the Gaussian's range, |x| ≤ c/√2w, from a table of Taylor
#: expansions about the nodes j/_NODES (see _erf_table): a dozen multiply-adds
#: instead of a rational function and an exponential.  Up to this c/√2w
#: (cutoff 11 widths); beyond it, Cephes' functions.
_NODES = 64
_TAYLOR = 12
_TABLE_MAX = 8.0


@functools.lru_cache(maxsize=8)
def _erf_table(x_max: float) -> np.ndarray:
    """Rows j = 0 … for the nodes x_j = j/_NODES ≥ 0: erf(x_j), erfc(x_j) and the
    Taylor coefficients b_n (n = 1 … _TAYLOR) of the increment

        erf(x_j + δ) − erf(x_j) = Σ_n b_n δⁿ,  b_n = (2/√π) e^{−x_j²} (−1)^{n−1} H_{n−1}(x_j) / n!

    (H the physicists' Hermite polynomials: the derivatives of erf).  For
    |δ| ≤ 1/(2·_NODES) and x ≤ _TABLE_MAX the first omitted term is below
    1e-17 of e^{−x_j²}, so erf to rounding in absolute terms and erfc (as
    erfc(x_j) − increment) to rounding in relative terms, as the tails of
    the line integrals need (kernels.Gaussian._line).  Cached (read-only):
    a kernel asks for its table on every call."""
    from .kernels import erf, erfc

    x = np.arange(int(math.ceil(x_max * _NODES)) + 3) / _NODES
    tab = np.zeros((x.size, 2 + _TAYLOR))
    tab[:, 0], tab[:, 1] = erf(x), erfc(x)
    h_prev, h = np.zeros_like(x), np.ones_like(x)  # H_{-1} (unused), H_0
    scale = 2.0 / math.sqrt(math.pi) * np.exp(-x * x)
    for n in range(1, _TAYLOR + 1):
        # b_n from H_{n-1}; then H_n = 2x H_{n-1} − 2(n−1) H_{n−2}
        tab[:, 1 + n] = scale * (-1.0) ** (n - 1) * h / math.factorial(n)
        h_prev, h = h, 2.0 * x * h - 2.0 * (n - 1) * h_prev
    tab.flags.writeable = False
    return tab


#: the depth profile's Φ table (_phi_window_table): Taylor terms and the largest offset δ from a
#: tabulated position, in erf's units (x = u/√2w); the first omitted term is then below 1e-19
_PHI_TERMS = 7
_PHI_DELTA = 2e-3


def _taylor_of_erf(x, n_terms):
    """(x.shape + (n_terms,)): erf(x) and the Taylor coefficients b_1 … of its
    increment about x (see _erf_table), by the Hermite recurrence."""
    from .kernels import erf

    out = np.zeros(x.shape + (n_terms,))
    out[..., 0] = erf(x)
    h_prev, h = np.zeros_like(x), np.ones_like(x)
    scale = 2.0 / math.sqrt(math.pi) * np.exp(-x * x)
    for n in range(1, n_terms):
        out[..., n] = scale * (-1.0) ** (n - 1) * h / math.factorial(n)
        h_prev, h = h, 2.0 * x * h - 2.0 * (n - 1) * h_prev
    return out


@functools.lru_cache(maxsize=8)
def _phi_window_table(c: float, s: float, e: float, h: float):
    """Φ(u) = (erf(u/s) + e)/2e, the Gaussian's cumulative 1D kernel (s = √2w,
    e = erf(c/s)), at the grid points of a particle's window on an evenly
    spaced grid (spacing h), as Taylor coefficients in δ.

    A particle at z sees its window's first grid point at u = a·h with
    a ∈ [a_lo, a_lo + 1], a_lo = −c/h, and the r-th at (a + r)·h.  The table
    holds, for F + 1 positions a_f = a_lo + f/F and rows r = 0 … R − 1, the
    coefficients of Φ at x = (a_f + r)·Δ, Δ = h/s, in powers of
    δ = (a − a_f)·Δ, |δ| ≤ Δ/2F ≤ _PHI_DELTA: one δ serves the whole window.
    Returns (table (F + 1, _PHI_TERMS, R), [a_lo, 1/h, Δ]), read-only."""
    delta = h / s
    n_pos = max(1, int(math.ceil(delta / (2.0 * _PHI_DELTA))))
    n_rows = int(math.floor(2.0 * c / h)) + 3
    a = -c / h + np.arange(n_pos + 1)[:, None] / n_pos + np.arange(n_rows)[None, :]
    table = _taylor_of_erf(a * delta, _PHI_TERMS) / (2.0 * e)
    table[..., 0] += 0.5
    table = np.ascontiguousarray(table.transpose(0, 2, 1))  # rows innermost: the loop's order
    table.flags.writeable = False
    scal = np.array([-c / h, 1.0 / h, delta])
    scal.flags.writeable = False
    return table, scal


#: erf on the Gaussian's range |x| ≤ X = c/√2w for the plane loops (_loops.plane_paths): a polynomial
#: of this many terms in x² (_erf_polynomial), which LLVM vectorises (the table's rows are gathers)
_ERF_POLY_TERMS = 20
#: the polynomial's largest error against erf (the C library's), absolute (2 ulp of 1; the table's is 4e-16)
_ERF_POLY_ERROR = 4.5e-16


@functools.lru_cache(maxsize=8)
def _erf_polynomial(x_max: float):
    """(coefficients (_ERF_POLY_TERMS,), highest first, and 1/z0) with
    erf(x) = x·P(x²/z0 − 1), z0 = X²/2, on |x| ≤ X = x_max·(1 + 1e-6), or None
    where that many terms do not reach _ERF_POLY_ERROR (X above ~2.7: cutoffs
    above ~3.8 widths).  P interpolates erf(x)/x at the Chebyshev points of
    w = x²/z0 − 1 ∈ [−1, 1] (erf(√z)/√z is entire in z, so the interpolant
    converges like a Taylor series: 18 terms for the default cutoff 3w);
    Newton's divided differences and the change to powers of w are done in
    100-digit decimals, so that the only errors are erf's (the C library's) at the nodes and
    the coefficients' rounding to float64.  Checked on 20 001 points of [0, X]
    before it is handed out.  Read-only; cached (asked on every call)."""
    from decimal import Decimal, localcontext

    from .kernels import erf

    n = _ERF_POLY_TERMS
    X = x_max * (1.0 + 1e-6)
    z0 = X * X / 2.0
    x = np.sqrt(z0 * (1.0 + np.cos(np.pi * (np.arange(n) + 0.5) / n)))
    with localcontext() as ctx:
        ctx.prec = 100
        w = [Decimal(float(v)) ** 2 / Decimal(z0) - 1 for v in x]
        dd = [Decimal(float(e)) / Decimal(float(v)) for e, v in zip(erf(x), x)]
        for k in range(1, n):
            for i in range(n - 1, k - 1, -1):
                dd[i] = (dd[i] - dd[i - 1]) / (w[i] - w[i - k])
        poly = [dd[n - 1]]  # powers of w, lowest first: Horner on the Newton form
        for k in range(n - 2, -1, -1):
            nxt = [Decimal(0)] * (len(poly) + 1)
            for i, a in enumerate(poly):
                nxt[i + 1] += a
                nxt[i] -= a * w[k]
            nxt[0] += dd[k]
            poly = nxt
        coef = np.array([float(a) for a in poly[::-1]])
    iz0 = 1.0 / z0
    xs = np.linspace(0.0, X, 20001)
    p = np.zeros_like(xs)
    wx = xs * xs * iz0 - 1.0
    for a in coef:
        p = p * wx + a
    if not np.abs(xs * p - erf(xs)).max() <= _ERF_POLY_ERROR:
        return None
    coef.flags.writeable = False
    return coef, iz0


_NO_TABLE = np.zeros((0, 2 + _TAYLOR))
_NO_TABLE.flags.writeable = False  # read-only like the tables: one compiled signature for both
_NO_PHI_TABLE = (np.zeros((0, 0, 0)), np.zeros(3))
for _a in _NO_PHI_TABLE:
    _a.flags.writeable = False


def kernel_code(kernel, dim: int):
    """(code, params, table) for a shipped kernel in ``dim`` resolved directions, or None.

    params (float64): cutoff, 2w² (Gaussian), √2·w (Gaussian), the norm in
    ``dim`` directions, the norm in 1 direction, erf(c / √2w) (Gaussian),
    1/√2w, 1/2w², √2w·√π/2 (Gaussian: products instead of divisions, within
    an ulp);
    table: :func:`_erf_table` for a Gaussian with c/√2w ≤ _TABLE_MAX, else empty."""
    from .kernels import Gaussian, Heaviside, Lucy

    kind = {Gaussian: GAUSSIAN, Lucy: LUCY, Heaviside: HEAVISIDE}.get(type(kernel))
    if kind is None or dim not in (1, 2, 3):
        return None
    params, table = _kernel_params(type(kernel), kind, float(kernel.cutoff),
                                   float(kernel.width) if kind == GAUSSIAN else 0.0, dim)
    return kind, np.array(params, np.float64), table


@functools.lru_cache(maxsize=32)
def _kernel_params(cls, kind, c, w, dim):
    """kernel_code's params (a tuple) and table, by value: asked several times a snapshot."""
    kernel = cls(width=w, cutoff=c) if kind == GAUSSIAN else cls(cutoff=c)
    if kind == GAUSSIAN:
        s = math.sqrt(2.0) * w
        params = (c, 2.0 * w**2, s, kernel._norm(dim), kernel._norm(1), math.erf(c / s),
                  1.0 / s, 1.0 / (2.0 * w**2), s * math.sqrt(math.pi) / 2.0)
        return params, (_erf_table(c / s) if c / s <= _TABLE_MAX else _NO_TABLE)
    return (c, 1.0, 1.0, kernel._norm(dim), kernel._norm(1), 1.0, 1.0, 1.0, 1.0), _NO_TABLE


def _functions():
    """The compiled loops (numba imported and the functions built here, once)."""
    global _JIT
    if _JIT is None:
        _JIT = _build()
    return _JIT


def available() -> bool:
    """Whether the compiled loops can be had here: numba is installed (found, not imported: the
    ahead-of-time module, when built, is used without it)."""
    import importlib.util

    return "numba" in sys.modules or importlib.util.find_spec("numba") is not None


# -- the entry points the accumulators call ----------------------------------------------------------

def weighted_sums(grid, kernel, box, columns, starts, vectors, kind, out):
    """out (G, k) += Σ_items weight(g) · columns[item]: :func:`cgpost.fields._weighted_sums`
    for a Cartesian grid and a shipped kernel (see :func:`kernel_code`).
    Raises as :func:`cgpost.weights.path_weight_blocks` does."""
    code, prm, tab = kernel_code(kernel, grid.dim)
    P = None
    if code == GAUSSIAN and grid.dim == 2 and kind in ("point", "segment"):
        P = _plane_pieces(grid, kernel, box, starts, vectors, kind)
    if P is None:
        P = _path_pieces(grid, kernel, box, starts, vectors, kind)
    n = P.x.shape[0]
    if n == 0:
        return out
    gc, ng, per, strides = _grid_arrays(grid, P.periods)
    paths = (P.x, P.piece_span, P.vs, P.lo, P.hi)
    pieces = np.ascontiguousarray(P.pieces, np.int64)
    s_end = np.ascontiguousarray(P.s_end, np.float64)
    factor = np.ascontiguousarray(P.factor, np.float64)
    columns = _c(columns)
    poly = _erf_polynomial(float(prm[0] * prm[6])) if code == GAUSSIAN and grid.dim == 2 else None
    if poly is not None:
        x, ps, vs, lo, hi = (_c(a) for a in paths)
        rest = _plane_sums(prm, poly, grid, gc, ng, per, strides, x, ps, vs, pieces, s_end, factor, lo, hi,
                           kind == "point", float(P.avg_factor), columns, out)
        if not rest.size:
            return out
        # the few paths left to the generic loop, on their own (the plane loop takes the (n, 2) arrays as they are)
        paths = tuple(a[rest] for a in paths)
        pieces, s_end, factor, columns = pieces[rest], s_end[rest], factor[rest], columns[rest]
    x, ps, vs, lo, hi = (_pad3(a) for a in paths)
    _functions()["paths"](code, prm, tab, gc, ng, per, strides, x, ps, vs, pieces, s_end, factor, lo, hi,
                          kind == "point", float(P.avg_factor), columns, out)
    return out


def _plane_pieces(grid, kernel, box, starts, vectors, kind):
    """:func:`cgpost.weights._path_pieces` of points or segments on a plane,
    in one compiled pass (its operations: the same pieces, bit for bit), or
    None where that would raise (too many pieces: it then names them)."""
    from .weights import _MAX_PIECES, _SPLIT, _Paths, averaging_factor

    starts = _c(starts)
    n = starts.shape[0]
    is_point = kind == "point"
    vec = starts if is_point else _c(vectors)  # not read for points
    x, ps, vs, lo, hi = (np.empty((n, 2)) for _ in range(5))
    pieces, factor = np.empty(n, np.int64), np.empty(n)
    a0, a1 = grid.axes
    total = _functions()["plane_pieces"](starts, vec, int(a0), int(a1), is_point, float(kernel.cutoff),
                                         float(_SPLIT), x, ps, vs, pieces, factor, lo, hi)
    if total > _MAX_PIECES:
        return None
    periods = [box.lengths[a] if box.periodic[a] else None for a in grid.axes]
    return _Paths(x, ps, vs, pieces, pieces > 1, np.ones(n), factor, lo, hi, periods, averaging_factor(grid, box))


def _plane_sums(prm, poly, grid, gc, ng, per, strides, x, ps, vs, pieces, s_end, factor, lo, hi, is_point, avg,
                columns, out):
    """The Gaussian's sums on a plane (:func:`cgpost._loops.plane_paths`) into ``out``;
    returns the items it left to the generic loop (resolved length below
    ``_codes.plane_min_alpha`` cutoffs).  Its buffers start at a piece's
    bounding box of candidates and double whenever a piece needs more."""
    hs, even = np.zeros(2), np.zeros(2, np.bool_)
    n_window = []
    for j, g in enumerate(grid.coords):
        spacing, off = _spacing(_c(g).tobytes())
        hs[j] = spacing if np.isfinite(off) else 0.0
        even[j] = bool(g.size > 1 and spacing > 0 and off <= 1e-9 * spacing)
        width = float(np.max(hi[:, j] - lo[:, j]))
        n_window.append(min(g.size, int(width / spacing) + 3) if spacing > 0 else g.size)
    cap = max(64, n_window[0] * n_window[1])
    state = np.zeros(3, np.int64)
    skipped = np.empty(x.shape[0], np.int64)
    min_alpha = _codes.plane_min_alpha * float(prm[0])
    # the loop adds whole vectors of _LANES columns (add_weighted): into sums padded to a multiple of
    # _LANES columns when the items outnumber a quarter of the grid points, as the copies in and out
    # cost ~20 ns a grid point and the vectors save ~60 ns an item (15 columns: plane_paths 8 %
    # faster, copies included, at 296 057 contacts on 35 880 points)
    k = columns.shape[1]
    kp = -(-k // _LANES) * _LANES
    sums = out
    if kp != k and 4 * x.shape[0] > out.shape[0]:
        sums = np.zeros((out.shape[0], kp))
        sums[:, :k] = out
    while True:
        bufs = np.zeros((5, cap))
        ibufs = np.zeros((4, cap), np.int64)
        done = _functions()["plane_paths"](prm, poly[0], poly[1], gc, ng, hs, even, per, strides, x, ps, vs, pieces,
                                           s_end, factor, lo, hi, is_point, avg, min_alpha, columns, sums, bufs,
                                           ibufs, skipped, state)
        if done == 0:
            if sums is not out:
                out[...] = sums[:, :k]
            return skipped[:state[2]]
        cap *= 2


def gradient_sums(grid, kernel, box, columns, starts, out):
    """out (D, G, k) += Σ_items ∂_j W(g − xᵢ) · columns[item] along each resolved axis j:
    :func:`cgpost.fields._gradient_sums` for a Cartesian grid and a shipped kernel."""
    from .weights import averaging_factor

    code, prm, _ = kernel_code(kernel, grid.dim)
    starts = np.asarray(starts, np.float64)
    if starts.shape[0] == 0:
        return out
    periods = [box.lengths[a] if box.periodic[a] else None for a in grid.axes]
    gc, ng, per, strides = _grid_arrays(grid, periods)
    x = _pad3(starts[:, grid.axes])
    _functions()["gradients"](code, prm, gc, ng, per, strides, x, grid.dim, float(averaging_factor(grid, box)),
                              _c(columns), out)
    return out


@functools.lru_cache(maxsize=16)
def _spacing(coords: bytes):
    """(mean spacing, largest distance from evenly spaced points) of grid
    coordinates (float64 bytes): asked twice a snapshot, computed once a grid."""
    g = np.frombuffer(coords, np.float64)
    if g.size < 2:
        return 0.0, math.inf
    spacing = (g[-1] - g[0]) / (g.size - 1)
    return float(spacing), float(np.abs(g - (g[0] + spacing * np.arange(g.size))).max())


def profile_sums(grid, kernel, avg, z, w_cols, phi_cols, res_w, res_phi, hist):
    """Σᵢ W(g − zᵢ) w_cols[i] into res_w, Σᵢ Φ(g − zᵢ) phi_cols[i] into res_phi
    (g below zᵢ + c) and the step histogram into hist: the loop of
    :meth:`cgpost.fields.CoarseGrainer._profile_point_sums`.  Arrays may be
    None (not wanted)."""
    code, prm, tab = kernel_code(kernel, 1)
    z = _c(z)
    n = z.size
    empty = np.zeros((n, 0))
    none = np.zeros((0, 0))
    g = _c(grid.coords[0])
    spacing, off = _spacing(g.tobytes())
    even = bool(off <= 1e-12 * abs(spacing))
    # the Φ table takes the window's points as evenly spaced from its first: exact to off × the 1D
    # kernel's peak (prm[4]) in Φ, held to 1e-14 (a linspace grid is even to rounding)
    phi_table = _NO_PHI_TABLE
    if code == GAUSSIAN and tab.size and phi_cols is not None and off * prm[4] <= 1e-14:
        phi_table = _phi_window_table(float(prm[0]), float(prm[2]), float(prm[5]), float(spacing))
    f = _functions()
    if f.get("aot") and n >= group_from:  # its grouped products call BLAS: scipy's, without scipy.linalg
        from ._aot import blas_without_scipy_linalg

        blas_without_scipy_linalg()
    f["profile"](code, prm, tab, g, z, float(avg),
                   empty if w_cols is None else _c(w_cols), empty if phi_cols is None else _c(phi_cols),
                   none if res_w is None else res_w, none if res_phi is None else res_phi,
                   none if hist is None else hist, even, *phi_table)


def gather_flow_flow(codes, flow, n_particles, cc, ax, tiny):
    """(nf, k) flow-row sums and the number of slow contacts: the
    Φ coefficients of the flow–flow contacts gathered onto their end points
    (:meth:`cgpost.fields.CoarseGrainer._profile_sums`), every column computed in
    the loop from the contact's force and branch vector (``codes``:
    :data:`STRESS` or :data:`FABRIC` per field, :data:`STORED` columns each: see
    :func:`expansion`) instead
    of as (m, k) arrays multiplied in by a sparse product.  ``flow``: the flow
    particles' rows (ascending), ``cc`` the classified contacts; contacts whose
    branch has |r_ax| ≤ ``tiny`` add nothing (the caller takes them by the
    general path)."""
    out = np.zeros((flow.size, sum(STORED[int(c)] for c in codes)))
    slow = _functions()["gather_contacts"](np.asarray(codes, np.int64), np.ascontiguousarray(flow, np.int64),
                                           int(n_particles), np.ascontiguousarray(cc.ff_i, np.int64),
                                           np.ascontiguousarray(cc.ff_j, np.int64), _c(cc.ff_force),
                                           _c(cc.ff_branch), int(ax), float(tiny), out)
    return out, int(slow)


def particle_columns(codes, m, v):
    """(n, k) columns of the shipped particle quantities ``codes`` (MASS m,
    MOMENTUM m v, MOMENTUM_FLUX m (v ⊗ v), side by side in that order of
    ``codes``, :data:`STORED` columns each: see :func:`expansion`), the products
    of their declarations, in one pass."""
    codes = np.asarray(codes, np.int64)
    out = np.empty((np.asarray(m).size, sum(STORED[int(c)] for c in codes)))
    _functions()["particle_columns"](codes, _c(m), _c(v), out)
    return out


def contact_columns(codes, force, vector):
    """(m, k) columns of the shipped flow–flow quantities ``codes`` (STRESS
    −f ⊗ r, FABRIC n ⊗ n with n = r/|r|, :data:`STORED` columns each: see
    :func:`expansion`) of contacts with forces and branch vectors (m, 3), in
    one pass: the products of their declarations."""
    codes = np.asarray(codes, np.int64)
    out = np.empty((np.asarray(force).shape[0], sum(STORED[int(c)] for c in codes)))
    _functions()["contact_columns"](codes, _c(force), _c(vector), out)
    return out


def flow_boundary_rows(fb, n_flow_first, r, con, radii, box):
    """The flow–boundary arrays of :func:`cgpost.classify.classify_contacts`
    (force on the flow particle, branch, contact point, lever; (n_fb, 3) each)
    from :func:`classify_pairs`' rows ``fb``, in one compiled pass of the
    numpy path's operations; raises its ValueErrors."""
    n = fb.shape[0]
    out = [np.empty((n, 3)) for _ in range(4)]
    none3 = np.zeros((0, 3))
    status = _functions()["flow_boundary_rows"](
        np.ascontiguousarray(fb, np.int64), int(n_flow_first), _c(r), _c(con.force),
        none3 if con.branch is None else _c(con.branch), none3 if con.point is None else _c(con.point),
        np.zeros(0) if radii is None else _c(radii), _c(box.lengths), np.ascontiguousarray(box.periodic, np.bool_),
        *out)
    if status == -1:
        raise ValueError("contact points are not given and particle radii are missing")
    if status == -2:
        raise ValueError("a flow-boundary contact joins two particles at the same position")
    return out


def wrap(box, r):
    """:meth:`cgpost.box.Box.wrap` of (n, 3) positions, in one compiled pass (the same operations)."""
    r = np.asarray(r)
    if r.ndim != 2 or r.shape[1] != 3:
        return box.wrap(r)
    out = np.empty(r.shape)
    _functions()["wrap"](_c(r), _c(box.lo), _c(box.lengths), np.asarray(box.periodic, np.bool_), out)
    return out


def classify_pairs(table, con, wall_id, boundary, r, box, contact_index=False):
    """:func:`cgpost.classify.classify_contacts`' pass over the contacts,
    compiled, for ids that fit a lookup table (``table``: id -> row, −1 if
    absent).  Returns (ff_i, ff_j, ff_force, ff_branch (minimum image), ff_c
    (the flow–flow contacts' indices if ``contact_index``, else None), fb
    (n_fb, 3) int: (contact, flow row, boundary row or −1 for a wall), those
    listing the flow particle first then the others, each in contact order,
    the count of the first, n_bb boundary–boundary and n_wall wall contacts),
    or None at an id not in the table (the caller's own path then names it).
    Positions ``r`` wrapped, float64."""
    m = len(con)
    ff_i, ff_j = np.empty(m, np.intp), np.empty(m, np.intp)
    ff_force, ff_branch = np.empty((m, 3)), np.empty((m, 3))
    ff_c = np.empty(m if contact_index else 0, np.intp)
    # m rows each, of which only the flow-boundary contacts' pages are ever touched
    fb1, fb2 = np.empty((m, 3), np.intp), np.empty((m, 3), np.intp)
    counts = np.zeros(5, np.int64)
    status = _functions()["classify_pairs"](table, np.ascontiguousarray(con.id1, np.int64),
                                            np.ascontiguousarray(con.id2, np.int64), int(wall_id),
                                            np.ascontiguousarray(boundary, np.bool_), _c(r), _c(con.force),
                                            _c(box.lengths), np.ascontiguousarray(box.periodic, np.bool_),
                                            ff_i, ff_j, ff_force, ff_branch, ff_c, fb1, fb2, counts)
    if status < 0:
        return None
    n_ff, n1, n2, n_bb, n_wall = (int(v) for v in counts)
    fb = np.concatenate([fb1[:n1], fb2[:n2]])
    # views of the m-sized buffers (most contacts are flow-flow: a copy would cost more than it frees)
    return (ff_i[:n_ff], ff_j[:n_ff], ff_force[:n_ff], ff_branch[:n_ff], ff_c[:n_ff] if contact_index else None,
            fb, n1, n_bb, n_wall)


def _c(a):
    """C-contiguous, writable float64 (numba compiles once per array type; a
    read-only array, e.g. a view of memory-mapped input, would be another)."""
    a = np.ascontiguousarray(a, np.float64)
    return a if a.flags.writeable else a.copy()


def warm_up():
    """Build (or import) the ahead-of-time module of every loop (:mod:`cgpost._aot`; where it
    cannot be built, compile or load from numba's cache the JIT loops) and call each for the one
    signature it is called with, on tiny inputs; returns the seconds it took.  The first call in a
    fresh environment builds (~10 s; the JIT loops: tens of seconds); running this once, e.g. at
    the start of a test session, leaves every later process only an import."""
    import time

    from .box import Box
    from .grid import Grid
    from .kernels import Gaussian

    t = time.perf_counter()
    box = Box([0, 0, 0], [2.0, 2.0, 4.0], [True, True, False])
    grid = Grid.linspace(x=(0, 1.9, 20), z=(0, 4, 41))
    k = Gaussian(0.25)
    x = np.array([[1.0, 1.0, 2.0]])
    cols = np.ones((1, 2))
    weighted_sums(grid, k, box, cols, x, None, "point", np.zeros((grid.size, 2)))
    weighted_sums(grid, k, box, cols, x, np.array([[0.1, 0.0, 0.5]]), "segment", np.zeros((grid.size, 2)))
    # a segment along the averaged y: the plane loop leaves it to the generic one (every other kernel's)
    weighted_sums(grid, k, box, cols, x, np.array([[0.0, 0.5, 0.0]]), "segment", np.zeros((grid.size, 2)))
    gradient_sums(grid, k, box, cols, x, np.zeros((2, grid.size, 2)))
    z = Grid.linspace(z=(0, 4, 41))
    profile_sums(z, k, 1.0, x[:, 2], cols, cols, np.zeros((41, 2)), np.zeros((41, 2)), np.zeros((42, 2)))
    _functions()["outer_rows"](np.ones((1, 3)), np.ones((1, 3)), np.empty((1, 9)))
    from .classify import ClassifiedContacts

    ff = ClassifiedContacts(*([np.zeros(1, np.intp)] * 2 + [np.ones((1, 3))] * 2 + [None] * 6))
    gather_flow_flow([STRESS, FABRIC], np.array([0]), 1, ff, 2, 0.0)
    particle_columns([MASS, MOMENTUM, MOMENTUM_FLUX], np.ones(1), np.ones((1, 3)))
    contact_columns([STRESS, FABRIC], np.ones((1, 3)), np.ones((1, 3)))
    wrap(box, x)
    from .snapshot import Contacts

    con = Contacts(np.array([1]), np.array([2]), np.ones((1, 3)))
    classify_pairs(np.array([0, 0, 1], np.intp), con, 0, np.zeros(2, bool), np.ones((2, 3)), box)
    flow_boundary_rows(np.zeros((0, 3), np.intp), 0, np.ones((2, 3)), con, None, box)
    f = _functions()  # with the reader's compiled parser (2.5 s to compile here)
    row = np.frombuffer(bytearray(b"1 2.5\n"), np.uint8)  # writable, as the reader passes its buffer
    f["parse_rows"](row, 0, 1, 2, np.zeros((1, 2)), 0)
    f["skip_lines"](row, 0, 1)
    f["check_values"](np.zeros((1, 2)), np.zeros(2, np.int64))
    return time.perf_counter() - t


def _pad3(a):
    """(n, D) -> C-contiguous (n, 3), zeros in the unresolved columns."""
    out = np.zeros((a.shape[0], 3))
    out[:, :a.shape[1]] = a
    return out


def _grid_arrays(grid, periods):
    """Coordinates padded to (3, max n) (an unresolved axis: one point at 0), the
    number of points per axis, the period (0: not periodic) and the flat stride."""
    D = grid.dim
    sizes = [c.size for c in grid.coords] + [1] * (3 - D)
    gc = np.zeros((3, max(sizes)))
    for j, c in enumerate(grid.coords):
        gc[j, :c.size] = c
    strides = [int(np.prod(grid.shape[j + 1:])) for j in range(D)] + [0] * (3 - D)
    per = [p if p is not None else 0.0 for p in periods] + [0.0] * (3 - D)
    return gc, np.array(sizes, np.int64), np.array(per, np.float64), np.array(strides, np.int64)


def _build():
    """The ahead-of-time module's functions (:mod:`cgpost._aot`: no numba in this process), or,
    where it cannot be built or is turned off, the JIT functions themselves."""
    from . import _aot

    module = _aot.load()
    if module is not None:
        return {**_aot.guarded(module), "aot": module}
    return _aot.jit_functions()


def loaded():
    """The compiled functions if this process has them already (nothing imported or built), else None."""
    return _JIT


def cheap() -> bool:
    """Whether the compiled loops cost this process next to nothing to get: loaded, importable
    from the ahead-of-time module already built, or numba already imported (its cache then
    loads them in ~0.1 s)."""
    if _JIT is not None or "numba" in sys.modules:
        return True
    from . import _aot

    return _aot.load(build=False) is not None


def _main() -> int:
    """``python -m cgpost.compiled``: build the ahead-of-time module now (e.g. once per node type of
    a cluster, before a job whose ranks would otherwise wait on the first one's build) and say
    where it is; exit 1 where it cannot be built (the JIT loops then serve, and are compiled)."""
    from . import _aot

    _aot.forget_failure()  # asked for: try again, whatever failed before
    took = warm_up()
    module = _aot.load(build=False)
    if module is None:
        print(f"cgpost: the compiled loops' module is not in use ({_aot.reason}); numba's JIT loops serve "
              f"(compiled or loaded in {took:.1f} s)", file=sys.stderr)
        return 1
    print(f"cgpost: compiled loops ready in {module.__file__} ({took:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
