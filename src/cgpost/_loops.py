"""The numba loops of :mod:`cgpost.compiled` (imported by it on first use only:
this module imports numba, ~0.3 s, and ``import cgpost`` must not).

Module-level functions, so that numba's on-disk cache (``cache=True``) finds
them again in the next process; constants are module globals, frozen into
the compiled code.
"""
import math

import numba
import numpy as np

from .compiled import _ERF_T as T
from .compiled import _ERF_U as U
from .compiled import _ERFC_P as P
from .compiled import _ERFC_Q as Q
from .compiled import _ERFC_R as R
from .compiled import _ERFC_S as S
from .compiled import _ERF_POLY_TERMS as erf_terms
from .compiled import _LANES as lanes
from .compiled import _MAXLOG as maxlog
from .compiled import _NODES, GAUSSIAN, LUCY
from .compiled import _TAYLOR as taylor
from ._parse import _as_double as as_double  # the float64 of 64 bits (an LLVM bitcast)
from ._prefetch import prefetch_row
from ._simd import add_scaled4
from .weights import _GL_W, _GL_X, _SHORT

jit = numba.njit(cache=True, nogil=True)
gl_x = tuple(float(v) for v in _GL_X)
gl_w = tuple(float(v) for v in _GL_W)
short = float(_SHORT)
nodes = float(_NODES)
node_step = 1.0 / _NODES


@jit
def outer_rows(a, b, out):
    # out[n] = a[n] ⊗ b[n] row-major, for fields._outer_rows
    for n in range(a.shape[0]):
        for i in range(3):
            ai = a[n, i]
            for j in range(3):
                out[n, 3 * i + j] = ai * b[n, j]


@jit
def erf_small(x):
    # erf for |x| <= 1 (odd in x, exactly)
    z = x * x
    p = T[0]
    for i in range(1, 5):
        p = p * z + T[i]
    q = z + U[0]
    for i in range(1, 5):
        q = q * z + U[i]
    return x * p / q


@jit
def erfc_large(x):
    # erfc for x >= 1
    z = -x * x
    if z < -maxlog:
        return 0.0
    z = math.exp(z)
    if x < 8.0:
        p = P[0]
        for i in range(1, 9):
            p = p * x + P[i]
        q = x + Q[0]
        for i in range(1, 8):
            q = q * x + Q[i]
    else:
        p = R[0]
        for i in range(1, 6):
            p = p * x + R[i]
        q = x + S[0]
        for i in range(1, 6):
            q = q * x + S[i]
    return (z * p) / q


@jit
def increment(tab, j, d):
    p = tab[j, 1 + taylor]
    for n in range(taylor - 1, 0, -1):
        p = p * d + tab[j, 1 + n]
    return p * d


@jit
def erf_t(tab, x):
    # erf, from the table where it covers x
    ax = -x if x < 0.0 else x
    j = int(ax * nodes + 0.5)
    if j + 1 >= tab.shape[0]:
        return erf(x)
    y = tab[j, 0] + increment(tab, j, ax - j * node_step)
    return -y if x < 0.0 else y


@jit
def erfc_t(tab, x):
    # erfc of x ≥ 0, from the table where it covers x
    j = int(x * nodes + 0.5)
    if j + 1 >= tab.shape[0]:
        return erfc(x)
    return tab[j, 1] - increment(tab, j, x - j * node_step)


@jit
def erf(x):
    ax = -x if x < 0.0 else x
    if ax > 1.0:
        y = 1.0 - erfc_large(ax)
        return -y if x < 0.0 else y
    return erf_small(x)


@jit
def erfc(a):
    x = -a if a < 0.0 else a
    if x < 1.0:
        return 1.0 - erf_small(a)
    y = erfc_large(x)
    return 2.0 - y if a < 0 else y


@jit
def profile_value(code, prm, r2):
    # the kernels' _profile, times the norm (as Kernel.profile)
    if code == GAUSSIAN:
        return prm[3] * math.exp(-r2 / prm[1])
    if code == LUCY:
        q2 = r2 / prm[0] ** 2
        q = math.sqrt(q2)
        return prm[3] * (1.0 - 6.0 * q2 + 8.0 * q2 * q - 3.0 * q2 * q2)
    return prm[3] * 1.0


@jit
def slope_value(code, prm, r2):
    # Kernel.slope inside the cutoff
    if code == GAUSSIAN:
        return prm[3] * (-math.exp(-r2 / prm[1]) / prm[1])
    if code == LUCY:
        q = math.sqrt(r2) / prm[0]
        return prm[3] * (-6.0 * (1.0 - q) ** 2 / prm[0] ** 2)
    return prm[3] * 0.0


@jit
def lucy_antiderivative(c, d2, u):
    r2 = d2 + u * u
    r = math.sqrt(r2)
    d = math.sqrt(d2)
    asinh_term = d2 * d2 * math.asinh(u / d) if d > 0 else 0.0
    g3 = 0.25 * u * r2 * r + 0.375 * d2 * u * r + 0.375 * asinh_term
    u3 = u * u * u
    g2 = d2 * u + u3 / 3.0
    g4 = d2 * d2 * u + 2.0 * d2 * u3 / 3.0 + u3 * u * u / 5.0
    return u - 6.0 * g2 / c**2 + 8.0 * g3 / c**3 - 3.0 * g4 / c**4


@jit
def gauss_line(prm, tab, d2, u_lo, u_hi):
    # Gaussian._line: erfc differences in the tails, where erf's would cancel
    a = u_lo * prm[6]
    b = u_hi * prm[6]
    if b < 0:
        diff = erfc_t(tab, -b) - erfc_t(tab, -a)
    elif a > 0:
        diff = erfc_t(tab, a) - erfc_t(tab, b)
    else:
        diff = erf_t(tab, b) - erf_t(tab, a)
    return math.exp(-d2 * prm[7]) * prm[8] * diff


@jit
def line_unnormalised(code, prm, tab, d2, u_lo, u_hi):
    # the kernels' _line
    if code == GAUSSIAN:
        return gauss_line(prm, tab, d2, u_lo, u_hi)
    if code == LUCY:
        return lucy_antiderivative(prm[0], d2, u_hi) - lucy_antiderivative(prm[0], d2, u_lo)
    return u_hi - u_lo


@jit
def cumulative(code, prm, tab, u):
    # Kernel.cumulative: the 1D kernel's integral from −c to u
    if code == GAUSSIAN:
        return (erf_t(tab, u / prm[2]) + prm[5]) / (2.0 * prm[5])
    return prm[4] * line_unnormalised(code, prm, tab, 0.0, -prm[0], u)


