"""Which directions are resolved, and where.

A :class:`Grid` names the resolved axes and gives each a set of evenly spaced
coordinates (numpy.linspace, both ends included).  Every other direction of
the system is averaged over the box: the kernel is taken constant along it and
divided by the box length, so "resolve z" gives the paper's depth profile
averaged over x and y (§3.3).  The grid knows nothing about kernels or fields.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .box import AXES, Box


@dataclass(frozen=True)
class Grid:
    """Resolved axes and their coordinates.

    Parameters
    ----------
    axes : tuple of int
        Resolved axis indices (0 = x, 1 = y, 2 = z), in the order of the
        field arrays' leading dimensions.
    coords : tuple of ndarray
        One strictly increasing coordinate array per resolved axis [length].
    """

    axes: tuple
    coords: tuple

    def __post_init__(self):
        axes = tuple(int(a) for a in self.axes)
        if not 0 <= len(axes) <= 3:
            raise ValueError("a grid resolves 0, 1, 2 or 3 directions")
        if len(set(axes)) != len(axes) or any(a not in (0, 1, 2) for a in axes):
            raise ValueError(f"grid axes must be distinct among x, y, z: {axes}")
        coords = tuple(np.asarray(c, dtype=np.float64).reshape(-1) for c in self.coords)
        if len(coords) != len(axes):
            raise ValueError("one coordinate array per resolved axis")
        for a, c in zip(axes, coords):
            if c.size < 1 or not np.all(np.isfinite(c)):
                raise ValueError(f"grid along {AXES[a]} is empty or not finite")
            if c.size > 1 and np.any(np.diff(c) <= 0):
                raise ValueError(f"grid along {AXES[a]} is not strictly increasing")
        object.__setattr__(self, "axes", axes)
        object.__setattr__(self, "coords", coords)

    @classmethod
    def none(cls) -> "Grid":
        """No resolved direction (MercuryCG's "O"): one value per field, the
        average over the whole box — σᵇ + σʷ is then −(1/V) Σ f⊗r, the virial."""
        return cls((), ())

    @classmethod
    def linspace(cls, **spec) -> "Grid":
        """``Grid.linspace(z=(0, 10, 101))``: n points from min to max inclusive."""
        axes, coords = [], []
        for name, (lo, hi, n) in spec.items():
            if name not in AXES:
                raise ValueError(f"unknown axis {name!r}; use x, y or z")
            n = int(n)
            if n < 1:
                raise ValueError(f"grid along {name} needs at least one point, not {n}")
            if n > 1 and not hi > lo:
                raise ValueError(f"grid along {name}: max {hi} must exceed min {lo}")
            axes.append(AXES.index(name))
            coords.append(np.linspace(float(lo), float(hi), n))
        return cls(tuple(axes), tuple(coords))

    @classmethod
    def parse(cls, specs) -> "Grid":
        """Parse ``["z=0:10:101", "x=0:20:41"]`` (the command-line form)."""
        kw = {}
        for spec in specs:
            try:
                name, rng = spec.split("=", 1)
                lo, hi, n = rng.split(":")
                name = name.strip().lower()
                kw[name] = (float(lo), float(hi), int(n))
            except ValueError:
                raise ValueError(f"grid {spec!r} is not AXIS=MIN:MAX:N") from None
            if name not in AXES:
                raise ValueError(f"grid {spec!r}: unknown axis {name!r}; use x, y or z")
        return cls.linspace(**kw)

    @property
    def dim(self) -> int:
        return len(self.axes)

    @property
    def shape(self) -> tuple:
        return tuple(c.size for c in self.coords)

    @property
    def size(self) -> int:
        return int(np.prod(self.shape))

    @property
    def names(self) -> tuple:
        return tuple(AXES[a] for a in self.axes)

    def averaged_axes(self, box: Box) -> tuple:
        """Axes of the system that are averaged over (not resolved)."""
        return tuple(a for a in range(box.dimension) if a not in self.axes)

    def check_in(self, box: Box) -> None:
        """Raise ValueError if the grid is outside the box or resolves z in 2D."""
        for a, c in zip(self.axes, self.coords):
            if a >= box.dimension:
                raise ValueError(f"grid resolves {AXES[a]}, which a {box.dimension}D system does not have")
            tol = 1e-9 * box.lengths[a]
            if c[0] < box.lo[a] - tol or c[-1] > box.hi[a] + tol:
                raise ValueError(
                    f"grid along {AXES[a]} [{c[0]:g}, {c[-1]:g}] is outside the box "
                    f"[{box.lo[a]:g}, {box.hi[a]:g}]"
                )

    def points(self) -> np.ndarray:
        """All grid points, shape (*shape, dim) (shape (0,) without resolved directions)."""
        if not self.axes:
            return np.zeros((0,))
        mesh = np.meshgrid(*self.coords, indexing="ij")
        return np.stack(mesh, axis=-1)
