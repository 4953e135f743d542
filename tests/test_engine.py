"""Hand-computable cases, invariances, edge cases of the engine."""
import math

import numpy as np
import pytest
from scipy.special import erf

import cgpost as cg
from systems import random_system

W = 0.25
K = cg.Gaussian(width=W)
C = K.cutoff
E = erf(C / (math.sqrt(2) * W))


def w1(u):
    """1D Gaussian of width W truncated at 3W, normalised (closed form)."""
    return np.where(np.abs(u) < C, np.exp(-u * u / (2 * W * W)) / (math.sqrt(2 * math.pi) * W * E), 0.0)


def cdf(u):
    u = np.clip(u, -C, C)
    return (erf(u / (math.sqrt(2) * W)) + E) / (2 * E)


BOX = cg.Box([0, 0, 0], [2.0, 3.0, 10.0], [True, True, False])
AREA = 6.0
Z = np.linspace(0, 10, 401)
GRID = cg.Grid.linspace(z=(0, 10, 401))
TOL = dict(rtol=1e-13, atol=1e-13)  # closed forms on both sides: rounding only


def test_one_particle():
    snap = cg.Snapshot(BOX, ids=[5], positions=[[0.3, 2.9, 4.1]], masses=[2.0], velocities=[[1.0, -2.0, 0.5]])
    f = cg.CoarseGrainer(GRID, K, gravity=(0, 0, -1)).compute(snap)
    rho = 2.0 * w1(Z - 4.1) / AREA
    np.testing.assert_allclose(f.density, rho, **TOL)
    np.testing.assert_allclose(f.momentum, rho[:, None] * [1.0, -2.0, 0.5], **TOL)
    # one particle has no fluctuation: V equals its velocity wherever ρ > 0
    inside = rho > 0
    np.testing.assert_allclose(f.velocity[inside], np.tile([1.0, -2.0, 0.5], (inside.sum(), 1)), rtol=1e-13)
    assert np.all(f.velocity[~inside] == 0) and not np.any(np.isnan(f.velocity))
    np.testing.assert_allclose(f.stress_kinetic, 0, atol=1e-13)
    np.testing.assert_allclose(f.body_force_density[:, 2], -rho, **TOL)


def test_kinetic_stress_two_particles():
    # two particles at the same height, velocities ±u: V = 0, σᵏ = −ρ u⊗u
    snap = cg.Snapshot(BOX, ids=[1, 2], positions=[[0, 0, 5], [1, 1, 5]], masses=[1, 1],
                       velocities=[[1, 0, 2], [-1, 0, -2]])
    f = cg.CoarseGrainer(GRID, K).compute(snap)
    u = np.array([1, 0, 2.0])
    np.testing.assert_allclose(f.velocity, 0, atol=1e-15)
    np.testing.assert_allclose(f.stress_kinetic, -f.density[:, None, None] * np.outer(u, u), **TOL)


def test_two_flow_particles_in_contact():
    # i above j; force on i from j pushes up: σᵇzz = −fz (Φ(z−zj) − Φ(z−zi))/A, compressive (< 0)
    zi, zj, fz = 5.45, 4.6, 3.0
    snap = cg.Snapshot(BOX, ids=[10, 20], positions=[[1, 1, zi], [1.2, 0.9, zj]], masses=[1, 1],
                       radii=[0.5, 0.5], contacts=cg.Contacts([10], [20], [[0.0, 0.0, fz]]))
    f = cg.CoarseGrainer(GRID, K).compute(snap)
    expect = -fz * (cdf(Z - zj) - cdf(Z - zi)) / AREA
    np.testing.assert_allclose(f.stress_contact[:, 2, 2], expect, **TOL)
    # branch x-component 1 − 1.2 = −0.2: σᵇzx = −fz rx ∫W = (rx/rz) σᵇzz
    np.testing.assert_allclose(f.stress_contact[:, 2, 0], expect * (-0.2 / (zi - zj)), **TOL)
    assert f.stress_contact[:, 2, 2].min() < 0 and f.stress_contact[:, 2, 2].max() <= 0
    np.testing.assert_allclose(f.stress_boundary, 0)
    np.testing.assert_allclose(f.ifd, 0)


