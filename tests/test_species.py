"""Mixtures (issue 10, points 1, 2, 5): fields per species and the inter-species
force density tᴬᴾ (cgpost.species), on random systems whose flow particles
are split into species; and ``cgpost --species``."""
import copy
import pickle

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.cli import main
from cgpost.species import SpeciesByType, SpeciesCoarseGrainer
from dumpfiles import write_atoms, write_contacts, write_pair
from systems import random_system
from compare import assert_fields_close
from test_balance import SMOOTH, _fd_divergence, grid_for, integrate_

NAMES3 = ("a", "b", "c")


def mixture(seed=4, n_species=3, walls=False, **kw):
    """A random system (tests/systems.py) with its flow particles split at random
    into ``n_species`` species (labels in ``snap.species``, types 1, 3, 4, … of
    the flow particles; the boundary keeps type 2); ``walls`` adds three wall
    contacts (id2 = WALL) on flow particles of different species."""
    kw = dict(dict(n_flow=30, n_base=12, lengths=(4.0, 3.5, 8.0), give_points=True), **kw)
    snap, g = random_system(seed=seed, **kw)
    rng = np.random.default_rng(seed + 100)
    flow = np.flatnonzero(~snap.boundary)
    lab = np.full(snap.n_particles, -1)
    lab[flow] = rng.permutation(np.arange(flow.size) % n_species)  # every species present
    snap.species = lab
    snap.types = np.where(snap.boundary, 2, np.array([1, 3, 4, 5])[np.maximum(lab, 0)])
    if walls:
        c = snap.contacts
        k = [flow[np.flatnonzero(lab[flow] == s)[0]] for s in range(min(3, n_species))]
        pts = snap.positions[k] - np.array([0.0, 0.0, 0.4])
        wf = rng.normal(size=(len(k), 3))
        snap.contacts = cg.Contacts(np.r_[c.id1, snap.ids[k]], np.r_[c.id2, np.full(len(k), cg.WALL)],
                                    np.r_[c.force, wf],
                                    point=np.r_[np.full((len(c), 3), np.nan) if c.point is None else c.point, pts])
        np.add.at(snap.forces, k, wf)
    return snap, g


def pair_counts(snap):
    """Number of contacts between species a and b (boundary = −1), to make sure a test is not vacuous."""
    index = {i: k for k, i in enumerate(snap.ids)}
    c = snap.contacts
    s1 = np.array([snap.species[index[i]] if not snap.boundary[index[i]] else -1 for i in c.id1])
    s2 = np.array([-1 if i == cg.WALL or snap.boundary[index[i]] else snap.species[index[i]] for i in c.id2])
    return s1, s2


def species_cg(grid, kernel, g, fields, names=NAMES3, **kw):
    return SpeciesCoarseGrainer(cg.CoarseGrainer(grid, kernel, gravity=g, fields=fields, **kw), names)


BALANCE = ["stress_contact", "stress_boundary", "ifd", "force_density", "body_force_density"]
CASES = [("depth-profile", cg.Gaussian(width=0.3), 1e-7), ("xyz", cg.Lucy(cutoff=0.9), 1e-5)]