@jit
def line_weight(code, prm, tab, yy, yv, vv, alpha, inv_alpha, s_end):
    # weights._line_weights for one (path, grid point); alpha = |v| and 1/alpha (0 for v = 0)
    c = prm[0]
    c2 = c * c
    moving = alpha > 0
    if moving:
        t0 = yv / alpha  # divided as the reference: near tangency the chord √(c² − d²) hangs on its last bit
        d2 = max(yy - t0 * t0, 0.0)
    else:
        t0 = 0.0
        d2 = yy
    if not d2 < c2:
        return 0.0
    h = math.sqrt(c2 - d2)
    if moving:
        s_lo = max(0.0, (-h - t0) * inv_alpha)
        s_hi = min(s_end, (h - t0) * inv_alpha)
    else:
        s_lo = 0.0
        s_hi = 1.0
    if not s_hi > s_lo:
        return 0.0
    if (s_hi - s_lo) * alpha > short * c:
        if code == GAUSSIAN:  # spelt out so that it is inlined (the generic call is not: 2x slower)
            return prm[3] * gauss_line(prm, tab, d2, t0 + s_lo * alpha, t0 + s_hi * alpha) * inv_alpha
        return prm[3] * line_unnormalised(code, prm, tab, d2, t0 + s_lo * alpha, t0 + s_hi * alpha) / alpha
    acc = 0.0
    for q in range(6):
        s = s_lo + (s_hi - s_lo) * (1.0 + gl_x[q]) / 2.0
        r2 = min(yy + 2.0 * s * yv + s * s * vv, c2)
        acc += gl_w[q] / 2.0 * profile_value(code, prm, r2)
    return (s_hi - s_lo) * acc


@jit
def search(g, n, value, right):
    # np.searchsorted(g[:n], value, "right" if right else "left")
    lo, hi = 0, n
    while lo < hi:
        mid = (lo + hi) >> 1
        if g[mid] < value or (right and g[mid] == value):
            lo = mid + 1
        else:
            hi = mid
    return lo


@jit
def shifts(g, G, period, lo, hi):
    # the periods m (m_lo ≤ m ≤ m_hi) whose copy g + m·period of the grid meets [lo, hi]: 0 alone
    # on an axis that is not periodic (where the shift m·period is then 0.0, and g[k] + 0.0 is g[k])
    if period == 0.0:
        return 0, 0
    return math.ceil((lo - g[G - 1]) / period), math.floor((hi - g[0]) / period)


@jit
def candidates(g, n, period, lo, hi, idx, coord):
    # weights._axis_candidates for one window: grid indices and unwrapped coordinates in [lo, hi]
    count = 0
    m_lo, m_hi = shifts(g, n, period, lo, hi)
    for m in range(m_lo, m_hi + 1):
        shift = m * period
        k0 = search(g, n, lo - shift, False)
        k1 = search(g, n, hi - shift, True)
        for k in range(k0, k1):
            if count == idx.size:
                return -1
            idx[count] = k
            coord[count] = g[k] + shift
            count += 1
    return count


@jit
def fill(gc, ng, per, strides, xp, lo3, hi3, idx, coord, counts):
    # the candidates of the three axes (an unresolved one: one, at y = 0); False if a buffer is short
    for j in range(3):
        if strides[j] == 0:
            idx[j, 0] = 0
            coord[j, 0] = xp[j]
            counts[j] = 1
            continue
        cnt = candidates(gc[j], ng[j], per[j], lo3[j], hi3[j], idx[j], coord[j])
        if cnt < 0:
            return False
        counts[j] = cnt
    return True


@jit
def paths(code, prm, tab, gc, ng, per, strides, x, ps, vs, pieces, s_end, factor, lo, hi, is_point, avg,
          cols, res):
    n, k = cols.shape
    c = prm[0]
    c2 = c * c
    cap = 64
    idx = np.zeros((3, cap), np.int64)
    coord = np.zeros((3, cap))
    counts = np.zeros(3, np.int64)
    lo3 = np.zeros(3)
    hi3 = np.zeros(3)
    xp = np.zeros(3)
    for i in range(n):
        v0, v1, v2 = vs[i, 0], vs[i, 1], vs[i, 2]
        vv = v0 * v0 + v1 * v1 + v2 * v2
        alpha = math.sqrt(vv)
        inv_alpha = 1.0 / alpha if alpha > 0 else 0.0
        f = factor[i]
        end = s_end[i]
        for kk in range(pieces[i]):
            for j in range(3):
                xp[j] = x[i, j] - kk * ps[i, j]
                lo3[j] = lo[i, j] + xp[j]
                hi3[j] = hi[i, j] + xp[j]
            while not fill(gc, ng, per, strides, xp, lo3, hi3, idx, coord, counts):
                cap *= 2
                idx = np.zeros((3, cap), np.int64)
                coord = np.zeros((3, cap))
            for a in range(counts[0]):
                y0 = coord[0, a] - xp[0]
                f0 = idx[0, a] * strides[0]
                for b in range(counts[1]):
                    y1 = coord[1, b] - xp[1]
                    f1 = f0 + idx[1, b] * strides[1]
                    for e in range(counts[2]):
                        y2 = coord[2, e] - xp[2]
                        yy = 0.0 + y0 * y0 + y1 * y1 + y2 * y2
                        if is_point:
                            if not yy < c2:
                                continue
                            w = profile_value(code, prm, yy) * avg
                        else:
                            yv = 0.0 + y0 * v0 + y1 * v1 + y2 * v2
                            t = -yv / vv if vv > 0 else 0.0
                            t = min(max(t, 0.0), end)
                            if not yy + t * (2.0 * yv + t * vv) < c2:
                                continue
                            w = line_weight(code, prm, tab, yy, yv, vv, alpha, inv_alpha, end) * f * avg
                        if w == 0.0:
                            continue
                        row = f1 + idx[2, e] * strides[2]
                        for q in range(k):
                            res[row, q] += w * cols[i, q]


# -- the Gaussian on a plane (two resolved axes): the common x–z map --------------------------------
# The generic loop above spends ~100 ns on each (path, grid point): a box of candidates of which a
# third lie outside the capsule, branches on every clipping case, erf from the table by a Horner chain
# of 12 dependent steps and libm's exp, none of which LLVM can vectorise. Here each piece's candidates
# are gathered into flat buffers: on an even grid a point's or a segment's whole box (its window; the
# ~40 % more points cost less than finding the capsule's extent column by column, two square roots
# and a search each), a ray's the capsule's columns (its box can be thrice its strip). Their weights
# are then one branch-free loop that LLVM vectorises: the same yy, y·v, capsule test, d², chord and
# clipping (bit for bit the generic loop's, so that the same grid points count, added in the same
# order), erf as a polynomial and exp by range reduction, both without table or branch. ~6 ns a
# (path, grid point); the multiply-adds of the columns follow at the points whose weight is not 0.

#: the shortest resolved path the plane loop takes, in cutoffs, and its runs' pieces (see cgpost._codes)
from ._codes import plane_min_alpha, whole_run  # noqa: F401 (plane_min_alpha: read by the tests here)

log2e = 1.4426950408889634
ln2_hi = 6.93145751953125E-1  # Cody and Waite's split of ln 2 (Cephes' exp): n·ln2_hi is exact
ln2_lo = 1.42860682030941723212E-6
inv_fact = tuple(1.0 / math.factorial(j) for j in range(14))


