"""The continuum fields of Weinhart et al. (2012) on a grid.

:class:`CoarseGrainer` ties the three orthogonal choices together — a
:class:`~cgpost.grid.Grid` (which directions are resolved, where), a
:class:`~cgpost.kernels.Kernel` (the coarse-graining function) and a set of
field names — and evaluates them for a :class:`~cgpost.snapshot.Snapshot`.

Fields split in two:

* *linear* sums, linear in the particle data and therefore safe to average
  over snapshots: ``density`` ρ (3), ``momentum`` p (4), ``momentum_flux``
  Σ mᵢvᵢvᵢWᵢ, ``stress_contact`` σᵇ (17b), ``stress_boundary`` σʷ (20b),
  ``stress_boundary_extended`` σʷ′ (24), ``ifd`` t (21) and
  ``force_density`` Σ fᵢWᵢ (when total forces are given);
* *derived* fields computed from (averaged) linear sums: ``velocity``
  V = p/ρ (0 where ρ = 0), ``stress_kinetic`` σᵏ (17a) = −(Σ mᵢvᵢvᵢWᵢ − ρVV),
  ``body_force_density`` b = Σ mᵢgWᵢ = ρg, ``stress`` σ = σᵏ + σᵇ + σʷ (20a) and
  ``stress_extended`` σ′ = σᵏ + σᵇ + σʷ′ (§2.5).

Sign convention: the paper's, literally — σᵇ = −Σ fᵢⱼ ⊗ rᵢⱼ ∫W, so a
compressive stress is negative.  Tensors are stored ``[..., α, β]`` with α the
force component and β the branch component, as in (17b).  Units: with the
system dimension d, densities are per length^d.
"""
from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from .classify import IdIndex, classify_contacts
from .grid import Grid
from .kernels import Kernel
from .snapshot import Snapshot
from .coordinates import coordinates_of
from .weights import _SHORT, SingularStressError


def _private_csc_matvecs():
    """Y += A·X in place for a CSC matrix A: scipy's own kernel.  It is
    private, so it is taken only if it exists and adds a 2 × 1 example right;
    otherwise (None) the public, allocating products are used."""
    try:
        from scipy.sparse._sparsetools import csc_matvecs
        for index in (np.int32, np.intp):  # both index types are used
            y = np.ones(4)
            csc_matvecs(2, 1, 2, np.array([0, 1], index), np.array([1], index), np.array([2.0]),
                        np.array([3.0, 4.0]), y)
            if not np.array_equal(y, [1.0, 1.0, 7.0, 9.0]):
                return None
    except Exception:  # pragma: no cover - depends on the scipy version
        return None
    return csc_matvecs


#: scipy.sparse and its kernel are imported where the reference path first uses them
#: (:func:`_import_scipy`), not with this module: importing scipy.sparse takes 0.15–0.4 s, most of a
#: command's start-up otherwise, and the compiled loops do not need it
sparse = None
_UNRESOLVED = object()
_csc_matvecs = _UNRESOLVED


def _import_scipy():
    """Bind ``sparse`` and ``_csc_matvecs`` once (a value set before, e.g. None to
    force the public products, is kept)."""
    global sparse, _csc_matvecs
    if sparse is None:
        from scipy import sparse as module

        sparse = module
    if _csc_matvecs is _UNRESOLVED:
        _csc_matvecs = _private_csc_matvecs()

class Fields(dict):
    """Field name -> ndarray of shape ``grid.shape + RANK[name]``, with the grid."""

    def __init__(self, grid: Grid, data=(), **meta):
        super().__init__(data)
        self.grid = grid
        self.meta = dict(meta)

    def __getattr__(self, name):
        try:
            return self[name]
        except KeyError:
            raise AttributeError(name) from None

    @property
    def coords(self) -> dict:
        """Axis name -> coordinate array."""
        return dict(zip(self.grid.names, self.grid.coords))


def _outer(a, b):
    return (a[:, :, None] * b[:, None, :]).reshape(-1, 9)


def _weights_matrix(w, g_idx, i_idx, n_grid, n_items):
    """Sparse (grid × items) weight matrix, built directly in CSC form.

    The weight functions emit their entries item by item (``i_idx`` never
    decreases), which is exactly CSC order: no conversion sort is needed, and
    the product with per-item columns then streams through the items while
    writing into the small grid-sized output, which stays in cache."""
    _import_scipy()
    indptr = np.zeros(n_items + 1, np.int64)
    np.cumsum(np.bincount(i_idx, minlength=n_items), out=indptr[1:])
    return sparse.csc_matrix((w, g_idx, indptr), shape=(n_grid, n_items))


def _add_csc_product(res, data, indices, indptr, columns):
    """res += A · columns in place, A the (len(res) × (len(indptr) − 1)) matrix
    in compressed columns (data, indices, indptr; index arrays of one dtype).

    In place through scipy's own kernel where it is available: a public
    product allocates a new (len(res), k) result for every block."""
    _import_scipy()
    columns = np.ascontiguousarray(columns, np.float64)
    if _csc_matvecs is not None:
        _csc_matvecs(res.shape[0], indptr.size - 1, columns.shape[1], indptr, indices, data, columns.ravel(),
                     res.ravel())
    else:
        res += sparse.csc_matrix((data, indices, indptr), shape=(res.shape[0], indptr.size - 1)) @ columns


#: flow particles or contacts per block: a snapshot with more of either is summed block by block
#: (CoarseGrainer.linear_sums), so that the per-item arrays — particle columns, classified contacts,
#: their columns and end points, ~0.15 kB per contact — take a block's memory (~0.6 GB), not the
#: snapshot's: 10⁷ particles with 3.3 × 10⁷ contacts peak at ~3 GB resident instead of 8.9 GB
#: (benchmarks/bench_big.py).  A block of contacts costs a pass over the particles it touches: in a
#: contact list in spatial order (as LAMMPS walks its neighbour list) about its own share of them
#: (1.02 × all flow particles in all at 10⁶ with blocks of 2²⁰), in a shuffled one up to 2 per
#: contact (2.8 ×, 1.5 × the CPU time).  2²² keeps 10⁶ particles (3.3 × 10⁶ contacts) in one block:
#: a quarter to a third less time than 2²¹'s two (0.67-0.70 against 0.94-1.11 µs a particle,
#: benchmarks/profile_phases.py --block), 603 MB above the snapshot's arrays instead of 426-474
#: (bench_engine case 3; issue 12: <= 0.8 GB)
BLOCK = 1 << 22


#: items per snapshot (flow particles + contacts) from which CoarseGrainer(compiled=None) takes the
#: compiled loops: ~5000 particles in a dense flow.  Below, the reference path saves the second or so
#: that importing numba and loading the loops costs a process (a run of small snapshots never repays it)
COMPILED_ABOVE = 20000


def _compiled():
    from . import compiled

    return compiled


def _compiled_for(coords, kernel):
    """:mod:`cgpost.compiled` if its loops cover these coordinates and this
    kernel (Cartesian, a shipped kernel class) and numba imports, else None."""
    from . import compiled
    from .coordinates import Cartesian

    if type(coords) is not Cartesian or compiled.kernel_code(kernel, max(coords.dim, 1)) is None:
        return None
    return compiled if compiled.available() else None