@pytest.mark.parametrize("layout,kernel,eps", CASES, ids=[f"{c[0]}-{c[1]!r}" for c in CASES])
def test_pointwise_momentum_balance_per_species(layout, kernel, eps):
    """∂β(σᵇᴬ + σʷᴬ)αβ + Σ_P tᴬᴾα = Σ_{i∈A}(fᵢ − bᵢ)αWᵢ at every grid point, for
    each of three species (no motion term: the static identity of Eqs. 16,
    20, 21 as tests/test_balance.py checks it for the mixture).

    Same finite differences and tolerance reasoning as
    test_balance.py::test_pointwise_momentum_balance: central differences
    with step eps, truncation ~eps²|∂³σ| and rounding ~1e-16|σ|/eps, both
    below 1e-6 of the largest force density; the 3w Gaussian only in the
    depth profile (lines along z never graze its cutoff sphere sideways), the
    C² Lucy kernel in 3D.  tᴬ is taken as Σ_P ifd_partner[A, P], so a
    partner contact that is lost or counted twice breaks the balance."""
    snap, g = mixture(seed=4, walls=True)
    s1, s2 = pair_counts(snap)
    assert np.sum((s1 >= 0) & (s2 >= 0) & (s1 != s2)) > 5  # many A–B contacts
    if layout == "depth-profile":
        grid = cg.Grid.linspace(z=(-0.3, 8.1, 61))
    else:
        grid = cg.Grid.linspace(x=(0.05, 3.95, 9), y=(0.1, 3.4, 8), z=(0.3, 7.7, 13))

    def make(grd):
        return species_cg(grd, kernel, g, BALANCE)

    base = make(grid).compute(snap)
    rhs = base.force_density_species - base.body_force_density_species
    t = base.ifd_partner.sum(axis=1)
    scale = np.abs(rhs).max()
    assert scale > 0

    def div(name):
        # the FD helper takes one field [..., α, β]; put the species axis inside the grid axes' front
        total = 0.0
        for j, a in enumerate(grid.axes):
            plus, minus = list(grid.coords), list(grid.coords)
            plus[j] = grid.coords[j] + eps
            minus[j] = grid.coords[j] - eps
            fp = make(cg.Grid(grid.axes, tuple(plus))).compute(snap)[name]
            fm = make(cg.Grid(grid.axes, tuple(minus))).compute(snap)[name]
            total = total + (fp[..., :, a] - fm[..., :, a]) / (2 * eps)
        return total

    resid = div("stress_contact_species") + div("stress_boundary_species") + t - rhs
    print(f"per-species balance residual / max force density: {np.abs(resid).max() / scale:.2e}")
    assert np.abs(resid).max() < 1e-6 * scale
    # every species' inter-species force density is not small: the identity does not pass trivially
    for a in range(3):
        assert np.abs(base.ifd_partner[a, :3]).max() > 0.05 * scale
    # and the mixture balance itself (the species fields sum to it)
    mix = (_fd_divergence(lambda grd: make(grd).coarse, snap, grid, eps, "stress_contact")
           + _fd_divergence(lambda grd: make(grd).coarse, snap, grid, eps, "stress_boundary"))
    assert np.abs(mix + base.ifd - (base.force_density - base.body_force_density)).max() < 1e-6 * scale


@pytest.mark.parametrize("give_points", [True, False], ids=["given-points", "sphere-points"])
@pytest.mark.parametrize("axes", [(2,), (0, 2)], ids=["z", "xz"])
def test_partner_force_density_antisymmetric_and_sum_rule(axes, give_points):
    """tᴬᴮ = −tᴮᴬ, tᴬᴬ = 0, tᴬ = Σ_P tᴬᴾ, Σ_A tᴬ,boundary = t (walls included) and
    Σ_A (σᵇᴬ + σʷᴬ) = σᵇ + σʷ, pointwise, on the depth-profile path (z) and the
    general path (x–z), with the contact points given (anywhere on the
    branch) or the sphere contact points.  Each side is the same sums in
    another order: round-off, 1e-13 of the largest value."""
    snap, g = mixture(seed=11, walls=True, give_points=give_points)
    if not give_points:  # wall contacts keep their points; the others are NaN rows: the sphere point
        c = snap.contacts
        point = np.where((c.id2 == cg.WALL)[:, None], c.point, np.nan)
        snap.contacts = cg.Contacts(c.id1, c.id2, c.force, point=point)
    grid, _ = grid_for(snap, axes, h=0.25)
    f = species_cg(grid, cg.Gaussian(0.3), g, ["stress_contact", "stress_boundary", "ifd"]).compute(snap)
    t = f.ifd_partner
    tol = 1e-13 * np.abs(t).max()
    antisym = np.abs(t[:, :3] + np.swapaxes(t[:, :3], 0, 1)).max()
    print(f"|t^AB + t^BA| / max|t| = {antisym / np.abs(t).max():.1e}")
    assert antisym <= tol
    for a in range(3):
        assert np.all(t[a, a] == 0)
        for b in range(3):
            if a != b:
                assert np.abs(t[a, b]).max() > 0.05 * np.abs(t).max()  # not vacuous
    np.testing.assert_allclose(f.ifd_species, t.sum(axis=1), rtol=0, atol=tol)
    np.testing.assert_allclose(t[:, 3].sum(axis=0), f.ifd, rtol=0, atol=tol)
    mix = f.stress_contact + f.stress_boundary
    species = (f.stress_contact_species + f.stress_boundary_species).sum(axis=0)
    rule = np.abs(species - mix).max() / np.abs(mix).max()
    print(f"sum rule residual / max|sigma^b + sigma^w| = {rule:.1e}")
    assert rule < 1e-13
    # the A–B halves are not the whole story: σʷᴬ alone is far from the mixture's σʷ
    assert np.abs(f.stress_boundary_species.sum(0) - f.stress_boundary).max() > 0.1 * np.abs(mix).max()


