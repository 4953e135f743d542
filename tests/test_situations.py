"""Real situations run in LAMMPS (PyPI build) from the decks in tests/decks/.

Each deck writes full-precision dumps (%.17g) of atoms, contacts (compute
pair/local + property/local) and the per-atom array of every wall fix with
the ``contacts`` keyword; the tests read them with the library
(``cgpost.read.read_frames``, ``cgpost.dumps``) and check

* ∫ρ dV = Σm on a grid reaching past the walls by the kernel's cutoff;
* ∫(σᵇ + σʷ) dV = −Σ f ⊗ r over all contacts, flow–flow with rᵢⱼ and wall
  with aᵢₖ = rᵢ − cᵢₖ (paper Eq. 22: exact, so rounding);
* at rest, the lithostatic balance σzz(z) = ∫_z^∞ (t_z + b_z) dz (y in 2D),
  to the bound set by the measured residual forces and kinetic stress
  (balance_checks.check_static);
* with atoms inserted during the run, that the count changes and the
  averaged ∫ρ dV is the mean Σm.

Integrals use a Gaussian cut at 8 widths on a grid of spacing ≤ w/1.5: the
kernel is smooth to e^-32 ≈ 1e-14 of its peak at the cutoff and the
trapezoid rule integrates it with an error below e^(−2π²w²/h²) < 1e-19
(tests/test_balance.py), so the integral identities are exact to rounding:
a sum of a few thousand terms, tolerance 1e-12 (relative) for ∫ρ and 1e-11
of the largest virial component for the stresses.

The settled decks' default seeds are ones that settle in 110–175 thousand
steps (about 1–4 s each here); settling time varies by 2–3× with the seed
(docs/LAMMPS-NOTES.md), the criterion (kinetic energy per particle < 1e-10)
does not.
"""
from __future__ import annotations

import math
from pathlib import Path

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.dumps import atoms_snapshot, concat_contacts, contacts_from_frame, wall_array_contacts
from cgpost.cli import main as cgpost_main
from cgpost.lammps_run import LammpsRun
from cgpost.read import read_frames
from compare import assert_fields_close

from balance_checks import check_static, contact_virial, integrate

DECKS = Path(__file__).resolve().parent / "decks"
W = 0.25
SMOOTH = cg.Gaussian(W, cutoff=8 * W)
H = 0.1  # grid spacing, < W / 1.5


def run_deck(deck, prefix, dimension, **variables):
    """Run a deck with dumps to ``prefix``; returns the kinetic energy per particle it ended with."""
    run = LammpsRun(DECKS / deck, {"dump": "yes", "out": prefix, **variables}, workdir=DECKS).run_deck()
    ke = run.lmp.extract_variable("ke_per")
    run.close()
    return ke


def wall_frames(path):
    for frame in read_frames(path):
        cols = [c for c in frame.columns if c != "id"]
        assert len(cols) == 8, frame.columns
        yield frame.timestep, wall_array_contacts(frame.column("id"), np.stack([frame.column(c) for c in cols], 1))


def snapshots(prefix, walls, dimension, with_walls=True):
    """Snapshots (atoms + pair contacts + wall contacts) of a deck's dumps, frame by frame."""
    atoms = read_frames(prefix + ".atoms")
    pairs = read_frames(prefix + ".contacts")
    wall_streams = [wall_frames(f"{prefix}.{w}") for w in walls]
    out = []
    for a, p, *ws in zip(atoms, pairs, *wall_streams):
        assert a.timestep == p.timestep and all(t == a.timestep for t, _ in ws)
        snap = atoms_snapshot(a, dimension=dimension)
        parts = [contacts_from_frame(p)] + ([c for _, c in ws] if with_walls else [])
        snap.contacts = concat_contacts(parts)
        out.append(snap)
    return out


def axis_grid(box, axis, top=None):
    """Grid along ``axis`` from the box's lower face to ``top`` (default the upper face), reaching past
    both by the cutoff."""
    lo = box.lo[axis] - SMOOTH.cutoff
    hi = (box.hi[axis] if top is None else top) + SMOOTH.cutoff
    n = int(math.ceil((hi - lo) / H)) + 1
    return np.linspace(lo, hi, n)


def check_integrals(snap, coarse, walls_matter=True):
    """∫ρ dV = Σm and ∫(σᵇ + σʷ) dV = −Σ f⊗r; returns the two relative residuals."""
    f = coarse.compute(snap)
    mass = snap.masses.sum()
    res_mass = abs(integrate(f.density, coarse.grid, snap.box) - mass) / mass
    virial = contact_virial(snap)
    got = integrate(f.stress_contact + f.stress_boundary, coarse.grid, snap.box)
    scale = np.abs(virial).max() if len(snap.contacts) else 1.0  # no contact yet: both are zero
    res_virial = np.abs(got - virial).max() / scale
    assert res_mass < 1e-12, res_mass
    assert res_virial < 1e-11, (res_virial, got, virial)
    if walls_matter:  # the test can fail: the walls' part is far above the tolerance
        no_walls = contact_virial(_without_walls(snap))
        assert np.abs(no_walls - virial).max() > 1e-3 * scale
    return res_mass, res_virial