def _weighted_sums(coords, kernel, box, columns, starts, vectors=None, kind="point", fast=None):
    """Σ_items weight(g) · columns[item] at every grid point g, shape (G, k).

    The weights (:func:`~cgpost.weights.path_weight_blocks`: points,
    segments or rays from ``starts`` along ``vectors``) are multiplied in
    block by block, so memory stays bounded by a block, not by all weights.
    Each block is added into the sums in place (scipy's CSC kernel); without
    it, blocks are pooled until they outweigh the (G, k) result that each
    public product allocates — on a 3D grid that is 10⁶ points × k.
    ``fast``: :mod:`cgpost.compiled` (from :func:`_compiled_for`) to add every
    weight straight into the sums instead, or None."""
    G = coords.size
    columns = np.ascontiguousarray(columns, np.float64)
    k = columns.shape[1]
    res = np.zeros((G, k))
    if fast is not None:
        return fast.weighted_sums(coords.grid, kernel, box, columns, starts, vectors, kind, res)
    pool, pooled = [], 0

    def flush():
        nonlocal pool, pooled
        if pool:
            g_idx = np.concatenate([p[0] for p in pool])
            i_idx = np.concatenate([p[1] for p in pool])
            w = np.concatenate([p[2] for p in pool])
            cols = np.concatenate([p[3] for p in pool])
            res[...] += _weights_matrix(w, g_idx, i_idx, G, cols.shape[0]) @ cols
        pool, pooled = [], 0

    _import_scipy()
    for rows, g_idx, i_idx, w in coords.path_weights(kernel, box, starts, vectors, kind):
        nb = rows.stop - rows.start
        if _csc_matvecs is not None:
            indptr = np.zeros(nb + 1, np.intp)
            np.cumsum(np.bincount(i_idx, minlength=nb), out=indptr[1:])
            _add_csc_product(res, w, g_idx.astype(np.intp, copy=False), indptr, columns[rows])
            continue
        offset = sum(p[3].shape[0] for p in pool)
        pool.append((g_idx, i_idx + offset, w, columns[rows]))
        pooled += g_idx.size
        if pooled >= G:
            flush()
    flush()
    return res


def _gradient_sums(coords, kernel, box, columns, starts, fast=None):
    """Σ_items ∇W(g − xᵢ) ⊗ columns[item] at every grid point g, shape (G, k, 3):
    the last axis is β, the derivative direction (zero along averaged axes).
    ``fast`` as :func:`_weighted_sums`."""
    G = coords.size
    columns = np.ascontiguousarray(columns, np.float64)
    k = columns.shape[1]
    blocks, grad_axes = coords.gradient_weights(kernel, box, starts)
    res = np.zeros((len(grad_axes), G, k))
    if fast is not None:
        blocks = ()
        fast.gradient_sums(coords.grid, kernel, box, columns, starts, res)
    for rows, g_idx, i_idx, grad in blocks:
        nb = rows.stop - rows.start
        indptr = np.zeros(nb + 1, np.intp)
        np.cumsum(np.bincount(i_idx, minlength=nb), out=indptr[1:])
        g_idx = g_idx.astype(np.intp, copy=False)
        for j in range(len(grad_axes)):
            _add_csc_product(res[j], np.ascontiguousarray(grad[:, j]), g_idx, indptr, columns[rows])
    out = np.zeros((G, k, 3))
    for j, a in enumerate(grad_axes):
        out[:, :, a] = res[j]
    return out.reshape(G, 3 * k)


#: contacts per chunk when their Q = −f⊗v are gathered onto end points (~0.6 MB)
_GATHER_CHUNK = 1 << 13


def _gather_to_rows(n_rows, rows, factors, columns_of, chunk=None):
    """A[p] = Σ_c Σ_e [rows[c, e] = p] · factors[c, e] · Q_c, shape (n_rows, k).

    Each contact's columns Q_c (``columns_of(slice)`` gives those of a chunk of
    contacts, (chunk, k)) are added, scaled, to the rows of its end points
    (``rows``/``factors``: shape (m, e), e entries per contact, a row < 0
    never occurs).  This is a product with an (n_rows × m) incidence matrix in
    compressed columns; done chunk by chunk into one output, the (m, k) array
    of all Q is never formed — at 10⁶ particles its memory traffic, not the
    arithmetic, was the cost."""
    m, e = rows.shape
    if m == 0:
        return np.zeros((n_rows, columns_of(slice(0, 0)).shape[1]))
    _import_scipy()
    rows = np.ascontiguousarray(rows, np.int32).ravel()
    factors = np.ascontiguousarray(factors, np.float64).ravel()
    if _csc_matvecs is None:  # the public API: one product, all Q at once
        mat = sparse.csc_matrix((factors, rows, np.arange(0, e * m + 1, e)), shape=(n_rows, m))
        return np.asarray(mat @ columns_of(slice(0, m)))
    chunk = chunk or _GATHER_CHUNK
    indptr = np.arange(0, e * chunk + 1, e, dtype=np.int32)
    out = None
    for s0 in range(0, m, chunk):
        s1 = min(m, s0 + chunk)
        k = s1 - s0
        q = columns_of(slice(s0, s1))
        if out is None:
            out = np.zeros((n_rows, q.shape[1]))
        _add_csc_product(out, factors[e * s0:e * s1], rows[e * s0:e * s1], indptr[:k + 1], q)
    return out


# -- the fields, each declared once ---------------------------------------------------------------------

class ParticleItems:
    """The flow particles of a snapshot, as the per-item quantities see them
    (``m`` (n,), ``v`` (n, 3), ``f`` (n, 3) or None, ``radius`` (n,) or None,
    ``dimension``).  ``counted`` (n,) float, or None for all: 1 for a particle
    whose own terms this snapshot adds, 0 for another process's (an MPI ghost
    atom, there as a contact's end point).  Slicing gives the same view of a
    block of particles."""

    def __init__(self, m, v, f, radius, dimension, counted=None):
        # f, radius: arrays, or (whole array, rows) to be gathered when a quantity first asks (most
        # fields never read the forces or the radii: a stack of samples need not copy them)
        self.m, self.v, self._f, self._radius, self.dimension = m, v, f, radius, dimension
        self.counted = counted

    @property
    def f(self):
        if isinstance(self._f, tuple):
            self._f = self._f[0][self._f[1]]
        return self._f

    @property
    def radius(self):
        if isinstance(self._radius, tuple):
            self._radius = self._radius[0][self._radius[1]]
        return self._radius

    def __getitem__(self, rows):
        return ParticleItems(self.m[rows], self.v[rows], None if self.f is None else self.f[rows],
                             None if self.radius is None else self.radius[rows], self.dimension,
                             None if self.counted is None else self.counted[rows])

    def __len__(self):
        return self.m.size

    def need_radius(self, what):
        if self.radius is None:
            raise ValueError(f"{what} needs the particle radii")
        return self.radius


def _particle_items(snap, rows, counted=None):
    """:class:`ParticleItems` of the particles at ``rows`` (flow rows of
    ``snap``).  ``counted``: whether some particles are not owned (MPI
    ghosts; None: look at ``snap.owned``)."""
    if counted is None:
        counted = snap.owned is not None and not snap.owned.all()
    return ParticleItems(snap.masses[rows], snap.velocities[rows], None if snap.forces is None else (snap.forces, rows),
                         None if snap.radii is None else (snap.radii, rows), snap.box.dimension,
                         snap.owned[rows].astype(np.float64) if counted else None)


class ContactItems:
    """Contacts of one kind along one path: ``force`` (m, 3) on the flow
    particle, ``vector`` (m, 3) the path vector (the branch rᵢⱼ, the lever
    aᵢₖ or the branch rᵢₖ), ``normal`` its unit vector.  Sliceable."""

    def __init__(self, force, vector):
        self.force, self.vector = force, vector

    def __getitem__(self, rows):
        return ContactItems(self.force[rows], None if self.vector is None else self.vector[rows])

    def __len__(self):
        return self.force.shape[0]

    @property
    def normal(self):
        n = np.sqrt(np.einsum("ij,ij->i", self.vector, self.vector))  # np.linalg.norm's axis=1 is 2× slower
        return self.vector / np.where(n > 0, n, 1.0)[:, None]


def _outer_rows(a, b):
    """(n, 9) rows of a ⊗ b [α, β].  Nine strided products: broadcasting over
    the trailing 3 × 3 runs numpy's inner loop three elements at a time, 2× slower.
    Once the compiled loops are loaded (a large job), their one-pass loop
    (the same products, 6× faster on 8192 rows) is used instead."""
    out = np.empty((a.shape[0], 9))
    loops = _compiled().loaded()
    if loops is not None and a.shape[0] >= 32:
        loops["outer_rows"](np.ascontiguousarray(a, np.float64), np.ascontiguousarray(b, np.float64), out)
        return out
    for i in range(3):
        for j in range(3):
            np.multiply(a[:, i], b[:, j], out=out[:, 3 * i + j])
    return out


