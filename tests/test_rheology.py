"""The fields granular rheology needs (issue 9): volume fraction, fabric,
temperature, pressure, friction coefficient — integrals exact to rounding,
the rest by their definitions, computed here independently of the registry."""
import numpy as np
import pytest

import cgpost as cg
from systems import random_system
from test_balance import SMOOTH, grid_for, integrate_

RHEOLOGY = ["density", "velocity", "stress_kinetic", "stress", "volume_fraction", "fabric", "temperature",
            "pressure", "friction_coefficient"]


@pytest.mark.parametrize("axes", [(2,), (0, 2), (0, 1, 2)], ids=["z", "xz", "xyz"])
def test_volume_fraction_and_fabric_integrals(axes):
    """∫φ dV = Σ Vᵢ (sphere volumes of the flow particles) and ∫F dV = Σ n⊗n
    over flow–flow contacts (n along rᵢⱼ) and flow–boundary contacts (n along
    aᵢₖ): exact to rounding (smooth kernel, spectral trapezoid rule), as for
    ∫ρ in test_balance.py."""
    snap, g = random_system(seed=3, n_flow=25, n_base=10, lengths=(4.0, 3.5, 8.0))
    grid, steps = grid_for(snap, axes, h=0.3 / 1.5)
    f = cg.CoarseGrainer(grid, SMOOTH, fields=RHEOLOGY, gravity=g).compute(snap)
    avg = np.prod([snap.box.lengths[a] for a in range(3) if a not in axes])
    flow = ~snap.boundary
    volumes = 4 / 3 * np.pi * snap.radii[flow] ** 3
    assert integrate_(f.volume_fraction, steps, len(axes), avg) == pytest.approx(volumes.sum(), rel=1e-11)
    cc = cg.classify_contacts(snap, positions=snap.box.wrap(snap.positions))
    n_ff = cc.ff_branch / np.linalg.norm(cc.ff_branch, axis=1)[:, None]
    n_fb = cc.fb_lever / np.linalg.norm(cc.fb_lever, axis=1)[:, None]
    expected = np.einsum("ka,kb->ab", n_ff, n_ff) + np.einsum("ka,kb->ab", n_fb, n_fb)
    assert np.trace(expected) == pytest.approx(len(cc.ff_i) + len(cc.fb_i))  # unit normals
    np.testing.assert_allclose(integrate_(f.fabric, steps, len(axes), avg), expected, rtol=0, atol=1e-11 * expected.max())


def test_volume_fraction_in_2d_uses_disc_areas():
    snap, g = random_system(seed=4, n_flow=20, n_base=8, lengths=(5.0, 8.0, 1.0), periodic=(True, False, True),
                            dimension=2, gravity=(0, -1, 0))
    grid, steps = grid_for(snap, (1,), h=0.2)
    f = cg.CoarseGrainer(grid, SMOOTH, fields=["volume_fraction"]).compute(snap)
    areas = np.pi * snap.radii[~snap.boundary] ** 2
    assert integrate_(f.volume_fraction, steps, 1, snap.box.lengths[0]) == pytest.approx(areas.sum(), rel=1e-11)


@pytest.mark.parametrize("dimension", [2, 3])
def test_temperature_pressure_and_friction_by_their_definitions(dimension):
    """T = −tr σᵏ/(dρ), p = −tr σ/d, μ = √(½ τ:τ)/p with τ = σ − (tr σ/d) I_d,
    each 0 where undefined (ρ = 0; p ≤ 0), from the fields σᵏ, σ and ρ the
    same run returns: 1e-13 relative (a few operations on the same numbers)."""
    if dimension == 3:
        snap, g = random_system(seed=6, n_flow=40, n_base=12)
        grid = cg.Grid.linspace(x=(0, 6, 13), z=(-1, 9, 41))
    else:
        snap, g = random_system(seed=6, n_flow=30, n_base=10, lengths=(6.0, 8.0, 1.0),
                                periodic=(True, False, True), dimension=2, gravity=(0, -1, 0))
        grid = cg.Grid.linspace(y=(-1, 9, 81))
    f = cg.CoarseGrainer(grid, cg.Lucy(cutoff=1.2), fields=RHEOLOGY, gravity=g).compute(snap)
    d = dimension
    rho, sk, s = f.density, f.stress_kinetic, f.stress
    T = np.where(rho > 0, -np.trace(sk, axis1=-2, axis2=-1) / (d * np.where(rho > 0, rho, 1)), 0)
    p = -np.trace(s, axis1=-2, axis2=-1) / d
    eye = np.diag([1.0] * d + [0.0] * (3 - d))
    tau = s - (np.trace(s, axis1=-2, axis2=-1) / d)[..., None, None] * eye
    resolved = p > 1e-12 * np.abs(s).max()  # p > 0 beyond the sums' rounding (fields.PRESSURE_RESOLVED)
    mu = np.where(resolved, np.sqrt(0.5 * np.sum(tau * tau, axis=(-2, -1))) / np.where(resolved, p, 1), 0)
    np.testing.assert_allclose(f.temperature, T, rtol=1e-13, atol=0)
    np.testing.assert_allclose(f.pressure, p, rtol=1e-13, atol=1e-15 * np.abs(p).max())
    np.testing.assert_allclose(f.friction_coefficient, mu, rtol=1e-12, atol=0)
    assert (rho == 0).any() and (f.temperature[rho == 0] == 0).all()  # outside the material: 0, not NaN
    assert (p > 0).any() and np.isfinite(f.friction_coefficient).all()
    # −tr σᵏ = Σ m |v′|² W ≥ 0; computed as Σ m v·v W − ρ V·V, it can round below zero by a few ulps
    assert (f.temperature >= -1e-12 * f.temperature.max()).all()


