"""Kernels: normalisation and exact line integrals, checked by quadrature."""
import math

import numpy as np
import pytest
from scipy.integrate import quad

import cgpost as cg

KERNELS = [
    cg.Gaussian(width=0.25),  # default cutoff 3w
    cg.Gaussian(width=0.25, cutoff=0.4),  # hard truncation well inside the bell
    cg.Lucy(cutoff=0.75),
    cg.Heaviside(cutoff=0.75),
]
SPHERE = {1: 2.0, 2: 2 * math.pi, 3: 4 * math.pi}


@pytest.mark.parametrize("kernel", KERNELS, ids=repr)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_kernel_integrates_to_one(kernel, dim):
    # ∫W dᴰr = S_D ∫₀^c r^{D−1} W(r) dr by adaptive quadrature up to the cutoff
    # (where W jumps for the truncated Gaussian), independent of the closed-form
    # normalisation in the kernel. quad reaches ~1e-14 here; 1e-12 leaves room.
    total = SPHERE[dim] * quad(lambda r: r ** (dim - 1) * kernel.value(r * r, dim), 0, kernel.cutoff,
                               epsabs=0, epsrel=1e-13)[0]
    assert total == pytest.approx(1.0, abs=1e-12)
    assert kernel.value(kernel.cutoff**2 * 1.0000001, dim) == 0.0


@pytest.mark.parametrize("kernel", KERNELS, ids=repr)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_line_integral_is_exact(kernel, dim):
    # closed-form ∫ W(sqrt(d² + u²)) du against adaptive quadrature, including a
    # line through the centre (d = 0, where Lucy's |u|³ term has a kink) and
    # intervals ending at the chord ends. Quadrature reaches ~1e-13 relative.
    rng = np.random.default_rng(3)
    c = kernel.cutoff
    for d in [0.0, 1e-9 * c, 0.3 * c, 0.99 * c] + list(rng.uniform(0, c, 5)):
        h = math.sqrt(c * c - d * d)
        for lo, hi in [(-h, h), (-h, 0.1 * h), (0.2 * h, 0.7 * h), (-0.9 * h, -0.5 * h)]:
            exact = quad(lambda u: kernel.value(d * d + u * u, dim), lo, hi, points=[0.0] if lo < 0 < hi else None,
                         epsabs=1e-15, epsrel=1e-13)[0]
            got = kernel.line_integral(d * d, lo, hi, dim)
            scale = kernel.value(0.0, dim) * c
            assert got == pytest.approx(exact, rel=1e-11, abs=1e-13 * scale)


def test_gaussian_defaults_and_errors():
    k = cg.Gaussian(width=0.5)
    assert k.cutoff == 1.5
    with pytest.raises(ValueError):
        cg.Gaussian(width=0)
    with pytest.raises(ValueError):
        cg.Gaussian(width=1, cutoff=-1)
    with pytest.raises(ValueError):
        cg.make_kernel("cubic", 1.0)
    assert isinstance(cg.make_kernel("Lucy", 0.25), cg.Lucy)
    assert cg.make_kernel("lucy", 0.25).cutoff == 0.75


def test_gaussian_line_integral_tails_keep_precision():
    # both ends in the same tail: erf(b) − erf(a) would cancel; erfc does not.
    k = cg.Gaussian(width=1.0, cutoff=8.0)
    got = k.line_integral(0.0, 6.0, 6.5, 1)
    exact = quad(lambda u: k.value(u * u, 1), 6.0, 6.5, epsabs=0, epsrel=1e-13)[0]
    assert got == pytest.approx(exact, rel=1e-12)


@pytest.mark.parametrize("kernel", KERNELS, ids=repr)
def test_cumulative_1d_kernel(kernel):
    # Φ(u) = ∫_{-c}^{u} W₁ by quadrature; Φ(c) = 1 exactly (to 1e-14)
    c = kernel.cutoff
    for u in np.linspace(-c, c, 9):
        exact = quad(lambda t: kernel.value(t * t, 1), -c, u, epsabs=1e-15, epsrel=1e-13)[0]
        assert kernel.cumulative(u) == pytest.approx(exact, abs=1e-13)
    assert kernel.cumulative(c) == pytest.approx(1.0, abs=1e-14)