@pytest.mark.parametrize("axes", [(2,), (0, 1, 2)], ids=["z", "xyz"])
def test_species_mass_integrals(axes):
    """∫ρᴬ dV = Σ_{i∈A} mᵢ and ∫pᴬ dV = Σ_{i∈A} mᵢvᵢ for each species (the smooth
    Gaussian of test_balance.py on a grid of spacing w/1.5: the trapezoid rule
    is exact to rounding; 1e-11 relative for sums of ~1e5 terms)."""
    snap, g = mixture(seed=1, n_flow=25, n_base=10, n_species=2)
    grid, steps = grid_for(snap, axes, h=0.3 / 1.5)
    f = species_cg(grid, SMOOTH, g, ["density", "momentum"], names=("a", "b")).compute(snap)
    avg = np.prod([snap.box.lengths[a] for a in range(3) if a not in axes])
    for a in range(2):
        mine = (snap.species == a) & ~snap.boundary
        mass = integrate_(f.density_species[a], steps, len(axes), avg)
        assert mass == pytest.approx(snap.masses[mine].sum(), rel=1e-11)
        mom = integrate_(f.momentum_species[a], steps, len(axes), avg)
        assert mom == pytest.approx((snap.masses[mine, None] * snap.velocities[mine]).sum(0), rel=1e-11, abs=1e-11)
    assert f.density_species[0].sum() != pytest.approx(f.density_species[1].sum(), rel=1e-3)


def test_one_species_is_the_mixture():
    """With one species every field equals the mixture's, bit for bit (the view's
    boundary mask is the snapshot's), and tᴬ,boundary is the mixture's t."""
    snap, g = mixture(seed=5, n_species=1, walls=True)
    grid = cg.Grid.linspace(z=(-1, 9, 81))
    f = species_cg(grid, cg.Gaussian(0.3), g, None, names=("only",)).compute(snap)
    assert set(f.meta["species"]) == {"only"} and f.meta["partners"] == ["only", "boundary"]
    n = 0
    for name in f:
        if name.endswith("_species"):
            np.testing.assert_array_equal(f[name][0], f[name[:-8]], err_msg=name)
            n += 1
    assert n >= 10 and "stress_extended_species" not in f and "stress_boundary_extended_species" not in f
    np.testing.assert_array_equal(f.ifd_partner[0, 1], f.ifd)
    assert np.all(f.ifd_partner[0, 0] == 0)


def _by_hand_sums(snap, coarse, a):
    """Linear sums of species a, the view built here: boundary | species != a."""
    v = cg.Snapshot(snap.box, snap.ids, snap.positions, snap.masses, snap.velocities, snap.radii, snap.types,
                    snap.forces, snap.boundary | (snap.species != a), snap.contacts, snap.timestep)
    return coarse.linear_sums(v)


