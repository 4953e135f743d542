"""Coarse-graining functions W (paper Eq. 3) and their exact line integrals.

Every kernel here is radial, W(r) = f(|r|) for |r| < c and 0 beyond the cutoff
c, and is normalised so that it integrates to exactly one over the D resolved
directions (D = 1, 2, 3).  The kernel knows nothing about grids or fields: it
provides

* ``value(r2, dim)``: W at squared distance ``r2`` [length^-dim];
* ``line_integral(d2, u_lo, u_hi, dim)``: the exact integral of W along a
  straight line at squared perpendicular distance ``d2`` from the kernel
  centre, between line coordinates ``u_lo <= u_hi`` measured from the foot of
  the perpendicular, both inside the cutoff ball (``d2 + u^2 <= c^2``)
  [length^(1-dim)].

The line integrals are the building blocks of ∫₀¹ W(r − rᵢ + s rᵢⱼ) ds in
Eqs. (17b), (20b) and of the semi-infinite ∫₀^∞ in Eq. (24); they are closed
forms (erf for the Gaussian, polynomials and asinh for Lucy), so the
truncation at c is treated exactly and nothing is left to quadrature.
"""
from __future__ import annotations

import math

import numpy as np

#: surface area of the unit sphere in 1, 2, 3 dimensions
_SPHERE = {1: 2.0, 2: 2.0 * math.pi, 3: 4.0 * math.pi}


def _check_dim(dim: int) -> None:
    if dim not in (1, 2, 3):
        raise ValueError(f"a kernel resolves 1, 2 or 3 directions, not {dim}")



def _gammainc_half(dim: int, x: float) -> float:
    """P(dim/2, x), the regularised lower incomplete gamma function: the share of a Gaussian's
    mass in ``dim`` directions inside its cutoff (x = c²/2w²).  dim 1, 2, 3 in closed form from
    the C library's erf and exp (to an ulp or two, as scipy's gammainc): scipy.special costs a
    process 0.1–0.5 s of imports, most of a run on small files; other dim by scipy."""
    if dim == 1:
        return math.erf(math.sqrt(x))
    if dim == 2:
        return -math.expm1(-x)
    if dim == 3 and x >= 2.0:
        return math.erf(math.sqrt(x)) - 2.0 * math.sqrt(x / math.pi) * math.exp(-x)
    if dim == 3:  # the series x^a e^-x / Γ(a+1) Σ xⁿ / (a+1)…(a+n): the difference above cancels
        a, term, total, n = 1.5, 1.0, 1.0, 0
        while term > 1e-17 * total:
            n += 1
            term *= x / (a + n)
            total += term
        return x**a * math.exp(-x) / math.gamma(a + 1.0) * total
    from scipy.special import gammainc

    return float(gammainc(dim / 2.0, x))


def erf(x):
    """erf elementwise (float64 array of x's shape) by the C library's (math.erf, within an ulp
    or so of scipy.special.erf, which would cost the imports :func:`_gammainc_half` avoids)."""
    x = np.asarray(x, np.float64)
    return np.fromiter(map(math.erf, x.ravel().tolist()), np.float64, x.size).reshape(x.shape)


def erfc(x):
    """erfc elementwise, as :func:`erf` (math.erfc: relative accuracy in the tail)."""
    x = np.asarray(x, np.float64)
    return np.fromiter(map(math.erfc, x.ravel().tolist()), np.float64, x.size).reshape(x.shape)

