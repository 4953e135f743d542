"""Contacts in periodic boxes narrower than a contact: the minimum image must be the contact's.

cgpost takes a contact's branch vector as the minimum image of r₁ − r₂ (a given one is mapped to
its minimum image too). Where a periodic length L is below twice a radii sum R = r₁ + r₂, a
particle can touch two images of its partner — or its own image, in a quasi-2D slab thinner than a
diameter — and the minimum image is then not always the contact's: the stress would silently lose
or misplace that contact's f ⊗ r. Such a contact is refused (ValueError from the classification;
from dump files `cgpost: error: FILE: timestep T: ...` and exit 2), every other one is classified
as before. The boxes and configurations are generated; the test's own count of the images of each
partner within R (by brute force over images −3..3) says which contacts must be refused.
"""
import subprocess
import sys

import numpy as np
import pytest
from dumpfiles import write_pair

import cgpost as cg
from cgpost.classify import classify_contacts


def images_within(r1, r2, R, box):
    """How many periodic images of r2 are closer than R to r1 (brute force)."""
    L = box.lengths
    shifts = [range(-3, 4) if box.periodic[a] else [0] for a in range(3)]
    n = 0
    for i in shifts[0]:
        for j in shifts[1]:
            for k in shifts[2]:
                d = r1 - (r2 + np.array([i, j, k]) * L)
                n += np.dot(d, d) < R * R
    return n


def generated(seed):
    """A slab periodic in x and y, thin along y (0.3 to 2.5 diameters), particles of diameter 1
    (some 0.6) and contacts between pairs nearer than R by their minimum image, some listed as
    contacts of a particle with itself."""
    rng = np.random.default_rng(seed)
    Ly = rng.uniform(0.3, 2.5)
    box = cg.Box([0, 0, 0], [6.0, Ly, 6.0], [True, True, False])
    n = 30
    pos = rng.uniform([0, 0, 1], [6.0, Ly, 5.0], (n, 3))
    radii = np.where(rng.uniform(size=n) < 0.3, 0.3, 0.5)
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)
             if np.linalg.norm(box.minimum_image(pos[i] - pos[j])) < radii[i] + radii[j]]
    if rng.uniform() < 0.3:
        k = int(rng.integers(n))
        pairs.append((k, k))
    pairs = np.array(pairs, np.int64).reshape(-1, 2)
    boundary = rng.uniform(size=n) < 0.2
    snap = cg.Snapshot(box, ids=np.arange(1, n + 1), positions=pos, masses=np.ones(n), radii=radii,
                       boundary=boundary, types=np.where(boundary, 2, 1),
                       contacts=cg.Contacts(pairs[:, 0] + 1, pairs[:, 1] + 1, rng.normal(size=(len(pairs), 3))))
    return snap, pairs


def must_refuse(snap, pairs):
    """The first contact the classification must refuse, by the brute-force count, or None: a
    particle with itself, or a pair (not both boundary: those enter no field) with two images near."""
    for i, j in pairs:
        if snap.boundary[i] and snap.boundary[j]:
            continue
        if i == j or images_within(snap.positions[i], snap.positions[j], snap.radii[i] + snap.radii[j],
                                   snap.box) > 1:
            return i, j
    return None


@pytest.mark.parametrize("fast", [False, True], ids=["numpy", "compiled"])
def test_contacts_through_two_images_are_refused_and_no_other(fast):
    from cgpost import compiled

    refused = kept = 0
    for seed in range(300):
        snap, pairs = generated(seed)
        bad = must_refuse(snap, pairs)
        if bad is None:
            cc = classify_contacts(snap, fast=compiled if fast else None)
            assert len(cc.ff_i) + len(cc.fb_i) + cc.n_boundary_boundary == len(pairs)
            kept += 1
            continue
        with pytest.raises(ValueError, match="with itself|two periodic images") as err:
            classify_contacts(snap, fast=compiled if fast else None)
        refused += 1
        assert "minimum image" in str(err.value)
    assert refused > 30 and kept > 30, (refused, kept)  # both outcomes well represented