def _without_walls(snap):
    import copy
    s = copy.copy(snap)
    keep = snap.contacts.id2 != cg.WALL
    c = snap.contacts
    s.contacts = cg.Contacts(c.id1[keep], c.id2[keep], c.force[keep],
                             branch=None if c.branch is None else c.branch[keep],
                             point=None if c.point is None else c.point[keep])
    return s



def depth_coarse(box, axis, gravity, extended=True, top=None):
    grid = cg.Grid((axis,), (axis_grid(box, axis, top),))
    ray = tuple(-1.0 if a == axis else 0.0 for a in range(3)) if extended else None
    return cg.CoarseGrainer(grid, SMOOTH, gravity=gravity, ray_direction=ray,
                            fields=None if extended else [f for f in cg.FIELDS if "extended" not in f])


SETTLED = {  # deck: (dimension, wall fixes, gravity axis, σ′ meaningful, particles created)
    "floor3d": (3, ["wall_floor"], 2, True, 100),
    "drum": (3, ["wall_drum"], 2, False, 78),
    "pour2d": (2, ["wall_side", "wall_floor"], 1, False, 60),
    "poly3d": (3, ["wall_x", "wall_y", "wall_floor"], 2, False, 60),
}


@pytest.fixture(scope="module", params=sorted(SETTLED))
def settled(request, tmp_path_factory):
    name = request.param
    dim, walls, axis, extended, n = SETTLED[name]
    prefix = str(tmp_path_factory.mktemp(name) / name)
    ke = run_deck(name + ".in", prefix, dim)
    (snap,) = snapshots(prefix, walls, dim)
    return name, ke, snap, prefix


def test_settled_integrals(settled):
    """∫ρ dV = Σm and ∫(σᵇ + σʷ) dV = −Σ f⊗r (flow–flow with rᵢⱼ, walls with
    aᵢₖ = rᵢ − cᵢₖ at their dumped contact points) for each settled deck, on
    a depth profile reaching past the floor (and the top of the box) by the
    cutoff.  Exact identities, so rounding: 1e-12 and 1e-11 (module
    docstring); poly3d's radii span [0.4, 0.6]; and the walls' share of the virial is above 1e-3 of it, so
    dropping the wall contacts would fail the test."""
    name, ke, snap, _ = settled
    dim, walls, axis, extended, n = SETTLED[name]
    g = np.zeros(3)
    g[axis] = -1.0
    REPORT[name + " integrals"] = check_integrals(snap, depth_coarse(snap.box, axis, g, extended))
    if name == "poly3d":  # radii uniform in [0.4, 0.6], density 6/π: m = d³
        r = snap.radii
        assert 0.4 <= r.min() < 0.42 and 0.58 < r.max() <= 0.6
        np.testing.assert_allclose(snap.masses, (2 * r) ** 3, rtol=1e-12)


def test_settled_lithostatic_balance(settled):
    """At rest (the deck's loop stopped at kinetic energy per particle < 1e-10
    m g d): σaa(z) = ∫_z^∞ (ta + ba) dz along the gravity axis a (z; y in 2D),
    with t the IFD of every wall (floor, side walls and, for the drum, the
    cylinder, whose contacts carry the weight partly by friction), to the
    bound set by the measured residual forces and kinetic stress, which must be
    below 1e-3 of the weight (check_static); the closed form with the
    residual forces R is an identity (1e-11).  σ′aa = ∫_z^∞ ba dz is checked
    too where σ′ is finite: only the flat floor; the drum and the boxes with
    side walls have wall contacts whose levers have no component along a,
    where σ′ is infinite (§2.5, cgpost raises SingularStressError)."""
    name, ke, snap, _ = settled
    dim, walls, axis, extended, n = SETTLED[name]
    assert ke < 1e-10 and snap.n_particles == n
    g = np.zeros(3)
    g[axis] = -1.0
    wall = snap.contacts.id2 == cg.WALL
    assert wall.sum() >= 5 and (~wall).sum() >= snap.n_particles  # walls and pairs both carry load
    f, rel, ident = check_static(snap, depth_coarse(snap.box, axis, g, extended), axis=axis, extended=extended)
    REPORT[name + " balance"] = (rel, ident)


def test_settled_balance_fails_without_walls(settled):
    """The balance test can fail: without the wall contacts the weight is not
    carried (σ at the floor misses ∫ t), far beyond check_static's bound."""
    name, ke, snap, _ = settled
    dim, walls, axis, extended, n = SETTLED[name]
    g = np.zeros(3)
    g[axis] = -1.0
    with pytest.raises(AssertionError):
        check_static(_without_walls(snap), depth_coarse(snap.box, axis, g, False), axis=axis, extended=False)


# -- 5. atoms inserted during the run (fix pour) ---------------------------------------------------

