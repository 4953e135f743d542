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

import numpy as np
from scipy import sparse

from .box import AXES
from .classify import classify_contacts
from .grid import Grid
from .kernels import Kernel
from .snapshot import Snapshot
from .weights import _SHORT, SingularStressError, averaging_factor, path_weight_blocks, profile_point_blocks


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


_csc_matvecs = _private_csc_matvecs()

#: every field the engine can return, in output order
FIELDS = (
    "density",
    "momentum",
    "velocity",
    "stress_kinetic",
    "stress_contact",
    "stress_boundary",
    "stress_boundary_extended",
    "ifd",
    "body_force_density",
    "stress",
    "stress_extended",
)
#: fields that are sums over particles/contacts, averaged over time as they are
LINEAR = (
    "density",
    "momentum",
    "momentum_flux",
    "stress_contact",
    "stress_boundary",
    "stress_boundary_extended",
    "ifd",
    "force_density",
)
OPTIONAL = ("force_density",)
_KINETIC = {"density", "momentum", "momentum_flux"}
_NEEDS = {
    "density": {"density"},
    "momentum": {"momentum"},
    "momentum_flux": {"momentum_flux"},
    "velocity": {"density", "momentum"},
    "stress_kinetic": _KINETIC,
    "stress_contact": {"stress_contact"},
    "stress_boundary": {"stress_boundary"},
    "stress_boundary_extended": {"stress_boundary_extended"},
    "ifd": {"ifd"},
    "force_density": {"force_density"},
    "body_force_density": {"density"},
    "stress": _KINETIC | {"stress_contact", "stress_boundary"},
    "stress_extended": _KINETIC | {"stress_contact", "stress_boundary_extended"},
}
#: trailing shape of each field: () scalar, (3,) vector, (3, 3) tensor [α, β]
RANK = {
    "density": (),
    "momentum": (3,),
    "momentum_flux": (3, 3),
    "velocity": (3,),
    "stress_kinetic": (3, 3),
    "stress_contact": (3, 3),
    "stress_boundary": (3, 3),
    "stress_boundary_extended": (3, 3),
    "ifd": (3,),
    "force_density": (3,),
    "body_force_density": (3,),
    "stress": (3, 3),
    "stress_extended": (3, 3),
}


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
    indptr = np.zeros(n_items + 1, np.int64)
    np.cumsum(np.bincount(i_idx, minlength=n_items), out=indptr[1:])
    return sparse.csc_matrix((w, g_idx, indptr), shape=(n_grid, n_items))


def _add_csc_product(res, data, indices, indptr, columns):
    """res += A · columns in place, A the (len(res) × (len(indptr) − 1)) matrix
    in compressed columns (data, indices, indptr; index arrays of one dtype).

    In place through scipy's own kernel where it is available: a public
    product allocates a new (len(res), k) result for every block."""
    columns = np.ascontiguousarray(columns, np.float64)
    if _csc_matvecs is not None:
        _csc_matvecs(res.shape[0], indptr.size - 1, columns.shape[1], indptr, indices, data, columns.ravel(),
                     res.ravel())
    else:
        res += sparse.csc_matrix((data, indices, indptr), shape=(res.shape[0], indptr.size - 1)) @ columns


def _weighted_sums(grid, kernel, box, columns, starts, vectors=None, kind="point"):
    """Σ_items weight(g) · columns[item] at every grid point g, shape (G, k).

    The weights (:func:`~cgpost.weights.path_weight_blocks`: points,
    segments or rays from ``starts`` along ``vectors``) are multiplied in
    block by block, so memory stays bounded by a block, not by all weights.
    Each block is added into the sums in place (scipy's CSC kernel); without
    it, blocks are pooled until they outweigh the (G, k) result that each
    public product allocates — on a 3D grid that is 10⁶ points × k."""
    G = grid.size
    columns = np.ascontiguousarray(columns, np.float64)
    k = columns.shape[1]
    res = np.zeros((G, k))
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

    for rows, g_idx, i_idx, w in path_weight_blocks(grid, kernel, box, starts, vectors, kind):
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


#: contacts per chunk when their Q = −f⊗v are gathered onto end points (~0.6 MB)
_GATHER_CHUNK = 1 << 13