def test_a_self_contact_names_its_particle_and_why():
    box = cg.Box([0, 0, 0], [4, 0.8, 4], [True, True, False])
    contacts = cg.Contacts([1, 1], [1, 2], [[0, 1.0, 0], [1.0, 0, 0]])
    snap = cg.Snapshot(box, ids=[1, 2], positions=[[1, 0.4, 2], [2, 0.4, 2]], masses=[1, 1], radii=[0.5, 0.5],
                       contacts=contacts)
    with pytest.raises(ValueError, match=r"particle 1 with itself: it touches its own periodic image \(the box "
                                         r"is 0.8 long along y"):
        cg.CoarseGrainer(cg.Grid.linspace(z=(0, 4, 5)), cg.Gaussian(0.5)).compute(snap)
    wide = cg.Box([0, 0, 0], [4, 4, 4], [True, True, False])
    snap = cg.Snapshot(wide, ids=[1, 2], positions=[[1, 0.4, 2], [2, 0.4, 2]], masses=[1, 1], radii=[0.5, 0.5],
                       contacts=contacts)
    with pytest.raises(ValueError, match="particle 1 with itself: no periodic image of it is that near"):
        cg.CoarseGrainer(cg.Grid.linspace(z=(0, 4, 5)), cg.Gaussian(0.5)).compute(snap)


def test_the_command_refuses_a_slab_thinner_than_a_contact(tmp_path):
    """The first generated slab with a contact to refuse, as dump files: the command says so in one
    line naming the file and the timestep, exit 2, no output."""
    snap, _ = next((s, p) for s, p in map(generated, range(100)) if must_refuse(s, p) is not None)
    snap.timestep = 100
    snap.forces = np.zeros((snap.n_particles, 3))
    write_pair(tmp_path, [snap])
    out = tmp_path / "out.h5"
    proc = subprocess.run([sys.executable, "-m", "cgpost.cli", str(tmp_path / "a.dump"), str(tmp_path / "c.dump"),
                           "--width", "0.5", "--boundary-types", "2", "-o", str(out), "--quiet"],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"cgpost: error: {tmp_path / 'a.dump'}"), lines
    assert "timestep 100" in lines[0] and "minimum image" in lines[0]
    assert not out.exists()


@pytest.mark.parametrize("fast", [False, True], ids=["numpy", "compiled"])
def test_a_particle_id_0_and_wall_contacts_are_refused_together(fast):
    """id2 = 0 marks a wall contact: with a particle whose id is 0, a contact naming it second would be
    read as a wall contact (its force on the wall, its partner's position ignored). Generated
    snapshots, ids from 0 or from 1, with and without wall contacts: refused exactly when both."""
    from cgpost import compiled

    outcomes = set()
    for seed in range(60):
        rng = np.random.default_rng(seed)
        snap, pairs = generated(seed + 1000)
        n = snap.n_particles
        first = int(rng.integers(0, 2))  # ids from 0 or from 1
        ids = np.arange(first, first + n)
        n_wall = int(rng.integers(0, 3))
        keep = pairs[:, 0] != pairs[:, 1]
        id1 = np.r_[ids[pairs[keep, 0]], ids[rng.choice(np.flatnonzero(~snap.boundary), n_wall)]]  # flow on walls
        id2 = np.r_[ids[pairs[keep, 1]], np.zeros(n_wall, np.int64)]
        points = np.r_[np.full((keep.sum(), 3), np.nan), rng.uniform(0, 1, (n_wall, 3))]
        wide = cg.Box([0, 0, 0], [6.0, 6.0, 6.0], [True, True, False])  # no image ambiguity
        s = cg.Snapshot(wide, ids=ids, positions=snap.positions, masses=snap.masses, radii=snap.radii,
                        boundary=snap.boundary, contacts=cg.Contacts(id1, id2, rng.normal(size=(len(id1), 3)),
                                                                     point=points))
        both = first == 0 and n_wall > 0
        outcomes.add(both)
        if both:
            with pytest.raises(ValueError, match="particle id 0 is also the mark of a wall contact"):
                classify_contacts(s, fast=compiled if fast else None)
        else:
            cc = classify_contacts(s, fast=compiled if fast else None)
            assert int(np.sum(cc.fb_k < 0)) == n_wall
    assert outcomes == {True, False}