#: FMA contraction for the polynomials only (the geometry keeps the generic loop's roundings)
fused = numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"contract"})
#: no ZeroDivisionError checks: a division by zero in a masked-out lane must not stop vectorisation
vector = numba.njit(cache=True, nogil=True, error_model="numpy")


@fused
def exp_vector(x):
    # e^x, relative error ≤ 2.3e-16 for x in [−708, 709] (clamped there): 2^n e^r, |r| ≤ ln2/2, and
    # e^r by its Taylor polynomial to r^13 (omitted term < 5e-18)
    x = min(max(x, -708.0), 709.0)
    n = math.floor(x * log2e + 0.5)
    r = x - n * ln2_hi
    r = r - n * ln2_lo
    p = inv_fact[13]
    for j in range(12, 1, -1):
        p = p * r + inv_fact[j]
    p = p * r + 1.0
    p = p * r + 1.0
    return p * as_double((int(n) + 1023) << 52)


@fused
def erf_poly(ep, iz0, x):
    # erf(x) = x P(x²/z0 − 1) on |x| ≤ X (compiled._erf_polynomial: z0 = X²/2, iz0 = 1/z0)
    w = x * x * iz0 - 1.0
    p = ep[0]
    for j in range(1, erf_terms):
        p = p * w + ep[j]
    return x * p


@vector
def axis_range(g, G, h, even, lo, hi):
    # grid indices k0 ≤ k < k1 with lo ≤ g[k] ≤ hi: on an even grid (to 1e-9 of h) from the spacing,
    # widened by 1e-6 h (a superset: the capsule test decides), else searched
    if even:
        ih = 1.0 / h
        k0 = math.ceil((lo - g[0]) * ih - 1e-6)
        k1 = math.floor((hi - g[0]) * ih + 1e-6) + 1
        return min(max(k0, 0), G), min(max(k1, 0), G)
    k0 = search_near(g, G, h, lo)
    k1 = search_near(g, G, h, hi)
    while k1 < G and g[k1] <= hi:
        k1 += 1
    return k0, k1


@vector
def axis_candidates(g, G, h, even, period, lo, hi, idx, coord):
    # candidates(): grid indices and unwrapped coordinates g[k] + m·period with lo ≤ · ≤ hi (a
    # superset on an even grid); −1 if the buffers are short
    count = 0
    m_lo, m_hi = shifts(g, G, period, lo, hi)
    for m in range(m_lo, m_hi + 1):
        shift = m * period
        k0, k1 = axis_range(g, G, h, even, lo - shift, hi - shift)
        if count + k1 - k0 > idx.size:
            return -1
        for k in range(k0, k1):
            idx[count] = k
            coord[count] = g[k] + shift
            count += 1
    return count


@vector
def column_range(y0, v0, v1, end, c2, slope, half, band, f0, f1, foot):
    # the y1 of the capsule {y : |y + s v| < c for some s in [0, end]} at this y0 (a superset): the
    # union of its end discs' chords and of the strip's (perpendicular distance |y0 v1 − y1 v0|/|v| < c,
    # foot of the perpendicular in [0, end]); empty: (inf, −inf)
    a = math.inf
    b = -math.inf
    r2 = c2 - y0 * y0
    if r2 > 0.0:
        r = math.sqrt(r2)
        a, b = -r, r
    if end < math.inf:
        e0 = y0 + end * v0
        r2 = c2 - e0 * e0
        if r2 > 0.0:
            r = math.sqrt(r2)
            a = min(a, -end * v1 - r)
            b = max(b, -end * v1 + r)
    # each bound widened by 1e-9 of the terms it is made of: for a path nearly along an axis, slope
    # or f0 is huge and a bound a difference of huge terms, whose rounding the widening covers
    if band:  # y1 within half of y0 v1/v0
        m = y0 * slope
        tol = 1e-9 * (abs(m) + half)
        s_lo, s_hi = m - half - tol, m + half + tol
    elif abs(y0 * v1) <= half * (1.0 + 1e-9):
        s_lo, s_hi = -math.inf, math.inf
    else:
        s_lo, s_hi = math.inf, -math.inf
    if foot:  # the foot s* = −(y0 v0 + y1 v1)/|v|² in [0, end]: y1 between y0 f0 and y0 f0 + f1
        p = y0 * f0
        q = p + f1
        tol = 1e-9 * (abs(p) + abs(q))
        s_lo = max(s_lo, min(p, q) - tol)
        s_hi = min(s_hi, max(p, q) + tol)
    elif not (-1e-9 <= y0 * f0 <= f1 + 1e-9):  # (in units of s)
        s_lo, s_hi = math.inf, -math.inf
    if s_lo <= s_hi:
        a = min(a, s_lo)
        b = max(b, s_hi)
    return a, b


@vector
def segment_weights(prm, ep, iz0, py0, py1, m, v0, v1, vv, alpha, inv_alpha, end, pre, wbuf):
    # line_weight's Gaussian case at m points (y0, y1) relative to the path start, times pre; 0 outside
    c = prm[0]
    c2 = c * c
    for e in range(m):
        y0 = py0[e]
        y1 = py1[e]
        yy = 0.0 + y0 * y0 + y1 * y1
        yv = 0.0 + y0 * v0 + y1 * v1
        t = -yv / vv
        t = min(max(t, 0.0), end)
        inside = yy + t * (2.0 * yv + t * vv) < c2  # the generic loop's capsule test
        t0 = yv / alpha  # divided as the reference: near tangency the chord √(c² − d²) hangs on its last bit
        d2 = max(yy - t0 * t0, 0.0)
        h = math.sqrt(max(c2 - d2, 0.0))
        s_lo = max(0.0, (-h - t0) * inv_alpha)
        s_hi = min(end, (h - t0) * inv_alpha)
        live = inside and d2 < c2 and s_hi > s_lo
        u_lo = t0 + s_lo * alpha
        u_hi = t0 + s_hi * alpha
        diff = erf_poly(ep, iz0, u_hi * prm[6]) - erf_poly(ep, iz0, u_lo * prm[6])
        value = pre * exp_vector(-d2 * prm[7]) * diff
        wbuf[e] = value if live else 0.0