@pytest.fixture(scope="module")
def insert3d(tmp_path_factory):
    prefix = str(tmp_path_factory.mktemp("insert3d") / "insert3d")
    run_deck("insert3d.in", prefix, 3)
    return snapshots(prefix, ["wall_floor"], 3), prefix


def test_insertion_changes_the_atom_count_and_conserves_mass(insert3d):
    """fix pour inserts batches during the sampled run: the atom count differs
    between samples (0 at step 0, then 20, 40, 53, 54).  Per sample ∫ρ dV = Σm and
    ∫(σᵇ + σʷ) dV = −Σ f⊗r (rounding, as for the settled decks); the
    TimeAverage of the samples gives ∫ρ̄ dV = mean Σm and
    ∫(σ̄ᵇ + σ̄ʷ) dV = the mean virial, to the same rounding."""
    snaps, _ = insert3d
    counts = [s.n_particles for s in snaps]
    assert len(snaps) == 31 and counts[0] == 0 and len(set(counts)) >= 4, counts
    assert counts == sorted(counts)  # nothing lost: the floor holds them
    box = snaps[0].box
    coarse = depth_coarse(box, 2, (0, 0, -1), extended=False)
    avg = cg.TimeAverage(coarse)
    virials = []
    for s in snaps:
        avg.add(s)
        if s.n_particles:
            check_integrals(s, coarse, walls_matter=False)
        virials.append(contact_virial(s))
    mean = avg.result()
    mean_mass = np.mean([s.masses.sum() for s in snaps])
    res_mass = abs(integrate(mean.density, coarse.grid, box) - mean_mass) / mean_mass
    assert res_mass < 1e-12
    vir = np.mean(virials, axis=0)
    got = integrate(mean.stress_contact + mean.stress_boundary, coarse.grid, box)
    res_vir = np.abs(got - vir).max() / np.abs(vir).max()
    assert res_vir < 1e-11
    assert sum(np.any(s.contacts.id2 == cg.WALL) for s in snaps) >= 5  # the first batch is on the floor
    REPORT["insert3d"] = (counts, res_mass, res_vir)


# -- the cgpost command on the same dumps -----------------------------------------------------------

def cli_equals_library(prefix, walls, dim, snaps, axis, extended, tmp_path):
    """cgpost ATOMS CONTACTS --wall-contacts WALL ... gives the library's time
    average of the same snapshots (1e-12).  The grid lies inside the box: the
    command still refuses a grid outside it (check_in)."""
    box = snaps[0].box
    lo, hi = float(box.lo[axis]), float(box.hi[axis])
    n = int(round((hi - lo) / H)) + 1
    g = np.zeros(3)
    g[axis] = -1.0
    fields = list(cg.FIELDS) if extended else [f for f in cg.FIELDS if "extended" not in f]
    coarse = cg.CoarseGrainer(cg.Grid.linspace(**{"xyz"[axis]: (lo, hi, n)}), SMOOTH, gravity=g, fields=fields,
                              ray_direction=tuple(g) if extended else None)
    avg = cg.TimeAverage(coarse)
    for snap in snaps:
        avg.add(snap)
    ref = avg.result()
    out = tmp_path / "cli.h5"
    args = [prefix + ".atoms", prefix + ".contacts", "-o", str(out), "--width", repr(W), "--cutoff", repr(8 * W),
            "--gravity", ",".join(repr(float(x)) for x in g), "--grid", f"{'xyz'[axis]}={lo!r}:{hi!r}:{n}",
            "--fields", ",".join(fields), "--quiet"]
    if extended:
        args += ["--extended-lines", "down"]
    for w in walls:
        args += ["--wall-contacts", f"{prefix}.{w}"]
    assert cgpost_main(args) == 0
    with h5py.File(out) as h5:
        assert list(h5.attrs["timesteps"]) == [s.timestep for s in snaps]
        assert h5.attrs["dimension"] == dim
        assert_fields_close(h5, ref, rtol=1e-12, atol=1e-12, names=fields)
    return ref


def test_settled_cli_equals_library(settled, tmp_path):
    """The command on each settled deck's dumps (atoms, contacts, every wall
    fix's array) equals the library path, to 1e-12 (both parse %.17g exactly
    and sum the same terms)."""
    name, ke, snap, prefix = settled
    dim, walls, axis, extended, n = SETTLED[name]
    ref = cli_equals_library(prefix, walls, dim, [snap], axis, extended, tmp_path)
    assert np.abs(ref.ifd[..., axis]).max() > 0  # the walls were read


def test_insertion_cli_equals_library(insert3d, tmp_path):
    """The command on the insertion dumps (31 frames, atom count 0 → 54, the
    first frame empty) equals the library's time average (1e-12)."""
    snaps, prefix = insert3d
    cli_equals_library(prefix, ["wall_floor"], 3, snaps, 2, False, tmp_path)


REPORT = {}


def teardown_module():
    for k, v in REPORT.items():
        print(k, v)
