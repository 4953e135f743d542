"""Coordinate systems: which directions are resolved, the averaging volume and the distances.

The engine (:mod:`cgpost.fields`) asks a coordinate system for kernel weights
of points, segments, rays and point gradients at its grid points, for the
averaging factor of the directions it does not resolve, and whether the
depth-profile fast path applies; it never computes a distance itself.  So a
new system (cylindrical r–z for a drum, say) is one class with these methods
and plugs in without touching fields or kernels, as MercuryCG's Coordinates
do.

:class:`Cartesian` is the one cgpost has: the resolved axes and points of a
:class:`~cgpost.grid.Grid`, Euclidean distances with periodic images, and
the box lengths of the other axes as the averaging volume.
"""
from __future__ import annotations

from .box import Box
from .grid import Grid
from .kernels import Kernel
from . import weights


class Cartesian:
    """Resolved Cartesian directions and their points (a :class:`Grid`).

    Every method takes the snapshot's box: periodic resolved axes wrap, the
    averaged axes contribute 1/L each."""

    name = "cartesian"

    def __init__(self, grid: Grid):
        self.grid = grid

    # the points, for the fields' shapes and the writer
    @property
    def shape(self):
        return self.grid.shape

    @property
    def size(self):
        return self.grid.size

    @property
    def dim(self):
        return self.grid.dim

    def check(self, box: Box):
        for a in self.grid.axes:
            if a >= box.dimension:
                raise ValueError(f"the grid resolves {'xyz'[a]}, which a {box.dimension}D system does not have")

    def averaging_factor(self, box: Box) -> float:
        """1 / the volume of the averaged directions."""
        return weights.averaging_factor(self.grid, box)

    def path_weights(self, kernel: Kernel, box: Box, starts, vectors=None, kind="point"):
        """Blocks of (rows, grid index, item index, weight) of points, segments or rays."""
        return weights.path_weight_blocks(self.grid, kernel, box, starts, vectors, kind)

    def gradient_weights(self, kernel: Kernel, box: Box, starts):
        """Blocks of (rows, grid index, item index, ∇W (nnz, dim)) of points,
        and the system axis of each gradient column."""
        return weights.point_gradient_blocks(self.grid, kernel, box, starts), self.grid.axes

    def profile_axis(self, box: Box):
        """The axis of the depth-profile fast path (one resolved, non-periodic
        direction: line integrals as differences of the cumulative kernel), or None."""
        if self.grid.dim == 1 and not box.periodic[self.grid.axes[0]]:
            return self.grid.axes[0]
        return None

    def profile_blocks(self, kernel: Kernel, box: Box, z):
        return weights.profile_point_blocks(self.grid, kernel, box, z)


def coordinates_of(grid_or_system):
    """A coordinate system: a Grid means Cartesian coordinates on it."""
    return Cartesian(grid_or_system) if isinstance(grid_or_system, Grid) else grid_or_system