@vector
def line_weights(prm, ep, iz0, py0, py1, m, v0, v1, vv, alpha, ua, ub, pre, wbuf):
    # segment_weights for a long line taken whole (plane_paths: a path cut into pieces elsewhere),
    # in operations that stay exact far along it: the squared distance from the line as the cross
    # product's square over |v|² (the difference |y|² − t0² loses |y|²·ε, 6e-12 at 160 cutoffs),
    # and the chord's ends as along-line coordinates, max(t0 + ua, −h) and min(t0 + ub, h), not
    # back from fractions of v; the chord meeting the line is the test (no capsule test apart).
    # [ua, ub]: the part of the line weighed, along it from its start (the whole: 0 and end·|v|)
    c = prm[0]
    c2 = c * c
    inv_vv = 1.0 / vv
    inv_alpha = 1.0 / alpha
    for e in range(m):
        y0 = py0[e]
        y1 = py1[e]
        cross = y0 * v1 - y1 * v0
        d2 = cross * cross * inv_vv
        t0 = (y0 * v0 + y1 * v1) * inv_alpha
        h = math.sqrt(max(c2 - d2, 0.0))
        u_lo = max(t0 + ua, -h)
        u_hi = min(t0 + ub, h)
        live = d2 < c2 and u_hi > u_lo
        diff = erf_poly(ep, iz0, u_hi * prm[6]) - erf_poly(ep, iz0, u_lo * prm[6])
        value = pre * exp_vector(-d2 * prm[7]) * diff
        wbuf[e] = value if live else 0.0


@vector
def point_weights(prm, py0, py1, m, pre, wbuf):
    # profile_value's Gaussian at m points, times pre; 0 outside the cutoff
    c = prm[0]
    c2 = c * c
    for e in range(m):
        y0 = py0[e]
        y1 = py1[e]
        yy = 0.0 + y0 * y0 + y1 * y1
        value = pre * exp_vector(-yy / prm[1])
        wbuf[e] = value if yy < c2 else 0.0


@jit
def plane_pieces(starts, vectors, a0, a1, is_point, c, split_at, x, ps, vs, pieces, factor, lo, hi):
    # weights._path_pieces of points or segments on the resolved axes (a0, a1), its operations: a
    # segment reaching more than split_at·c along an axis is cut into ceil(reach / 2c) pieces, each
    # weighing 1/pieces. Returns the number of pieces in all.
    total = 0
    for i in range(starts.shape[0]):
        x[i, 0], x[i, 1] = starts[i, a0], starts[i, a1]
        v0 = 0.0 if is_point else vectors[i, a0]
        v1 = 0.0 if is_point else vectors[i, a1]
        n = 1.0
        if not is_point:
            reach = max(abs(v0), abs(v1))
            if reach > split_at * c:
                n = math.ceil(reach / (2.0 * c))
        p0, p1 = v0 / n, v1 / n
        ps[i, 0], ps[i, 1] = p0, p1
        vs[i, 0], vs[i, 1] = (p0, p1) if n > 1.0 else (v0, v1)
        pieces[i] = int(n)
        factor[i] = 1.0 / n if n > 1.0 else 1.0
        lo[i, 0], lo[i, 1] = min(0.0, -p0) - c, min(0.0, -p1) - c
        hi[i, 0], hi[i, 1] = max(0.0, -p0) + c, max(0.0, -p1) + c
        total += int(n)
    return total


@vector
def box_candidates(g0, G0, ih0, per0, g1, G1, ih1, per1, st0, st1, xl, xh, zl, zh, xp0, xp1, py0, py1, prow):
    # every grid point of the box [xl, xh] × [zl, zh] (a superset by 1e-6 h; each grid point as its
    # copies g[k] + m·period on a periodic axis, as axis_candidates), column by column, into the
    # buffers: y relative to the piece start (xp0, xp1). Their count, −1 if the buffers are short.
    cap = py0.size
    npt = 0
    a_lo, a_hi = shifts(g0, G0, per0, xl, xh)
    b_lo, b_hi = shifts(g1, G1, per1, zl, zh)
    for a in range(a_lo, a_hi + 1):
        sx = a * per0
        ka, kb = even_range(g0, G0, ih0, xl - sx, xh - sx)
        for kx in range(ka, kb):
            y0 = (g0[kx] + sx) - xp0
            row0 = kx * st0
            for b in range(b_lo, b_hi + 1):
                sz = b * per1
                za, zb = even_range(g1, G1, ih1, zl - sz, zh - sz)
                if npt + zb - za > cap:
                    return -1
                for kz in range(za, zb):
                    py0[npt] = y0
                    py1[npt] = (g1[kz] + sz) - xp1
                    prow[npt] = row0 + kz * st1
                    npt += 1
    return npt


@vector
def even_range(g, G, ih, lo, hi):
    # grid indices k0 ≤ k < k1 with lo ≤ g[0] + k h ≤ hi on an even axis (a superset by 1e-6 h)
    k0 = math.ceil((lo - g[0]) * ih - 1e-6)
    k1 = math.floor((hi - g[0]) * ih + 1e-6) + 1
    return min(max(k0, 0), G), min(max(k1, 0), G)


@vector
def add_weighted(wbuf, prow, npt, live, cols, i, res):
    # res[prow[e], :k] += wbuf[e] · cols[i] at the points whose weight is not 0, gathered first into
    # live without a branch (a box's points outside the capsule are a third of them, in no pattern a
    # branch predictor learns). res may have more columns than cols (padded: _plane_sums)
    nn = 0
    for e in range(npt):
        live[nn] = e
        nn += wbuf[e] != 0.0
    k = cols.shape[1]
    kp = res.shape[1]
    if kp % lanes == 0 and (kp == k or i + 1 < cols.shape[0]):
        # whole vectors of columns, a row's k rounded up (the padding's lanes read on into row i + 1
        # of cols, and are not kept; the last row has no next: the loop below): the vectorized loop
        # below spends as much on its k mod 4 columns left, one at a time, and its set-up as on the
        # vectors (k = 15: 3 vectors and 3 singles a point). Unsigned: no negative-index fix-ups
        for t in range(nn):
            e = np.uint64(live[t])
            w = wbuf[e]
            row = prow[e]
            for q in range(0, kp, lanes):
                add_scaled4(res, row, cols, i, w, q)
        return
    for t in range(nn):
        e = live[t]
        w = wbuf[e]
        row = prow[e]
        for q in range(k):
            res[row, q] += w * cols[i, q]


@vector
def weigh(prm, ep, iz0, is_point, py0, py1, npt, v0, v1, vv, alpha, inv_alpha, end, pre, wbuf):
    # the weights of a point or a path at the npt buffered points
    if is_point:
        point_weights(prm, py0, py1, npt, pre, wbuf)
    else:
        segment_weights(prm, ep, iz0, py0, py1, npt, v0, v1, vv, alpha, inv_alpha, end, pre, wbuf)


