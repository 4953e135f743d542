"""Flow or boundary: select fixed particles, and sort contacts accordingly.

The paper (§2.1) splits particles into N flowing and K fixed boundary
particles.  Contacts between two flowing particles feed the contact stress
σᵇ (17b); contacts between a flowing and a boundary particle (or a wall)
feed σʷ (20b), the IFD t (21) and σʷ′ (24); boundary–boundary contacts are
ignored.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .snapshot import WALL, Snapshot, ids_fit_a_table


def boundary_mask(types=None, ids=None, *, boundary_types=(), boundary_ids=()) -> np.ndarray:
    """Boolean mask of boundary particles, by type and/or by id.

    Parameters
    ----------
    types, ids : ndarray of int, shape (N,)
        Per-particle type and id (either may be omitted if not used).
    boundary_types, boundary_ids : iterable of int
        Types / ids that are fixed boundary particles.
    """
    n = len(types) if types is not None else len(ids)
    mask = np.zeros(n, bool)
    if len(boundary_types):
        mask |= np.isin(np.asarray(types), np.asarray(list(boundary_types)))
    if len(boundary_ids):
        mask |= np.isin(np.asarray(ids), np.asarray(list(boundary_ids)))
    return mask


@dataclass
class ClassifiedContacts:
    """Contacts split by kind, each oriented with the flowing particle first.

    Flow–flow (arrays of length n_ff):
        ``ff_i, ff_j`` particle indices, ``ff_force`` fᵢⱼ (on i from j),
        ``ff_branch`` rᵢⱼ = rᵢ − rⱼ (minimum image).
    Flow–boundary (length n_fb):
        ``fb_i`` flow index, ``fb_k`` boundary index (−1 for a wall),
        ``fb_force`` fᵢₖ (on the flow particle), ``fb_point`` cᵢₖ,
        ``fb_lever`` aᵢₖ = rᵢ − cᵢₖ (Eq. 18), ``fb_branch`` rᵢₖ (Eq. 23; for
        a wall, aᵢₖ, whose semi-infinite line serves Eq. 23 equally).
    """

    ff_i: np.ndarray
    ff_j: np.ndarray
    ff_force: np.ndarray
    ff_branch: np.ndarray
    fb_i: np.ndarray
    fb_k: np.ndarray
    fb_force: np.ndarray
    fb_point: np.ndarray
    fb_lever: np.ndarray
    fb_branch: np.ndarray
    n_boundary_boundary: int = 0


class IdIndex:
    """Row of each particle id, for looking up the ids a contact names.

    LAMMPS ids are mostly 1..N: then a lookup table (one gather) replaces the
    binary search, which at 10⁶ particles costs 50× more in cache misses."""

    def __init__(self, ids):
        ids = np.asarray(ids)
        self.size = ids.size
        self.table = None
        if ids_fit_a_table(ids):
            self.table = np.full(int(ids.max()) + 1, -1, np.intp)
            self.table[ids] = np.arange(ids.size)
        else:
            self.order = np.argsort(ids, kind="stable")
            self.ids_sorted = ids[self.order]

    def has(self, pid) -> bool:
        """Whether particle id ``pid`` is one of the ids."""
        if self.table is not None:
            return 0 <= pid < self.table.size and self.table[pid] >= 0
        k = int(np.searchsorted(self.ids_sorted, pid))
        return k < self.size and self.ids_sorted[k] == pid

    def rows(self, query, what="contact"):
        """Row indices of ``query`` ids; ValueError naming the first unknown id."""
        query = np.asarray(query)
        if query.size == 0:
            return np.zeros(0, np.intp)
        if self.size == 0:
            raise ValueError(f"{what} refers to particle id {int(query[0])}, which is not in the atom data")
        if self.table is not None:
            hi = self.table.size - 1
            inside = (query >= 0) & (query <= hi)
            rows = self.table[np.where(inside, query, 0)]
            found = inside & (rows >= 0)
        else:
            pos = np.minimum(np.searchsorted(self.ids_sorted, query), self.size - 1)
            found = self.ids_sorted[pos] == query
            rows = self.order[pos]
        if not np.all(found):
            bad = int(query[~found][0])
            raise ValueError(f"{what} refers to particle id {bad}, which is not in the atom data")
        return rows


def classify_contacts(snap: Snapshot, positions=None, index=None, fast=None) -> ClassifiedContacts:
    """Split ``snap.contacts`` into flow–flow and flow–boundary contacts.

    ``positions`` (wrapped into the box) default to ``snap.positions``;
    ``index``: an :class:`IdIndex` of ``snap.ids`` to reuse (a snapshot whose
    contacts are classified block by block), else built here.
    A contact that lists the boundary particle first is flipped: the force on
    the flow particle is minus the listed force, the branch is negated.
    ``fast``: :mod:`cgpost.compiled` to classify the contacts in one compiled
    pass (ids that fit a lookup table; the same arrays), or None.
    """
    box = snap.box
    r = snap.positions if positions is None else positions
    con = snap.contacts
    index = IdIndex(snap.ids) if index is None else index
    if index.has(WALL) and len(con) and np.any(con.id2 == WALL):
        raise ValueError(f"particle id {WALL} is also the mark of a wall contact (id2 = {WALL}): a contact naming "
                         f"particle {WALL} second cannot be told from a wall contact; number the particles from 1, "
                         f"as LAMMPS does")
    done = None
    if fast is not None and index.table is not None:
        done = fast.classify_pairs(index.table, con, WALL, snap.boundary, r, box,
                                   contact_index=con.branch is not None)
    if done is None:
        return _classified_by_numpy(snap, r, index)
    ff_i, ff_j, ff_force, ff_branch, ff_c, fb, n_flow_first, n_bb, n_wall = done
    _check_wall_points(con, n_wall > 0)
    if con.branch is not None:
        ff_branch = box.minimum_image(con.branch[ff_c])
    fb_force, fb_branch, fb_point, fb_lever = fast.flow_boundary_rows(fb, n_flow_first, r, con, snap.radii, box)
    fb_i, fb_k = np.ascontiguousarray(fb[:, 1]), np.ascontiguousarray(fb[:, 2])
    _check_images(snap, ff_i, ff_j, ff_branch, fb_i, fb_k, fb_branch)
    return ClassifiedContacts(ff_i=ff_i, ff_j=ff_j, ff_force=ff_force, ff_branch=ff_branch, fb_i=fb_i, fb_k=fb_k,
                              fb_force=fb_force, fb_point=fb_point, fb_lever=fb_lever, fb_branch=fb_branch,
                              n_boundary_boundary=n_bb)


def _check_images(snap, ff_i, ff_j, ff_branch, fb_i, fb_k, fb_branch):
    """Refuse contacts whose branch vector the minimum image cannot give.

    A contact's branch vector is the minimum image of r₁ − r₂ (a given one is
    mapped to its minimum image too): the contact's own only where no other
    periodic image of the partner is within the radii sum R = r₁ + r₂. Along a
    periodic axis of length L another image can be that near only if L < 2R, so
    the search runs only where L < 4 × the largest radius; a particle listed in
    contact with itself is refused always (its minimum image is itself). Without
    radii only that last test is made. ValueError naming the first such contact."""
    same = np.flatnonzero(ff_i == ff_j)
    box, radii = snap.box, snap.radii
    given = " (of a given branch vector too)" if snap.contacts.branch is not None else ""
    L = box.lengths
    if same.size:
        k = int(ff_i[same[0]])
        near = [a for a in np.flatnonzero(box.periodic) if radii is not None and L[a] < 2.0 * radii[k]]
        why = (f"it touches its own periodic image (the box is {L[near[0]]:.6g} long along {'xyz'[near[0]]}, "
               f"less than its diameter)" if near else "no periodic image of it is that near")
        raise ValueError(f"a contact of particle {int(snap.ids[k])} with itself: {why}; cgpost takes a contact's "
                         f"branch vector as the minimum image{given}, which is never a particle's own")
    if radii is None or radii.size == 0:
        return
    thin = [a for a in np.flatnonzero(box.periodic) if L[a] < 4.0 * float(radii.max())]
    if not thin:
        return
    pair = fb_k >= 0
    for i, j, b in ((ff_i, ff_j, ff_branch), (fb_i[pair], fb_k[pair], fb_branch[pair])):
        R = radii[i] + radii[j]
        bb = np.einsum("ij,ij->i", b, b)
        for a in thin:
            other = bb - b[:, a] ** 2 + (L[a] - np.abs(b[:, a])) ** 2  # the next image along a, squared
            bad = np.flatnonzero(other < R * R)
            if bad.size:
                c = bad[0]
                raise ValueError(
                    f"particles {int(snap.ids[i[c]])} and {int(snap.ids[j[c]])} are in contact, and two periodic "
                    f"images of the second are within their radii sum {float(R[c]):.6g} of the first (the box is "
                    f"{L[a]:.6g} long along {'xyz'[a]}, less than twice that): cgpost takes a contact's branch "
                    f"vector as the minimum image{given}, which cannot tell them apart")


def _check_wall_points(con, any_wall):
    if any_wall and (con.point is None or np.any(np.isnan(con.point[con.id2 == WALL]))):
        raise ValueError("wall contacts (id2 = 0) need contact points")


def _classified_by_numpy(snap, r, index) -> ClassifiedContacts:
    """classify_contacts without the compiled pass (the operations that pass repeats)."""
    box, con = snap.box, snap.contacts
    wall = con.id2 == WALL
    any_wall = bool(np.any(wall))
    i1 = index.rows(con.id1)
    if any_wall:
        i2 = np.full(len(con), -1, np.intp)
        i2[~wall] = index.rows(con.id2[~wall])
    else:
        i2 = index.rows(con.id2)
    _check_wall_points(con, any_wall)
    b1 = snap.boundary[i1]
    b2 = np.where(wall, True, snap.boundary[np.maximum(i2, 0)])
    ff = ~b1 & ~b2
    fb1 = ~b1 & b2  # flow particle listed first
    fb2 = b1 & ~b2 & ~wall  # boundary particle listed first: flip
    n_bb = int(np.sum(b1 & b2))
    ff_i = np.compress(ff, i1)
    ff_j = np.compress(ff, i2)
    ff_force = np.compress(ff, con.force, axis=0)
    fb_i = np.concatenate([i1[fb1], i2[fb2]])
    fb_k = np.concatenate([i2[fb1], i1[fb2]])
    fb_force = np.concatenate([con.force[fb1], -con.force[fb2]])
    if con.branch is None:
        # take, then in place: at 10⁶ particles these gathers and the copies
        # of (m, 3) arrays are what classification costs
        ff_branch = r.take(ff_i, axis=0)
        ff_branch -= r.take(ff_j, axis=0)
        box.minimum_image(ff_branch, out=ff_branch)
        fb_branch = np.zeros((fb_i.size, 3))
        pair = fb_k >= 0
        fb_branch[pair] = r[fb_i[pair]] - r[fb_k[pair]]
    else:
        ff_branch = box.minimum_image(np.compress(ff, con.branch, axis=0))
        fb_branch = np.concatenate([con.branch[fb1], -con.branch[fb2]])
    box.minimum_image(fb_branch, out=fb_branch)
    given = np.zeros((fb_i.size, 3)) + np.nan
    if con.point is not None:
        given = np.concatenate([con.point[fb1], con.point[fb2]])
    unset = np.all(np.isnan(given), axis=1)
    fb_point = np.where(unset[:, None], 0.0, given)
    fb_lever = box.minimum_image(r[fb_i] - fb_point)
    if np.any(unset):
        if snap.radii is None:
            raise ValueError("contact points are not given and particle radii are missing")
        u = np.flatnonzero(unset)
        dist = np.linalg.norm(fb_branch[u], axis=1)
        if np.any(dist == 0):
            raise ValueError("a flow-boundary contact joins two particles at the same position")
        normal = fb_branch[u] / dist[:, None]
        overlap = snap.radii[fb_i[u]] + snap.radii[fb_k[u]] - dist
        fb_lever[u] = (snap.radii[fb_i[u]] - overlap / 2.0)[:, None] * normal
        fb_point[u] = r[fb_i[u]] - fb_lever[u]
    is_wall = fb_k < 0
    if np.any(is_wall):
        fb_branch[is_wall] = fb_lever[is_wall]
    _check_images(snap, ff_i, ff_j, ff_branch, fb_i, fb_k, fb_branch)
    return ClassifiedContacts(
        ff_i=ff_i,
        ff_j=ff_j,
        ff_force=ff_force,
        ff_branch=ff_branch,
        fb_i=fb_i,
        fb_k=fb_k,
        fb_force=fb_force,
        fb_point=fb_point,
        fb_lever=fb_lever,
        fb_branch=fb_branch,
        n_boundary_boundary=n_bb,
    )


def select_ids(selection: str, ids, types, positions, masses=None, radii=None) -> np.ndarray:
    """Ids of the particles matched by an MDAnalysis selection string.

    The particles are wrapped in an in-memory ``MDAnalysis.Universe`` with
    ids, types (as strings, so ``"type 2"`` works), masses, radii and
    positions, so the full selection language is available:
    ``"type 2 3"``, ``"id 1:64"``, ``"prop z < 2.5"``, ``"type 2 and prop mass > 4"``.
    Positions there are MDAnalysis's float32: selections by position are
    approximate to ~1e-7 relative; nothing else uses them.
    """
    import MDAnalysis as mda
    from MDAnalysis.exceptions import SelectionError

    ids = np.asarray(ids)
    u = mda.Universe.empty(ids.size, trajectory=True)
    u.add_TopologyAttr("ids", ids)
    u.add_TopologyAttr("types", np.asarray(types).astype(str))
    if masses is not None:
        u.add_TopologyAttr("masses", np.asarray(masses))
    if radii is not None:
        u.add_TopologyAttr("radii", np.asarray(radii))
    u.atoms.positions = np.asarray(positions)
    try:
        group = u.select_atoms(selection)
    except (SelectionError, ValueError, TypeError, IndexError) as err:
        raise ValueError(f"bad selection {selection!r}: {err}") from None
    return ids[group.indices]