def test_time_average_per_species_equals_averaging_by_hand():
    """TimeAverage of a SpeciesCoarseGrainer: the species' linear sums averaged
    over the snapshots, Vᴬ = ⟨pᴬ⟩/⟨ρᴬ⟩ and σᵏᴬ = −(⟨Σmvv W⟩ᴬ − ⟨ρᴬ⟩VᴬVᴬ) derived
    from the averages (the mixture's rule, per species); equal to doing so by
    hand to rounding (1e-12 relative).  It pickles (the run API's worker
    processes send it back), and two worker processes give the serial result."""
    snaps = []
    for k in range(3):
        s, g = mixture(seed=20 + k, n_species=2)
        s.timestep = 100 * k
        snaps.append(s)
    grid = cg.Grid.linspace(z=(-1, 9, 51))
    fields = ["density", "velocity", "stress_kinetic", "stress", "ifd"]
    scg = species_cg(grid, cg.Gaussian(0.3), g, fields, names=("a", "b"))
    avg = cg.TimeAverage(scg)
    for s in snaps:
        avg.add(s)
    res = pickle.loads(pickle.dumps(avg)).result()
    plain = cg.CoarseGrainer(grid, cg.Gaussian(0.3), gravity=g,
                             fields=["density", "momentum", "stress_contact", "stress_boundary"])
    for a in range(2):
        sums = [_by_hand_sums(s, plain, a) for s in snaps]
        mean = {k: np.mean([x[k] for x in sums], axis=0) for k in sums[0]}
        rho = mean["density"]
        V = np.where(rho[:, None] > 0, mean["momentum"] / np.where(rho > 0, rho, 1)[:, None], 0)
        np.testing.assert_allclose(res.velocity_species[a], V, rtol=1e-12, atol=1e-12 * np.abs(V).max())
        np.testing.assert_allclose(res.density_species[a], rho, rtol=1e-12, atol=1e-14)
        # σᴬ − σᵏᴬ = ⟨σᵇᴬ⟩ + ⟨σʷᴬ⟩
        np.testing.assert_allclose(res.stress_species[a] - res.stress_kinetic_species[a],
                                   mean["stress_contact"] + mean["stress_boundary"], rtol=0,
                                   atol=1e-12 * np.abs(mean["stress_contact"]).max())
        # not ⟨pᴬ/ρᴬ⟩: the rule matters here
        per = [scg.compute(s).velocity_species[a] for s in snaps]
        assert np.abs(np.mean(per, axis=0) - V).max() > 1e-3 * np.abs(V).max()
    # σᵏᴬ from the averages: −(⟨Σ_{i∈A} m v v W⟩ − ⟨ρᴬ⟩ Vᴬ Vᴬ), Σ m v v W of species 0 by hand (a snapshot
    # of its particles alone)
    mflux = []
    for s in snaps:
        sub = cg.CoarseGrainer(grid, cg.Gaussian(0.3), fields=["stress_kinetic"])
        mflux.append(sub.linear_sums(cg.Snapshot(s.box, s.ids, s.positions, s.masses, s.velocities,
                                                 boundary=s.boundary | (s.species != 0)))["momentum_flux"])
    rho, V = res.density_species[0], res.velocity_species[0]
    sk = -(np.mean(mflux, axis=0) - rho[:, None, None] * V[:, :, None] * V[:, None, :])
    np.testing.assert_allclose(res.stress_kinetic_species[0], sk, rtol=0, atol=1e-12 * np.abs(sk).max())
    # the run API in two worker processes: partial sums merged, the same result
    serial = cg.CoarseGrain(snaps, coarse=scg).run(verbose=False).results
    par = cg.CoarseGrain(snaps, coarse=scg).run(backend="multiprocessing", n_workers=2, verbose=False).results
    for name in serial:
        np.testing.assert_allclose(par[name], serial[name], rtol=1e-13, atol=1e-14, err_msg=name)
        np.testing.assert_allclose(serial[name], res[name], rtol=1e-13, atol=1e-14, err_msg=name)


# -- the command line ------------------------------------------------------------------------------------

W = 0.3


def frames(n=3):
    """Dump frames of a 2-species mixture: flow types 1 and 3 (fixed per particle
    across frames: the same ids, split by index), boundary type 2."""
    out = []
    for k in range(n):
        s, g = random_system(seed=60 + k, n_flow=25, n_base=10, lengths=(4.0, 3.5, 8.0))
        new = dict(zip(s.ids, 101 + np.arange(s.n_particles)))
        remap = np.vectorize(new.get)
        s.ids = remap(s.ids)
        s.contacts = cg.Contacts(remap(s.contacts.id1), remap(s.contacts.id2), s.contacts.force)
        s.types = np.where(s.boundary, 2, np.where(np.arange(s.n_particles) % 2 == 0, 1, 3))
        s.timestep = 1000 + 100 * k
        out.append(s)
    return out, g