@vector
def plane_paths(prm, ep, iz0, gc, ng, hs, even, per, strides, x, ps, vs, pieces, s_end, factor, lo, hi, is_point,
                avg, min_alpha, cols, res, bufs, ibufs, skipped, state):
    # paths() for a Gaussian with two resolved axes (x, ps, vs, lo, hi: (n, 2)), from item state[0]
    # on. Paths with |v| < min_alpha are left to paths(): their indices are appended to skipped
    # (state[2] of them). A path cut into pieces (pieces[i] > 1: their vector vs, their share
    # factor) is taken whole, in runs of up to whole_run pieces. Returns 0 when done, −1 if a buffer is
    # short (state then says where to resume: item state[0], its run state[1]; what came before was
    # added, this run not).
    n, k = cols.shape
    c = prm[0]
    c2 = c * c
    G0, G1 = ng[0], ng[1]
    g0, g1 = gc[0], gc[1]
    h0, h1 = hs[0], hs[1]
    even0, even1 = even[0], even[1]
    st0, st1 = strides[0], strides[1]
    ih0 = 1.0 / h0 if h0 > 0.0 else 0.0
    ih1 = 1.0 / h1 if h1 > 0.0 else 0.0
    py0, py1, wbuf, ca, cb = bufs[0], bufs[1], bufs[2], bufs[3], bufs[4]
    prow, ia, ib, live = ibufs[0], ibufs[1], ibufs[2], ibufs[3]
    cap = py0.size
    margin = 1e-9 * c
    n_skipped = state[2]
    first_run = state[1]
    for i in range(state[0], n):
        v0, v1 = vs[i, 0], vs[i, 1]
        vv = v0 * v0 + v1 * v1  # the generic loop's, whose + 0² adds nothing
        alpha = math.sqrt(vv)
        if not is_point and not alpha >= min_alpha:
            skipped[n_skipped] = i
            n_skipped += 1
            continue
        inv_alpha = 1.0 / alpha if alpha > 0 else 0.0
        end = s_end[i]
        n_pieces = pieces[i]
        # a path cut into pieces (reaching more than weights._SPLIT cutoffs along an axis: a segment,
        # or a ray up to where it leaves the grid's reach, s in [0, 1] of its pieces' span either way)
        # is taken whole, by its capsule's columns: its pieces' boxes hold twice its capsule's grid
        # points (each box reaches c past its piece's ends, and a slanted piece's box is mostly
        # outside its strip), and each grid point near a joint is weighed once, not once a piece;
        # whole, that is, in runs of up to whole_run pieces (the last run the rest), so that the
        # buffers hold one run's capsule, not the path's (a ray along a periodic axis can be 10^7
        # pieces long: gigabytes)
        whole = n_pieces > 1
        # a piece's weights times pre are its part of the path's integral (the piece's 1/|v| and share),
        # so a run's are too, with the same pre
        pre = prm[3] * avg if is_point else prm[3] * prm[8] * inv_alpha * (factor[i] * avg)
        if whole:
            v0, v1 = n_pieces * v0, n_pieces * v1
            vv = v0 * v0 + v1 * v1
            alpha = math.sqrt(vv)
            inv_alpha = 1.0 / alpha
        band = v0 != 0.0
        foot = v1 != 0.0
        if is_point:
            slope = half = f0 = f1 = 0.0
        else:
            slope = v1 / v0 if band else 0.0
            half = c * alpha / abs(v0) if band else c * alpha
            f0 = -v0 / v1 if foot else -v0 / vv
            f1 = -end * vv / v1 if foot else end
        # points and segments on an even grid: every grid point of the piece's box (its window);
        # rays, whose box can be thrice their strip, and whole paths: the capsule's columns
        boxed = even0 and even1 and end < math.inf and not whole
        xp0, xp1 = x[i, 0], x[i, 1]
        ell = end * alpha
        # a run's candidates: the capsule's columns within its box (its pieces' s-range, c and a
        # relative margin around); its weights: the whole line's, clipped along it to the run's
        # [ua, ub], each edge the same number for the two runs it parts (no gap, no overlap)
        runs = (n_pieces + whole_run - 1) // whole_run if whole else 1
        for run in range(first_run, runs):
            lo0, lo1, hi0, hi1 = lo[i, 0], lo[i, 1], hi[i, 0], hi[i, 1]
            ua, ub = 0.0, ell
            if whole:
                ka = run * whole_run
                kb = min(ka + whole_run, n_pieces)
                sa = ka / n_pieces
                sb = kb / n_pieces
                a0, a1, b0, b1 = -sa * v0, -sa * v1, -sb * v0, -sb * v1
                reach = c + 1e-9 * (c + abs(a0) + abs(a1) + abs(b0) + abs(b1))
                lo0, hi0 = min(a0, b0) - reach, max(a0, b0) + reach
                lo1, hi1 = min(a1, b1) - reach, max(a1, b1) + reach
                ua = ka * alpha / n_pieces
                ub = kb * alpha / n_pieces if kb < n_pieces else ell
            if boxed:
                npt = box_candidates(g0, G0, ih0, per[0], g1, G1, ih1, per[1], st0, st1, lo0 + xp0 - margin,
                                     hi0 + xp0 + margin, lo1 + xp1 - margin, hi1 + xp1 + margin, xp0, xp1,
                                     py0, py1, prow)
                if npt < 0:
                    state[0], state[1], state[2] = i, 0, n_skipped
                    return -1
                weigh(prm, ep, iz0, is_point, py0, py1, npt, v0, v1, vv, alpha, inv_alpha, end, pre, wbuf)
                add_weighted(wbuf, prow, npt, live, cols, i, res)
                continue
            na = axis_candidates(g0, G0, h0, even0, per[0], lo0 + xp0, hi0 + xp0, ia, ca)
            short = na < 0
            npt = 0
            for a in range(max(na, 0)):
                y0 = ca[a] - xp0
                if is_point:
                    r2 = c2 - y0 * y0
                    r = math.sqrt(r2) if r2 > 0.0 else -1.0
                    za, zb = -r, r
                else:
                    za, zb = column_range(y0, v0, v1, end, c2, slope, half, band, f0, f1, foot)
                zl = max(za, lo1) - margin + xp1
                zh = min(zb, hi1) + margin + xp1
                if not zl <= zh:
                    continue
                row0 = ia[a] * st0
                if per[1] == 0.0:
                    kz0, kz1 = axis_range(g1, G1, h1, even1, zl, zh)
                    if npt + kz1 - kz0 > cap:
                        short = True
                        break
                    for kz in range(kz0, kz1):
                        py0[npt] = y0
                        py1[npt] = g1[kz] - xp1
                        prow[npt] = row0 + kz * st1
                        npt += 1
                    continue
                m = axis_candidates(g1, G1, h1, even1, per[1], zl, zh, ib, cb)
                if m < 0 or npt + m > cap:
                    short = True
                    break
                for e in range(m):
                    py0[npt] = y0
                    py1[npt] = cb[e] - xp1
                    prow[npt] = row0 + ib[e] * st1
                    npt += 1
            if short:
                state[0], state[1], state[2] = i, run, n_skipped
                return -1
            if whole:
                line_weights(prm, ep, iz0, py0, py1, npt, v0, v1, vv, alpha, ua, ub, pre, wbuf)
            else:
                weigh(prm, ep, iz0, is_point, py0, py1, npt, v0, v1, vv, alpha, inv_alpha, end, pre, wbuf)
            add_weighted(wbuf, prow, npt, live, cols, i, res)
        first_run = 0
    state[0], state[1], state[2] = n, 0, n_skipped
    return 0


