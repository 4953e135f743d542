"""Random DEM-like systems for the engine tests (no LAMMPS needed)."""
from __future__ import annotations

import numpy as np

import cgpost as cg


def random_system(
    seed=0,
    n_flow=40,
    n_base=15,
    lengths=(6.0, 5.0, 8.0),
    periodic=(True, True, False),
    dimension=3,
    gravity=(0.3, 0.0, -1.0),
    give_branch=False,
    give_points=False,
    reach=0.3,
    base_top=2.0,
):
    """Flow particles (radius 0.5) above a layer of boundary particles
    (radius 1.0), with contacts between all pairs closer than R₁ + R₂ + reach
    (minimum image) carrying random forces, listed in random order so that
    some flow–boundary contacts name the boundary particle first.  The total
    force on each particle is the sum of its contact forces plus m g.
    """
    rng = np.random.default_rng(seed)
    L = np.asarray(lengths, float)
    box = cg.Box([0, 0, 0], L, periodic, dimension=dimension)
    n = n_flow + n_base
    pos = np.empty((n, 3))
    if dimension == 3:
        pos[:n_base] = rng.uniform([0, 0, 1.0], [L[0], L[1], base_top], (n_base, 3))
        pos[n_base:] = rng.uniform([0, 0, 2.0], [L[0], L[1], L[2] - 2.0], (n_flow, 3))
    else:
        pos[:n_base] = np.c_[rng.uniform(0, L[0], n_base), rng.uniform(1.0, 2.0, n_base), np.zeros(n_base)]
        pos[n_base:] = np.c_[rng.uniform(0, L[0], n_flow), rng.uniform(2.0, L[1] - 2.0, n_flow), np.zeros(n_flow)]
    radii = np.r_[np.full(n_base, 1.0), np.full(n_flow, 0.5)]
    masses = rng.uniform(0.5, 2.0, n)
    vel = rng.normal(size=(n, 3))
    if dimension == 2:
        vel[:, 2] = 0
    ids = rng.permutation(np.arange(1, n + 1) * 3 + 7)  # unsorted, non-contiguous
    boundary = np.r_[np.ones(n_base, bool), np.zeros(n_flow, bool)]

    d = box.minimum_image(pos[:, None, :] - pos[None, :, :])
    dist = np.linalg.norm(d, axis=-1)
    ii, jj = np.nonzero(np.triu(dist < radii[:, None] + radii[None, :] + reach, k=1))
    flip = rng.random(ii.size) < 0.5
    a, b = np.where(flip, jj, ii), np.where(flip, ii, jj)
    order = rng.permutation(a.size)
    a, b = a[order], b[order]
    force = rng.normal(size=(a.size, 3))
    if dimension == 2:
        force[:, 2] = 0
    total = np.zeros((n, 3))
    np.add.at(total, a, force)
    np.add.at(total, b, -force)
    g = np.asarray(gravity, float)
    total += masses[:, None] * g
    branch = box.minimum_image(pos[a] - pos[b]) if give_branch else None
    point = None
    if give_points:
        # a contact point anywhere between the two centres (not the sphere one)
        frac = rng.uniform(0.2, 0.8, a.size)[:, None]
        point = box.wrap(pos[a] - frac * box.minimum_image(pos[a] - pos[b]))
    contacts = cg.Contacts(ids[a], ids[b], force, branch=branch, point=point)
    snap = cg.Snapshot(
        box,
        ids=ids,
        positions=pos,
        masses=masses,
        velocities=vel,
        radii=radii,
        types=np.where(boundary, 2, 1),
        forces=total,
        boundary=boundary,
        contacts=contacts,
        timestep=1000,
    )
    return snap, g


def virial_sums(snap):
    """Right-hand sides of Eq. (22): −Σ fᵢⱼ⊗rᵢⱼ, −Σ fᵢₖ⊗aᵢₖ, Σ fᵢₖ."""
    cc = cg.classify_contacts(snap, positions=snap.box.wrap(snap.positions))
    return (
        -np.einsum("ka,kb->ab", cc.ff_force, cc.ff_branch),
        -np.einsum("ka,kb->ab", cc.fb_force, cc.fb_lever),
        cc.fb_force.sum(axis=0),
        cc,
    )