@pytest.fixture(scope="module")
def dumps(tmp_path_factory):
    d = tmp_path_factory.mktemp("species")
    snaps, g = frames()
    write_pair(d, snaps, "atoms.dump", "contacts.dump")
    return d, snaps, g


def test_cli_species_output_layout(dumps, tmp_path):
    """``--species types`` and ``--species NAME=SELECTION``: the mixture fields
    as without it, ``<field>_species`` (species, grid…) and ``ifd_partner``
    (species, partner, grid…, 3), equal to SpeciesCoarseGrainer's time average
    of the same snapshots (dump files print %.17g: summation order only,
    1e-12); xarray labels the string scales species and partner; --jobs 2
    gives the serial result to rounding."""
    import xarray as xr

    d, snaps, g = dumps
    common = [d / "atoms.dump", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--quiet",
              "--grid", "z=0:8:41", "--gravity", "0.3,0,-1", "--fields", "density,velocity,stress,ifd"]
    assert main([str(a) for a in common + ["-o", tmp_path / "t.h5", "--species", "types"]]) == 0
    assert main([str(a) for a in common + ["-o", tmp_path / "s.h5", "--species", "big=type 3",
                                           "--species", "small=type 1", "--jobs", "2"]]) == 0
    assert main([str(a) for a in common + ["-o", tmp_path / "m.h5"]]) == 0
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(0, 8, 41)), cg.Gaussian(W), gravity=g,
                              fields=["density", "velocity", "stress", "ifd"])
    avg = cg.TimeAverage(SpeciesCoarseGrainer(coarse, ["1", "3"], SpeciesByType([1, 3])))
    for s in snaps:
        avg.add(s)
    ref = avg.result()
    shapes = {"density": (41,), "velocity": (41, 3), "stress": (41, 3, 3), "ifd": (41, 3)}
    with h5py.File(tmp_path / "t.h5") as h5, h5py.File(tmp_path / "m.h5") as m, h5py.File(tmp_path / "s.h5") as s:
        for name, shape in shapes.items():
            assert h5[name].shape == shape and h5[name + "_species"].shape == (2,) + shape
            # the mixture as without --species (which sums the frames in stacks: another order of additions)
            assert_fields_close(h5, m, rtol=1e-12, atol=1e-13, names=[name])
            np.testing.assert_allclose(h5[name + "_species"][()], ref[name + "_species"], rtol=1e-12,
                                       atol=1e-13 * np.abs(ref[name + "_species"]).max(), err_msg=name)
            # big = type 3, small = type 1: the same species in the other order
            np.testing.assert_allclose(s[name + "_species"][()], h5[name + "_species"][()][::-1], rtol=1e-12,
                                       atol=1e-13 * np.abs(ref[name + "_species"]).max(), err_msg=name)
        assert h5["ifd_partner"].shape == (2, 3, 41, 3)
        np.testing.assert_allclose(h5["ifd_partner"][()], ref["ifd_partner"], rtol=1e-12,
                                   atol=1e-13 * np.abs(ref["ifd_partner"]).max())
        assert "stress_extended_species" not in h5 and "stress_species" in h5
        assert h5.attrs["species_option"] == "--species types"
    with xr.open_dataset(tmp_path / "t.h5", engine="h5netcdf") as ds:
        assert ds["ifd_partner"].dims == ("species", "partner", "z", "alpha")
        assert ds["stress_species"].dims == ("species", "z", "alpha", "beta")
        assert ds["density_species"].dims == ("species", "z")
        assert ds["density"].dims == ("z",)
        assert list(ds["species"].values) == ["1", "3"]
        assert list(ds["partner"].values) == ["1", "3", "boundary"]
        np.testing.assert_array_equal(ds["density_species"].sel(species="3").values,
                                      ds["density_species"].values[1])
    with xr.open_dataset(tmp_path / "s.h5", engine="h5netcdf") as ds:
        assert list(ds["species"].values) == ["big", "small"]
        assert list(ds["partner"].values) == ["big", "small", "boundary"]


