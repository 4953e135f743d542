"""One snapshot of a DEM simulation: particles, contacts and the box.

Plain containers of float64 numpy arrays; they check shapes and finiteness and
nothing else.  Which particles are fixed boundary particles is the caller's
choice, given as a boolean mask (see :mod:`cgpost.classify` for helpers).
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from .box import Box

#: id2 value of a contact with a wall that has no particle (e.g. fix wall/gran)
WALL = 0


def _vec(name, a, n):
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n, 3):
        raise ValueError(f"{name} must have shape ({n}, 3), not {a.shape}")
    _finite(name, a)
    return a


def ids_fit_a_table(ids) -> bool:
    """Whether per-id arrays (index = id) are affordable: LAMMPS ids are mostly
    1..N, and then a table replaces sorting and binary search."""
    return ids.size > 0 and int(ids.min()) >= 0 and int(ids.max()) <= 4 * ids.size + 1024


def first_duplicate_id(ids):
    """The smallest id that occurs twice, or None (a count per id where the
    ids fit a table, else a sort)."""
    if ids.size == 0:
        return None
    if ids_fit_a_table(ids):
        counts = np.bincount(ids)
        twice = np.flatnonzero(counts > 1)
    else:
        u, counts = np.unique(ids, return_counts=True)
        twice = u[counts > 1]
    return int(twice[0]) if twice.size else None


def _finite(name, a):
    if math.isfinite(a.sum()):
        return  # a NaN or an infinity makes the sum one (so does an overflow: then the rows are looked at)
    bad = ~np.isfinite(a)
    if np.any(bad):
        row = int(np.argwhere(bad)[0][0])
        raise ValueError(f"{name} has a non-finite value in row {row}")


@dataclass
class Contacts:
    """Pairwise contacts.

    Attributes
    ----------
    id1, id2 : ndarray of int, shape (M,)
        The two particle ids; ``id2 == 0`` marks a wall contact (no partner
        particle), which needs ``point``.
    force : ndarray, shape (M, 3)
        Total (normal + tangential) force on ``id1`` from ``id2`` [force].
    branch : ndarray, shape (M, 3), optional
        x(id1) − x(id2), minimum image [length].  Computed from the positions
        when absent.
    point : ndarray, shape (M, 3), optional
        Contact point [length]; a row of NaN means "not given".  When absent the sphere contact point
        c = r₁ − (R₁ − δ/2) n is used, with n the unit branch vector and
        δ = R₁ + R₂ − |r₁ − r₂| the overlap (as in MercuryCG).
    """

    id1: np.ndarray
    id2: np.ndarray
    force: np.ndarray
    branch: np.ndarray | None = None
    point: np.ndarray | None = None

    def __post_init__(self):
        self.id1 = np.asarray(self.id1, dtype=np.int64).reshape(-1)
        self.id2 = np.asarray(self.id2, dtype=np.int64).reshape(-1)
        m = self.id1.size
        if self.id2.size != m:
            raise ValueError("contacts: id1 and id2 differ in length")
        self.force = _vec("contact force", self.force, m)
        if self.branch is not None:
            self.branch = _vec("contact branch vector", self.branch, m)
        if self.point is not None:
            point = np.asarray(self.point, dtype=np.float64)
            if point.shape != (m, 3):
                raise ValueError(f"contact point must have shape ({m}, 3), not {point.shape}")
            if not math.isfinite(point.sum()):  # (a finite sum: every point given, every one finite)
                unset = np.all(np.isnan(point), axis=1)  # rows of NaN: "not given, use the sphere point"
                _finite("contact point", point[~unset])
            self.point = point

    def __len__(self):
        return self.id1.size

    def take(self, rows):
        """The contacts at ``rows`` (a slice gives views), not validated again."""
        part = copy.copy(self)
        for f in dataclasses.fields(self):
            a = getattr(self, f.name)
            setattr(part, f.name, None if a is None else a[rows])
        return part

    @classmethod
    def empty(cls):
        return cls(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)))

    @classmethod
    def unchecked(cls, id1, id2, force, branch=None, point=None):
        """Contacts of arrays that already have the dtypes and shapes above,
        taken as they are (no copies, no checks): the parts of a whole that is
        checked once, e.g. joined by :func:`cgpost.dumps.concat_contacts`."""
        out = cls.__new__(cls)
        out.id1, out.id2, out.force, out.branch, out.point = id1, id2, force, branch, point
        return out


@dataclass
class Snapshot:
    """Particles and contacts at one instant.

    Attributes
    ----------
    box : Box
    ids : ndarray of int, shape (N,)
        Unique particle ids (any order).
    positions : ndarray, shape (N, 3) [length]
    masses : ndarray, shape (N,) [mass]
    velocities : ndarray, shape (N, 3), optional [length/time]; zero if absent
    radii : ndarray, shape (N,), optional [length]; needed only to place
        contact points that the contacts do not give
    types : ndarray of int, shape (N,), optional
    forces : ndarray, shape (N, 3), optional
        Total force on each particle (contacts plus body force) [force].
    boundary : ndarray of bool, shape (N,), optional
        True for fixed boundary particles; they take no part in ρ, p or σᵏ.
    contacts : Contacts, optional
    timestep : int, optional
    species : ndarray of int, shape (N,), optional
        Species label of each flow particle (0, 1, …; any value for boundary
        particles, which have no species), for :mod:`cgpost.species`.
    owned : ndarray of bool, shape (N,), optional
        False for a copy of a particle that another process counts (an MPI
        rank's ghost atom, present only as the partner of a contact this
        process holds): its own terms (ρ, p, …) are left out, its position,
        radius and boundary flag serve the contact.  Default: all True.
    """

    box: Box
    ids: np.ndarray
    positions: np.ndarray
    masses: np.ndarray
    velocities: np.ndarray | None = None
    radii: np.ndarray | None = None
    types: np.ndarray | None = None
    forces: np.ndarray | None = None
    boundary: np.ndarray | None = None
    contacts: Contacts | None = None
    timestep: int | None = None
    species: np.ndarray | None = None
    owned: np.ndarray | None = None

    def __post_init__(self):
        self.ids = np.asarray(self.ids, dtype=np.int64).reshape(-1)
        n = self.ids.size
        dup = first_duplicate_id(self.ids)
        if dup is not None:
            raise ValueError(f"particle id {dup} appears more than once")
        self.positions = _vec("positions", self.positions, n)
        self.masses = np.asarray(self.masses, dtype=np.float64).reshape(-1)
        if self.masses.size != n:
            raise ValueError(f"masses must have {n} entries, not {self.masses.size}")
        _finite("masses", self.masses)
        self.velocities = np.zeros((n, 3)) if self.velocities is None else _vec("velocities", self.velocities, n)
        if self.radii is not None:
            self.radii = np.asarray(self.radii, dtype=np.float64).reshape(-1)
            if self.radii.size != n:
                raise ValueError(f"radii must have {n} entries, not {self.radii.size}")
            _finite("radii", self.radii)
        if self.types is not None:
            self.types = np.asarray(self.types, dtype=np.int64).reshape(-1)
        if self.forces is not None:
            self.forces = _vec("forces", self.forces, n)
        if self.species is not None:
            self.species = np.asarray(self.species, dtype=np.int64).reshape(-1)
            if self.species.size != n:
                raise ValueError(f"species must have {n} entries, not {self.species.size}")
        self.boundary = np.zeros(n, bool) if self.boundary is None else np.asarray(self.boundary, bool).reshape(-1)
        if self.boundary.size != n:
            raise ValueError(f"boundary mask must have {n} entries, not {self.boundary.size}")
        if self.owned is not None:
            self.owned = np.asarray(self.owned, bool).reshape(-1)
            if self.owned.size != n:
                raise ValueError(f"owned mask must have {n} entries, not {self.owned.size}")
        if self.contacts is None:
            self.contacts = Contacts.empty()

    @classmethod
    def trusted(cls, box, ids, positions, masses, velocities, radii=None, types=None, forces=None, boundary=None,
                contacts=None, timestep=None):
        """A snapshot of arrays that already have the dtypes and shapes above
        (int64 ids and types, float64 (n, 3) vectors and (n,) masses and radii,
        an (n,) bool mask, Contacts that were checked) and ids known to be
        unique (a LAMMPS process's own atoms: LAMMPS keeps its atom IDs
        unique; a dump frame's, searched for duplicates by the reader, which
        names the line), taken as they are (no copies): only the finiteness of
        the float arrays is checked, a sum each."""
        out = cls.__new__(cls)
        out.box, out.ids, out.positions, out.masses, out.velocities = box, ids, positions, masses, velocities
        out.radii, out.types, out.forces, out.timestep = radii, types, forces, timestep
        out.boundary = np.zeros(ids.size, bool) if boundary is None else boundary
        out.contacts = Contacts.empty() if contacts is None else contacts
        out.species = out.owned = None
        for name in ("positions", "masses", "velocities", "radii", "forces"):
            a = getattr(out, name)
            if a is not None:
                _finite(name, a)
        return out

    @property
    def n_particles(self) -> int:
        return self.ids.size

    def take_particles(self, rows):
        """The particles at ``rows`` (an index array) as a snapshot without
        contacts, every per-particle array taken at ``rows``; the data are
        this snapshot's, so they are not validated again."""
        part = copy.copy(self)
        for f in dataclasses.fields(self):
            a = getattr(self, f.name)
            if isinstance(a, np.ndarray):
                setattr(part, f.name, a[rows])
        part.contacts = Contacts.empty()
        return part