def test_temperature_of_a_uniform_gas_is_its_velocity_variance():
    """N particles with velocities drawn with variance s² per component, all at
    one point of a fully averaged box: T = mean of |v − V|²/3 over particles
    weighted by mass — here equal masses: the sample variance (ddof 0)."""
    rng = np.random.default_rng(2)
    n = 500
    box = cg.Box([0, 0, 0], [10, 10, 10], [True, True, False])
    v = rng.normal(0.3, 1.7, (n, 3))
    snap = cg.Snapshot(box, ids=np.arange(1, n + 1), positions=np.tile([5.0, 5.0, 5.0], (n, 1)),
                       masses=np.ones(n), velocities=v)
    f = cg.CoarseGrainer(cg.Grid.linspace(z=(5, 5, 1)), cg.Lucy(cutoff=1.0), fields=["temperature"]).compute(snap)
    assert f.temperature[0] == pytest.approx(((v - v.mean(0)) ** 2).sum(1).mean() / 3, rel=1e-12)


def test_fields_need_what_they_need():
    snap, g = random_system(seed=1)
    snap.radii = None
    with pytest.raises(ValueError, match="volume_fraction needs the particle radii"):
        cg.CoarseGrainer(cg.Grid.linspace(z=(0, 8, 9)), SMOOTH, fields=["volume_fraction"]).compute(snap)


def test_velocity_gradient_is_the_derivative_of_the_velocity():
    """The analytic ∇V = (∇p − V⊗∇ρ)/ρ against central differences of V on a
    fine grid, where ρ > 1 % of its maximum (V = p/ρ is ill-conditioned at
    the edge of the support).  Central differences err by h²/6 |V‴|: the
    difference must fall as h² (ratio 4 ± 0.5 when h halves) and be below
    1e-3 of |∇V| at the finer grid; an error in the analytic gradient would
    show as a floor that does not fall.  Lucy kernel (smooth at its cutoff:
    a truncated Gaussian jumps there, and a difference across the jump is
    not a derivative).  Depth profile (z) and periodic x."""
    snap, g = random_system(seed=6, n_flow=60, n_base=12)
    K = cg.Lucy(cutoff=1.5)

    def fd_error(grid, axis, periodic):
        f = cg.CoarseGrainer(grid, K, fields=["density", "velocity", "velocity_gradient"]).compute(snap)
        V, h = f.velocity, grid.coords[0][1] - grid.coords[0][0]
        if periodic:
            fd, an, ok = (np.roll(V, -1, 0) - np.roll(V, 1, 0)) / (2 * h), f.velocity_gradient[..., axis], slice(None)
        else:
            fd, an = (V[2:] - V[:-2]) / (2 * h), f.velocity_gradient[1:-1, :, axis]
            ok = f.density[1:-1] > 1e-2 * f.density.max()
        others = [a for a in range(3) if a != axis]
        assert np.all(f.velocity_gradient[..., others] == 0)  # averaged directions
        return np.abs(fd - an)[ok].max(), np.abs(an[ok]).max()

    for axis, make, periodic in ((2, lambda n: cg.Grid.linspace(z=(-1, 9, n)), False),
                                 (0, lambda n: cg.Grid.linspace(x=(0, 6 * (1 - 1 / (n - 1)), n - 1)), True)):
        coarse_err, scale = fd_error(make(1001), axis, periodic)
        fine_err, _ = fd_error(make(2001), axis, periodic)
        assert 3.5 < coarse_err / fine_err < 4.5, (coarse_err, fine_err)
        assert fine_err < 1e-3 * scale