@pytest.mark.parametrize("species,expect", [
    (["A=type 1"], ["--species: flow particle", "(type 3) is in no species"]),
    (["A=type 1 3", "B=type 3"], ["--species: flow particle", "(type 3) is in species A and B"]),
    (["A=type 9", "B=type 1 3"], ["--species A", "selects no particle", "types: 1, 2, 3"]),
    (["A=type 2", "B=type 1 3"], ["--species A", "selects only boundary particles"]),
    (["A=", "B=type 1 3"], ["--species", "selection is empty"]),
    (["A=typo 1", "B=type 1 3"], ["--species A", "bad selection"]),
    (["types", "A=type 1"], ["cannot be combined"]),
    (["boundary=type 1 3"], ["boundary", "choose another"]),
    (["A=type 1", "A=type 3"], ["species A is given twice"]),
    (["type 1"], ["is not 'types' or NAME=SELECTION"]),
], ids=["in-none", "in-two", "unknown-type", "boundary-only", "empty", "syntax", "types-and-names",
        "reserved-name", "twice", "no-name"])
def test_cli_species_errors(dumps, tmp_path, capsys, species, expect):
    """A bad species selection: one line ``cgpost: error: …`` naming the problem
    (and the particle), exit code 2, no output file."""
    d, _, _ = dumps
    out = tmp_path / "bad.h5"
    args = [d / "atoms.dump", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--quiet",
            "--grid", "z=0:8:21", "-o", out]
    for s in species:
        args += ["--species", s]
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("cgpost: error: "), err
    for e in expect:
        assert e in lines[0], lines[0]
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith("bad.h5")]


def test_flow_particle_without_species_is_an_error():
    """A flow particle whose label is no species (−1, or ≥ S) would be every
    species' boundary and silently lost: a ValueError naming it."""
    snap, g = mixture(seed=3, n_species=2)
    k = np.flatnonzero(~snap.boundary)[4]
    scg = species_cg(cg.Grid.linspace(z=(-1, 9, 21)), cg.Gaussian(0.3), g, ["density"], names=("a", "b"))
    for bad in (-1, 2):
        snap.species[k] = bad
        with pytest.raises(ValueError, match=f"flow particle {snap.ids[k]} is in no species"):
            scg.compute(snap)
    snap.species[snap.boundary] = 7  # boundary particles have no species: their labels are ignored
    snap.species[k] = 0
    scg.compute(snap)


@pytest.mark.parametrize("new_type", [1, 3, 5])
@pytest.mark.parametrize("how", ["names", "types"])
def test_cli_particle_appearing_later(dumps, tmp_path, capsys, new_type, how):
    """A flow particle that first appears in a later frame (as with fix pour):
    selections name particles by id on the first frame, so it is in no named
    species — one line naming it and the timestep, exit 2, no output; by type
    it joins its type's species when that type is a species (the run is the
    time average of the labelled frames), and is an error otherwise."""
    _, snaps, g = dumps
    snaps = copy.deepcopy(snaps)
    last = snaps[-1]
    k = np.flatnonzero(~last.boundary)[3]
    old = last.ids[k]
    last.ids = last.ids.copy()
    last.ids[k] = 10_000
    last.types = last.types.copy()
    last.types[k] = new_type
    for side in ("id1", "id2"):
        setattr(last.contacts, side, np.where(getattr(last.contacts, side) == old, 10_000,
                                              getattr(last.contacts, side)))
    write_atoms(tmp_path / "a.dump", snaps)
    write_contacts(tmp_path / "c.dump", snaps)
    species = ["--species", "types"] if how == "types" else ["--species", "A=type 1", "--species", "B=type 3"]
    out = tmp_path / "out.h5"
    args = [tmp_path / "a.dump", tmp_path / "c.dump", "--width", W, "--boundary-types", "2", "--quiet",
            "--grid", "z=0:8:21", "--gravity", "0.3,0,-1", "--fields", "density,ifd", "-o", out] + species
    code = main([str(a) for a in args])
    err = capsys.readouterr().err
    if how == "types" and new_type in (1, 3):
        assert code == 0, err
        coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(0, 8, 21)), cg.Gaussian(W), gravity=g,
                                  fields=["density", "ifd"])
        avg = cg.TimeAverage(SpeciesCoarseGrainer(coarse, ["1", "3"], SpeciesByType([1, 3])))
        for s in snaps:
            avg.add(s)
        with h5py.File(out) as h5:
            np.testing.assert_allclose(h5["density_species"][()], avg.result()["density_species"], rtol=1e-12,
                                       atol=1e-13 * h5["density_species"][()].max())
        return
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("cgpost: error: ") and "flow particle 10000 is in no species" in lines[0], err
    assert f"timestep {last.timestep}" in lines[0], err
    if how == "names":
        assert "chosen before the first snapshot" in lines[0], err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if p.name.startswith("out.h5")]