def stack_snapshots(snaps) -> Snapshot:
    """One snapshot holding the particles and contacts of ``snaps`` side by side.

    Every linear sum of the paper's fields (ρ, p, Σ mvvW, σᵇ, σʷ, σʷ′, t, …)
    is a sum over particles and contacts, each item's term depending on its own
    data and the box only, so the sums of the stack are the sums of the parts
    added (to rounding: the order of the additions changes): several small
    snapshots are coarse-grained for the Python overhead of one.

    The snapshots must have equal boxes, the same optional arrays and the
    same contact columns, and positive ids (:func:`stackable`).  Snapshot ``k``'s ids become ``id + k·s`` (``s``
    exceeds every id; a wall's id2, 0, stays), so the stack's ids are unique
    and every contact keeps its partners.  ``timestep`` is the first
    snapshot's.  The parts were validated: the stack is not validated again."""
    snaps = list(snaps)
    first = snaps[0]
    if len(snaps) == 1:
        return first
    span = max((int(s.ids.max()) for s in snaps if s.ids.size), default=0) + 1
    shift = [k * span for k in range(len(snaps))]
    out = copy.copy(first)
    out.ids = np.concatenate([s.ids + d for s, d in zip(snaps, shift)])
    for name in ("positions", "masses", "velocities", "radii", "types", "forces", "boundary", "species", "owned"):
        if getattr(first, name) is not None:
            setattr(out, name, np.concatenate([getattr(s, name) for s in snaps]))
    con = copy.copy(first.contacts)
    parts = [s.contacts for s in snaps]
    con.id1 = np.concatenate([c.id1 + d for c, d in zip(parts, shift)])
    con.id2 = np.concatenate([np.where(c.id2 == WALL, WALL, c.id2 + d) for c, d in zip(parts, shift)])
    for name in ("force", "branch", "point"):
        if getattr(first.contacts, name) is not None:
            setattr(con, name, np.concatenate([getattr(c, name) for c in parts]))
    out.contacts = con
    return out


def stackable(a: Snapshot, b: Snapshot) -> bool:
    """Whether :func:`stack_snapshots` may put ``a`` and ``b`` together: the same
    box, the same optional arrays present, the same contact columns given,
    positive ids."""
    same = lambda name, x, y: (getattr(x, name) is None) == (getattr(y, name) is None)  # noqa: E731
    boxes = a.box is b.box or (a.box.dimension == b.box.dimension and all(
        np.array_equal(getattr(a.box, k), getattr(b.box, k)) for k in ("lo", "hi", "periodic")))
    return (boxes
            and all(same(n, a, b) for n in ("radii", "types", "forces", "species", "owned"))
            and all(same(n, a.contacts, b.contacts) for n in ("branch", "point"))
            and all(s.ids.size == 0 or int(s.ids.min()) > 0 for s in (a, b)))
