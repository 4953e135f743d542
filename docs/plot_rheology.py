"""Rheology depth profiles of the chute (issue 9): plot them and print the bulk numbers.

Usage:  python docs/plot_rheology.py FILE.h5 FIG.png

FILE.h5 is a depth profile written by ``cgpost-lammps chute --fields
rheology,stress_extended`` (see docs/make_rheology.sh).  The figure has seven
panels sharing z: volume fraction phi, velocity Vx, temperature T, shear rate
gamma_dot, pressure p (compression positive), friction coefficient mu and
inertial number I; grey lines at the bed and surface.

Printed: the bed, the surface and the flow height; over the bulk (the layer
from bed + 2d to surface - 2d, d = 1 the flow particles' diameter: two
diameters above the bed leave out the layering the rough base imposes and the
kernel's reach into the base (3w); two below the surface leave out the dilute,
ballistic top where p -> 0) the mean and min-max of mu, -sigma_xz/sigma_zz
against tan(theta), I, phi, T, Vx, gamma_dot, p; the momentum balance of the
whole profile (steady uniform flow: sigma'_xz/sigma'_zz = g_x/g_z = -tan
theta at every height, so the departure measures the mean acceleration of
the flow above); and where mu and I are ill-defined (p small).

Sign convention: the paper's, sigma = -sum f (x) r, compression negative;
``pressure`` = -tr sigma / 3 is positive in compression.
"""
from __future__ import annotations

import sys

import h5py
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from cgpost.analysis import bed_and_surface  # noqa: E402

D = 1.0  # flow particle diameter (chute.in)


def load(path):
    with h5py.File(path, "r") as f:
        data = {k: f[k][()] for k in f if isinstance(f[k], h5py.Dataset)}
        attrs = dict(f.attrs)
    return data, attrs