@jit
def gradients(code, prm, gc, ng, per, strides, x, D, avg, cols, res):
    n, k = cols.shape
    c = prm[0]
    c2 = c * c
    cap = 64
    idx = np.zeros((3, cap), np.int64)
    coord = np.zeros((3, cap))
    counts = np.zeros(3, np.int64)
    lo3 = np.zeros(3)
    hi3 = np.zeros(3)
    xp = np.zeros(3)
    y = np.zeros(3)
    for i in range(n):
        for j in range(3):
            xp[j] = x[i, j]
            lo3[j] = x[i, j] - c
            hi3[j] = x[i, j] + c
        while not fill(gc, ng, per, strides, xp, lo3, hi3, idx, coord, counts):
            cap *= 2
            idx = np.zeros((3, cap), np.int64)
            coord = np.zeros((3, cap))
        for a in range(counts[0]):
            y[0] = coord[0, a] - xp[0]
            for b in range(counts[1]):
                y[1] = coord[1, b] - xp[1]
                for e in range(counts[2]):
                    y[2] = coord[2, e] - xp[2]
                    yy = 0.0 + y[0] * y[0] + y[1] * y[1] + y[2] * y[2]
                    if not yy < c2:
                        continue
                    slope = 2.0 * slope_value(code, prm, yy) * avg
                    row = idx[0, a] * strides[0] + idx[1, b] * strides[1] + idx[2, e] * strides[2]
                    for j in range(D):
                        gj = y[j] * slope
                        for q in range(k):
                            res[j, row, q] += gj * cols[i, q]


@jit
def search_near(g, G, h, value):
    # np.searchsorted(g, value, "left"), from a guess for evenly spaced points (h > 0)
    if h <= 0.0:
        return search(g, G, value, False)
    k = int(min(max((value - g[0]) / h + 1.0, 0.0), float(G)))
    for _ in range(4):
        if k > 0 and g[k - 1] >= value:
            k -= 1
        elif k < G and g[k] < value:
            k += 1
        else:
            return k
    return search(g, G, value, False)


#: steps of the Gaussian recurrence before W is evaluated afresh (bounds its rounding, ~1 ulp a step)
reseed = 32


#: points whose windows start at the same grid point, from which their sums go through one matrix
#: product (BLAS) (see cgpost._codes)
from ._codes import group_from
#: how many points ahead profile() prefetches (each point's window is ~100 ns of work, a row from
#: memory ~100 ns away: a few points ahead is enough)
lookahead = 8