def _sphere_volume(p: ParticleItems):
    R = p.need_radius("volume_fraction")
    return (np.pi * R * R if p.dimension == 2 else 4.0 / 3.0 * np.pi * R**3)[:, None]


#: the paths a linear sum can take, and where its items come from:
#: (items, path kind, which vector) -> description
PATHS = {
    ("particles", "point", "centre"): "W(r − rᵢ) at each flow particle's centre",
    ("particles", "gradient", "centre"): "∇W(r − rᵢ) at each flow particle's centre (a trailing axis β)",
    ("flow-flow", "segment", "branch"): "∫₀¹ W(r − rᵢ + s rᵢⱼ) ds along each flow–flow branch vector",
    ("flow-boundary", "segment", "lever"): "∫₀¹ W(r − rᵢ + s aᵢₖ) ds from the flow particle to the contact point",
    ("flow-boundary", "ray", "branch"): "∫₀^∞ W(r − rᵢ + s rᵢₖ) ds from the flow particle into the boundary",
    ("flow-boundary", "point", "contact"): "W(r − cᵢₖ) at each flow–boundary contact point",
}


@dataclass(frozen=True)
class Term:
    """One sum of a linear field: Σ over ``items`` of ``quantity`` times the
    weight of ``path`` (a key of :data:`PATHS`)."""

    path: tuple
    quantity: Callable


@dataclass(frozen=True)
class Field:
    """A field, declared once; the engine, the time average, the writer and the
    command line all read the declarations.

    A *linear* field has ``terms`` (sums over particles or contacts, safe to
    average over snapshots).  A *derived* field has ``needs`` (the fields it is
    computed from) and ``derive(values, context)`` -> array, evaluated on the
    (time-averaged) linear sums.  ``output=False`` marks a linear sum that
    only serves derived fields; ``default=False`` keeps a field out of the
    default set.  ``units`` are in mass, length, time and d, the system
    dimension."""

    name: str
    rank: tuple
    description: str
    units: str
    terms: tuple = ()
    needs: tuple = ()
    derive: Callable | None = None
    output: bool = True
    default: bool = True

    @property
    def linear(self) -> bool:
        return bool(self.terms)


def _safe_ratio(num, den, ok):
    """num / den where ok, else 0 (broadcast over num's trailing axes)."""
    extra = num.ndim - ok.ndim
    okx = ok.reshape(ok.shape + (1,) * extra)
    denx = np.where(ok, den, 1.0).reshape(ok.shape + (1,) * extra)
    return np.where(okx, num / denx, 0.0)


def _velocity(v, c):
    return _safe_ratio(v["momentum"], v["density"], v["density"] > 0)


def _kinetic(v, c):
    # σᵏ = −Σ mᵢ v′ᵢ v′ᵢ Wᵢ with v′ = v − V(r): expands to −(Σ m v v W − ρ V V)
    V = v["velocity"]
    return -(v["momentum_flux"] - v["density"][..., None, None] * V[..., :, None] * V[..., None, :])


def _identity(c):
    eye = np.zeros((3, 3))
    eye[range(c.dimension), range(c.dimension)] = 1.0
    return eye


def _trace(t):
    return np.trace(t, axis1=-2, axis2=-1)


def _deviator(t, c):
    """t − (tr t / d) I_d: the deviator in the system's d dimensions."""
    return t - (_trace(t) / c.dimension)[..., None, None] * _identity(c)


def _pressure(v, c):
    return -_trace(v["stress"]) / c.dimension


#: a pressure below this fraction of the largest stress entry on the grid is zero to rounding: above
#: the flow every contact's terms of a depth profile cancel ([Φ(end) − Φ(start)]/v, Φ = 1 at both
#: ends) to ~1e-16 of the stresses they carry, and a ratio of two such residues is noise, not a μ or
#: an I.  Inside the material p is far above it (a Gaussian cut at 3w still weighs e^-4.5 ≈ 0.01)
PRESSURE_RESOLVED = 1e-12


def _positive_pressure(v):
    """Where p > 0 beyond the rounding of the sums (:data:`PRESSURE_RESOLVED`)."""
    p = v["pressure"]
    scale = float(np.abs(v["stress"]).max()) if v["stress"].size else 0.0
    return p > PRESSURE_RESOLVED * scale


def _friction(v, c):
    dev = _deviator(v["stress"], c)
    tau = np.sqrt(0.5 * np.sum(dev * dev, axis=(-2, -1)))
    p = v["pressure"]
    return _safe_ratio(tau, p, _positive_pressure(v))


def _velocity_gradient(v, c):
    rho = v["density"]
    num = v["momentum_gradient"] - v["velocity"][..., :, None] * v["density_gradient"][..., None, :]
    return _safe_ratio(num, rho, rho > 0)


def _inertial(v, c):
    rho, phi, p = v["density"], v["volume_fraction"], v["pressure"]
    ok = (rho > 0) & (phi > 0) & _positive_pressure(v)
    safe = lambda a: np.where(ok, a, 1.0)
    d_mean = v["mass_diameter"] / safe(rho)
    # I = γ̇ d̄ / √(p / ρₚ), ρₚ = ρ / φ
    return np.where(ok, v["shear_rate"] * d_mean * np.sqrt(safe(rho) / (safe(phi) * safe(p))), 0.0)


def _temperature(v, c):
    rho = v["density"]
    return _safe_ratio(-_trace(v["stress_kinetic"]) / c.dimension, rho, rho > 0)


