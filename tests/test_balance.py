"""The paper's identities on random systems: conservation, Eq. (22), the
pointwise momentum balance (16)/(25), Eq. (27)."""
import math

import numpy as np
import pytest
from scipy.special import erf

import cgpost as cg
from systems import random_system, virial_sums

# A Gaussian cut at 8 widths jumps by e^-32 ≈ 1e-14 of its peak at the cutoff,
# so it is smooth to rounding, and the trapezoid rule on a grid of spacing
# h <= w/1.5 integrates it (and its line integrals) with an error of order
# exp(-2π²w²/h²) < 1e-19: spatial integrals below are exact to rounding.
SMOOTH = cg.Gaussian(width=0.3, cutoff=8 * 0.3)


def periodic_axis(L, h):
    n = int(math.ceil(L / h))
    return np.arange(n) * (L / n), L / n


def integrate_(field, steps, n_resolved, averaged_volume=1.0):
    """∫ field dV: trapezoid sum over the resolved axes (zero at the ends or
    periodic), times the lengths of the averaged axes."""
    return field.sum(axis=tuple(range(n_resolved))) * np.prod(steps) * averaged_volume


def grid_for(snap, axes, h=0.2):
    coords, steps = [], []
    for a in axes:
        L = snap.box.lengths[a]
        if snap.box.periodic[a]:
            c, s = periodic_axis(L, h)
        else:  # wide enough that nothing reaches the ends
            n = int(math.ceil((L + 8.0) / h))
            c = np.linspace(-4.0, L + 4.0, n + 1)
            s = c[1] - c[0]
        coords.append(c)
        steps.append(s)
    return cg.Grid(tuple(axes), tuple(coords)), steps


@pytest.mark.parametrize("axes", [(2,), (0, 2), (0, 1, 2)], ids=["z", "xz", "xyz"])
def test_mass_momentum_and_virial_integrals(axes):
    """∫ρ = Σm, ∫p = Σmv over flow particles; Eq. (22) for σᵇ, σʷ and t."""
    snap, g = random_system(seed=1, n_flow=25, n_base=10, lengths=(4.0, 3.5, 8.0))
    grid, steps = grid_for(snap, axes, h=0.3 / 1.5)
    f = cg.CoarseGrainer(grid, SMOOTH, gravity=g).compute(snap)
    flow = ~snap.boundary
    D = len(axes)
    avg = np.prod([snap.box.lengths[a] for a in range(3) if a not in axes])

    def integrate(field, steps, D):
        return integrate_(field, steps, D, avg)
    tol = dict(rel=1e-11, abs=1e-11)  # rounding on sums of ~1e5 terms
    assert integrate(f.density, steps, D) == pytest.approx(snap.masses[flow].sum(), **tol)
    assert integrate(f.momentum, steps, D) == pytest.approx(
        (snap.masses[flow, None] * snap.velocities[flow]).sum(0), **tol)
    sb, sw, t, cc = virial_sums(snap)
    assert len(cc.fb_i) > 5 and len(cc.ff_i) > 5 and cc.n_boundary_boundary > 0
    assert integrate(f.stress_contact, steps, D) == pytest.approx(sb, **tol)
    assert integrate(f.stress_boundary, steps, D) == pytest.approx(sw, **tol)
    assert integrate(f.ifd, steps, D) == pytest.approx(t, **tol)
    assert integrate(f.body_force_density, steps, D) == pytest.approx(snap.masses[flow].sum() * g, **tol)


@pytest.mark.parametrize("kernel", [cg.Gaussian(width=0.25), cg.Lucy(cutoff=0.75), cg.Heaviside(cutoff=0.6)],
                         ids=repr)