def bulk_stats(z, mask, values):
    v = values[mask]
    return float(v.mean()), float(v.min()), float(v.max())


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2:
        print(__doc__.strip().splitlines()[2], file=sys.stderr)
        return 2
    src, fig_path = argv
    f, a = load(src)
    z = f["z"]
    if "bed" in a and "surface" in a:
        bed, surface = float(a["bed"]), float(a["surface"])
        how = "file attributes"
    else:
        bed, surface = bed_and_surface(z, f["stress_extended"][:, 2, 2])
        how = "bed_and_surface(z, stress_extended[:, 2, 2])"
    theta = float(a.get("theta_degrees", 26.0))
    tan = np.tan(np.radians(theta))
    g = np.asarray(a["gravity"], float)

    phi = f["volume_fraction"]
    vx = f["velocity"][:, 0]
    T = f["temperature"]
    gd = f["shear_rate"]
    p = f["pressure"]
    mu = f["friction_coefficient"]
    I = f["inertial_number"]
    s = f["stress"]
    sxz, szz = s[:, 0, 2], s[:, 2, 2]
    ratio = np.divide(-sxz, szz, out=np.full_like(szz, np.nan), where=szz < 0)

    n_snap = a.get("n_snapshots", "?")
    print(f"{src}: {n_snap} snapshots, t in [{a.get('t_avg', '?')}, {a.get('t_end', '?')}], "
          f"w = {a.get('width', '?')}, theta = {theta:g} deg, tan theta = {tan:.4f}")
    print(f"bed {bed:.2f}, surface {surface:.2f} ({how}); flow height h = {surface - bed:.2f} d")

    lo, hi = bed + 2 * D, surface - 2 * D
    bulk = (z >= lo) & (z <= hi)
    print(f"bulk: bed + 2d .. surface - 2d = [{lo:.2f}, {hi:.2f}] ({bulk.sum()} grid points)")
    if "stress_extended" in f:
        se_ = f["stress_extended"]
        ratio_ext = np.divide(-se_[:, 0, 2], se_[:, 2, 2], out=np.full_like(szz, np.nan), where=se_[:, 2, 2] < 0)
        rel = np.abs(s[:, 0, 2] - se_[:, 0, 2]) / np.abs(se_[:, 0, 2]).max()
        z_same = float(z[(z > bed) & (rel > 1e-3)].max())
        print(f"sigma (20a) and the extended sigma' differ in xz by more than 0.1 % of max |sigma'_xz| up to z = "
              f"{z_same:.2f} (the base's IFD reaches that high), not above")
    else:
        ratio_ext = np.full_like(szz, np.nan)
    rows = [("mu = |dev sigma| / p", mu), ("-sigma_xz / sigma_zz", ratio), ("-sigma'_xz / sigma'_zz", ratio_ext),
            ("I", I), ("phi", phi),
            ("T [g d]", T), ("Vx [sqrt(g d)]", vx), ("gamma_dot [sqrt(g/d)]", gd), ("p [m g / d^2]", p), ("p / (rho_p g d)", p / (6 / np.pi)),
            ("-sigma_zz / p", -szz / np.where(p > 0, p, np.nan)),
            ("sigma_xz / p (sigma_xz > 0)", sxz / np.where(p > 0, p, np.nan))]
    for name, v in rows:
        m, vmin, vmax = bulk_stats(z, bulk, v)
        print(f"  {name:<24s} mean {m:.4f}  min-max {vmin:.4f}-{vmax:.4f}")
    wide = (z >= bed + D) & (z <= surface - D)
    print(f"wider layer bed + 1d .. surface - 1d = [{bed + D:.2f}, {surface - D:.2f}]:")
    for name, v in rows[:6]:
        m, vmin, vmax = bulk_stats(z, wide, v)
        print(f"  {name:<24s} mean {m:.4f}  min-max {vmin:.4f}-{vmax:.4f}")
    for name, r_ in (("-sigma_xz/sigma_zz", ratio), ("-sigma'_xz/sigma'_zz", ratio_ext)):
        m = bulk_stats(z, bulk, r_)[0]
        print(f"{name} in the bulk against tan {theta:g} deg = {tan:.4f}: {(m / tan - 1) * 100:+.2f} %")
    mm = bulk_stats(z, bulk, mu)[0]
    print(f"mu in the bulk against tan {theta:g} deg: {(mm / tan - 1) * 100:+.2f} %")

    # momentum balance of everything above z: sigma'_az(z) = int_z^inf (b_a - d/dt p_a) dz, b = rho g
    if "stress_extended" in f and "density" in f:
        se = f["stress_extended"]
        rho = f["density"]
        seg = 0.5 * (rho[1:] + rho[:-1]) * np.diff(z)
        M = np.zeros_like(rho)
        M[:-1] = np.cumsum(seg[::-1])[::-1]  # mass per area above z
        k = int(np.argmin(np.abs(z - bed)))
        print(f"momentum balance (extended stress, whole flow above the bed, M = {M[k]:.3f} per area): "
              f"-sigma'_xz/sigma'_zz = {-se[k, 0, 2] / se[k, 2, 2]:.4f} at the bed; "
              f"implied mean acceleration of the flow a_x = g_x - sigma'_xz/M = {g[0] - se[k, 0, 2] / M[k]:+.2e}, "
              f"a_z = {g[2] - se[k, 2, 2] / M[k]:+.2e} (g_x = {g[0]:.4f})")
        r_all = np.divide(-se[:, 0, 2], se[:, 2, 2], out=np.full_like(z, np.nan), where=se[:, 2, 2] < -0.02 * M[k])
        ok = (z >= bed) & np.isfinite(r_all)
        print(f"  -sigma'_xz/sigma'_zz from the bed to where sigma'_zz is 2 % of its basal value: "
              f"{np.nanmin(r_all[ok]):.4f}-{np.nanmax(r_all[ok]):.4f}")

    # where mu and I stop being meaningful: p small near the surface
    p_bed = float(np.interp(bed, z, p))
    for frac in (0.1, 0.02):
        zz = z[(z > bed) & (p < frac * p_bed)]
        print(f"p < {frac:g} p(bed) = {frac * p_bed:.3f} above z = {zz.min():.2f} ({zz.min() - surface:+.2f} d from the surface)")
    lowp = (z > bed) & (p < 0.1 * p_bed)
    z_low = float(z[lowp].min())
    top = lowp & (z <= surface)
    print(f"top layer z in [{z_low:.2f}, surface {surface:.2f}] (p < 0.1 p(bed)): mu {mu[top].min():.3f}-{mu[top].max():.3f}, "
          f"I {I[top].min():.2f}-{I[top].max():.2f} (I ~ 1/sqrt(p) grows without bound as p -> 0)")
    above = (z > surface) & (f["density"] > 0)
    print(f"above the surface (dilute, phi < {phi[above].max():.3f}): mu up to {mu[above].max():.3g}, I up to "
          f"{I[above].max():.3g}: ratios of vanishing sums, ill-defined")
    near = (z >= bed) & (z < bed + D)
    print(f"near the bed z in [{bed:.2f}, {bed + D:.2f}): mu {mu[near].min():.3f}-{mu[near].max():.3f}, "
          f"-sigma_xz/sigma_zz {np.nanmin(ratio[near]):.3f}-{np.nanmax(ratio[near]):.3f} (sigma of Eq. 20a; "
          f"there the base's IFD t carries part of the load, so sigma_xz/sigma_zz need not be -tan theta), "
          f"I {I[near].min():.3f}-{I[near].max():.3f}")
    print(f"mu and I are plotted solid from the bed to where p >= 0.1 p(bed), z < {z_low:.2f}; dotted from there "
          f"to the surface, not drawn in the base or above the surface")
    sxx, syy = s[:, 0, 0], s[:, 1, 1]
    for name, v in (("sigma_xx / sigma_zz", sxx / np.where(szz < 0, szz, np.nan)), ("sigma_yy / sigma_zz", syy / np.where(szz < 0, szz, np.nan))):
        m_, a_, b_ = bulk_stats(z, bulk, v)
        print(f"  bulk {name:<20s} mean {m_:.4f}  min-max {a_:.4f}-{b_:.4f} (normal stress differences)")

    # ---- figure
    zmin, zmax = max(z.min(), bed - 3.0), min(z.max(), surface + 2.2)
    sel = (z >= zmin) & (z <= zmax)
    good = sel & (z >= bed) & ~lowp
    dotted = sel & (z >= bed) & lowp & (z <= surface)
    dilute = sel & (z >= surface)
    dense = sel & (z <= surface)
    ext = None
    if "stress_extended" in f:
        se = f["stress_extended"]
        ext = np.divide(-se[:, 0, 2], se[:, 2, 2], out=np.full_like(z, np.nan), where=(se[:, 2, 2] < 0) & (z <= surface))
    fig, axes = plt.subplots(1, 7, figsize=(15, 5.6), sharey=True, constrained_layout=True)
    panels = [
        (phi, r"volume fraction $\phi$", None),
        (vx, r"velocity $V_x$ [$\sqrt{gd}$]", None),
        (T, r"temperature $T$ [$gd$]", None),
        (gd, r"shear rate $\dot\gamma$ [$\sqrt{g/d}$]", None),
        (p, "pressure $p = -\\mathrm{tr}\\,\\sigma/3$\n(compressive positive) [$mg/d^2$]", None),
        (mu, r"friction coefficient $\mu$", "mu"),
        (I, r"inertial number $I$", "I"),
    ]
    for ax, (v, label, kind) in zip(axes, panels):
        ax.axhspan(lo, hi, color="0.92", zorder=0)
        for zl in (bed, surface):
            ax.axhline(zl, color="0.55", lw=0.9)
        if kind is None:
            ax.plot(np.where(dense, v, np.nan)[sel], z[sel], "b-", lw=1.4)
            ax.plot(np.where(dilute, v, np.nan)[sel], z[sel], "b:", lw=1.2)
            ax.set_xlim(0, 1.15 * np.nanmax(np.where(dense, v, np.nan)) if label.startswith("shear") else None)
        else:
            ax.plot(np.where(good, v, np.nan)[sel], z[sel], "b-", lw=1.4,
                    label=r"$\mu = |\mathrm{dev}\,\sigma|/p$" if kind == "mu" else None)
            ax.plot(np.where(dotted, v, np.nan)[sel], z[sel], "b:", lw=1.0)
            if kind == "mu":
                if ext is not None:
                    ax.plot(ext[sel], z[sel], "g--", lw=1.2, label=r"$-\sigma'_{xz}/\sigma'_{zz}$ (extended)")
                ax.axvline(tan, color="r", ls=":", lw=1.3, label=rf"$\tan {theta:g}° = {tan:.3f}$")
                ax.set_xlim(0, 1.0)
                ax.legend(fontsize=7.5, loc="lower right", framealpha=0.95)
            else:
                ax.set_xlim(0, 1.25 * np.nanmax(np.where(good, v, np.nan)))
        ax.set_xlabel(label, fontsize=9)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3, lw=0.5)
    axes[0].set_ylabel("z [d]")
    axes[0].set_ylim(zmin, zmax)
    tr = axes[0].get_yaxis_transform()
    axes[0].text(0.97, bed, "bed ", ha="right", va="bottom", fontsize=8, color="0.35", transform=tr)
    axes[0].text(0.97, surface, "surface ", ha="right", va="bottom", fontsize=8, color="0.35", transform=tr)
    axes[0].text(0.97, 0.5 * (lo + hi), "bulk ", ha="right", va="center", fontsize=8, color="0.35", transform=tr)
    fig.suptitle(f"chute, θ = {theta:g}°, t in [{a.get('t_avg', 0):g}, {a.get('t_end', 0):g}] ({n_snap} snapshots), "
                 f"w = {a.get('width', 0):g} d. Shaded: bulk (bed + 2d to surface − 2d). "
                 f"Dotted: above the surface (dilute); μ, I where p < 0.1 p(bed)", fontsize=10)
    fig.savefig(fig_path, dpi=130)
    print(f"wrote {fig_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