def test_particle_on_boundary_particle():
    # flow particle (R=0.5) resting on a boundary particle (R=1) below it,
    # overlap δ = 0.01, listed boundary-first (force on the boundary particle).
    Ri, Rk, delta, fz = 0.5, 1.0, 0.01, 2.0
    zk = 3.0
    zi = zk + Ri + Rk - delta
    snap = cg.Snapshot(BOX, ids=[1, 2], positions=[[1, 1, zi], [1, 1, zk]], masses=[1.0, 1.0], radii=[Ri, Rk],
                       boundary=[False, True], contacts=cg.Contacts([2], [1], [[0, 0, -fz]]))
    f = cg.CoarseGrainer(GRID, K, gravity=(0, 0, -1)).compute(snap)
    zc = zi - (Ri - delta / 2)  # sphere contact point c = rᵢ − (Rᵢ − δ/2) n
    np.testing.assert_allclose(f.ifd[:, 2], fz * w1(Z - zc) / AREA, **TOL)
    np.testing.assert_allclose(f.stress_boundary[:, 2, 2], -fz * (cdf(Z - zc) - cdf(Z - zi)) / AREA, **TOL)
    np.testing.assert_allclose(f.stress_boundary_extended[:, 2, 2], -fz * (1 - cdf(Z - zi)) / AREA, **TOL)
    np.testing.assert_allclose(f.stress[:, 2, 2], f.stress_boundary[:, 2, 2], **TOL)  # V=0 and no flow contacts
    # the boundary particle carries no mass into ρ
    np.testing.assert_allclose(f.density, w1(Z - zi) / AREA, **TOL)


def test_contact_with_no_resolved_branch_component():
    # a horizontal flow–flow contact in a depth profile: ∫₀¹ W ds = W(z − zᵢ),
    # and a nearly horizontal one must agree with it to first order
    for dz in [0.0, 1e-14, 1e-9]:
        snap = cg.Snapshot(BOX, ids=[1, 2], positions=[[0.5, 1, 5.0], [1.4, 1, 5.0 - dz]], masses=[1, 1],
                           contacts=cg.Contacts([1], [2], [[-1.0, 0, 0]]))
        f = cg.CoarseGrainer(GRID, K, fields=["stress_contact"]).compute(snap)
        np.testing.assert_allclose(f.stress_contact[:, 0, 0], -(-1.0) * (-0.9) * w1(Z - 5.0 + dz / 2) / AREA,
                                   rtol=1e-8, atol=1e-12)
        assert np.all(np.isfinite(f.stress_contact))


def test_singular_extended_stress_is_reported():
    # a boundary contact whose branch lies in the averaging plane: Eq. (24) infinite (0.9 apart in x,
    # the next image 1.1 away: beyond the radii sum 1, so the contact is with the minimum image)
    snap = cg.Snapshot(BOX, ids=[1, 2], positions=[[0.2, 1, 5.0], [1.1, 1, 5.0]], masses=[1, 1],
                       radii=[0.5, 0.5], boundary=[False, True], contacts=cg.Contacts([1], [2], [[1.0, 0, 0]]))
    cgr = cg.CoarseGrainer(GRID, K)
    with pytest.raises(cg.SingularStressError, match="flow particle 1 on boundary particle 2"):
        cgr.compute(snap)
    # without the extended stress the same snapshot is fine
    f = cg.CoarseGrainer(GRID, K, fields=["stress", "ifd"]).compute(snap)
    assert np.all(np.isfinite(f.stress))
    # all resolved directions periodic: the line wraps forever
    grid_x = cg.Grid.linspace(x=(0, 2, 21))
    snap2 = cg.Snapshot(BOX, ids=[1, 2], positions=[[0.2, 1, 5.0], [1.0, 1, 4.0]], masses=[1, 1],
                        radii=[0.5, 1.0], boundary=[False, True], contacts=cg.Contacts([1], [2], [[1.0, 0, 0]]))
    with pytest.raises(cg.SingularStressError, match="wraps"):
        cg.CoarseGrainer(grid_x, K).compute(snap2)