@pytest.mark.parametrize("dim", [1, 2, 3])
def test_each_kernel_conserves_mass_in_1d_2d_3d(kernel, dim):
    """∫ρ dV = m for one particle near a periodic corner, in 1, 2, 3 resolved
    directions: the engine's density, evaluated at single grid points along
    a ray from the particle that crosses the periodic edges (so the weight
    comes from images), integrated radially by adaptive quadrature up to the
    cutoff (where the truncated kernels jump): S_D ∫₀^c r^{D−1} ρ(r) dr times
    the averaged lengths.  Quadrature is good to ~1e-12; tolerance 1e-10."""
    from scipy.integrate import quad
    L = np.array([2.0, 2.2, 2.4])
    box = cg.Box([0, 0, 0], L, [True, True, True])
    x = np.array([0.13, 2.1, 1.9])
    snap = cg.Snapshot(box, ids=[1], positions=[x], masses=[3.0])
    axes = tuple(range(dim))
    e = np.array([-0.6, 0.48, 0.64])[:dim]
    e /= np.linalg.norm(e)

    def rho(r):
        pt = x[:dim] + r * e
        grid = cg.Grid(axes, tuple(np.array([p]) for p in pt))
        return cg.CoarseGrainer(grid, kernel, fields=["density"]).compute(snap).density.item()

    sphere = {1: 2.0, 2: 2 * math.pi, 3: 4 * math.pi}[dim]
    radial = quad(lambda r: r ** (dim - 1) * rho(r), 0, kernel.cutoff, epsabs=0, epsrel=1e-12, limit=200)[0]
    avg = np.prod([L[a] for a in range(3) if a not in axes])
    assert sphere * radial * avg == pytest.approx(3.0, rel=1e-10)


def _fd_divergence(cg_factory, snap, grid, eps, name):
    """Σ_β ∂β F[..., α, β] by central differences of ``name`` on shifted grids."""
    div = 0.0
    for j, a in enumerate(grid.axes):
        plus = list(grid.coords)
        minus = list(grid.coords)
        plus[j] = grid.coords[j] + eps
        minus[j] = grid.coords[j] - eps
        fp = cg_factory(cg.Grid(grid.axes, tuple(plus))).compute(snap)[name]
        fm = cg_factory(cg.Grid(grid.axes, tuple(minus))).compute(snap)[name]
        div = div + (fp[..., :, a] - fm[..., :, a]) / (2 * eps)
    return div


CASES = [
    ("depth-profile", cg.Lucy(cutoff=0.9), 1e-5),
    ("depth-profile", cg.Gaussian(width=0.3), 1e-7),
    ("depth-profile", cg.Gaussian(width=0.3, cutoff=2.4), 1e-5),
    ("xyz", cg.Lucy(cutoff=0.9), 1e-5),
    ("xyz", cg.Gaussian(width=0.3, cutoff=2.4), 1e-5),
]


@pytest.mark.parametrize("layout,kernel,eps", CASES, ids=[f"{c[0]}-{c[1]!r}" for c in CASES])
def test_pointwise_momentum_balance(layout, kernel, eps):
    """∂β(σᵇ + σʷ)αβ + tα = Σᵢ(fᵢ − bᵢ)αWᵢ  and  ∂β(σᵇ + σʷ′)αβ = Σᵢ(fᵢ − bᵢ)αWᵢ
    (Eqs. 16, 20, 21, 24 with no motion term), at every grid point, on a
    random system with periodic x and y.

    Central differences with step eps: truncation error ~eps²·|∂³σ| and
    rounding ~1e-16·|σ|/eps stay below 1e-6 of the largest force density.
    The Gaussian cut at 3w jumps by e^-4.5 at its cutoff, so a line integral's
    derivative across a line that grazes the cutoff sphere is infinite (the
    chord grows as sqrt(c² − d²)); the identity still holds exactly (it only
    involves the derivative along the line), but finite differences of the
    separate partial derivatives are ill-conditioned there.  In a depth
    profile every line is along z and that cannot happen, so the 3w Gaussian
    is tested there (eps = 1e-7: the stencil must not straddle the cutoff);
    in 3D the C² Lucy kernel and a Gaussian cut at 8w stand in.
    """
    axes = (2,) if layout == "depth-profile" else (0, 1, 2)
    snap, g = random_system(seed=4, n_flow=30, n_base=12, lengths=(4.0, 3.5, 8.0), give_points=True)
    if len(axes) == 1:
        grid = cg.Grid.linspace(z=(-0.3, 8.1, 61))
    else:
        grid = cg.Grid.linspace(x=(0.05, 3.95, 9), y=(0.1, 3.4, 8), z=(0.3, 7.7, 13))

    def make(grd):
        return cg.CoarseGrainer(grd, kernel, gravity=g,
                                fields=["stress_contact", "stress_boundary", "stress_boundary_extended", "ifd",
                                        "force_density", "body_force_density"])

    base = make(grid).compute(snap)
    rhs = base.force_density - base.body_force_density
    scale = np.abs(rhs).max()
    assert scale > 0
    div_sw = _fd_divergence(make, snap, grid, eps, "stress_contact") + \
        _fd_divergence(make, snap, grid, eps, "stress_boundary")
    assert np.abs(div_sw + base.ifd - rhs).max() < 1e-6 * scale
    div_ext = _fd_divergence(make, snap, grid, eps, "stress_contact") + \
        _fd_divergence(make, snap, grid, eps, "stress_boundary_extended")
    assert np.abs(div_ext - rhs).max() < 1e-6 * scale
    # the IFD is not small here: the identity is not passing trivially
    assert np.abs(base.ifd).max() > 0.1 * scale