def _gather_outer_to_rows(n_rows, rows, factors, force, vec, chunk=None):
    """A[p] = Σ_c Σ_e [rows[c, e] = p] · factors[c, e] · (−f_c ⊗ v_c), shape (n_rows, 9).

    Each contact's term −f⊗v (its Q of Eq. 17b/20b/24) is added, scaled, to
    the rows of its end points (``rows``/``factors``: shape (m, e), e entries
    per contact, a row < 0 never occurs).  This is a product with an
    (n_rows × m) incidence matrix in compressed columns; done chunk by chunk
    into one output, the (m, 9) array of all Q is never formed — at 10⁶
    particles its memory traffic, not the arithmetic, was the cost."""
    m, e = rows.shape
    out = np.zeros((n_rows, 9))
    if m == 0:
        return out
    rows = np.ascontiguousarray(rows, np.int32).ravel()
    factors = np.ascontiguousarray(factors, np.float64).ravel()
    if _csc_matvecs is None:  # the public API: one product, all Q at once
        mat = sparse.csc_matrix((factors, rows, np.arange(0, e * m + 1, e)), shape=(n_rows, m))
        return np.asarray(mat @ _outer(-force, vec))
    chunk = chunk or _GATHER_CHUNK
    indptr = np.arange(0, e * chunk + 1, e, dtype=np.int32)
    q = np.empty((chunk, 3, 3))
    for s0 in range(0, m, chunk):
        s1 = min(m, s0 + chunk)
        k = s1 - s0
        np.multiply(force[s0:s1, :, None], vec[s0:s1, None, :], out=q[:k])
        _add_csc_product(out, factors[e * s0:e * s1], rows[e * s0:e * s1], indptr[:k + 1], q[:k].reshape(k, 9))
    out *= -1.0
    return out