def _fields(snap, grid=None, kernel=K):
    grid = grid or cg.Grid.linspace(x=(0, 4, 17), z=(-1, 9, 41))
    return cg.CoarseGrainer(grid, kernel, gravity=(0.3, 0, -1)).compute(snap)


def _assert_same(a, b):
    for name in a:
        np.testing.assert_allclose(a[name], b[name], rtol=1e-12, atol=1e-12 * (np.abs(a[name]).max() + 1e-300),
                                   err_msg=name)


def test_invariance_renumber_swap_and_shift():
    snap, _ = random_system(seed=11, n_flow=30, n_base=12, lengths=(4.0, 3.5, 8.0))
    ref = _fields(snap)
    rng = np.random.default_rng(0)

    # renumber ids (new values, new order)
    perm = rng.permutation(snap.n_particles)
    new_id = dict(zip(snap.ids, rng.permutation(10_000)[: snap.n_particles] + 1))
    c = snap.contacts
    renum = cg.Snapshot(snap.box, ids=[new_id[i] for i in snap.ids[perm]], positions=snap.positions[perm],
                        masses=snap.masses[perm], velocities=snap.velocities[perm], radii=snap.radii[perm],
                        boundary=snap.boundary[perm],
                        contacts=cg.Contacts([new_id[i] for i in c.id1], [new_id[i] for i in c.id2], c.force))
    _assert_same(ref, _fields(renum))

    # swap the ids of every other contact, negating the force
    sw = np.arange(len(c)) % 2 == 0
    swapped = cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions, masses=snap.masses,
                          velocities=snap.velocities, radii=snap.radii, boundary=snap.boundary,
                          contacts=cg.Contacts(np.where(sw, c.id2, c.id1), np.where(sw, c.id1, c.id2),
                                               np.where(sw[:, None], -c.force, c.force)))
    _assert_same(ref, _fields(swapped))

    # move particles by whole box lengths in the periodic directions
    shift = np.zeros_like(snap.positions)
    shift[:, 0] = rng.integers(-2, 3, snap.n_particles) * snap.box.lengths[0]
    shift[:, 1] = rng.integers(-2, 3, snap.n_particles) * snap.box.lengths[1]
    moved = cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions + shift, masses=snap.masses,
                        velocities=snap.velocities, radii=snap.radii, boundary=snap.boundary, contacts=c)
    _assert_same(ref, _fields(moved))


def test_given_branch_and_points_match_computed_ones():
    snap, _ = random_system(seed=12, n_flow=30, n_base=12, lengths=(4.0, 3.5, 8.0), give_branch=True)
    ref = _fields(snap)
    snap.contacts.branch = None
    _assert_same(ref, _fields(snap))


@pytest.mark.parametrize("ids", [[3, 1, 7, 3], [10**12, 5, 10**12, 6]])
def test_duplicate_particle_id_is_named(ids):
    # both ways of finding it: the count per id (ids up to ~4N) and the sort
    with pytest.raises(ValueError, match=f"particle id {ids[0]} appears more than once"):
        cg.Snapshot(BOX, ids=ids, positions=np.zeros((4, 3)), masses=np.ones(4))


def test_unknown_contact_id_is_an_error():
    snap = cg.Snapshot(BOX, ids=[1, 2], positions=[[0, 0, 5], [0, 0, 6]], masses=[1, 1],
                       contacts=cg.Contacts([1], [7], [[0, 0, 1.0]]))
    with pytest.raises(ValueError, match="particle id 7"):
        cg.CoarseGrainer(GRID, K).compute(snap)


def test_wall_contact_uses_given_point():
    # a flat wall at z = 2 (no boundary particle): id2 = 0 and the contact point
    snap = cg.Snapshot(BOX, ids=[1], positions=[[1, 1, 2.45]], masses=[1.0],
                       contacts=cg.Contacts([1], [cg.WALL], [[0, 0, 1.5]], point=[[1, 1, 2.0]]))
    f = cg.CoarseGrainer(GRID, K).compute(snap)
    np.testing.assert_allclose(f.ifd[:, 2], 1.5 * w1(Z - 2.0) / AREA, **TOL)
    np.testing.assert_allclose(f.stress_boundary_extended[:, 2, 2], -1.5 * (1 - cdf(Z - 2.45)) / AREA, **TOL)


