"""The simulation box: bounds, periodicity, dimension, minimum image.

Only orthogonal boxes are supported (LAMMPS ``xlo xhi`` style, no tilt factors).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

AXES = "xyz"


@dataclass(frozen=True)
class Box:
    """An orthogonal simulation box.

    Parameters
    ----------
    lo, hi : array_like, shape (3,)
        Lower and upper bounds [length].
    periodic : array_like of bool, shape (3,)
        Which directions are periodic.
    dimension : {2, 3}
        The system's dimension. In 2D (LAMMPS ``dimension 2``) the particles
        live in the x–y plane and densities are per unit area; z is neither
        resolved nor averaged over.
    """

    lo: np.ndarray
    hi: np.ndarray
    periodic: np.ndarray = field(default_factory=lambda: np.zeros(3, bool))
    dimension: int = 3

    def __post_init__(self):
        lo = np.asarray(self.lo, dtype=np.float64).reshape(3)
        hi = np.asarray(self.hi, dtype=np.float64).reshape(3)
        periodic = np.asarray(self.periodic, dtype=bool).reshape(3)
        if self.dimension not in (2, 3):
            raise ValueError(f"box dimension must be 2 or 3, not {self.dimension}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box bounds are not finite")
        live = slice(0, self.dimension)
        if np.any(hi[live] <= lo[live]):
            raise ValueError(f"box has hi <= lo: lo={lo.tolist()}, hi={hi.tolist()}")
        if self.dimension == 2 and periodic[2]:
            periodic = periodic.copy()
            periodic[2] = False  # z has no meaning in a 2D system
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)
        object.__setattr__(self, "periodic", periodic)

    @property
    def lengths(self) -> np.ndarray:
        """Box edge lengths, shape (3,) [length]."""
        return self.hi - self.lo

    def minimum_image(self, d: np.ndarray, out=None) -> np.ndarray:
        """Map difference vectors ``d`` (shape (..., 3)) to their minimum image
        in the periodic directions (into ``out``, float64, if given: may be ``d``)."""
        if out is None:
            d = np.array(d, dtype=np.float64, copy=True)
        else:
            if out is not d:
                out[...] = d
            d = out
        L = self.lengths
        for a in np.flatnonzero(self.periodic):
            d[..., a] -= L[a] * np.round(d[..., a] / L[a])
        return d

    def wrap(self, r: np.ndarray) -> np.ndarray:
        """Wrap positions (shape (..., 3)) into [lo, hi) along periodic directions."""
        r = np.array(r, dtype=np.float64, copy=True)
        L = self.lengths
        for a in np.flatnonzero(self.periodic):
            r[..., a] = self.lo[a] + np.mod(r[..., a] - self.lo[a], L[a])
        return r

    def same_as(self, other: "Box", rtol: float = 1e-12) -> bool:
        return (
            self.dimension == other.dimension
            and bool(np.all(self.periodic == other.periodic))
            and np.allclose(self.lo, other.lo, rtol=rtol, atol=0)
            and np.allclose(self.hi, other.hi, rtol=rtol, atol=0)
        )