class CoarseGrainer:
    """Coarse-grain snapshots into the fields of the paper.

    Parameters
    ----------
    grid : Grid
        Resolved directions and grid points; others are averaged over the box.
    kernel : Kernel
        Coarse-graining function W (Gaussian, Lucy, Heaviside).
    fields : iterable of str, optional
        Subset of :data:`FIELDS` (plus ``force_density``); default all of FIELDS.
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

    Examples
    --------
    >>> cg = CoarseGrainer(Grid.linspace(z=(0, 10, 101)), Gaussian(width=0.25),
    ...                    gravity=(0, 0, -1))
    >>> f = cg.compute(snapshot)          # doctest: +SKIP
    >>> f["stress"].shape                 # doctest: +SKIP
    (101, 3, 3)
    """

    def __init__(self, grid: Grid, kernel: Kernel, fields=None, gravity=None, method="auto",
                 ray_direction=None):
        if ray_direction is not None:
            ray_direction = np.asarray(ray_direction, np.float64).reshape(3)
            if not (np.all(np.isfinite(ray_direction)) and np.any(ray_direction != 0)):
                raise ValueError("ray_direction must be a finite non-zero vector")
        self.ray_direction = ray_direction
        if method not in ("auto", "general"):
            raise ValueError(f"method must be 'auto' or 'general', not {method!r}")
        self.method = method
        self.grid = grid
        self.kernel = kernel
        fields = tuple(FIELDS if fields is None else fields)
        unknown = [f for f in fields if f not in _NEEDS or f == "momentum_flux"]
        if unknown:
            raise ValueError(f"unknown field(s) {', '.join(unknown)}; choose from {', '.join(FIELDS + OPTIONAL)}")
        self.fields = fields
        self.linear = tuple(name for name in LINEAR if any(name in _NEEDS[f] for f in fields))
        g = np.zeros(3) if gravity is None else np.asarray(gravity, np.float64).reshape(3)
        if not np.all(np.isfinite(g)):
            raise ValueError("gravity is not finite")
        self.gravity = g

    # -- one snapshot --------------------------------------------------------
    def linear_sums(self, snap: Snapshot) -> dict:
        """The linear sums of one snapshot (see module docstring).

        Returns a dict name -> ndarray of shape ``grid.shape + RANK[name]``.
        """
        grid, kernel, box = self.grid, self.kernel, snap.box
        for a in grid.axes:
            if a >= box.dimension:
                raise ValueError(f"the grid resolves {AXES[a]}, which a {box.dimension}D system does not have")
        want = set(self.linear)
        r = box.wrap(snap.positions)
        if "force_density" in want and snap.forces is None:
            raise ValueError("force_density needs the total force on each particle")
        if self.method == "auto" and grid.dim == 1 and not box.periodic[grid.axes[0]]:
            out = self._profile_sums(snap, r, want)
            return {name: out[name].reshape(grid.shape + RANK[name]) for name in self.linear}
        out = {}
        size = grid.size

        def sums(columns, starts, vectors=None, kind="point"):
            return _weighted_sums(grid, kernel, box, columns, starts, vectors, kind)

        flow = np.flatnonzero(~snap.boundary)
        if want & (_KINETIC | {"force_density"}):
            m = snap.masses[flow]
            v = snap.velocities[flow]
            cols, names = [], []
            if "density" in want:
                cols.append(m[:, None]); names.append(("density", 1))
            if "momentum" in want:
                cols.append(m[:, None] * v); names.append(("momentum", 3))
            if "momentum_flux" in want:
                cols.append(m[:, None] * _outer(v, v)); names.append(("momentum_flux", 9))
            if "force_density" in want:
                cols.append(snap.forces[flow]); names.append(("force_density", 3))
            res = sums(np.hstack(cols), r[flow])
            col = 0
            for name, k in names:
                out[name] = res[:, col:col + k]
                col += k

        contact_fields = want & {"stress_contact", "stress_boundary", "stress_boundary_extended", "ifd"}
        if contact_fields:
            cc = self._classify(snap, r)
            if "stress_contact" in want:
                out["stress_contact"] = sums(_outer(-cc.ff_force, cc.ff_branch), r[cc.ff_i], cc.ff_branch, "segment")
            if "stress_boundary" in want:
                out["stress_boundary"] = sums(_outer(-cc.fb_force, cc.fb_lever), r[cc.fb_i], cc.fb_lever, "segment")
            if "ifd" in want:
                out["ifd"] = sums(cc.fb_force, cc.fb_point)
            if "stress_boundary_extended" in want:
                try:
                    out["stress_boundary_extended"] = sums(_outer(-cc.fb_force, cc.fb_branch), r[cc.fb_i],
                                                           cc.fb_branch, "ray")
                except SingularStressError as err:
                    raise self._singular(err, snap, cc, int(err.items[0])) from None
        return {name: out[name].reshape(grid.shape + RANK[name]) for name in self.linear}

    def _profile_sums(self, snap: Snapshot, r, want) -> dict:
        """Linear sums for a depth profile (one non-periodic resolved axis).

        Exact like the general path, but every line integral is written as
        [Φ(end) − Φ(start)]/v with the cumulative 1D kernel Φ (see
        :func:`~cgpost.weights.profile_point_blocks`): each contact adds a
        coefficient to its two end points, and the fields are point sums over
        particle centres and contact points.  Contacts whose branch barely
        moves along the axis (|v| ≤ 1e-4 c, where the difference would lose
        digits) go through the general path.

        Memory traffic, not arithmetic, sets the cost at 10⁶ particles, so
        the per-particle columns are built once, contiguous and for flow
        particles only, the contact coefficients are gathered onto their end
        points by one sparse product (no per-column passes), and the kernel
        weights are consumed block by block while in cache.
        """
        grid, kernel, box = self.grid, self.kernel, snap.box
        ax = grid.axes[0]
        G = grid.size
        tiny = _SHORT * kernel.cutoff
        avg = averaging_factor(grid, box)
        flow = np.flatnonzero(~snap.boundary)
        nf = flow.size
        out = {}

        # per-flow-particle columns weighted by W: m, m v, m v v, f
        w_layout = [(name, k) for name, k in (("density", 1), ("momentum", 3), ("momentum_flux", 9),
                                             ("force_density", 3)) if name in want]
        w_cols = None
        if w_layout:
            w_cols = np.empty((nf, sum(k for _, k in w_layout)))
            m = snap.masses[flow]
            v = snap.velocities[flow]
            col = 0
            for name, k in w_layout:
                block = w_cols[:, col:col + k]
                if name == "density":
                    block[:, 0] = m
                elif name == "momentum":
                    np.multiply(m[:, None], v, out=block)
                elif name == "momentum_flux":
                    np.multiply((m[:, None] * v)[:, :, None], v[:, None, :], out=block.reshape(nf, 3, 3))
                else:
                    block[...] = snap.forces[flow]
                col += k

        const = {}  # name -> (9,) constant added at every grid point
        extra = {}  # name -> contributions from the general path

        def general(name, starts, vectors, q, kind):
            extra[name] = extra.get(name, 0.0) + _weighted_sums(grid, kernel, box, q, starts, vectors, kind)

        def end_point_terms(force, vec):
            """1/v_a per contact, the factor its line puts on Φ at the end
            points (0 where |v_a| ≤ 1e-4 c), and which contacts those are,
            for the general path."""
            va = vec[:, ax]
            fast = np.abs(va) > tiny
            inv = np.zeros(va.shape)
            np.divide(1.0, va, out=inv, where=fast)
            return inv, fast

        def slow(name, i, force, vec, fast, kind):
            """The contacts with |v_a| ≤ 1e-4 c, through the general path."""
            if not np.all(fast):
                general(name, r[i[~fast]], vec[~fast], _outer(-force[~fast], vec[~fast]), kind)

        contact_fields = want & {"stress_contact", "stress_boundary", "stress_boundary_extended", "ifd"}
        cc = self._classify(snap, r) if contact_fields else None
        # flow particle centres: W-weighted columns, and the Φ coefficients of σᵇ
        phi = None
        if "stress_contact" in want:
            local = np.full(snap.n_particles, -1, np.int32)  # particle row -> flow row
            local[flow] = np.arange(nf, dtype=np.int32)
            inv, fast = end_point_terms(cc.ff_force, cc.ff_branch)
            # Φ(end)/v at r_j, −Φ(start)/v at r_i: two entries per contact
            phi = _gather_outer_to_rows(nf, np.stack([local[cc.ff_j], local[cc.ff_i]], axis=1),
                                        np.stack([inv, -inv], axis=1), cc.ff_force, cc.ff_branch)
            slow("stress_contact", cc.ff_i, cc.ff_force, cc.ff_branch, fast, "segment")
        if w_cols is not None or phi is not None:
            res_w, res_phi = self._profile_point_sums(box, r[flow, ax], w_cols, phi)
            col = 0
            for name, k in w_layout:
                out[name] = res_w[:, col:col + k]
                col += k
            if phi is not None:
                out["stress_contact"] = res_phi

        # flow–boundary contacts: their own end points, few and far between
        # (most flow particles touch no boundary), as 2 m points — the flow
        # particle centres, then the contact points — each with its columns
        fb_names = [nm for nm in ("stress_boundary", "stress_boundary_extended") if nm in want]
        if "ifd" in want or fb_names:
            m_fb = cc.fb_i.size
            z = np.concatenate([r[cc.fb_i, ax], cc.fb_point[:, ax]])
            cp_w = None
            if "ifd" in want:
                cp_w = np.zeros((2 * m_fb, 3))
                cp_w[m_fb:] = cc.fb_force
            cp_phi = np.zeros((2 * m_fb, 9 * len(fb_names))) if fb_names else None
            for j, name in enumerate(fb_names):
                vec = cc.fb_lever if name == "stress_boundary" else cc.fb_branch
                inv, fast = end_point_terms(cc.fb_force, vec)
                coef = _outer(-cc.fb_force, vec) * inv[:, None]
                cp_phi[:m_fb, 9 * j:9 * j + 9] = -coef  # the line starts at r_i ...
                if name == "stress_boundary":
                    cp_phi[m_fb:, 9 * j:9 * j + 9] = coef  # ... and ends at the contact point
                    slow(name, cc.fb_i, cc.fb_force, vec, fast, "segment")
                else:
                    # ... or runs to infinity: going down (v > 0) Φ(+∞) = 1 everywhere
                    const[name] = coef[inv > 0].sum(axis=0) * avg
                    try:
                        slow(name, cc.fb_i, cc.fb_force, vec, fast, "ray")
                    except SingularStressError as err:
                        k = int(np.flatnonzero(~fast)[err.items[0]])
                        raise self._singular(err, snap, cc, k) from None
            res_w, res_phi = self._profile_point_sums(box, z, cp_w, cp_phi)
            if cp_w is not None:
                out["ifd"] = res_w
            for j, name in enumerate(fb_names):
                out[name] = res_phi[:, 9 * j:9 * j + 9]
        for name, c in const.items():
            out[name] = out[name] + c
        for name, e in extra.items():
            out[name] = out[name] + e
        return out

    def _profile_point_sums(self, box, z, w_cols, phi_cols):
        """Σᵢ W(g − zᵢ) w_cols[i] and Σᵢ Φ(g − zᵢ) phi_cols[i] at every grid point g.

        ``z``: (n,) point coordinates; ``w_cols``, ``phi_cols``: (n, k) and
        (n, l) C-contiguous, or None.  Returns the two sums, (G, k) and (G, l)
        (None for None).  Φ = 1 above a point's cutoff enters as a histogram
        of the points' step indices, cumulated."""
        G = self.grid.size
        avg = averaging_factor(self.grid, box)
        res_w = None if w_cols is None else np.zeros((G, w_cols.shape[1]))
        res_phi = hist = None
        if phi_cols is not None:
            res_phi = np.zeros((G, phi_cols.shape[1]))
            hist = np.zeros((G + 1, phi_cols.shape[1]))
        for rows, indptr, g_idx, W, Phi, step in profile_point_blocks(self.grid, self.kernel, box, z):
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

    def _classify(self, snap, r):
        cc = classify_contacts(snap, positions=r)
        if self.ray_direction is not None:
            flip = cc.fb_branch @ self.ray_direction > 0  # the line runs along −v
            cc.fb_branch = np.where(flip[:, None], -cc.fb_branch, cc.fb_branch)
        return cc

    @staticmethod
    def _singular(err, snap, cc, k):
        other = "a wall" if cc.fb_k[k] < 0 else f"boundary particle {snap.ids[cc.fb_k[k]]}"
        return SingularStressError(f"{err} (first: flow particle {snap.ids[cc.fb_i[k]]} on {other})", err.items)

    def derive(self, sums: dict) -> Fields:
        """Requested fields from (possibly time-averaged) linear sums."""
        rho = sums.get("density")
        out = Fields(self.grid)
        velocity = None
        if rho is not None and "momentum" in sums:
            positive = rho > 0
            safe = np.where(positive, rho, 1.0)
            velocity = np.where(positive[..., None], sums["momentum"] / safe[..., None], 0.0)
        kinetic = None
        if _KINETIC <= sums.keys():
            # σᵏ = −Σ mᵢ v′ᵢ v′ᵢ Wᵢ with v′ = v − V(r): expands to −(Σ m v v W − ρ V V)
            kinetic = -(sums["momentum_flux"] - rho[..., None, None] * velocity[..., :, None] * velocity[..., None, :])
        for name in self.fields:
            if name in sums:
                out[name] = sums[name]
            elif name == "velocity":
                out[name] = velocity
            elif name == "stress_kinetic":
                out[name] = kinetic
            elif name == "body_force_density":
                out[name] = rho[..., None] * self.gravity
            elif name == "stress":
                out[name] = kinetic + sums["stress_contact"] + sums["stress_boundary"]
            elif name == "stress_extended":
                out[name] = kinetic + sums["stress_contact"] + sums["stress_boundary_extended"]
        return out

    def compute(self, snap: Snapshot) -> Fields:
        """All requested fields of one snapshot."""
        return self.derive(self.linear_sums(snap))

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

def estimate_memory(n_grid: int, fields=None) -> float:
    """Bytes a time average over a grid of ``n_grid`` points needs (an estimate
    from above): the averaged linear sums, one snapshot's sums and the
    weighted sums being added (3 × the linear components), the derived fields
    and their copy on writing (2 × the output components), float64."""
    fields = tuple(FIELDS if fields is None else fields)
    linear = [name for name in LINEAR if any(name in _NEEDS[f] for f in fields)]
    per_point = 3 * sum(int(np.prod(RANK[n])) for n in linear) + 2 * sum(int(np.prod(RANK[f])) for f in fields)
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