@jit
def profile(code, prm, tab, g, z, avg, w_cols, phi_cols, res_w, res_phi, hist, even, ptab, pscal):
    # Σᵢ W(g − zᵢ) w_cols[i] into res_w, Σᵢ Φ(g − zᵢ) phi_cols[i] into res_phi (g below zᵢ + c) and
    # phi_cols[i] into hist at the first g ≥ zᵢ + c (Φ = 1 from there on).  The points are taken
    # in the order of their windows' first grid point k0 (a counting sort); a group of at least
    # group_from points with one k0 is summed as (R × nb) weights times (nb × k) columns.
    # even: g is evenly spaced (to 1e-12 of its spacing); with a Gaussian, its weights at
    # consecutive grid points then follow W(u + h) = W(u) R, R(u + h) = R(u) b, b = exp(-h^2/w^2):
    # two products a point instead of an exp.  ptab (non-empty on such a grid): Φ's Taylor
    # coefficients at the window's grid points for F + 1 positions of the point between two grid
    # points (compiled._phi_window_table), so that every Φ of a point is a short dot product with
    # the same powers of its offset δ from the nearest position: independent multiply-adds instead
    # of erf_t's 12-step Horner chain a point
    n = z.size
    G = g.size
    c = prm[0]
    c2 = c * c
    a_w = avg * prm[3]
    n_pos = ptab.shape[0] - 1
    n_terms = ptab.shape[1]
    n_rows = ptab.shape[2]
    a_lo, inv_h, delta = pscal[0], pscal[1], pscal[2]
    kw = w_cols.shape[1]
    kp = phi_cols.shape[1]
    h = (g[G - 1] - g[0]) / (G - 1) if G > 1 else 0.0
    recur = even and code == GAUSSIAN and h > 0.0
    b = math.exp(-h * h * 2.0 * prm[7])
    wbuf = np.zeros(G)
    pbuf = np.zeros(G)
    powers = np.ones(max(ptab.shape[1], 1))
    k0s = np.empty(n, np.int64)
    steps = np.empty(n, np.int64)
    count = np.zeros(G + 2, np.int64)
    width = 0
    for i in range(n):
        k0s[i] = search_near(g, G, h, z[i] - c)
        steps[i] = search_near(g, G, h, z[i] + c)
        count[k0s[i] + 1] += 1
        width = max(width, steps[i] - k0s[i])
    for k in range(G + 1):
        count[k + 1] += count[k]
    order = np.empty(n, np.int64)
    fill = count[:G + 1].copy()
    for i in range(n):  # stable: within a group, the points keep their order
        order[fill[k0s[i]]] = i
        fill[k0s[i]] += 1
    # a product of at most 2^17 multiply-adds: OpenBLAS runs those on one thread (above, its threads
    # then spin between the small products, and the process's CPU time doubles on two cores)
    chunk = max(group_from, (1 << 17) // max(1, width * max(kw, kp, 1)))
    biggest = 0
    for k in range(G + 1):
        biggest = max(biggest, min(count[k + 1] - count[k], chunk))
    nb_max = biggest if biggest >= group_from else 0
    w_mat = np.zeros(nb_max * width if kw else 0)
    p_mat = np.zeros(nb_max * width if kp else 0)
    w_grp = np.zeros((nb_max if kw else 0, kw))
    p_grp = np.zeros((nb_max if kp else 0, kp))
    for c0 in range(n):
        k = k0s[order[c0]]  # a chunk of the points whose windows start at grid point k
        if c0 > count[k] and (c0 - count[k]) % chunk:
            continue
        lo, hi = c0, min(count[k + 1], c0 + chunk)
        nb = hi - lo
        grouped = nb >= group_from and width > 0
        R = min(width, G - k)
        for t in range(nb):
            ahead = lo + t + lookahead
            if ahead < n:  # the points come in window order, not memory order: ask for a later one's rows
                j = order[ahead]
                prefetch_row(z, j)
                prefetch_row(k0s, j)
                prefetch_row(steps, j)
                if kw:
                    prefetch_row(w_cols, j)
                if kp:
                    prefetch_row(phi_cols, j)
            i = order[lo + t]
            k0, step = k0s[i], steps[i]
            zi = z[i]
            # a grouped point's W and Φ go straight into its row of the group's matrices, another's
            # into the buffers by grid point
            if grouped:
                wd, pd, off = w_mat, p_mat, t * R - k0
            else:
                wd, pd, off = wbuf, pbuf, 0
            # W and Φ at the window's grid points k0 … step − 1, into wbuf and pbuf (by grid point);
            # written out here, not called: a call with its arguments cost ~70 ns a point
            if kw:
                if recur:
                    for j0 in range(k0, step, reseed):
                        u0 = g[j0] - zi
                        W = a_w * math.exp(-(u0 * u0) * prm[7])
                        Rw = math.exp(-(2.0 * u0 * h + h * h) * prm[7])
                        for kg in range(j0, min(j0 + reseed, step)):
                            wd[kg + off] = W
                            W *= Rw
                            Rw *= b
                    # the end points may lie on the cutoff sphere (to rounding), where the kernel is 0
                    for kg in (k0, step - 1):
                        if kg >= k0 and (g[kg] - zi) ** 2 >= c2:
                            wd[kg + off] = 0.0
                else:
                    for kg in range(k0, step):
                        u = min(max(g[kg] - zi, -c), c)
                        r2 = u * u
                        wd[kg + off] = avg * profile_value(code, prm, r2) if r2 < c2 else 0.0
            if kp:
                # (g[k0] − zᵢ)/h = a + sh: sh > 0 where the grid starts above zᵢ − c (the window's
                # first points are missing, so its rows start at sh); a's nearest tabulated position
                # a_lo + f/F; δ the rest, in erf's units
                m = step - k0
                a = (g[k0] - zi) * inv_h if m > 0 else 0.0
                sh = int(max(a - a_lo, 0.0)) if n_pos >= 0 else 0
                if n_pos >= 0 and sh + m <= n_rows and m > 0:
                    a -= sh
                    f = int(min(max((a - a_lo) * n_pos + 0.5, 0.0), float(n_pos)))
                    d = (a - (a_lo + f / n_pos)) * delta
                    if n_terms == 7:  # the table's (compiled._PHI_TERMS): written out, a sum of short chains
                        d2 = d * d
                        d3 = d2 * d
                        for r in range(m):
                            j = sh + r
                            lo_ = ptab[f, 0, j] + ptab[f, 1, j] * d + ptab[f, 2, j] * d2
                            hi_ = (ptab[f, 3, j] + ptab[f, 4, j] * d + ptab[f, 5, j] * d2 + ptab[f, 6, j] * d3) * d3
                            pd[k0 + r + off] = (lo_ + hi_) * avg
                    else:
                        for t_ in range(1, n_terms):
                            powers[t_] = powers[t_ - 1] * d
                        for r in range(m):
                            pd[k0 + r + off] = 0.0
                        for t_ in range(n_terms - 1, -1, -1):  # the small terms first; r innermost
                            p_t = powers[t_]
                            for r in range(m):
                                pd[k0 + r + off] += ptab[f, t_, sh + r] * p_t
                        for r in range(m):
                            pd[k0 + r + off] *= avg
                else:
                    for kg in range(k0, step):
                        u = min(max(g[kg] - zi, -c), c)
                        if code == GAUSSIAN:  # spelt out: the call below is not inlined, and costs 2x
                            Phi = (erf_t(tab, u * prm[6]) + prm[5]) / (2.0 * prm[5])
                        else:
                            Phi = cumulative(code, prm, tab, u)
                        pd[kg + off] = Phi * avg
            if grouped:
                for r in range(step - k0, R):  # beyond the window: 0
                    if kw:
                        w_mat[t * R + r] = 0.0
                    if kp:
                        p_mat[t * R + r] = 0.0
                for q in range(kw):
                    w_grp[t, q] = w_cols[i, q]
                for q in range(kp):
                    p_grp[t, q] = phi_cols[i, q]
            else:
                for kg in range(k0, step):
                    W = wbuf[kg]
                    for q in range(kw):
                        res_w[kg, q] += W * w_cols[i, q]
                for kg in range(k0, step):
                    Phi = pbuf[kg]
                    for q in range(kp):
                        res_phi[kg, q] += Phi * phi_cols[i, q]
            for q in range(kp):
                hist[step, q] += phi_cols[i, q]
        if grouped and R > 0:
            if kw:
                part = np.dot(w_mat[:nb * R].reshape((nb, R)).T, w_grp[:nb])
                for r in range(R):
                    for q in range(kw):
                        res_w[k + r, q] += part[r, q]
            if kp:
                part = np.dot(p_mat[:nb * R].reshape((nb, R)).T, p_grp[:nb])
                for r in range(R):
                    for q in range(kp):
                        res_phi[k + r, q] += part[r, q]


from .compiled import FABRIC, MASS, MOMENTUM, STRESS  # noqa: E402 - the codes of the quantities computed here


@jit
def wrap(r, lo, lengths, periodic, out):
    # Box.wrap: lo + (x − lo) mod L along the periodic axes (Python's float mod, as np.mod: the sign
    # of L), the other axes copied; one pass over the rows instead of a copy and two per axis
    for i in range(r.shape[0]):
        for a in range(3):
            x = r[i, a]
            if periodic[a]:
                x = lo[a] + (x - lo[a]) % lengths[a]
            out[i, a] = x


@jit
def particle_columns(codes, m, v, out):
    # compiled.particle_columns: MASS m, MOMENTUM m v, MOMENTUM_FLUX m (v ⊗ v) (fields' declarations;
    # a symmetric tensor as its 6 entries a ≤ b)
    for i in range(m.size):
        mi = m[i]
        o = 0
        for t in range(codes.size):
            if codes[t] == MASS:
                out[i, o] = mi
                o += 1
            elif codes[t] == MOMENTUM:
                for a in range(3):
                    out[i, o + a] = mi * v[i, a]
                o += 3
            else:  # symmetric: the 6 products a ≤ b (v_b v_a is v_a v_b, bit for bit)
                for a in range(3):
                    for b in range(a, 3):
                        out[i, o] = mi * (v[i, a] * v[i, b])
                        o += 1


@jit
def contact_quantities(codes, force, vector, c, q):
    # the shipped flow-flow columns of contact c into q, their count: STRESS −f ⊗ r and FABRIC n ⊗ n
    # (as fields._outer_rows and ContactItems.normal; a symmetric tensor as its 6 entries a ≤ b)
    r0, r1, r2 = vector[c, 0], vector[c, 1], vector[c, 2]
    o = 0
    for t in range(codes.size):
        if codes[t] == STRESS:
            a0, a1, a2 = -force[c, 0], -force[c, 1], -force[c, 2]
            q[o], q[o + 1], q[o + 2] = a0 * r0, a0 * r1, a0 * r2
            q[o + 3], q[o + 4], q[o + 5] = a1 * r0, a1 * r1, a1 * r2
            q[o + 6], q[o + 7], q[o + 8] = a2 * r0, a2 * r1, a2 * r2
            o += 9
        else:
            norm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
            if not norm > 0:
                norm = 1.0
            n0, n1, n2 = r0 / norm, r1 / norm, r2 / norm
            q[o], q[o + 1], q[o + 2] = n0 * n0, n0 * n1, n0 * n2
            q[o + 3], q[o + 4], q[o + 5] = n1 * n1, n1 * n2, n2 * n2
            o += 6
    return o


@jit
def contact_columns(codes, force, vector, out):
    # compiled.contact_columns: contact_quantities of every contact, a row each
    for c in range(force.shape[0]):
        contact_quantities(codes, force, vector, c, out[c])


@jit
def gather_contacts(codes, flow, n_particles, ii, jj, force, vector, ax, tiny, out):
    # fields._gather_to_rows of the shipped flow-flow columns, each computed here from its contact:
    # STRESS −f ⊗ r and FABRIC n ⊗ n (as fields._outer_rows and ContactItems.normal), times
    # ±1/r_ax, added to the flow rows of the end point j (+) and then of the start i (−): the
    # additions of the sparse product, in its order.  A contact with |r_ax| ≤ tiny adds nothing
    # (the caller sums it by the general path); returns how many did so.
    local = np.full(n_particles, -1, np.int64)
    for t in range(flow.size):
        local[flow[t]] = t
    q = np.empty(out.shape[1])
    slow = 0
    m = ii.size
    for c in range(m):
        # the end points' rows in a shuffled particle list are far apart: ask for them ahead, the
        # flow rows two steps before their out rows (which need them)
        if c + 2 * lookahead < m:
            prefetch_row(local, jj[c + 2 * lookahead])
            prefetch_row(local, ii[c + 2 * lookahead])
        if c + lookahead < m:
            for end in (local[jj[c + lookahead]], local[ii[c + lookahead]]):
                if end >= 0:
                    prefetch_row(out, end)
        va = vector[c, ax]
        if not abs(va) > tiny:
            slow += 1
            continue
        inv = 1.0 / va
        o = contact_quantities(codes, force, vector, c, q)
        row = local[jj[c]]
        for e in range(o):
            out[row, e] += inv * q[e]
        row = local[ii[c]]
        neg = -inv
        for e in range(o):
            out[row, e] += neg * q[e]
    return slow


@jit
def minimum_image_row(d, lengths, periodic):
    # Box.minimum_image of one (3,) difference, in place (its operations)
    for e in range(3):
        if periodic[e]:
            d[e] -= lengths[e] * np.rint(d[e] / lengths[e])


@jit
def flow_boundary_rows(fb, n1, r, force, branch, point, radii, lengths, periodic, fb_force, fb_branch, fb_point,
                       fb_lever):
    # classify.classify_contacts' flow-boundary arrays from classify_pairs' rows fb (contact, flow row,
    # boundary row or −1), the first n1 listing the flow particle first (else force and given branch
    # flip); branch, point, radii: empty (0, 3) / (0,) when not given. Returns 0, −1 if a contact
    # point must come from radii that are not given, −2 if such a contact has zero length.
    has_branch, has_point, has_radii = branch.shape[0] > 0, point.shape[0] > 0, radii.size > 0
    for t in range(fb.shape[0]):
        c, i, k = fb[t, 0], fb[t, 1], fb[t, 2]
        for e in range(3):
            fb_force[t, e] = force[c, e] if t < n1 else -force[c, e]
            if has_branch:
                fb_branch[t, e] = branch[c, e] if t < n1 else -branch[c, e]
            else:
                fb_branch[t, e] = r[i, e] - r[k, e] if k >= 0 else 0.0
        minimum_image_row(fb_branch[t], lengths, periodic)
        unset = True
        if has_point:
            unset = math.isnan(point[c, 0]) and math.isnan(point[c, 1]) and math.isnan(point[c, 2])
        for e in range(3):
            fb_point[t, e] = 0.0 if unset else point[c, e]
            fb_lever[t, e] = r[i, e] - fb_point[t, e]
        minimum_image_row(fb_lever[t], lengths, periodic)
        if unset:
            if not has_radii:
                return -1
            b0, b1, b2 = fb_branch[t, 0], fb_branch[t, 1], fb_branch[t, 2]
            dist = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2)
            if dist == 0:
                return -2
            half = radii[i] - (radii[i] + radii[k] - dist) / 2.0
            for e in range(3):
                fb_lever[t, e] = half * (fb_branch[t, e] / dist)
                fb_point[t, e] = r[i, e] - fb_lever[t, e]
        if k < 0:
            for e in range(3):
                fb_branch[t, e] = fb_lever[t, e]
    return 0