def test_velocity_gradient_on_a_map():
    """xz map: the analytic ∂V/∂z equals central differences to second order
    (one refinement, error ratio 3–5: on a map the asymptotic 4 is reached
    more slowly — 3.7 and 3.6 at 201/401/801 points — and points are kept
    where ρ > 5 % of its maximum)."""
    snap, g = random_system(seed=7, n_flow=40, n_base=10, lengths=(4.0, 3.5, 8.0))
    K = cg.Lucy(cutoff=1.5)
    errs = []
    for n in (201, 401):
        grid = cg.Grid.linspace(x=(0, 4 * (1 - 1 / n), n), z=(1, 7, n))
        f = cg.CoarseGrainer(grid, K, fields=["density", "velocity", "velocity_gradient"]).compute(snap)
        h = grid.coords[1][1] - grid.coords[1][0]
        fd = (f.velocity[:, 2:] - f.velocity[:, :-2]) / (2 * h)
        ok = f.density[:, 1:-1] > 5e-2 * f.density.max()
        errs.append(np.abs(fd - f.velocity_gradient[:, 1:-1, :, 2])[ok].max())
    assert 3.0 < errs[0] / errs[1] < 5.0, errs


def test_strain_rate_shear_rate_and_inertial_number_by_their_definitions():
    snap, g = random_system(seed=8, n_flow=50, n_base=12)
    grid = cg.Grid.linspace(z=(-1, 9, 201))
    f = cg.CoarseGrainer(grid, cg.Lucy(cutoff=1.5), fields=list(cg.fields.FIELD_SETS["rheology"]),
                         gravity=g).compute(snap)
    L = f.velocity_gradient
    D = 0.5 * (L + np.swapaxes(L, -1, -2))
    np.testing.assert_allclose(f.strain_rate, D, rtol=1e-14, atol=0)
    Dd = D - (np.trace(D, axis1=-2, axis2=-1) / 3)[..., None, None] * np.eye(3)
    np.testing.assert_allclose(f.shear_rate, np.sqrt(2 * np.sum(Dd * Dd, axis=(-2, -1))), rtol=1e-13, atol=0)
    # I = γ̇ d̄ / √(p/ρₚ): d̄ = Σ m d W / ρ — every flow particle here has d = 1, so d̄ = 1 where ρ > 0
    rho, phi, p = f.density, f.volume_fraction, f.pressure
    ok = (rho > 0) & (phi > 0) & (p > 0)
    expected = np.where(ok, f.shear_rate * 1.0 / np.sqrt(np.where(ok, p, 1) / np.where(ok, rho / np.where(ok, phi, 1), 1)), 0)
    assert ok.any() and (~ok).any()
    np.testing.assert_allclose(f.inertial_number, expected, rtol=1e-12, atol=0)


def test_gradient_fields_refuse_the_heaviside_kernel():
    snap, g = random_system(seed=1)
    with pytest.raises(ValueError, match="velocity_gradient need the kernel's gradient"):
        cg.CoarseGrainer(cg.Grid.linspace(z=(0, 8, 9)), cg.Heaviside(cutoff=1.0), fields=["velocity_gradient"])


def test_no_resolved_direction_gives_the_virial():
    """Grid.none() (MercuryCG's "O"): one value per field, the box average —
    ρ = Σm/V, σᵇ = −(1/V) Σ fᵢⱼ⊗rᵢⱼ, σʷ = −(1/V) Σ fᵢₖ⊗aᵢₖ, t = (1/V) Σ fᵢₖ, F = (1/V) Σ n⊗n
    exactly (rounding); the extended stress, infinite there (§2.5), is not in
    the default set, and asking for it is the usual SingularStressError."""
    from systems import virial_sums

    snap, g = random_system(seed=1, n_flow=25, n_base=10, lengths=(4.0, 3.5, 8.0))
    V = 4.0 * 3.5 * 8.0
    coarse = cg.CoarseGrainer(cg.Grid.none(), cg.Gaussian(0.3), gravity=g)
    assert "stress_extended" not in coarse.fields and "stress" in coarse.fields
    f = coarse.compute(snap)
    sb, sw, t, cc = virial_sums(snap)
    flow = ~snap.boundary
    assert f.density.shape == () and f.stress.shape == (3, 3)
    assert f.density == pytest.approx(snap.masses[flow].sum() / V, rel=1e-14)
    np.testing.assert_allclose(f.stress_contact, sb / V, rtol=0, atol=1e-15 * np.abs(sb).max())
    np.testing.assert_allclose(f.stress_boundary, sw / V, rtol=0, atol=1e-15 * np.abs(sw).max())
    np.testing.assert_allclose(f.ifd, t / V, rtol=0, atol=1e-15 * np.abs(t).max())
    mv = snap.masses[flow, None] * snap.velocities[flow]
    np.testing.assert_allclose(f.velocity, mv.sum(0) / snap.masses[flow].sum(), rtol=1e-13)
    with pytest.raises(cg.SingularStressError, match="without a resolved direction"):
        cg.CoarseGrainer(cg.Grid.none(), cg.Gaussian(0.3), fields=["stress_extended"]).compute(snap)