def test_memory_and_work_estimates_count_the_species(dumps, tmp_path, capsys, monkeypatch):
    """A mixture holds every field once per species more (and ifd_partner):
    the memory check counts them. With the memory set between the mixture's
    need and the mixture-plus-species need, the run without species goes, the
    one with species is refused in one line, with no output; the work check
    counts each contact from both ends."""
    from cgpost import options
    from cgpost.fields import estimate_memory, estimate_pairs

    d, snaps, g = dumps
    fields = ("density", "velocity", "stress", "ifd")
    n = 2001
    alone = estimate_memory(n, fields)
    mixed = estimate_memory(n, fields, 2, fields)
    assert mixed > 2.5 * (alone - 64e6) + 64e6  # two species' fields plus ifd_partner
    monkeypatch.setattr(options, "available_memory", lambda: 0.5 * (alone + mixed))
    common = [d / "atoms.dump", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--quiet",
              "--grid", f"z=0:8:{n}", "--gravity", "0.3,0,-1", "--fields", ",".join(fields)]
    assert main([str(a) for a in common + ["-o", tmp_path / "m.h5"]]) == 0
    capsys.readouterr()
    out = tmp_path / "s.h5"
    assert main([str(a) for a in common + ["-o", out, "--species", "types"]]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "for the mixture and its 2 species" in err[0] and not out.exists(), err
    # work: a mixture is refused where its estimate passes the limit, the mixture alone is not
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(0, 8, 41)), cg.Gaussian(W), gravity=g, fields=fields)
    mix = SpeciesCoarseGrainer(coarse, ["1", "3"], SpeciesByType([1, 3]))
    box = snaps[0].box
    one = estimate_pairs(coarse.grid, coarse.kernel, box, 35, 100, fields)
    monkeypatch.setattr(options, "MAX_PAIRS", 1.5 * one)
    options.check_work(coarse, box, 35, 100, 1)
    with pytest.raises(options.OptionError, match="kernel evaluations"):
        options.check_work(mix, box, 35, 100, 1)


