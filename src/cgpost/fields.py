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
from .weights import _SHORT, SingularStressError, averaging_factor, path_weights, profile_point_weights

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


def _scatter_add(out, index, values):
    """out[index] += values for repeated indices (a fast np.add.at for 2D):
    one bincount per column keeps each pass's output array small enough for
    the cache at 10⁶ particles."""
    n, k = out.shape
    index = np.asarray(index)
    values = np.asarray(values)
    for j in range(k):
        out[:, j] += np.bincount(index, weights=values[:, j], minlength=n)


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

        def accumulate(g_idx, i_idx, w, n_items, columns):
            mat = _weights_matrix(w, g_idx, i_idx, size, n_items)
            return np.asarray(mat @ columns)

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
            g_idx, i_idx, w = path_weights(grid, kernel, box, r[flow], kind="point")
            res = accumulate(g_idx, i_idx, w, flow.size, np.hstack(cols))
            col = 0
            for name, k in names:
                out[name] = res[:, col:col + k]
                col += k

        contact_fields = want & {"stress_contact", "stress_boundary", "stress_boundary_extended", "ifd"}
        if contact_fields:
            cc = self._classify(snap, r)
            if "stress_contact" in want:
                g_idx, i_idx, w = path_weights(grid, kernel, box, r[cc.ff_i], cc.ff_branch, kind="segment")
                out["stress_contact"] = -accumulate(g_idx, i_idx, w, cc.ff_i.size, _outer(cc.ff_force, cc.ff_branch))
            if "stress_boundary" in want:
                g_idx, i_idx, w = path_weights(grid, kernel, box, r[cc.fb_i], cc.fb_lever, kind="segment")
                out["stress_boundary"] = -accumulate(g_idx, i_idx, w, cc.fb_i.size, _outer(cc.fb_force, cc.fb_lever))
            if "ifd" in want:
                g_idx, i_idx, w = path_weights(grid, kernel, box, cc.fb_point, kind="point")
                out["ifd"] = accumulate(g_idx, i_idx, w, cc.fb_i.size, cc.fb_force)
            if "stress_boundary_extended" in want:
                try:
                    g_idx, i_idx, w = path_weights(grid, kernel, box, r[cc.fb_i], cc.fb_branch, kind="ray")
                except SingularStressError as err:
                    raise self._singular(err, snap, cc, int(err.items[0])) from None
                out["stress_boundary_extended"] = -accumulate(
                    g_idx, i_idx, w, cc.fb_i.size, _outer(cc.fb_force, cc.fb_branch)
                )
        return {name: out[name].reshape(grid.shape + RANK[name]) for name in self.linear}

    def _profile_sums(self, snap: Snapshot, r, want) -> dict:
        """Linear sums for a depth profile (one non-periodic resolved axis).

        Exact like the general path, but every line integral is written as
        [Φ(end) − Φ(start)]/v with the cumulative 1D kernel Φ (see
        :func:`~cgpost.weights.profile_point_weights`): each contact adds a
        coefficient to its two end points, and the fields are point sums over
        particle centres and contact points.  Contacts whose branch barely
        moves along the axis (|v| ≤ 1e-4 c, where the difference would lose
        digits) go through the general path.
        """
        grid, kernel, box = self.grid, self.kernel, snap.box
        ax = grid.axes[0]
        G = grid.size
        tiny = _SHORT * kernel.cutoff
        avg = averaging_factor(grid, box)
        n = snap.n_particles
        flow = np.flatnonzero(~snap.boundary)
        out = {}
        w_cols, w_names = [], []  # per-particle columns weighted by W
        phi = {}  # name -> per-particle (n, 9) coefficients of Φ
        const = {}  # name -> (9,) constant added at every grid point
        extra = {}  # name -> contributions from the general path
        if "density" in want:
            w_cols.append(snap.masses[:, None]); w_names.append(("density", 1))
        if "momentum" in want:
            w_cols.append(snap.masses[:, None] * snap.velocities); w_names.append(("momentum", 3))
        if "momentum_flux" in want:
            w_cols.append(snap.masses[:, None] * _outer(snap.velocities, snap.velocities))
            w_names.append(("momentum_flux", 9))
        if "force_density" in want:
            w_cols.append(snap.forces); w_names.append(("force_density", 3))

        def general(name, starts, vectors, q, kind):
            g_idx, i_idx, w = path_weights(self.grid, kernel, box, starts, vectors, kind=kind)
            mat = _weights_matrix(w, g_idx, i_idx, G, len(starts))
            extra[name] = extra.get(name, 0.0) + np.asarray(mat @ q)

        def end_point_terms(force, vec):
            """Q = −f⊗v per contact, the coefficient Q/v_a its line puts on Φ at the end
            points, and which contacts go through the general path (|v_a| ≤ 1e-4 c)."""
            q = -_outer(force, vec)
            va = vec[:, ax]
            fast = np.abs(va) > tiny
            return q, va, fast, np.where(fast[:, None], q / np.where(fast, va, 1.0)[:, None], 0.0)

        contact_fields = want & {"stress_contact", "stress_boundary", "stress_boundary_extended", "ifd"}
        cp_phi = cp_w = None
        if contact_fields:
            cc = self._classify(snap, r)
            if "stress_contact" in want:
                q, _, fast, coef = end_point_terms(cc.ff_force, cc.ff_branch)
                a = np.zeros((n, 9))
                _scatter_add(a, cc.ff_j, coef)
                _scatter_add(a, cc.ff_i, -coef)
                phi["stress_contact"] = a
                if not np.all(fast):
                    general("stress_contact", r[cc.ff_i[~fast]], cc.ff_branch[~fast], q[~fast], "segment")
            if "stress_boundary" in want or "ifd" in want:
                cp_phi = np.zeros((cc.fb_i.size, 9))
                cp_w = cc.fb_force
            if "stress_boundary" in want:
                q, _, fast, coef = end_point_terms(cc.fb_force, cc.fb_lever)
                a = np.zeros((n, 9))
                _scatter_add(a, cc.fb_i, -coef)
                phi["stress_boundary"] = a
                cp_phi = coef  # the other end point is the contact point
                if not np.all(fast):
                    general("stress_boundary", r[cc.fb_i[~fast]], cc.fb_lever[~fast], q[~fast], "segment")
            if "stress_boundary_extended" in want:
                q, v, fast, coef = end_point_terms(cc.fb_force, cc.fb_branch)
                a = np.zeros((n, 9))
                _scatter_add(a, cc.fb_i, -coef)
                phi["stress_boundary_extended"] = a
                # ∫₀^∞ for a path going down (v > 0) ends at Φ(+∞) = 1 everywhere
                const["stress_boundary_extended"] = coef[v > 0].sum(axis=0) * avg
                if not np.all(fast):
                    try:
                        general("stress_boundary_extended", r[cc.fb_i[~fast]], cc.fb_branch[~fast], q[~fast], "ray")
                    except SingularStressError as err:
                        k = int(np.flatnonzero(~fast)[err.items[0]])
                        raise self._singular(err, snap, cc, k) from None

        # particle centres (flow only; boundary particles are no end points)
        g_idx, i_idx, W, Phi, step = profile_point_weights(grid, kernel, box, r[flow, ax])
        if w_cols:
            mat = _weights_matrix(W, g_idx, i_idx, G, flow.size)
            res = np.asarray(mat @ np.hstack(w_cols)[flow])
            col = 0
            for name, k in w_names:
                out[name] = res[:, col:col + k]
                col += k
        if phi:
            names = list(phi)
            coef = np.hstack([phi[nm] for nm in names])[flow]
            res = np.asarray(_weights_matrix(Phi, g_idx, i_idx, G, flow.size) @ coef)
            res += self._steps(step, coef, G) * avg
            for j, nm in enumerate(names):
                out[nm] = res[:, 9 * j:9 * j + 9]
        # contact points
        if cp_w is not None:
            g_idx, i_idx, W, Phi, step = profile_point_weights(grid, kernel, box, cc.fb_point[:, ax])
            if "ifd" in want:
                out["ifd"] = np.asarray(_weights_matrix(W, g_idx, i_idx, G, cp_w.shape[0]) @ cp_w)
            if "stress_boundary" in want:
                mat = _weights_matrix(Phi, g_idx, i_idx, G, cp_phi.shape[0])
                out["stress_boundary"] = out["stress_boundary"] + np.asarray(mat @ cp_phi) \
                    + self._steps(step, cp_phi, G) * avg
        for name, c in const.items():
            out[name] = out[name] + c
        for name, e in extra.items():
            out[name] = out[name] + e
        return out

    def _classify(self, snap, r):
        cc = classify_contacts(snap, positions=r)
        if self.ray_direction is not None:
            flip = cc.fb_branch @ self.ray_direction > 0  # the line runs along −v
            cc.fb_branch = np.where(flip[:, None], -cc.fb_branch, cc.fb_branch)
        return cc

    @staticmethod
    def _steps(step, coef, G):
        """Σ_p coef_p over points whose cutoff lies entirely below each grid point."""
        hist = np.zeros((G + 1, coef.shape[1]))
        _scatter_add(hist, step, coef)
        return np.cumsum(hist[:G], axis=0)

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
