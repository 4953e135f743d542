"""Engine speed: cgpost against a dense numpy evaluation of the same fields.

Run:  python benchmarks/bench_engine.py [--quick]

Prints, for each case, the median time per snapshot of cgpost and of the
dense baseline (every item evaluated at every grid point, with the same
closed-form kernel integrals), measured in the same process, and their
ratio.  The machine is shared and noisy: medians over repeats, and ratios.

Cases (issue #2):
  1. chute-like snapshot (~1000 flow + ~50 boundary particles, ~3000
     contacts, w = 0.25), 200-point depth profile, all fields; target ≤ 5 ms;
  2. the same with x, y, z resolved at spacing w/2 (the dense baseline is
     timed on a subset of items and scaled to all of them: it would take
     minutes);
  3. 10³ … 10⁶ particles (contacts in proportion) on a depth profile: the
     time per particle must stay flat;
  4. (beyond the issue) an x–z map at spacing w for 10⁴ and 10⁵ particles:
     time per particle and peak memory, which the block-by-block weights keep
     proportional to the particles.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from chute_like import chute_like  # noqa: E402

import cgpost as cg  # noqa: E402
from cgpost.classify import classify_contacts  # noqa: E402
from cgpost.fields import _outer  # noqa: E402


def median_time(fn, repeats):
    fn()  # warm-up: first-touch allocations and caches are not what a long run sees
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def dense_fields(snap, grid, kernel, items=None):
    """All fields by brute force: every item at every grid point.

    Line integrals use the same exact chord formula as cgpost but on the
    full (items × grid points) arrays.  ``items`` limits each item class to
    its first k entries (to time huge cases on a subset)."""
    box = snap.box
    pts = grid.points().reshape(-1, grid.dim)
    axes = list(grid.axes)
    D = grid.dim
    c = kernel.cutoff
    avg = cg.weights.averaging_factor(grid, box)
    L = box.lengths[axes]
    per = box.periodic[axes]
    r = box.wrap(snap.positions)
    flow = np.flatnonzero(~snap.boundary)[:items]

    def mi(d):
        d = d.copy()
        for j in range(D):
            if per[j]:
                d[..., j] -= L[j] * np.round(d[..., j] / L[j])
        return d

    def point(x):
        y = mi(pts[None, :, :] - x[:, None, axes])
        return kernel.value((y * y).sum(-1), D) * avg

    def line(x, v, ray):
        y = mi(pts[None, :, :] - x[:, None, axes])
        vv = v[:, None, axes]
        a = np.sqrt((vv * vv).sum(-1))
        t0 = (y * vv).sum(-1) / a
        d2 = np.maximum((y * y).sum(-1) - t0 * t0, 0)
        inside = d2 < c * c
        h = np.sqrt(np.where(inside, c * c - d2, 0))
        lo = np.maximum(0, (-h - t0) / a)
        hi = (h - t0) / a if ray else np.minimum(1, (h - t0) / a)
        ok = inside & (hi > lo)
        w = np.zeros(ok.shape)
        a = np.broadcast_to(a, ok.shape)
        w[ok] = kernel.line_integral(d2[ok], (t0 + lo * a)[ok], (t0 + hi * a)[ok], D) / a[ok]
        return w * avg

    m = snap.masses[flow]
    v = snap.velocities[flow]
    Wp = point(r[flow])
    out = {"density": Wp.T @ m, "momentum": Wp.T @ (m[:, None] * v),
           "momentum_flux": Wp.T @ (m[:, None] * _outer(v, v))}
    cc = classify_contacts(snap, positions=r)
    ff = slice(0, items)
    out["stress_contact"] = -line(r[cc.ff_i[ff]], cc.ff_branch[ff], False).T @ _outer(cc.ff_force[ff],
                                                                                       cc.ff_branch[ff])
    out["stress_boundary"] = -line(r[cc.fb_i[ff]], cc.fb_lever[ff], False).T @ _outer(cc.fb_force[ff],
                                                                                      cc.fb_lever[ff])
    out["ifd"] = point(cc.fb_point[ff]).T @ cc.fb_force[ff]
    out["stress_boundary_extended"] = -line(r[cc.fb_i[ff]], cc.fb_branch[ff], True).T @ _outer(
        cc.fb_force[ff], cc.fb_branch[ff])
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="fewer repeats and sizes up to 1e5")
    args = ap.parse_args(argv)
    rep = 5 if args.quick else 21
    kernel = cg.Gaussian(width=0.25)
    gravity = (np.sin(np.radians(26)), 0, -np.cos(np.radians(26)))

    snap = chute_like(1000, reach=0.12)
    cc = classify_contacts(snap)
    print(f"chute-like snapshot: {(~snap.boundary).sum()} flow + {snap.boundary.sum()} boundary particles, "
          f"{len(cc.ff_i)} flow-flow + {len(cc.fb_i)} flow-boundary contacts, box {snap.box.lengths.round(2)}")

    # 1. depth profile, 200 points, all fields
    grid = cg.Grid.linspace(z=(0, snap.box.hi[2], 200))
    coarse = cg.CoarseGrainer(grid, kernel, gravity=gravity)
    t_cg = median_time(lambda: coarse.compute(snap), rep)
    t_dense = median_time(lambda: dense_fields(snap, grid, kernel), max(3, rep // 4))
    f = coarse.linear_sums(snap)
    d = dense_fields(snap, grid, kernel)
    err = max(np.abs(f[k] - d[k].reshape(f[k].shape)).max() / np.abs(d[k]).max() for k in d)
    print(f"1. depth profile (200 points), all fields: cgpost {t_cg * 1e3:.2f} ms/snapshot (target <= 5), "
          f"dense {t_dense * 1e3:.1f} ms, ratio dense/cgpost {t_dense / t_cg:.1f}; "
          f"max relative difference {err:.1e}")

    # 2. x, y, z resolved at spacing w/2
    h = kernel.width / 2
    L = snap.box.lengths
    grid3 = cg.Grid.linspace(x=(0, L[0] - h, int(round(L[0] / h))), y=(0, L[1] - h, int(round(L[1] / h))),
                             z=(0, L[2], int(round(L[2] / h)) + 1))
    coarse3 = cg.CoarseGrainer(grid3, kernel, gravity=gravity)
    t3 = median_time(lambda: coarse3.compute(snap), max(3, rep // 4))
    k = 20  # dense baseline on k items of each class, scaled to all items
    t3d = median_time(lambda: dense_fields(snap, grid3, kernel, items=k), 3)
    n_items = (~snap.boundary).sum() + len(cc.ff_i) + 3 * len(cc.fb_i)
    t3d_all = t3d * n_items / (k * 5)
    print(f"2. x,y,z resolved at spacing w/2 ({grid3.size} points): cgpost {t3:.3f} s/snapshot, "
          f"dense (estimated from {k} items per class) {t3d_all:.1f} s, ratio {t3d_all / t3:.0f}")

    # 3. scaling on a depth profile, in both particle orders.  The sizes are
    # timed round-robin (each round: every size, warm-up then timed calls), so
    # that a busy spell of this shared machine hits all sizes alike; the
    # figure per size is the median over rounds.
    sizes = [10**3, 10**4, 10**5] + ([] if args.quick else [10**6])
    rounds = 3 if args.quick else 7
    print(f"3. depth profile (200 points), all fields: time per particle (flat is the target); "
          f"sizes timed round-robin, median of {rounds} rounds")
    for order in ("random", "spatial"):
        print(f"   particles in {order} order"
              + (" (as LAMMPS keeps and dumps them: atom_modify sort; contacts by first atom)"
                 if order == "spatial" else " (worst case for memory locality)"))
        cases = {}
        for n in sizes:
            s = chute_like(n, reach=0.12, order=order)
            cases[n] = (s, cg.CoarseGrainer(cg.Grid.linspace(z=(0, s.box.hi[2], 200)), kernel, gravity=gravity))
        times = {n: [] for n in sizes}
        for _ in range(rounds):
            for n, (s, cgn) in cases.items():
                times[n].append(median_time(lambda: cgn.compute(s), max(1, 10**4 // n)))  # noqa: B023
        per = {n: float(np.median(t)) / n * 1e6 for n, t in times.items()}
        for n, (s, _) in cases.items():
            lo, hi = np.min(times[n]) / n * 1e6, np.max(times[n]) / n * 1e6
            print(f"   {n:>8d} particles, {len(s.contacts):>8d} contacts: {np.median(times[n]) * 1e3:9.1f} ms, "
                  f"{per[n]:.2f} us/particle (rounds {lo:.2f}-{hi:.2f}), relative to 1e3: {per[n] / per[sizes[0]]:.2f}")
        print(f"   time per particle, largest/smallest over the sizes: {max(per.values()) / min(per.values()):.2f}; "
              f"{sizes[-1]:.0e}/1e4: {per[sizes[-1]] / per[10**4]:.2f}")
        s, cgn = cases[sizes[-1]]
        held = sum(a.nbytes for a in (s.ids, s.positions, s.masses, s.velocities, s.radii, s.boundary,
                                      s.contacts.id1, s.contacts.id2, s.contacts.force))
        tracemalloc.start()  # numpy reports its allocations to tracemalloc
        cgn.compute(s)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        print(f"   memory at {sizes[-1]:.0e}: snapshot arrays {held / 1e6:.0f} MB, "
              f"peak allocated while computing {peak / 1e6:.0f} MB more")
        del cases

    # 4. an x-z map (the general path) at spacing w
    sizes = [10**4] + ([] if args.quick else [10**5])
    print("4. x-z map at spacing w, all fields (general path): time per particle and memory")
    per = {}
    for n in sizes:
        s = chute_like(n, reach=0.12)
        L = s.box.lengths
        g = cg.Grid.linspace(x=(0, L[0] - kernel.width, int(round(L[0] / kernel.width))),
                             z=(0, L[2], int(round(L[2] / kernel.width)) + 1))
        cgn = cg.CoarseGrainer(g, kernel, gravity=gravity)
        t = median_time(lambda: cgn.compute(s), 3)  # noqa: B023
        tracemalloc.start()
        cgn.compute(s)
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        per[n] = t / n * 1e6
        print(f"   {n:>8d} particles, {g.size} points: {t:.2f} s (median of 3), {per[n]:.1f} us/particle, "
              f"relative to 1e4: {per[n] / per[sizes[0]]:.2f}; peak memory while computing {peak / 1e6:.0f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