def test_two_dimensional_system():
    # LAMMPS dimension 2: x–y plane, densities per area; a profile along y
    box = cg.Box([0, 0, -0.5], [4.0, 6.0, 0.5], [True, False, False], dimension=2)
    snap = cg.Snapshot(box, ids=[1, 2], positions=[[1, 2.0, 0], [3.5, 3.0, 0]], masses=[1.0, 2.0])
    grid = cg.Grid.linspace(y=(0, 6, 241))
    f = cg.CoarseGrainer(grid, K, fields=["density"]).compute(snap)
    y = grid.coords[0]
    np.testing.assert_allclose(f.density, (w1(y - 2.0) + 2.0 * w1(y - 3.0)) / 4.0, **TOL)
    with pytest.raises(ValueError, match="2D system"):
        cg.CoarseGrainer(cg.Grid.linspace(z=(0, 1, 3)), K).compute(snap)


def test_time_average_derives_velocity_from_averaged_sums():
    a = cg.Snapshot(BOX, ids=[1], positions=[[0, 0, 5.0]], masses=[1.0], velocities=[[2.0, 0, 0]], timestep=10)
    b = cg.Snapshot(BOX, ids=[1], positions=[[0, 0, 5.2]], masses=[3.0], velocities=[[0.0, 0, 0]], timestep=20)
    cgr = cg.CoarseGrainer(GRID, K)
    avg = cg.TimeAverage(cgr)
    avg.add(a)
    avg.add(b)
    f = avg.result()
    rho = (w1(Z - 5.0) + 3.0 * w1(Z - 5.2)) / 2 / AREA
    p = w1(Z - 5.0) * 2.0 / 2 / AREA
    np.testing.assert_allclose(f.density, rho, **TOL)
    vx = np.where(rho > 0, p / np.where(rho > 0, rho, 1), 0)
    np.testing.assert_allclose(f.velocity[:, 0], vx, **TOL)
    # σᵏxx = −(⟨Σ m v v W⟩ − ρ V V): nonzero although each snapshot alone has σᵏ = 0
    kxx = -(w1(Z - 5.0) * 4.0 / 2 / AREA - rho * vx * vx)
    np.testing.assert_allclose(f.stress_kinetic[:, 0, 0], kxx, **TOL)
    assert f.meta["timesteps"] == [10, 20] and f.meta["n_snapshots"] == 2


@pytest.mark.parametrize("kernel", [cg.Gaussian(width=0.25), cg.Lucy(cutoff=0.8), cg.Heaviside(cutoff=0.6)], ids=repr)
def test_depth_profile_fast_path_equals_general_path(kernel):
    """The depth-profile path (line integrals as differences of the cumulative
    kernel at end points) against the general path, on a system that also has
    contacts with no or almost no branch component along z (sent through the
    general path).  Differences of Φ lose at most ~1e-12 relative for
    |v| > 1e-4 c; tolerance 1e-10 of each field's largest value."""
    snap, g = random_system(seed=21, n_flow=40, n_base=15, lengths=(4.0, 3.5, 8.0))
    # make three contacts (flow–flow and flow–boundary) horizontal or nearly so
    cc = cg.classify_contacts(snap)
    for (i, j), dz in zip([(cc.ff_i[0], cc.ff_j[0]), (cc.fb_i[0], cc.fb_k[0]), (cc.ff_i[1], cc.ff_j[1])],
                          [1e-13, 0.0, 1e-6]):
        snap.positions[j, 2] = snap.positions[i, 2] - dz
    grid = cg.Grid.linspace(z=(-1.0, 9.0, 301))
    fields = [f for f in cg.FIELDS if f not in ("stress_boundary_extended", "stress_extended")] + ["force_density"]
    fast = cg.CoarseGrainer(grid, kernel, fields=fields, gravity=g).compute(snap)
    slow = cg.CoarseGrainer(grid, kernel, fields=fields, gravity=g, method="general").compute(snap)
    for name in fields:
        np.testing.assert_allclose(fast[name], slow[name], rtol=0, atol=1e-10 * np.abs(slow[name]).max(),
                                   err_msg=name)
    # the extended stress is singular for the exactly horizontal boundary contact, on both paths
    for method in ("auto", "general"):
        with pytest.raises(cg.SingularStressError):
            cg.CoarseGrainer(grid, kernel, method=method).compute(snap)
    # and finite, equal on both paths, once that contact is tilted a little
    snap.positions[cc.fb_k[0], 2] -= 1e-3
    a = cg.CoarseGrainer(grid, kernel, fields=["stress_extended"]).compute(snap)["stress_extended"]
    b = cg.CoarseGrainer(grid, kernel, fields=["stress_extended"], method="general").compute(snap)["stress_extended"]
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-10 * np.abs(b).max())