def test_segregation_deck_in_situ(tmp_path):
    """The bidisperse chute deck (lammps_inputs/segregation.in, a smaller flow: 552 small and 69
    large, equal volumes, placed low) five time units after its mixed start, sampled in situ with species by
    type: LAMMPS's force on every flow atom is the contact forces plus m g to 1e-10 of the largest
    contact force (so the per-pair spring constants of segregation_contacts.in are the forces cgpost
    reads), the species add up to the mixture (ρ, σᵇ + σʷ: round-off, 1e-12 of the largest value),
    tᴸˢ = −tˢᴸ to round-off, and the small particles do push on the large ones."""
    from cgpost.lammps_run import DECKS, LammpsRun, force_balance

    deck = DECKS / "segregation.in"
    run = LammpsRun(deck, {"t_avg": 5, "t_end": 5, "n_small": 552, "n_large": 69, "slab_top": 36,
                                  "out": str(tmp_path / "seg")},
                    workdir=deck.parent).run_deck()
    g, _ = run.gravity()
    np.testing.assert_allclose(g, [np.sin(np.radians(26)), 0, -np.cos(np.radians(26))], rtol=1e-12)
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 25, 131)), cg.Gaussian(0.5), gravity=g,
                              fields=["density", "stress_contact", "stress_boundary", "ifd"])
    mix = SpeciesCoarseGrainer(coarse, ["1", "3"], SpeciesByType([1, 3]))
    run.attach(25)
    seen = []
    avg = run.sample(cg.TimeAverage(mix), 200, 25, boundary=lambda run, ids, types: types == 2,
                     check=lambda s: seen.append(force_balance(s, g)))
    run.close()
    assert max(r / s for r, _, s in seen) < 1e-10, seen
    f = avg.result()
    tol = 1e-12
    np.testing.assert_allclose(f["density_species"].sum(0), f["density"], rtol=0, atol=tol * f["density"].max())
    contact = f["stress_contact"] + f["stress_boundary"]
    per = (f["stress_contact_species"] + f["stress_boundary_species"]).sum(0)
    np.testing.assert_allclose(per, contact, rtol=0, atol=tol * np.abs(contact).max())
    t = f["ifd_partner"]
    np.testing.assert_allclose(t[1, 0], -t[0, 1], rtol=0, atol=tol * np.abs(t).max())
    assert np.abs(t[1, 0]).max() > 0.05 * np.abs(t).max()
    # the deck writes its restart at t_avg where `out` says, and nothing else
    assert [p.name for p in tmp_path.iterdir()] == ["seg_t5.restart"]


def test_cli_species_with_windows_and_standard_errors(dumps, tmp_path):
    """--species with --window K: each output is the species' time average over its window (as
    SpeciesCoarseGrainer's TimeAverage of those snapshots, to 1e-12: summation order only); with
    --sem: every species field gets its <field>_sem of the same shape, equal to the run API's
    Recording with StandardError on the same species, and the means are those without --sem."""
    from cgpost.series import Recording, StandardError

    d, snaps, g = dumps
    common = [d / "atoms.dump", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--quiet",
              "--grid", "z=0:8:41", "--gravity", "0.3,0,-1", "--fields", "density,velocity,stress,ifd",
              "--species", "types"]
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(0, 8, 41)), cg.Gaussian(W), gravity=g,
                              fields=["density", "velocity", "stress", "ifd"])
    species = SpeciesCoarseGrainer(coarse, ["1", "3"], SpeciesByType([1, 3]))
    k = 2
    assert main([str(a) for a in common + ["-o", tmp_path / "w.h5", "--window", str(k)]]) == 0
    names = ["density_species", "velocity_species", "stress_species", "ifd_species", "ifd_partner", "density"]
    with h5py.File(tmp_path / "w.h5") as h5:
        n_out = -(-len(snaps) // k)
        for w in range(n_out):
            avg = cg.TimeAverage(species)
            for s in snaps[w * k:(w + 1) * k]:
                avg.add(s)
            ref = avg.result()
            for name in names:
                assert h5[name].shape == (n_out,) + ref[name].shape, name
                np.testing.assert_allclose(h5[name][w], ref[name], rtol=1e-12,
                                           atol=1e-13 * max(np.abs(ref[name]).max(), 1e-300), err_msg=f"{name} {w}")
    assert main([str(a) for a in common + ["-o", tmp_path / "m.h5", "--sem"]]) == 0
    assert main([str(a) for a in common + ["-o", tmp_path / "plain.h5"]]) == 0
    rec = cg.CoarseGrain(snaps, coarse=species).run(verbose=False, average=Recording(species, [StandardError()]))
    with h5py.File(tmp_path / "m.h5") as h5, h5py.File(tmp_path / "plain.h5") as plain:
        for name in names:
            np.testing.assert_array_equal(h5[name][()], plain[name][()])
            assert h5[f"{name}_sem"].shape == h5[name].shape, name
            want = rec.results[f"{name}_sem"]
            np.testing.assert_allclose(h5[f"{name}_sem"][()], want, rtol=1e-9,
                                       atol=1e-12 * max(np.abs(want).max(), 1e-300), err_msg=name)
