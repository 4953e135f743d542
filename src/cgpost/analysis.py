"""Derived quantities of depth profiles (paper §3.3)."""
from __future__ import annotations

import numpy as np


def weight_above(z, body_force_z):
    """∫_z^∞ b_z dz′ on the grid (trapezoid rule from the top; b vanishes above
    the top grid point when the grid covers the flow).  Shape of ``z``.
    With gravity along −z this is negative: minus the weight per area of the
    flow above z, which the lithostatic balance σ′zz = ∫_z^∞ b_z dz (Eq. 6 at
    rest) equates to σ′zz."""
    z = np.asarray(z, np.float64)
    b = np.asarray(body_force_z, np.float64)
    seg = 0.5 * (b[1:] + b[:-1]) * np.diff(z)
    out = np.zeros_like(b)
    out[:-1] = np.cumsum(seg[::-1])[::-1]
    return out


def _crossing(z, f, level, upper=True):
    """Highest (upper=True) z where f crosses ``level`` downward going up,
    linearly interpolated between grid points."""
    above = f >= level
    idx = np.flatnonzero(above)
    if idx.size == 0:
        return np.nan
    k = idx[-1] if upper else idx[0]
    if k + 1 >= z.size:
        return float(z[k])
    f0, f1 = f[k], f[k + 1]
    if f0 == f1:
        return float(z[k])
    return float(z[k] + (level - f0) / (f1 - f0) * (z[k + 1] - z[k]))


def bed_and_surface(z, stress_extended_zz, tolerance=0.02):
    """Bed and surface heights from the extended normal stress (paper §3.3).

    With compression negative, P(z) = −σ′zz(z) rises from zero at the free
    surface to its maximum at the bed and stays there inside the base (σ′
    extends into the boundary).  The bed is the highest z where P reaches
    (1 − tolerance)·max P, the surface the highest z where P still exceeds
    tolerance·max P ("where it reaches its maximum value and where it
    vanishes, to within 2%").

    Returns (bed, surface) in the units of ``z``.
    """
    z = np.asarray(z, np.float64)
    p = -np.asarray(stress_extended_zz, np.float64)
    top = p.max()
    if not top > 0:
        raise ValueError("the extended normal stress is nowhere compressive: no bed or surface")
    return _crossing(z, p, (1 - tolerance) * top), _crossing(z, p, tolerance * top)


def profile_attributes(fields, tolerance=0.02) -> dict:
    """``{bed, surface, bed_surface_tolerance}`` for a depth profile with the
    extended stress, else ``{}`` (written as HDF5 attributes by both commands)."""
    grid = fields.grid
    if grid.dim != 1 or "stress_extended" not in fields:
        return {}
    a = grid.axes[0]
    try:
        bed, surface = bed_and_surface(grid.coords[0], fields["stress_extended"][:, a, a], tolerance)
    except ValueError:
        return {}
    return dict(bed=bed, surface=surface, bed_surface_tolerance=tolerance)