@pytest.mark.parametrize("resolve", ["z", "xz"])
def test_blocks_and_chunks_change_nothing(monkeypatch, resolve):
    """Both paths consume kernel weights in blocks and (depth profile) gather
    contact terms in chunks, for bounded memory and locality at 10⁶
    particles.  Tiny blocks and chunks (many, with ragged ends), and the
    public-scipy fallbacks (all Q at once; products pooled until they
    outweigh the grid) must give the same fields: only the order of
    floating-point summation differs, so 1e-13 of each field's largest value."""
    from cgpost import fields as fields_module
    from cgpost import weights as weights_module

    snap, g = random_system(seed=5, n_flow=60, n_base=20, lengths=(4.0, 3.5, 8.0))
    grid = cg.Grid.linspace(z=(-1.0, 9.0, 157)) if resolve == "z" else \
        cg.Grid.linspace(x=(0.0, 3.9, 27), z=(-1.0, 9.0, 61))
    coarse = cg.CoarseGrainer(grid, K, fields=list(cg.FIELDS) + ["force_density"], gravity=g)
    ref = coarse.compute(snap)
    variants = {"tiny blocks": dict(_PROFILE_BLOCK=7, _CHUNK=50), "tiny chunks": dict(_GATHER_CHUNK=3),
                "public scipy": dict(_csc_matvecs=None), "public scipy, tiny blocks": dict(_csc_matvecs=None, _CHUNK=50)}
    for label, patch in variants.items():
        with monkeypatch.context() as mp:
            for name, value in patch.items():
                mp.setattr(weights_module if name in ("_PROFILE_BLOCK", "_CHUNK") else fields_module, name, value)
            out = coarse.compute(snap)
        for name in ref:
            # a ratio (μ = |dev σ| / p) amplifies the summation-order difference where its denominator
            # is small (p → 0 at the edge of the material): compared relative to itself there
            rtol = 1e-9 if name == "friction_coefficient" else 0
            np.testing.assert_allclose(out[name], ref[name], rtol=rtol, atol=1e-13 * np.abs(ref[name]).max(),
                                       err_msg=f"{label}: {name}")


def test_sparse_large_ids_use_the_search_path():
    # ids far beyond 4N take the binary-search path of IdIndex; both paths must agree
    ids = [10**12, 10**12 + 7]
    snap = cg.Snapshot(BOX, ids=ids, positions=[[0, 0, 5.45], [0.1, 0, 4.6]], masses=[1, 1],
                       contacts=cg.Contacts([ids[0]], [ids[1]], [[0, 0, 3.0]]))
    dense = cg.Snapshot(BOX, ids=[1, 2], positions=snap.positions, masses=[1, 1],
                        contacts=cg.Contacts([1], [2], [[0, 0, 3.0]]))
    a = cg.CoarseGrainer(GRID, K).compute(snap)
    b = cg.CoarseGrainer(GRID, K).compute(dense)
    np.testing.assert_array_equal(a.stress_contact, b.stress_contact)
    bad = cg.Snapshot(BOX, ids=ids, positions=snap.positions, masses=[1, 1],
                      contacts=cg.Contacts([ids[0]], [3], [[0, 0, 3.0]]))
    with pytest.raises(ValueError, match="particle id 3,"):
        cg.CoarseGrainer(GRID, K).compute(bad)
