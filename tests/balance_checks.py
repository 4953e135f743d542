"""Checks shared by the LAMMPS tests (test_lammps.py, test_situations.py).

* :func:`closed_form_balance` / :func:`check_static`: the lithostatic balance
  of a depth profile at rest, σαa(z) = ∫_z^∞ (tα + bα) dz, to the bound set by
  the measured residual forces and kinetic stress;
* :func:`contact_virial`: −Σ f ⊗ r over all contacts, computed from the raw
  contact list and the positions (not through the engine's classification);
* :func:`integrate`: ∫ field dV on a grid that reaches past every particle and
  contact point by the kernel's cutoff.
"""
from __future__ import annotations

import numpy as np

import cgpost as cg


def closed_form_balance(snap, coarse, axis):
    """Exact right-hand sides of the static balance in a depth profile along
    ``axis`` (averaged over the others): with Φ the kernel's cumulative 1D
    profile and A the averaged area,

        B(z) = ∫_z^∞ b dz = Σᵢ mᵢ g (1 − Φ(z − zᵢ)) / A,
        T(z) = ∫_z^∞ t dz = Σᵢₖ fᵢₖ (1 − Φ(z − cᵢₖ)) / A,
        R(z) = Σᵢ rᵢ (1 − Φ(z − zᵢ)) / A,  rᵢ = Σ contact forces on i + mᵢ g,

    so that, exactly, σ′αa = B − R + σᵏαa and σαa = B + T − R + σᵏαa.
    Wall contacts (id2 = WALL) are flow–boundary contacts at their contact
    points, so T includes every wall's IFD."""
    grid, kernel = coarse.grid, coarse.kernel
    z = grid.coords[0]
    area = np.prod([snap.box.lengths[a] for a in grid.averaged_axes(snap.box)])
    r = snap.box.wrap(snap.positions)
    flow = ~snap.boundary
    tail = lambda pts: 1.0 - kernel.cumulative(np.clip(z[:, None] - pts[None, :], -kernel.cutoff, kernel.cutoff))
    B = tail(r[flow, axis]) @ (snap.masses[flow, None] * coarse.gravity) / area
    cc = cg.classify_contacts(snap, positions=r)
    T = tail(cc.fb_point[:, axis]) @ cc.fb_force / area
    resid = np.zeros((snap.n_particles, 3))
    np.add.at(resid, cc.ff_i, cc.ff_force)
    np.add.at(resid, cc.ff_j, -cc.ff_force)
    np.add.at(resid, cc.fb_i, cc.fb_force)
    resid += snap.masses[:, None] * coarse.gravity
    R = tail(r[flow, axis]) @ resid[flow] / area
    return B, T, R, resid[flow]


def check_static(snap, coarse, axis, extended=True, static_enough=1e-3):
    """Assert the lithostatic balance of a packing at rest, profile along ``axis``.

    σaa(z) = ∫_z^∞ (ta + ba) dz (and, if ``extended``, σ′aa(z) = ∫_z^∞ ba dz)
    to the bound set by what was measured: the only error terms are the
    residual forces rᵢ (Σᵢ|rᵢa|/A bounds R) and the kinetic stress; the
    packing must be static enough for that bound to be below
    ``static_enough`` of the weight.  The closed forms including R are then
    checked to rounding (the identity itself).  ``extended=False`` where σ′
    is not meaningful (a wall contact whose lever has no component along
    ``axis``: a vertical side wall, paper §2.5).

    Returns (fields, bound / weight, identity residual / weight)."""
    f = coarse.compute(snap)
    B, T, R, resid = closed_form_balance(snap, coarse, axis)
    weight = np.abs(B).max()
    kin = np.abs(f.stress_kinetic[:, axis, axis]).max()
    area = np.prod([snap.box.lengths[a] for a in coarse.grid.averaged_axes(snap.box)])
    bound = np.abs(resid[:, axis]).sum() / area + kin
    assert bound < static_enough * weight, (bound, weight)
    s = f.stress[:, axis, axis]
    np.testing.assert_allclose(s, B[:, axis] + T[:, axis], rtol=0, atol=bound + 1e-12 * weight)
    identity = np.abs(s - f.stress_kinetic[:, axis, axis] - (B + T - R)[:, axis]).max()
    if extended:
        np.testing.assert_allclose(f.stress_extended[:, axis, axis], B[:, axis], rtol=0,
                                   atol=bound + 1e-12 * weight)
        # the closed form including R is exact (rounding): the identity itself, at rest
        identity = max(identity, np.abs(f.stress_extended[:, axis, axis] - f.stress_kinetic[:, axis, axis]
                                        - (B - R)[:, axis]).max())
    assert identity < 1e-11 * weight, (identity, weight)
    return f, bound / weight, identity / weight


def contact_virial(snap):
    """−Σ f ⊗ r over all contacts of ``snap`` [force·length], from the raw list:
    a flow–flow contact with its branch rᵢⱼ = x(id1) − x(id2) (minimum image),
    a wall contact (id2 = WALL) with aᵢₖ = rᵢ − cᵢₖ.  Only walls serve as
    boundaries here (no boundary particles)."""
    assert not snap.boundary.any()
    con = snap.contacts
    row = {int(i): k for k, i in enumerate(snap.ids)}
    i1 = np.array([row[int(i)] for i in con.id1], int)
    wall = con.id2 == cg.WALL
    lever = np.empty((len(con), 3))
    i2 = np.array([row[int(i)] for i in con.id2[~wall]], int)
    lever[~wall] = snap.positions[i1[~wall]] - snap.positions[i2]
    lever[wall] = snap.positions[i1[wall]] - con.point[wall]
    L = snap.box.lengths
    per = snap.box.periodic
    lever[:, per] -= L[per] * np.round(lever[:, per] / L[per])
    return -np.einsum("ka,kb->ab", con.force, lever)


def integrate(field, grid, box):
    """∫ field dV: the trapezoid sum over the resolved axes (the field is zero
    at the ends: the grid reaches past everything by the cutoff), times the
    lengths of the averaged axes."""
    steps = [c[1] - c[0] for c in grid.coords]
    avg = np.prod([box.lengths[a] for a in grid.averaged_axes(box)])
    return field.sum(axis=tuple(range(grid.dim))) * np.prod(steps) * avg