REGISTRY = {f.name: f for f in (
    # linear sums (Eqs. 3, 4, 17, 20b, 21, 24)
    Field("density", (), "rho = sum_i m_i W_i, Eq. (3)", "mass / length^d",
          terms=(Term(("particles", "point", "centre"), lambda p: p.m[:, None]),)),
    Field("momentum", (3,), "p = sum_i m_i v_i W_i, Eq. (4)", "mass / (length^(d-1) time)",
          terms=(Term(("particles", "point", "centre"), lambda p: p.m[:, None] * p.v),)),
    Field("momentum_flux", (3, 3), "sum_i m_i v_i v_i W_i (for sigma^k)", "mass / (length^(d-2) time^2)",
          terms=(Term(("particles", "point", "centre"), lambda p: p.m[:, None] * _outer_rows(p.v, p.v)),),
          output=False),
    Field("stress_contact", (3, 3), "sigma^b, Eq. (17b), flow-flow contacts", "force / length^(d-1)",
          terms=(Term(("flow-flow", "segment", "branch"), lambda c: _outer_rows(-c.force, c.vector)),)),
    Field("stress_boundary", (3, 3), "sigma^w, Eq. (20b), flow-boundary contacts", "force / length^(d-1)",
          terms=(Term(("flow-boundary", "segment", "lever"), lambda c: _outer_rows(-c.force, c.vector)),)),
    Field("stress_boundary_extended", (3, 3), "sigma^w', Eq. (24)", "force / length^(d-1)",
          terms=(Term(("flow-boundary", "ray", "branch"), lambda c: _outer_rows(-c.force, c.vector)),)),
    Field("ifd", (3,), "t, boundary interaction force density, Eq. (21)", "force / length^d",
          terms=(Term(("flow-boundary", "point", "contact"), lambda c: c.force),)),
    Field("force_density", (3,), "sum_i f_i W_i (total particle forces)", "force / length^d",
          terms=(Term(("particles", "point", "centre"),
                      lambda p: p.f if p.f is not None else _missing("force_density", "the total force on each particle")),),
          default=False),
    # derived from the (averaged) linear sums
    Field("velocity", (3,), "V = p / rho (0 where rho = 0)", "length / time",
          needs=("density", "momentum"), derive=_velocity),
    Field("stress_kinetic", (3, 3), "sigma^k, Eq. (17a)", "force / length^(d-1)",
          needs=("density", "momentum_flux", "velocity"), derive=_kinetic),
    Field("body_force_density", (3,), "b = rho g", "force / length^d",
          needs=("density",), derive=lambda v, c: v["density"][..., None] * c.gravity),
    Field("stress", (3, 3), "sigma = sigma^k + sigma^b + sigma^w, Eq. (20a)", "force / length^(d-1)",
          needs=("stress_kinetic", "stress_contact", "stress_boundary"),
          derive=lambda v, c: v["stress_kinetic"] + v["stress_contact"] + v["stress_boundary"]),
    Field("stress_extended", (3, 3), "sigma' = sigma^k + sigma^b + sigma^w', Sec. 2.5", "force / length^(d-1)",
          needs=("stress_kinetic", "stress_contact", "stress_boundary_extended"),
          derive=lambda v, c: v["stress_kinetic"] + v["stress_contact"] + v["stress_boundary_extended"]),
    # granular rheology
    Field("volume_fraction", (), "phi = sum_i V_i W_i, V_i the particle volume (disc area in 2D)", "1",
          terms=(Term(("particles", "point", "centre"), _sphere_volume),), default=False),
    Field("fabric", (3, 3), "F = sum n n int_0^1 W ds, flow-flow along r_ij and flow-boundary along a_ik "
                            "(n the unit contact normal)", "1 / length^d",
          terms=(Term(("flow-flow", "segment", "branch"), lambda c: _outer_rows(c.normal, c.normal)),
                 Term(("flow-boundary", "segment", "lever"), lambda c: _outer_rows(c.normal, c.normal)))),
    Field("mass_diameter", (), "sum_i m_i d_i W_i (d_i = 2 R_i), for the mean diameter", "mass / length^(d-1)",
          terms=(Term(("particles", "point", "centre"), lambda p: (p.m * 2.0 * p.need_radius("inertial_number"))[:, None]),),
          output=False),
    Field("density_gradient", (3,), "grad rho = sum_i m_i grad W_i [beta]", "mass / length^(d+1)",
          terms=(Term(("particles", "gradient", "centre"), lambda p: p.m[:, None]),), output=False),
    Field("momentum_gradient", (3, 3), "grad p = sum_i m_i v_i grad W_i [alpha, beta]", "mass / (length^d time)",
          terms=(Term(("particles", "gradient", "centre"), lambda p: p.m[:, None] * p.v),), output=False),
    Field("velocity_gradient", (3, 3), "dV_alpha/dr_beta = (grad p - V grad rho) / rho, analytic; 0 where rho = 0 "
                                       "and along averaged directions", "1 / time",
          needs=("momentum_gradient", "density_gradient", "velocity", "density"), derive=_velocity_gradient,
          default=False),
    Field("strain_rate", (3, 3), "D = (grad V + grad V^T) / 2", "1 / time",
          needs=("velocity_gradient",), derive=lambda v, c: 0.5 * (v["velocity_gradient"] + np.swapaxes(
              v["velocity_gradient"], -1, -2)), default=False),
    Field("shear_rate", (), "gamma_dot = sqrt(2 D':D'), D' = D - (tr D / d) I", "1 / time",
          needs=("strain_rate",), derive=lambda v, c: np.sqrt(2.0 * np.sum(
              _deviator(v["strain_rate"], c) ** 2, axis=(-2, -1))), default=False),
    Field("temperature", (), "T = -tr sigma^k / (d rho) (0 where rho = 0)", "length^2 / time^2",
          needs=("stress_kinetic", "density"), derive=_temperature),
    Field("pressure", (), "p = -tr sigma / d, sigma of Eq. (20a): compression positive", "force / length^(d-1)",
          needs=("stress",), derive=_pressure),
    Field("friction_coefficient", (), "mu = |dev sigma| / p, |tau| = sqrt(tau:tau / 2) (0 where p <= 0 to "
                                      "rounding: p <= 1e-12 max|sigma|)", "1",
          needs=("stress", "pressure"), derive=_friction),
    Field("inertial_number", (), "I = gamma_dot d_mean / sqrt(p / rho_p), d_mean = sum m d W / rho, "
                                 "rho_p = rho / phi (0 where rho = 0, phi = 0 or p <= 1e-12 max|sigma|)", "1",
          needs=("shear_rate", "mass_diameter", "density", "volume_fraction", "pressure", "stress"),
          derive=_inertial,
          default=False),
)}


#: output order: the paper's fields first, as in its tables
_ORDER = ("density", "momentum", "velocity", "stress_kinetic", "stress_contact", "stress_boundary",
          "stress_boundary_extended", "ifd", "body_force_density", "stress", "stress_extended")
REGISTRY = {**{n: REGISTRY[n] for n in _ORDER}, **{n: f for n, f in REGISTRY.items() if n not in _ORDER}}


def _shipped_codes():
    """(path, quantity function) of each shipped term that a compiled loop
    computes itself -> the loop's code (cgpost.compiled: the particle columns
    m, m v, m v ⊗ v; the flow–flow columns −f ⊗ r, n ⊗ n).  Looked up by
    identity, so a field declared anew (register) with another function takes
    the generic columns."""
    from . import compiled

    shipped = {("particles", "point", "centre"): (("density", compiled.MASS), ("momentum", compiled.MOMENTUM),
                                                  ("momentum_flux", compiled.MOMENTUM_FLUX)),
               ("flow-flow", "segment", "branch"): (("stress_contact", compiled.STRESS),
                                                    ("fabric", compiled.FABRIC))}
    codes = {}
    for path, names in shipped.items():
        for name, code in names:
            for term in REGISTRY[name].terms:
                if term.path == path:
                    codes[path, term.quantity] = code
    return codes


_SHIPPED = _shipped_codes()


def _compiled_codes(path, group):
    """The compiled loop's codes for every field of a path group, in order, or
    None if one of them is not a shipped quantity (then the generic columns)."""
    from .compiled import WIDTH

    codes = []
    for name, k in group:
        terms = [t for t in REGISTRY[name].terms if t.path == path]
        code = _SHIPPED.get((path, terms[0].quantity)) if len(terms) == 1 else None
        if code is None or WIDTH[code] != k:
            return None
        codes.append(code)
    return codes


def _missing(name, what):
    raise ValueError(f"{name} needs {what}")


def register(field: Field) -> Field:
    """Add a field to :data:`REGISTRY` (the engine, writer and CLIs read it)."""
    for n in field.needs:
        if n not in REGISTRY:
            raise ValueError(f"field {field.name} needs {n}, which is not declared")
    for t in field.terms:
        if t.path not in PATHS:
            raise ValueError(f"field {field.name}: unknown path {t.path}")
    REGISTRY[field.name] = field
    return field


def default_fields():
    return tuple(n for n, f in REGISTRY.items() if f.output and f.default)


def output_fields():
    return tuple(n for n, f in REGISTRY.items() if f.output)


def linear_needs(names) -> tuple:
    """The linear sums that the fields ``names`` are computed from, in registry order."""
    need, todo = set(), list(names)
    while todo:
        f = REGISTRY[todo.pop()]
        if f.linear:
            need.add(f.name)
        todo.extend(n for n in f.needs if n not in need)
    return tuple(n for n, f in REGISTRY.items() if f.linear and n in need)


#: the default output fields, in output order (the paper's, then fabric, T, p, μ)
FIELDS = default_fields()
#: named sets of fields
FIELD_SETS = {
    "paper": _ORDER,
    "rheology": ("density", "velocity", "volume_fraction", "temperature", "velocity_gradient", "strain_rate",
                 "shear_rate", "stress", "pressure", "friction_coefficient", "inertial_number", "fabric"),
}
#: output fields that are not in the default set
OPTIONAL = tuple(n for n in output_fields() if n not in FIELDS)
#: every linear sum, in registry order
LINEAR = tuple(n for n, f in REGISTRY.items() if f.linear)
#: trailing shape of each field: () scalar, (3,) vector, (3, 3) tensor [α, β]
RANK = {n: f.rank for n, f in REGISTRY.items()}
#: the linear sums each field needs
_NEEDS = {n: set(linear_needs([n])) for n in REGISTRY}