class Kernel:
    """Base class of radial kernels with support radius ``cutoff``."""

    name = "kernel"

    def __init__(self, cutoff: float):
        cutoff = float(cutoff)
        if not (cutoff > 0 and math.isfinite(cutoff)):
            raise ValueError(f"kernel cutoff must be a positive finite length, not {cutoff}")
        self.cutoff = cutoff

    # -- to be provided by subclasses -------------------------------------
    def _norm(self, dim: int) -> float:  # pragma: no cover - abstract
        raise NotImplementedError

    def _profile(self, r2):  # pragma: no cover - abstract
        """Unnormalised f(r) inside the cutoff, no truncation test."""
        raise NotImplementedError

    def _line(self, d2, u_lo, u_hi):  # pragma: no cover - abstract
        """Unnormalised ∫_{u_lo}^{u_hi} f(sqrt(d2 + u²)) du."""
        raise NotImplementedError

    # -- public interface --------------------------------------------------
    def value(self, r2, dim: int):
        """W at squared distance ``r2`` (array) for ``dim`` resolved directions."""
        _check_dim(dim)
        r2 = np.asarray(r2, dtype=np.float64)
        inside = r2 < self.cutoff**2
        return np.where(inside, self._norm(dim) * self._profile(np.where(inside, r2, 0.0)), 0.0)

    def profile(self, r2, dim: int):
        """W at ``r2`` without the cutoff test (caller guarantees r2 <= c²)."""
        return self._norm(dim) * self._profile(r2)

    def _slope(self, r2):  # pragma: no cover - abstract
        """Unnormalised df/d(r²) inside the cutoff."""
        raise NotImplementedError

    def slope(self, r2, dim: int):
        """dW/d(r²) at ``r2`` (0 at and beyond the cutoff), so that
        ∇W(x) = 2 x · slope(|x|², dim): the exact gradient of the kernel away
        from its cutoff sphere, where a truncated kernel jumps (the Gaussian by
        its value there, e^{-c²/2w²} of its peak; Lucy is smooth)."""
        _check_dim(dim)
        r2 = np.asarray(r2, dtype=np.float64)
        inside = r2 < self.cutoff**2
        return np.where(inside, self._norm(dim) * self._slope(np.where(inside, r2, 0.0)), 0.0)

    has_gradient = True

    def line_integral(self, d2, u_lo, u_hi, dim: int):
        """∫ W along a line inside the cutoff ball; see the module docstring."""
        _check_dim(dim)
        return self._norm(dim) * self._line(
            np.asarray(d2, np.float64), np.asarray(u_lo, np.float64), np.asarray(u_hi, np.float64)
        )

    def cumulative(self, u):
        """Φ(u) = ∫_{−c}^{u} W₁(u′) du′ of the 1D kernel, for −c ≤ u ≤ c."""
        return self.line_integral(0.0, -self.cutoff, u, 1)

    @property
    def scale(self) -> float:
        """A length on which the kernel varies (used for numerical thresholds)."""
        return self.cutoff / 3.0

    def describe(self) -> dict:
        return {"kernel": self.name, "cutoff": self.cutoff}

    def __repr__(self):
        args = ", ".join(f"{k}={v!r}" for k, v in self.describe().items() if k != "kernel")
        return f"{type(self).__name__}({args})"


class Gaussian(Kernel):
    """Gaussian of standard deviation ``width`` (the paper's choice, §3.1),
    truncated at ``cutoff`` (default 3·width) and renormalised:

        W(r) = exp(−r²/2w²) / [(2πw²)^{D/2} P(D/2, c²/2w²)]   for r < c,

    with P the regularised lower incomplete gamma function, so that ∫W dᴰr = 1
    exactly despite the truncation.
    """

    name = "gaussian"

    def __init__(self, width: float, cutoff: float | None = None):
        width = float(width)
        if not (width > 0 and math.isfinite(width)):
            raise ValueError(f"Gaussian width must be a positive finite length, not {width}")
        super().__init__(3.0 * width if cutoff is None else cutoff)
        self.width = width
        self._norms = {}

    def _norm(self, dim):
        if dim not in self._norms:
            w, c = self.width, self.cutoff
            mass = (2.0 * math.pi * w * w) ** (dim / 2.0) * _gammainc_half(dim, c * c / (2.0 * w * w))
            self._norms[dim] = 1.0 / mass
        return self._norms[dim]

    def _profile(self, r2):
        return np.exp(-r2 / (2.0 * self.width**2))

    def _slope(self, r2):
        return -np.exp(-r2 / (2.0 * self.width**2)) / (2.0 * self.width**2)

    def _line(self, d2, u_lo, u_hi):
        from scipy.special import erf, erfc

        s = math.sqrt(2.0) * self.width
        a, b = u_lo / s, u_hi / s
        # erf(b) - erf(a) without cancellation in the tails: where both
        # arguments lie on one side, erfc on that side (two special-function
        # calls per entry, each only where it is used)
        both_neg = b < 0
        tail = (a > 0) | both_neg
        p = np.where(both_neg, -b, a)[tail]
        q = np.where(both_neg, -a, b)[tail]
        diff = np.empty(np.shape(a))
        diff[tail] = erfc(p) - erfc(q)
        mid = ~tail
        diff[mid] = erf(b[mid]) - erf(a[mid])
        return np.exp(-d2 / (2.0 * self.width**2)) * (s * math.sqrt(math.pi) / 2.0) * diff

    def cumulative(self, u):
        # one erf per point: Φ is only ever used in sums, where an absolute
        # error of 1e-16 is what matters, so the tail cancellation is harmless
        from scipy.special import erf

        s = math.sqrt(2.0) * self.width
        e = math.erf(self.cutoff / s)
        return (erf(np.asarray(u, np.float64) / s) + e) / (2.0 * e)

    @property
    def scale(self):
        return self.width

    def describe(self):
        return {"kernel": self.name, "width": self.width, "cutoff": self.cutoff}