def _cdf(u, w, c):
    """∫_{-∞}^{u} of the 1D Gaussian of width w truncated at c, normalised."""
    u = np.clip(u, -c, c)
    e = erf(c / (math.sqrt(2) * w))
    return (erf(u / (math.sqrt(2) * w)) + e) / (2 * e)


def test_eq27_extended_stress_from_ifd():
    """Eq. (27) in a depth profile: σ′αz = σαz − ∫_z^∞ tα dz.

    The right side uses the closed-form CDF of the truncated Gaussian written
    here; both sides are closed forms, so they agree to rounding (1e-12 of
    the largest boundary stress)."""
    snap, g = random_system(seed=7, n_flow=30, n_base=12, lengths=(4.0, 3.5, 8.0))
    w = 0.25
    kernel = cg.Gaussian(width=w)
    grid = cg.Grid.linspace(z=(-1.0, 9.0, 201))
    f = cg.CoarseGrainer(grid, kernel, gravity=g).compute(snap)
    _, _, _, cc = virial_sums(snap)
    z = grid.coords[0]
    area = snap.box.lengths[0] * snap.box.lengths[1]
    tail = (1 - _cdf(z[:, None] - cc.fb_point[None, :, 2], w, kernel.cutoff)) @ cc.fb_force / area
    lhs = f.stress_extended[:, :, 2]
    rhs = f.stress[:, :, 2] - tail
    scale = np.abs(f.stress_boundary_extended).max()
    assert scale > 0
    np.testing.assert_allclose(lhs, rhs, rtol=0, atol=1e-12 * scale)


@pytest.mark.parametrize("method", ["auto", "general"])
def test_overhanging_base_and_ray_direction(method):
    """Boundary particles reaching up into the flow (base_top = 4): some flow
    particles sit below a boundary particle's centre, so their Eq. (24) line
    runs up through the flow and σ′ keeps a constant above it (paper §2.5).
    With lines sent into the base (ray_direction = −z), Eq. (27) holds exactly
    again (closed forms on both sides: 1e-12 of the largest value), and the
    literal Eq. (24) stress differs from it by the forces of the upward lines."""
    snap, g = random_system(seed=8, n_flow=30, n_base=14, lengths=(4.0, 3.5, 8.0), base_top=4.0)
    w = 0.25
    kernel = cg.Gaussian(width=w)
    grid = cg.Grid.linspace(z=(-1.0, 9.0, 201))
    _, _, _, cc = virial_sums(snap)
    up = cc.fb_branch[:, 2] < 0
    assert up.sum() >= 2  # the configuration really has overhangs
    z = grid.coords[0]
    area = snap.box.lengths[0] * snap.box.lengths[1]
    tail = (1 - _cdf(z[:, None] - cc.fb_point[None, :, 2], w, kernel.cutoff)) @ cc.fb_force / area
    down = cg.CoarseGrainer(grid, kernel, gravity=g, method=method, ray_direction=(0, 0, -1)).compute(snap)
    literal = cg.CoarseGrainer(grid, kernel, gravity=g, method=method).compute(snap)
    scale = np.abs(down.stress_boundary_extended).max()
    np.testing.assert_allclose(down.stress_extended[:, :, 2], down.stress[:, :, 2] - tail, rtol=0, atol=1e-12 * scale)
    # literal Eq. (24): above everything σ′αz = Σ_up f_α (the upward lines' constant), not 0
    top = literal.stress_extended[-1, :, 2]
    np.testing.assert_allclose(top, cc.fb_force[up].sum(0) / area, rtol=1e-12, atol=1e-12 * scale)