@dataclass
class _Context:
    gravity: np.ndarray
    dimension: int


class CoarseGrainer:
    """Coarse-grain snapshots into the fields of the paper.

    Parameters
    ----------
    grid : Grid or coordinate system
        Resolved directions and grid points; others are averaged over the box.
        A Grid means Cartesian coordinates on it (:mod:`cgpost.coordinates`:
        the coordinate system owns the distances and the averaging volume).
    kernel : Kernel
        Coarse-graining function W (Gaussian, Lucy, Heaviside).
    fields : iterable of str, optional
        Names from :data:`REGISTRY`; default :func:`default_fields`.
    gravity : array_like, shape (3,), optional
        g for the body-force density b = ρg [length/time²]; default zero.
    ray_direction : array_like, shape (3,), optional
        None (default): σʷ′ exactly as Eq. (24), each semi-infinite line running
        from rᵢ through the boundary particle's centre, along −rᵢₖ.  A vector d:
        each line runs along ±rᵢₖ, whichever goes along d (into the base).
        Identity (23) holds for any line direction, so the balance
        ∂β σ′αβ = Σ(fᵢ − bᵢ)αWᵢ holds either way; but where a flow particle sits
        below a boundary particle's centre (an overhanging rough base), the
        Eq. (24) line runs up through the flow and σ′ does not vanish above it
        (the paper's "artificial results", §2.5).  With d pointing into the base
        every line ends there, and in a depth profile σ′ then obeys Eq. (27).
    compiled : bool or None, optional
        True: add the kernel weights into the sums in compiled loops
        (:mod:`cgpost.compiled`, numba) where they apply — Cartesian
        coordinates and the shipped kernels; False: the reference path, which
        builds sparse weights and multiplies them in.  Equal to rounding.
        None (default): the compiled loops for a snapshot of at least
        ``COMPILED_ABOVE`` items (flow particles + contacts), where they repay
        the second or so that importing numba and loading them costs a
        process once, and for any snapshot once numba is imported (reading a
        dump file imports it); the reference path otherwise.
    block : int, optional
        Flow particles or contacts per block (default :data:`BLOCK`): a
        snapshot with more of either is summed block by block
        (:meth:`linear_sums`), which bounds the memory of the per-item arrays
        by a block's; equal to rounding (the order of additions changes).

    The fields are evaluated by one of two accumulators that know path kinds
    (point, segment, ray), never field names: the depth-profile path (one
    non-periodic resolved direction: every line integral as end-point
    differences of the cumulative kernel) and the general path.

    Examples
    --------
    >>> cg = CoarseGrainer(Grid.linspace(z=(0, 10, 101)), Gaussian(width=0.25),
    ...                    gravity=(0, 0, -1))
    >>> f = cg.compute(snapshot)          # doctest: +SKIP
    >>> f["stress"].shape                 # doctest: +SKIP
    (101, 3, 3)
    """

    def __init__(self, grid, kernel: Kernel, fields=None, gravity=None, method="auto",
                 ray_direction=None, compiled=None, block=None):
        block = BLOCK if block is None else block
        if isinstance(block, bool) or not isinstance(block, (int, np.integer)) or block < 1:
            raise ValueError(f"block must be a positive integer, not {block!r}")
        self.block = int(block)
        if ray_direction is not None:
            ray_direction = np.asarray(ray_direction, np.float64).reshape(3)
            if not (np.all(np.isfinite(ray_direction)) and np.any(ray_direction != 0)):
                raise ValueError("ray_direction must be a finite non-zero vector")
        self.ray_direction = ray_direction
        if method not in ("auto", "general"):
            raise ValueError(f"method must be 'auto' or 'general', not {method!r}")
        self.method = method
        if compiled not in (None, True, False):
            raise ValueError(f"compiled must be None (automatic), True or False, not {compiled!r}")
        self.compiled = compiled
        self._fast_now = None  # the choice for the snapshot being coarse-grained (see _choose_fast)
        self.coordinates = coordinates_of(grid)
        self.grid = self.coordinates.grid  # the points, for the fields' shapes and the output
        grid = self.grid
        self.kernel = kernel
        if fields is None:
            fields = default_fields()
            if grid.dim == 0:  # the extended stress is infinite without a resolved direction (§2.5)
                fields = tuple(f for f in fields if f not in ("stress_boundary_extended", "stress_extended"))
        fields = tuple(fields)
        unknown = [f for f in fields if f not in REGISTRY or not REGISTRY[f].output]
        if unknown:
            raise ValueError(f"unknown field(s) {', '.join(unknown)}; choose from {', '.join(output_fields())}")
        self.fields = fields
        self.linear = linear_needs(fields)
        g = np.zeros(3) if gravity is None else np.asarray(gravity, np.float64).reshape(3)
        if not np.all(np.isfinite(g)):
            raise ValueError("gravity is not finite")
        self.gravity = g
        if not getattr(kernel, "has_gradient", True) and any(
                t.path[1] == "gradient" for n in self.linear for t in REGISTRY[n].terms):
            wants = [f for f in fields if any(t.path[1] == "gradient" for n in linear_needs([f])
                                              for t in REGISTRY[n].terms)]
            raise ValueError(f"{', '.join(wants)} need the kernel's gradient, which for the {kernel.name} kernel is a "
                             f"delta on its cutoff sphere: use the Gaussian or Lucy kernel")
        # the path groups: every term of every linear sum, grouped by path (names only: the
        # quantities stay in the registry, so that a CoarseGrainer pickles for worker processes)
        self._groups = {}
        for name in self.linear:
            for term in REGISTRY[name].terms:
                self._groups.setdefault(term.path, []).append((name, int(np.prod(RANK[name]) or 1)))

    # -- one snapshot --------------------------------------------------------
    def linear_sums(self, snap: Snapshot) -> dict:
        """The linear sums of one snapshot.

        Returns a dict name -> ndarray of shape ``grid.shape + RANK[name]``.

        Every sum is linear in the particles and in the contacts, so a
        snapshot with more than ``block`` flow particles or contacts is
        summed in parts and the parts added: the particle path groups over
        blocks of ``block`` flow particles, the contact path groups over
        blocks of ``block`` contacts (:meth:`_contact_blocks`).  The
        per-item arrays (columns, classified contacts, end points) then take
        a block's memory, not the snapshot's; only the order of the
        additions changes.
        """
        grid, box = self.grid, snap.box
        self.coordinates.check(box)
        flow = np.flatnonzero(~snap.boundary)
        contact_groups = {p: g for p, g in self._groups.items() if p[0] != "particles"}
        blocked = max(flow.size, len(snap.contacts) if contact_groups else 0) > self.block
        # the choice holds for this snapshot only (and a module does not pickle: workers send CoarseGrainers back)
        self._fast_now = self._choose_fast(snap)
        try:
            r = box.wrap(snap.positions) if self._fast_now is None else self._fast_now.wrap(box, snap.positions)
            if not blocked:
                cc = self._classify(snap, r) if contact_groups else None
                parts = self._accumulate(snap, r, flow, _particle_items(snap, flow), cc)
            else:
                parts = self._blocked_sums(snap, r, flow, contact_groups)
        finally:
            self._fast_now = None
        out = {}
        G = grid.size
        for name in self.linear:
            k = math.prod(RANK[name])  # math's, not numpy's: a sixth of a small snapshot's time went to np.prod
            total = np.zeros((G, k))
            for term in REGISTRY[name].terms:
                total += parts[(term.path, name)]
            out[name] = total.reshape(grid.shape + RANK[name])
        return out

    def _blocked_sums(self, snap, r, flow, contact_groups):
        """:meth:`linear_sums`' parts, (path, name) -> (G, k), added block by
        block: the particle groups over blocks of flow particles, then the
        contact groups over blocks of contacts."""
        parts = {}

        def add(part):
            for key, value in part.items():
                parts[key] = parts[key] + value if key in parts else value

        particle_groups = {p: g for p, g in self._groups.items() if p[0] == "particles"}
        if particle_groups:
            particles_only = self._restricted(particle_groups)
            counted = snap.owned is not None and not snap.owned.all()
            for start in range(0, flow.size, self.block):
                rows = flow[start:start + self.block]
                add(particles_only._accumulate(snap, r, rows, _particle_items(snap, rows, counted), None))
        if contact_groups:
            contacts_only = self._restricted(contact_groups)
            m = len(snap.contacts)
            for where, sub, r_sub, cc in self._contact_blocks(snap, r):
                try:
                    part = contacts_only._accumulate(sub, r_sub, np.flatnonzero(~sub.boundary), None, cc)
                except SingularStressError as err:  # its count is this block's: say so
                    raise SingularStressError(f"{err}; counted in contacts {where.start + 1}-{min(where.stop, m)} "
                                              f"of {m}, summed block by block", err.items) from None
                del sub, r_sub, cc  # this block's arrays go before the next block's come
                add(part)
        for path, group in self._groups.items():  # the groups that no block had items for
            for name, k in group:
                parts.setdefault((path, name), np.zeros((self.grid.size, k)))
        return parts

    def _accumulate(self, snap, r, flow, particles, cc):
        """The sums of every path group by the accumulator for this grid: the
        box (no resolved direction), the depth profile or the general one;
        a dict (path, field name) -> (G, k)."""
        if self.grid.dim == 0:
            return self._box_sums(snap, r, flow, particles, cc)
        if self.method == "auto" and self.coordinates.profile_axis(snap.box) is not None:
            return self._profile_sums(snap, r, flow, particles, cc)
        return self._general_sums(snap, r, flow, particles, cc)

    def _restricted(self, groups):
        """This coarse-grainer summing only the path groups ``groups`` (a dict
        path -> group, a part of ``_groups``): a shallow copy, as the
        accumulators read ``self._groups`` (and ``_fast_now``, copied along)."""
        part = copy.copy(self)
        part._groups = groups
        return part

    def _contact_blocks(self, snap, r):
        """(slice of ``snap.contacts``, sub-snapshot, its wrapped positions
        (n_sub, 3), its classified contacts) for each block of ``block``
        contacts of ``snap``.

        Each block is classified against the whole snapshot (``r``: its
        wrapped positions; one id index serves every block); then the
        particles that its flow–flow and flow–boundary contacts touch are
        taken out in their order (a dump's spatial order stays) and the
        contacts' particle indices renumbered to theirs.  The accumulators'
        per-particle arrays (a depth profile gathers each contact onto its
        end points) are then the block's size, not the snapshot's; a particle
        whose contacts fall in two blocks is an end point in both, which
        changes only the order of additions.  The sub-snapshot keeps the
        particles' ids (for error messages) and has no contacts of its own:
        they come classified.  A block with neither kind (boundary–boundary
        contacts only) yields nothing."""
        index = IdIndex(snap.ids)
        touched = np.zeros(snap.n_particles, bool)
        renumber = np.zeros(snap.n_particles, np.intp)  # read only at the rows of the current block
        whole = copy.copy(snap)  # the snapshot's particles with one block of contacts, not re-validated
        con = snap.contacts
        for start in range(0, len(con), self.block):
            where = slice(start, start + self.block)
            whole.contacts = con.take(where)
            cc = self._classify(whole, r, index)
            if cc.ff_i.size + cc.fb_i.size == 0:
                continue
            pair = cc.fb_k >= 0
            for ends in (cc.ff_i, cc.ff_j, cc.fb_i, cc.fb_k[pair]):
                touched[ends] = True
            rows = np.flatnonzero(touched)
            touched[rows] = False
            renumber[rows] = np.arange(rows.size)
            fb_k = np.full(cc.fb_k.size, -1, np.intp)
            fb_k[pair] = renumber[cc.fb_k[pair]]
            cc = dataclasses.replace(cc, ff_i=renumber[cc.ff_i], ff_j=renumber[cc.ff_j], fb_i=renumber[cc.fb_i],
                                     fb_k=fb_k)
            yield where, snap.take_particles(rows), r[rows], cc
            del cc, rows, fb_k  # before the next block is classified

    def _items(self, path, r, flow, particles, cc):
        """(starts, vectors, items) of a path: where its paths start, their vectors, the item view."""
        kind, _, along = path
        if kind == "particles":
            return r[flow], None, particles
        if kind == "flow-flow":
            return r[cc.ff_i], cc.ff_branch, ContactItems(cc.ff_force, cc.ff_branch)
        if along == "contact":
            return cc.fb_point, None, ContactItems(cc.fb_force, cc.fb_lever)
        vec = cc.fb_lever if along == "lever" else cc.fb_branch
        return r[cc.fb_i], vec, ContactItems(cc.fb_force, vec)

    @staticmethod
    def _columns(path, group, items):
        """(n, k) columns of every field of a path group, side by side."""
        cols = []
        for name, k in group:
            if path[1] == "gradient":
                k //= 3  # the gradient adds the trailing axis β
            for term in REGISTRY[name].terms:
                if term.path == path:
                    cols.append(np.asarray(term.quantity(items), np.float64).reshape(len(items), k))
        out = cols[0] if len(cols) == 1 else np.hstack(cols)
        if getattr(items, "counted", None) is not None:
            # a ghost's row stays (a contact's path may end there) but adds nothing: x·0 = 0,
            # x·1 = x exactly, so the owned rows' sums are those of a snapshot without ghosts
            out = out * items.counted[:, None]
        return out

    @staticmethod
    def _split_gradient(group, path, res, into):
        """Gradient sums (G, 3 k) laid out [k][β] into each field's (G, k·3)."""
        col = 0
        for name, k in group:  # k counts the field's components, β included
            into[(path, name)] = res[:, col:col + k]
            col += k

    @staticmethod
    def _split(group, path, res, into):
        col = 0
        for name, k in group:
            into[(path, name)] = res[:, col:col + k]
            col += k

    def _box_sums(self, snap, r, flow, particles, cc):
        """No resolved direction: the kernel is constant over the box, so every
        point and every segment contributes its whole quantity divided by the
        box volume, a gradient nothing; a ray's integral is infinite (§2.5:
        its branch vector has no component along a resolved direction)."""
        vol = self.coordinates.averaging_factor(snap.box)
        out = {}
        for path, group in self._groups.items():
            starts, vectors, items = self._items(path, r, flow, particles, cc)
            if path[1] == "ray" and len(items):
                k = 0
                raise self._singular(SingularStressError(
                    "the extended boundary stress (Eq. 24) is infinite without a resolved direction: every "
                    f"semi-infinite line stays in the averaging volume ({len(items)} flow-boundary contacts)",
                    np.arange(len(items))), snap, cc, k)
            columns = self._columns(path, group, items)
            res = np.zeros((1, sum(k for _, k in group)))
            if path[1] != "gradient":
                res[0, :columns.shape[1]] = columns.sum(axis=0) * vol
            self._split(group, path, res, out)
        return out

    def _general_sums(self, snap, r, flow, particles, cc):
        """Every path group through the general weights (points, segments, rays)."""
        coords, kernel, box = self.coordinates, self.kernel, snap.box
        out = {}
        for path, group in self._groups.items():
            starts, vectors, items = self._items(path, r, flow, particles, cc)
            columns, full = self._shipped_columns(path, group, items)
            if columns is None:
                columns = self._columns(path, group, items)
            if path[1] == "gradient":
                self._split_gradient(group, path, _gradient_sums(coords, kernel, box, columns, starts, self._fast()),
                                     out)
                continue
            try:
                res = _weighted_sums(coords, kernel, box, columns, starts, vectors, path[1], self._fast())
            except SingularStressError as err:
                raise self._singular(err, snap, cc, int(err.items[0])) from None
            self._split(group, path, res if full is None else res[:, full], out)
        return out

    def _shipped_columns(self, path, group, items):
        """(columns, expansion) of a path group whose fields are all shipped
        quantities, computed by the compiled loops in one pass (a symmetric
        tensor as its 6 entries: the sums' columns ``expansion`` are the
        fields'); (None, None) for any other group or without the loops."""
        fast = self._fast()
        codes = _compiled_codes(path, group) if fast is not None and path[1] != "gradient" else None
        if codes is None:
            return None, None
        if path[0] == "particles":
            columns = fast.particle_columns(codes, items.m, items.v)
            if items.counted is not None:
                columns *= items.counted[:, None]  # as _columns: a ghost adds nothing
        else:
            columns = fast.contact_columns(codes, items.force, items.vector)
        return columns, fast.expansion(codes)

    def _profile_sums(self, snap, r, flow, particles, cc):
        """The path groups of a depth profile (one non-periodic resolved axis).

        Exact like the general path, but every line integral is written as
        [Φ(end) − Φ(start)]/v with the cumulative 1D kernel Φ (see
        :func:`~cgpost.weights.profile_point_blocks`): each contact adds a
        coefficient to its two end points, and the fields are point sums over
        particle centres and contact points.  Contacts whose path barely
        moves along the axis (|v| ≤ 1e-4 c, where the difference would lose
        digits) go through the general path.

        Memory traffic, not arithmetic, sets the cost at 10⁶ particles, so
        the per-particle columns are built once, contiguous and for flow
        particles only, the flow–flow coefficients are gathered onto their
        end points by one sparse product (no per-column passes, no (m, 9)
        array), and the kernel weights are consumed block by block while in
        cache.  With the compiled loops, the shipped quantities' columns
        (:func:`_compiled_codes`) are computed inside them — the flow–flow
        ones while being gathered onto the end points, a symmetric tensor as
        its 6 entries — and any other declaration takes the generic columns.
        """
        coords, kernel, box = self.coordinates, self.kernel, snap.box
        ax = coords.profile_axis(box)
        tiny = _SHORT * kernel.cutoff
        avg = coords.averaging_factor(box)
        nf = flow.size
        out = {}
        groups = self._groups

        def general(path, group, starts, vectors, items):
            res = _weighted_sums(coords, kernel, box, self._columns(path, group, items), starts, vectors, path[1],
                                 self._fast())
            part = {}
            self._split(group, path, res, part)
            for key, value in part.items():
                out[key] = out[key] + value

        def end_point_factors(vec):
            """1/v_a per contact (0 where |v_a| ≤ 1e-4 c) and which contacts are fast."""
            va = vec[:, ax]
            fast = np.abs(va) > tiny
            inv = np.zeros(va.shape)
            np.divide(1.0, va, out=inv, where=fast)
            return inv, fast

        # gradients of point sums: through the general weights (their cost is that of a density)
        g_path = ("particles", "gradient", "centre")
        if g_path in groups:
            cols = self._columns(g_path, groups[g_path], particles)
            self._split_gradient(groups[g_path], g_path,
                                 _gradient_sums(coords, kernel, box, cols, r[flow], self._fast()), out)

        # flow particle centres: W-weighted particle columns, Φ-weighted flow–flow coefficients
        p_path = ("particles", "point", "centre")
        ff_path = ("flow-flow", "segment", "branch")
        w_cols = None
        w_full = phi_full = None  # the compiled loops' columns -> the fields' (compiled.expansion)
        if p_path in groups:  # the shipped quantities in one compiled pass, any other by its declaration
            w_cols, w_full = self._shipped_columns(p_path, groups[p_path], particles)
            if w_cols is None:
                w_cols = self._columns(p_path, groups[p_path], particles)
        phi = None
        ff_slow = None
        codes = _compiled_codes(ff_path, groups[ff_path]) if ff_path in groups and self._fast() else None
        if codes is not None:  # the shipped quantities: computed and gathered in one compiled loop
            phi, n_slow = self._fast().gather_flow_flow(codes, flow, snap.n_particles, cc, ax, tiny)
            phi_full = self._fast().expansion(codes)
            if n_slow:
                ff_slow = ~(np.abs(cc.ff_branch[:, ax]) > tiny)
        elif ff_path in groups:
            group = groups[ff_path]
            local = np.full(snap.n_particles, -1, np.int32)  # particle row -> flow row
            local[flow] = np.arange(nf, dtype=np.int32)
            inv, fast = end_point_factors(cc.ff_branch)
            items = ContactItems(cc.ff_force, cc.ff_branch)
            # Φ(end)/v at r_j, −Φ(start)/v at r_i: two entries per contact
            phi = _gather_to_rows(nf, np.stack([local[cc.ff_j], local[cc.ff_i]], axis=1),
                                  np.stack([inv, -inv], axis=1), lambda rows: self._columns(ff_path, group, items[rows]))
            if not np.all(fast):
                ff_slow = ~fast
        if w_cols is not None or phi is not None:
            res_w, res_phi = self._profile_point_sums(box, r[flow, ax], w_cols, phi)
            if w_cols is not None:
                self._split(groups[p_path], p_path, res_w if w_full is None else res_w[:, w_full], out)
            if phi is not None:
                self._split(groups[ff_path], ff_path, res_phi if phi_full is None else res_phi[:, phi_full], out)
        if ff_slow is not None:
            s = np.flatnonzero(ff_slow)
            general(ff_path, groups[ff_path], r[cc.ff_i[s]], cc.ff_branch[s],
                    ContactItems(cc.ff_force[s], cc.ff_branch[s]))

        # flow–boundary contacts: their own end points, few and far between (most flow particles
        # touch no boundary) — the flow particle centres, where every line starts, and the contact
        # points, where the segments end and the interaction force density sits: two point sums,
        # each with only the columns that are not zero there
        fb = [p for p in groups if p[0] == "flow-boundary"]
        if not fb:
            return out
        m_fb = cc.fb_i.size
        cp_path = ("flow-boundary", "point", "contact")
        cp_w = None
        if cp_path in groups:
            cp_w = self._columns(cp_path, groups[cp_path], ContactItems(cc.fb_force, cc.fb_lever))
        lines = [p for p in fb if p[1] in ("segment", "ray")]
        widths = [sum(k for _, k in groups[p]) for p in lines]
        at_start = np.empty((m_fb, sum(widths))) if lines else None
        seg_width = sum(w for p, w in zip(lines, widths) if p[1] == "segment")
        at_end = np.empty((m_fb, seg_width)) if seg_width else None
        const, slow = {}, []
        col = end_col = 0
        for path, width in zip(lines, widths):
            group = groups[path]
            vec = cc.fb_lever if path[2] == "lever" else cc.fb_branch
            inv, fast = end_point_factors(vec)
            coef = self._columns(path, group, ContactItems(cc.fb_force, vec)) * inv[:, None]
            np.negative(coef, out=at_start[:, col:col + width])  # the line starts at r_i ...
            if path[1] == "segment":
                at_end[:, end_col:end_col + width] = coef  # ... and ends at the contact point
                end_col += width
            else:
                # ... or runs to infinity: going down (v > 0) Φ(+∞) = 1 everywhere
                const[path] = coef[inv > 0].sum(axis=0) * avg
            if not np.all(fast):
                slow.append((path, np.flatnonzero(~fast), vec))
            col += width
        res_start = res_end = None
        if at_start is not None:
            _, res_start = self._profile_point_sums(box, r[cc.fb_i, ax], None, at_start)
        if cp_w is not None or at_end is not None:
            res_w, res_end = self._profile_point_sums(box, cc.fb_point[:, ax], cp_w, at_end)
            if cp_w is not None:
                self._split(groups[cp_path], cp_path, res_w, out)
        col = end_col = 0
        for path, width in zip(lines, widths):
            block = res_start[:, col:col + width]
            if path[1] == "segment":
                block = block + res_end[:, end_col:end_col + width]
                end_col += width
            if path in const:
                block = block + const[path]
            self._split(groups[path], path, block, out)
            col += width
        for path, s, vec in slow:
            try:
                general(path, groups[path], r[cc.fb_i[s]], vec[s], ContactItems(cc.fb_force[s], vec[s]))
            except SingularStressError as err:
                raise self._singular(err, snap, cc, int(s[err.items[0]])) from None
        return out

    def _profile_point_sums(self, box, z, w_cols, phi_cols):
        """Σᵢ W(g − zᵢ) w_cols[i] and Σᵢ Φ(g − zᵢ) phi_cols[i] at every grid point g.

        ``z``: (n,) point coordinates; ``w_cols``, ``phi_cols``: (n, k) and
        (n, l) C-contiguous, or None.  Returns the two sums, (G, k) and (G, l)
        (None for None).  Φ = 1 above a point's cutoff enters as a histogram
        of the points' step indices, cumulated."""
        G = self.grid.coords[0].size
        avg = self.coordinates.averaging_factor(box)
        w_cols = None if w_cols is None else np.ascontiguousarray(w_cols)
        phi_cols = None if phi_cols is None else np.ascontiguousarray(phi_cols)
        res_w = None if w_cols is None else np.zeros((G, w_cols.shape[1]))
        res_phi = hist = None
        if phi_cols is not None:
            res_phi = np.zeros((G, phi_cols.shape[1]))
            hist = np.zeros((G + 1, phi_cols.shape[1]))
        blocks = self.coordinates.profile_blocks(self.kernel, box, z)
        fast = self._fast()
        if fast is not None:  # the same sums, every weight added as it is computed
            blocks = ()
            fast.profile_sums(self.grid, self.kernel, avg, z, w_cols, phi_cols, res_w, res_phi, hist)
        for rows, indptr, g_idx, W, Phi, step in blocks:
            nb = rows.stop - rows.start
            if res_w is not None:
                _add_csc_product(res_w, W, g_idx, indptr, w_cols[rows])
            if res_phi is not None:
                a = phi_cols[rows]
                _add_csc_product(res_phi, Phi, g_idx, indptr, a)
                _add_csc_product(hist, np.ones(nb), step, np.arange(nb + 1, dtype=np.int32), a)
        if res_phi is not None:
            res_phi += np.cumsum(hist[:G], axis=0) * avg
        return res_w, res_phi

    def _fast(self):
        """:mod:`cgpost.compiled` for the snapshot being coarse-grained, or None."""
        return self._fast_now

    def _choose_fast(self, snap):
        """:mod:`cgpost.compiled` if it applies (see :func:`_compiled_for`) and
        is wanted for this snapshot (``compiled``), else None.  The size test
        comes first: a small job that would have to build the loops or import
        numba does not; once they cost next to nothing (the ahead-of-time
        module built, a millisecond to import, or numba imported, ~0.1 s to
        load its cache: :func:`cgpost.compiled.cheap`), even a 1000-particle
        snapshot repays them (1.3 against 2.5 ms each)."""
        if self.compiled is False or self.grid.dim == 0:
            return None
        if (self.compiled is None and int((~snap.boundary).sum()) + len(snap.contacts) < COMPILED_ABOVE
                and not _compiled().cheap()):
            return None
        return _compiled_for(self.coordinates, self.kernel)

    def _classify(self, snap, r, index=None):
        cc = classify_contacts(snap, positions=r, index=index, fast=self._fast())
        if self.ray_direction is not None:
            flip = cc.fb_branch @ self.ray_direction > 0  # the line runs along −v
            cc.fb_branch = np.where(flip[:, None], -cc.fb_branch, cc.fb_branch)
        return cc

    @staticmethod
    def _singular(err, snap, cc, k):
        other = "a wall" if cc.fb_k[k] < 0 else f"boundary particle {snap.ids[cc.fb_k[k]]}"
        return SingularStressError(f"{err} (first: flow particle {snap.ids[cc.fb_i[k]]} on {other})", err.items)

    def derive(self, sums: dict, dimension: int = 3) -> Fields:
        """The requested fields from (possibly time-averaged) linear sums, each
        derived field from its declaration, in dependency order.  ``dimension``:
        the system's (for the deviator, the trace and the temperature)."""
        ctx = _Context(self.gravity, int(dimension))
        values = dict(sums)

        def get(name):
            if name not in values:
                f = REGISTRY[name]
                if f.linear:
                    raise KeyError(f"linear sum {name} was not computed")
                for n in f.needs:
                    get(n)
                values[name] = f.derive(values, ctx)
            return values[name]

        out = Fields(self.grid)
        for name in self.fields:
            out[name] = get(name)
        return out

    def compute(self, snap: Snapshot) -> Fields:
        """All requested fields of one snapshot."""
        return self.derive(self.linear_sums(snap), snap.box.dimension)

    def describe(self) -> dict:
        """What a reader of the output needs to know about this coarse-graining."""
        d = dict(self.kernel.describe())
        d.update(
            resolved_axes=",".join(self.grid.names),
            gravity=self.gravity.tolist(),
            extended_stress_lines=("Eq. (24): from r_i along -r_ik" if self.ray_direction is None else
                                   f"along +-r_ik, whichever goes along {self.ray_direction.tolist()}"),
            sign_convention=(
                "paper's (Weinhart et al. 2012): sigma = -sum f (x) r, compression negative; "
                "tensors [alpha, beta] = [force component, branch component]"
            ),
        )
        return d