@jit
def classify_pairs(table, id1, id2, wall_id, boundary, r, force, lengths, periodic, ff_i, ff_j, ff_force,
                   ff_branch, ff_c, fb1, fb2, counts):
    # classify.classify_contacts in one pass: the flow-flow arrays (the branch rᵢ − rⱼ in its minimum
    # image, Box.minimum_image's operations; ff_c the contacts' indices if it is not empty) and the
    # flow-boundary contacts as rows (contact, flow row, boundary row or −1 for a wall): fb1 those
    # listing the flow particle first, fb2 the boundary particle first, each in contact order.
    # counts: flow-flow, fb1, fb2, boundary-boundary, wall contacts.  Returns 0, or −1 at the first
    # id not in the table (the caller names it).
    top = table.size
    n_ff = n1 = n2 = n_bb = n_wall = 0
    want_c = ff_c.size > 0
    m = id1.size
    for c in range(m):
        # ids name rows anywhere in the table and the particle arrays: ask for them ahead, the table
        # two steps before the rows it gives
        if c + 2 * lookahead < m:
            for b in (id1[c + 2 * lookahead], id2[c + 2 * lookahead]):
                if b >= 0 and b < top:
                    prefetch_row(table, b)
        if c + lookahead < m:
            for b in (id1[c + lookahead], id2[c + lookahead]):
                if b >= 0 and b < top and table[b] >= 0:
                    prefetch_row(r, table[b])
                    prefetch_row(boundary, table[b])
        a = id1[c]
        if a < 0 or a >= top or table[a] < 0:
            return -1
        p = table[a]
        b = id2[c]
        wall = b == wall_id
        if wall:
            q = -1
        else:
            if b < 0 or b >= top or table[b] < 0:
                return -1
            q = table[b]
        if wall:
            n_wall += 1
        b1 = boundary[p]
        b2 = True if wall else boundary[q]
        if not b1 and not b2:
            if want_c:
                ff_c[n_ff] = c
            ff_i[n_ff] = p
            ff_j[n_ff] = q
            for e in range(3):
                ff_force[n_ff, e] = force[c, e]
                d = r[p, e] - r[q, e]
                if periodic[e] and abs(d) > 0.49 * lengths[e]:  # below, the image shift is 0 (x − L·0 = x)
                    d -= lengths[e] * np.rint(d / lengths[e])
                ff_branch[n_ff, e] = d
            n_ff += 1
        elif not b1:
            fb1[n1, 0], fb1[n1, 1], fb1[n1, 2] = c, p, q
            n1 += 1
        elif not wall and not b2:
            fb2[n2, 0], fb2[n2, 1], fb2[n2, 2] = c, q, p
            n2 += 1
        else:
            n_bb += 1
    counts[0], counts[1], counts[2], counts[3], counts[4] = n_ff, n1, n2, n_bb, n_wall
    return 0
