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
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

import cgpost as cg
from cgpost.dumps import atoms_snapshot, concat_contacts, contacts_from_frame, wall_array_contacts
from cgpost.lammps_run import LammpsRun
from cgpost.read import read_frames

from balance_checks import check_static, contact_virial, integrate

DECKS = Path(__file__).resolve().parent / "decks"
W = 0.25
SMOOTH = cg.Gaussian(W, cutoff=8 * W)
H = 0.1  # grid spacing, < W / 1.5


def run_deck(deck, prefix, dimension, **variables):
    """Run a deck with dumps to ``prefix``; returns the kinetic energy per particle it ended with."""
    run = LammpsRun(deck, {"dump": "yes", "out": prefix, **variables}, dimension=dimension, decks=DECKS).run_deck()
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
    scale = np.abs(virial).max()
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


REPORT = {}


# -- 1. a pour onto a flat wall/gran floor, settled ------------------------------------------------

@pytest.fixture(scope="module")
def floor3d(tmp_path_factory):
    prefix = str(tmp_path_factory.mktemp("floor3d") / "floor3d")
    ke = run_deck("floor3d.in", prefix, 3)
    (snap,) = snapshots(prefix, ["wall_floor"], 3)
    return ke, snap, prefix


def test_floor3d_integrals(floor3d):
    ke, snap, _ = floor3d
    coarse = cg.CoarseGrainer(cg.Grid((2,), (axis_grid(snap.box, 2),)), SMOOTH, gravity=(0, 0, -1))
    REPORT["floor3d integrals"] = check_integrals(snap, coarse)


def test_floor3d_lithostatic_balance(floor3d):
    ke, snap, _ = floor3d
    assert ke < 1e-10 and snap.n_particles == 100
    coarse = cg.CoarseGrainer(cg.Grid((2,), (axis_grid(snap.box, 2),)), SMOOTH, gravity=(0, 0, -1),
                              ray_direction=(0, 0, -1))
    f, rel, ident = check_static(snap, coarse, axis=2)
    REPORT["floor3d balance"] = (rel, ident)
    print(REPORT)