# -- what a run will need, before it starts -------------------------------------------------------------

def _components_per_point(fields) -> int:
    linear = [name for name in LINEAR if any(name in _NEEDS[f] for f in fields)]
    return 3 * sum(int(np.prod(RANK[n])) for n in linear) + 2 * sum(int(np.prod(RANK[f])) for f in fields)


def estimate_memory(n_grid: int, fields=None, n_species: int = 0, species_fields=None) -> float:
    """Bytes a time average over a grid of ``n_grid`` points needs (an estimate
    from above): the averaged linear sums, one snapshot's sums and the
    weighted sums being added (3 × the linear components), the derived fields
    and their copy on writing (2 × the output components), float64.

    A mixture of ``n_species`` species (:mod:`cgpost.species`) adds the same
    for each species over ``species_fields`` (default: ``fields``), and, if
    ``ifd`` is a field, ``ifd_partner``: S × (S + 1) vectors, held 5 times."""
    fields = tuple(FIELDS if fields is None else fields)
    per_point = _components_per_point(fields)
    if n_species:
        own = tuple(fields if species_fields is None else species_fields)
        per_point += n_species * _components_per_point(own)
        if "ifd" in fields:
            per_point += 5 * n_species * (n_species + 1) * 3
    return 8.0 * float(n_grid) * per_point + 64e6  # + blocks of weights and the particle arrays