class Lucy(Kernel):
    """Lucy's compact polynomial, f(q) = (1 + 3q)(1 − q)³ with q = r/c, zero
    for r ≥ c; twice continuously differentiable at the cutoff.

    Its support radius is ``cutoff`` (``width`` is accepted for symmetry with
    the Gaussian: the default cutoff is 3·width, which gives a 1D standard
    deviation of 0.93·width).
    """

    name = "lucy"
    # f(q) = 1 - 6 q^2 + 8 q^3 - 3 q^4
    _coef = {0: 1.0, 2: -6.0, 3: 8.0, 4: -3.0}

    def __init__(self, width: float | None = None, cutoff: float | None = None):
        if cutoff is None:
            if width is None:
                raise ValueError("Lucy needs a width or a cutoff")
            cutoff = 3.0 * float(width)
        super().__init__(cutoff)
        self.width = width

    def _norm(self, dim):
        c = self.cutoff
        mass = _SPHERE[dim] * c**dim * sum(a / (dim + k) for k, a in self._coef.items())
        return 1.0 / mass

    def _profile(self, r2):
        q2 = r2 / self.cutoff**2
        q = np.sqrt(q2)
        return 1.0 - 6.0 * q2 + 8.0 * q2 * q - 3.0 * q2 * q2

    def _slope(self, r2):
        # f = 1 − 6q² + 8q³ − 3q⁴, df/d(q²) = −6 + 12q − 6q² = −6(1 − q)²
        q = np.sqrt(r2) / self.cutoff
        return -6.0 * (1.0 - q) ** 2 / self.cutoff**2

    def _antiderivative(self, d2, u):
        """∫₀^u f(sqrt(d2 + v²)) dv (closed form, odd in u)."""
        c = self.cutoff
        r2 = d2 + u * u
        r = np.sqrt(r2)
        d = np.sqrt(d2)
        safe = np.where(d > 0, d, 1.0)
        asinh_term = np.where(d > 0, d2 * d2 * np.arcsinh(u / safe), 0.0)
        # ∫ (v² + d²)^{3/2} dv
        g3 = 0.25 * u * r2 * r + 0.375 * d2 * u * r + 0.375 * asinh_term
        g2 = d2 * u + u**3 / 3.0
        g4 = d2 * d2 * u + 2.0 * d2 * u**3 / 3.0 + u**5 / 5.0
        return u - 6.0 * g2 / c**2 + 8.0 * g3 / c**3 - 3.0 * g4 / c**4

    def _line(self, d2, u_lo, u_hi):
        return self._antiderivative(d2, u_hi) - self._antiderivative(d2, u_lo)

    def describe(self):
        return {"kernel": self.name, "cutoff": self.cutoff}


class Heaviside(Kernel):
    """Uniform weight inside a ball of radius ``cutoff`` (default 3·width)."""

    name = "heaviside"

    def __init__(self, width: float | None = None, cutoff: float | None = None):
        if cutoff is None:
            if width is None:
                raise ValueError("Heaviside needs a width or a cutoff")
            cutoff = 3.0 * float(width)
        super().__init__(cutoff)
        self.width = width

    def _norm(self, dim):
        c = self.cutoff
        return 1.0 / (_SPHERE[dim] * c**dim / dim)

    def _profile(self, r2):
        return np.ones_like(r2)

    def _slope(self, r2):
        return np.zeros_like(r2)

    #: its gradient is a delta on the cutoff sphere and zero elsewhere: no gradient fields
    has_gradient = False

    def _line(self, d2, u_lo, u_hi):
        return u_hi - u_lo

    def describe(self):
        return {"kernel": self.name, "cutoff": self.cutoff}


KERNELS = {"gaussian": Gaussian, "lucy": Lucy, "heaviside": Heaviside}


def make_kernel(name: str, width: float, cutoff: float | None = None) -> Kernel:
    """Build a kernel by name (``gaussian``, ``lucy``, ``heaviside``)."""
    try:
        cls = KERNELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown kernel {name!r}; choose one of {', '.join(KERNELS)}") from None
    return cls(width=width, cutoff=cutoff)
