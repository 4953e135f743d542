"""Figures: depth profiles in the style of the paper's Fig. 3, maps like Fig. 1.

Plots show −σ so that compression is positive and say so ("compressive").
"""
from __future__ import annotations

import os

import numpy as np

from .analysis import bed_and_surface, weight_above
from .fields import Fields


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path):
    """Save in the format the extension names, atomically (see write.atomic_output)."""
    from .write import atomic_output

    ext = os.path.splitext(os.fspath(path))[1].lower()
    with atomic_output(path, ext or ".png") as tmp:
        fig.savefig(tmp, dpi=150, format=ext.lstrip(".") or None)


def max_abs_eigenvalue(tensor):
    """|σ| = max_|x|=1 |σx| of the symmetric part (paper Fig. 1), shape tensor.shape[:-2]."""
    sym = 0.5 * (tensor + np.swapaxes(tensor, -1, -2))
    return np.abs(np.linalg.eigvalsh(sym)).max(axis=-1)


def depth_profile(fields: Fields, path, title=None, bed_surface=True):
    """−σzz (dashed), −σ′zz (solid) and the weight of the flow above (dotted)
    against z, with the bed and surface found from σ′zz (grey lines)."""
    plt = _figure()
    (axis,) = fields.grid.names
    z = fields.grid.coords[0]
    a = "xyz".index(axis)
    fig, ax = plt.subplots(figsize=(4.5, 5.5))
    if "stress" in fields:
        ax.plot(-fields["stress"][:, a, a], z, "b--", label=f"$-\\sigma_{{{axis}{axis}}}$ (no IFD correction)")
    if "stress_extended" in fields:
        ax.plot(-fields["stress_extended"][:, a, a], z, "b-", label=f"$-\\sigma'_{{{axis}{axis}}}$ (with IFD)")
    if "body_force_density" in fields:
        w = -weight_above(z, fields["body_force_density"][:, a])
        ax.plot(w, z, "r:", lw=2, label="weight of the flow above")
    if bed_surface and "stress_extended" in fields:
        try:
            bed, surface = bed_and_surface(z, fields["stress_extended"][:, a, a])
            for h in (bed, surface):
                ax.axhline(h, color="0.6", lw=1)
        except ValueError:
            pass
    ax.set_xlabel(f"compressive normal stress $-\\sigma_{{{axis}{axis}}}$")
    ax.set_ylabel(axis)
    ax.legend(loc="upper right", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def maps(fields: Fields, path, particles=None, title=None):
    """Contour maps on a 2D grid: |t| and |σ| (max |eigenvalue|) as in Fig. 1,
    with particles drawn if given as (positions (n, 3), radii (n,), boundary (n,))."""
    plt = _figure()
    names = fields.grid.names
    axes = fields.grid.axes
    X, Y = np.meshgrid(*fields.grid.coords, indexing="ij")
    panels = []
    if "ifd" in fields:
        panels.append(("|t|  (boundary IFD, Eq. 21)", np.linalg.norm(fields["ifd"], axis=-1)))
    if "stress" in fields:
        panels.append(("|σ|  (max |eigenvalue|, Eq. 20a)", max_abs_eigenvalue(fields["stress"])))
    if not panels and "density" in fields:
        panels.append(("density ρ", fields["density"]))
    fig, axs = plt.subplots(1, len(panels), figsize=(5.0 * len(panels), 4.2), squeeze=False)
    for ax, (label, val) in zip(axs[0], panels):
        cs = ax.contourf(X, Y, val, levels=30, cmap="viridis")
        fig.colorbar(cs, ax=ax, shrink=0.85)
        if particles is not None:
            pos, rad, bnd = particles
            for p, r, b in zip(pos, rad, bnd):
                ax.add_patch(plt.Circle((p[axes[0]], p[axes[1]]), r, fill=False, color="w", lw=0.8))
                if b:
                    ax.plot(p[axes[0]], p[axes[1]], "wx", ms=6)
        ax.set_aspect("equal")
        ax.set_xlabel(names[0])
        ax.set_ylabel(names[1])
        ax.set_title(label, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