def estimate_pairs(grid: Grid, kernel: Kernel, box, n_particles: int, n_contacts: int, fields=None) -> float:
    """(item, grid point) kernel evaluations per snapshot, an estimate: a point
    touches the grid points within the cutoff, a contact segment those within
    the cutoff of a branch (taken as 2 cutoffs long), a ray those along the
    whole extent of each non-periodic resolved direction."""
    fields = tuple(FIELDS if fields is None else fields)
    need = set().union(*(_NEEDS[f] for f in fields))
    c = kernel.cutoff

    def touched(extra, ray=False):
        total = 1.0
        for a, g in zip(grid.axes, grid.coords):
            h = (g[-1] - g[0]) / (g.size - 1) if g.size > 1 else np.inf
            if ray and not box.periodic[a]:
                total *= g.size
            else:
                total *= min(g.size, (2 * c + extra) / h + 1)
        return total

    pairs = 0.0
    if need & {"density", "momentum", "momentum_flux", "force_density"}:
        pairs += n_particles * touched(0.0)
    segments = len(need & {"stress_contact", "stress_boundary"}) + ("ifd" in need)
    pairs += segments * n_contacts * touched(2 * c)
    if "stress_boundary_extended" in need:
        pairs += n_contacts * touched(2 * c, ray=True)
    return pairs
