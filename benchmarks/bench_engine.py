"""Engine speed: cgpost against a dense numpy evaluation of the same fields.

Run:  python benchmarks/bench_engine.py [--quick]

Prints, for each case, the median CPU time (see CLOCK) per snapshot of cgpost and of the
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

Issue 12 targets, cases 3 and 4: ≤ 0.7 µs per particle per snapshot on the
depth profile and ≤ 1 µs on the x–z map.  Both cases time the compiled loops
(cgpost.compiled, the default) and the reference path (``compiled=False``:
sparse weights multiplied in, what cgpost did before) round-robin in this
process, and print the ratio.  Case 0 measures the compiled loops' one-off
costs in fresh processes: building the ahead-of-time module and importing it
built, and (turned off) compiling numba's JIT loops and loading them from
numba's cache.
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import tracemalloc

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from chute_like import chute_like  # noqa: E402

import cgpost as cg  # noqa: E402
from cgpost.classify import classify_contacts  # noqa: E402
from cgpost.fields import _outer  # noqa: E402


#: the clock of every timing: this process's CPU time. The engine is single-threaded (numpy and the
#: compiled loops), so its CPU time is its wall time on an idle core; on this shared 2-core machine
#: the wall time also holds the waits for a core (other sessions' LAMMPS runs), 1-3x the CPU time.
CLOCK = time.process_time


def median_time(fn, repeats):
    fn()  # warm-up: first-touch allocations and caches are not what a long run sees
    ts = []
    for _ in range(repeats):
        t = CLOCK()
        fn()
        ts.append(CLOCK() - t)
    return float(np.median(ts))


_FIRST_CALL = """
import sys, time, numpy as np
t0 = time.perf_counter()
import cgpost as cg
t1 = time.perf_counter()
snap = cg.Snapshot(cg.Box([0, 0, 0], [2, 2, 4], [True, True, False]), ids=[1, 2], positions=[[1, 1, 2], [1, 1.2, 2.9]],
                   masses=[1, 1], velocities=[[0, 0, 0], [1, 0, 0]], contacts=cg.Contacts([1], [2], [[0, 0, 1.0]]))
k = cg.Gaussian(0.25)
fields = list(cg.FIELDS) + ["velocity_gradient"]
for g in (cg.Grid.linspace(z=(0, 4, 41)), cg.Grid.linspace(x=(0, 1.9, 20), z=(0, 4, 41))):
    cg.CoarseGrainer(g, k, fields=fields, compiled=True).compute(snap)
t2 = time.perf_counter()
print(t1 - t0, t2 - t1, int("numba" in sys.modules))
"""


def first_call_costs(repeats=3):
    """Seconds to import cgpost and for the first compiled calls (a depth profile and a map, all
    fields and gradients) in a fresh process, and whether numba was imported: with the
    ahead-of-time module (cgpost._aot) to build (an empty cache folder) and built, and with it
    turned off (CGPOST_AOT=0: numba's JIT loops) on an empty numba cache (compiling) and a filled
    one.  Medians of ``repeats`` processes each where the cache is filled; one where it is empty."""
    src = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "src")
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        numba_cache, aot_cache = os.path.join(cache, "numba"), os.path.join(cache, "aot")
        base = dict(os.environ, NUMBA_CACHE_DIR=numba_cache, CGPOST_CACHE_DIR=aot_cache,
                    PYTHONPATH=src + os.pathsep + os.environ.get("PYTHONPATH", ""))
        for label, env, empty in (("aot build", base, aot_cache), ("aot built", base, None),
                                  ("jit compile", dict(base, CGPOST_AOT="0"), numba_cache),
                                  ("jit cached", dict(base, CGPOST_AOT="0"), None)):
            runs = []
            for _ in range(repeats if empty is None else 1):
                if empty is not None:  # an empty cache every time
                    subprocess.run(["rm", "-rf", empty], check=True)
                    os.makedirs(empty)
                res = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True, text=True,
                                     check=True)
                runs.append([float(v) for v in res.stdout.split()])
            out[label] = np.median(np.array(runs), axis=0)
    return out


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
    ap.add_argument("--cases", default="0,1,2,3,4", help="which cases to run (default all: 0,1,2,3,4)")
    args = ap.parse_args(argv)
    cases_wanted = {int(c) for c in args.cases.split(",")}
    rep = 5 if args.quick else 21
    kernel = cg.Gaussian(width=0.25)
    gravity = (np.sin(np.radians(26)), 0, -np.cos(np.radians(26)))

    if 0 in cases_wanted:
        costs = first_call_costs()
        what = {"aot build": "ahead-of-time module, empty cache (builds it)", "aot built": "ahead-of-time module built",
                "jit compile": "JIT loops (CGPOST_AOT=0), numba cache empty", "jit cached": "JIT loops, numba cache filled"}
        for label, (t_cg, t_call, numba) in costs.items():
            print(f"0. fresh process, {what[label]}: import cgpost {t_cg:.3f} s, first compiled calls (profile + map, "
                  f"all fields, gradients) {t_call:.2f} s, numba imported: {'yes' if numba else 'no'}"
                  + (" (median of 3 processes)" if label.endswith(("built", "cached")) else ""))

    snap = chute_like(1000, reach=0.12)
    cc = classify_contacts(snap)
    print(f"chute-like snapshot: {(~snap.boundary).sum()} flow + {snap.boundary.sum()} boundary particles, "
          f"{len(cc.ff_i)} flow-flow + {len(cc.fb_i)} flow-boundary contacts, box {snap.box.lengths.round(2)}")

    if cases_wanted & {1, 2}:
        cases_12(snap, kernel, gravity, rep, cc)
    if 3 in cases_wanted:
        case_3(args, kernel, gravity)
    if 4 in cases_wanted:
        case_4(args, kernel, gravity)
    return 0


def cases_12(snap, kernel, gravity, rep, cc):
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



def _paths(grid, kernel, gravity):
    """The compiled loops and the reference path (its baseline), on one grid."""
    return {"compiled": cg.CoarseGrainer(grid, kernel, gravity=gravity, compiled=True),
            "reference": cg.CoarseGrainer(grid, kernel, gravity=gravity, compiled=False)}


def _check_equal(s, paths):
    """Largest difference between the two paths over all fields, relative to each field's largest value."""
    a, b = paths["compiled"].compute(s), paths["reference"].compute(s)
    return max(float(np.abs(a[k] - b[k]).max() / max(np.abs(b[k]).max(), 1e-300)) for k in b
               if k not in ("friction_coefficient",))


def case_3(args, kernel, gravity):
    # 3. scaling on a depth profile, in both particle orders.  The sizes and
    # the two paths are timed round-robin (each round: every size and path,
    # warm-up then timed calls), so that a busy spell of this shared machine
    # hits all alike; the figure per size is the median over rounds.
    sizes = [10**3, 10**4, 10**5] + ([] if args.quick else [10**6])
    rounds = 3 if args.quick else 7
    target = 0.7
    print(f"3. depth profile (200 points), all fields: time per particle (flat is the target; issue 12: "
          f"<= {target} us from 1e4 on); compiled loops and the reference path, sizes timed round-robin, "
          f"median of {rounds} rounds")
    for order in ("random", "spatial"):
        print(f"   particles in {order} order"
              + (" (as LAMMPS keeps and dumps them: atom_modify sort; contacts by first atom)"
                 if order == "spatial" else " (worst case for memory locality)"))
        cases = {}
        for n in sizes:
            s = chute_like(n, reach=0.12, order=order)
            cases[n] = (s, _paths(cg.Grid.linspace(z=(0, s.box.hi[2], 200)), kernel, gravity))
        times = {(n, p): [] for n in sizes for p in ("compiled", "reference")}
        for _ in range(rounds):
            for n, (s, paths) in cases.items():
                for p, cgn in paths.items():
                    times[n, p].append(median_time(lambda: cgn.compute(s), max(1, 10**4 // n)))  # noqa: B023
        per = {key: float(np.median(t)) / key[0] * 1e6 for key, t in times.items()}
        for n, (s, paths) in cases.items():
            line = f"   {n:>8d} particles, {len(s.contacts):>8d} contacts:"
            for p in ("compiled", "reference"):
                t = np.array(times[n, p]) / n * 1e6
                line += f" {p} {per[n, p]:.2f} us/particle ({t.min():.2f}-{t.max():.2f});"
            ratios = np.array(times[n, "reference"]) / np.array(times[n, "compiled"])
            verdict = "" if n < 10**4 else (" - target met" if per[n, "compiled"] <= target else
                                            f" - target missed by {per[n, 'compiled'] / target:.2f}x")
            print(line + f" reference/compiled {np.median(ratios):.2f} (rounds {ratios.min():.2f}-{ratios.max():.2f})"
                  + verdict + (f"; max difference {_check_equal(s, paths):.1e}" if n <= 10**4 else ""))
        comp = {n: per[n, "compiled"] for n in sizes}
        print(f"   compiled time per particle, largest/smallest over the sizes: "
              f"{max(comp.values()) / min(comp.values()):.2f}; {sizes[-1]:.0e}/1e4: {comp[sizes[-1]] / comp[10**4]:.2f}")
        s, paths = cases[sizes[-1]]
        held = sum(a.nbytes for a in (s.ids, s.positions, s.masses, s.velocities, s.radii, s.boundary,
                                      s.contacts.id1, s.contacts.id2, s.contacts.force))
        for p, cgn in paths.items():
            tracemalloc.start()  # numpy reports its allocations to tracemalloc
            cgn.compute(s)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            print(f"   memory at {sizes[-1]:.0e}, {p}: snapshot arrays {held / 1e6:.0f} MB, "
                  f"peak allocated while computing {peak / 1e6:.0f} MB more")
        del cases


def case_4(args, kernel, gravity):
    # 4. an x-z map (the general path) at spacing w
    sizes = [10**4] + ([] if args.quick else [10**5])
    rounds = 3
    target = 1.0
    print(f"4. x-z map at spacing w, all fields (general path): time per particle (issue 12: <= {target} us) "
          f"and memory; compiled loops and the reference path alternated, median of {rounds} rounds")
    for n in sizes:
        s = chute_like(n, reach=0.12)
        L = s.box.lengths
        g = cg.Grid.linspace(x=(0, L[0] - kernel.width, int(round(L[0] / kernel.width))),
                             z=(0, L[2], int(round(L[2] / kernel.width)) + 1))
        paths = _paths(g, kernel, gravity)
        times = {p: [] for p in paths}
        for _ in range(rounds):
            for p, cgn in paths.items():
                times[p].append(median_time(lambda: cgn.compute(s), 1))  # noqa: B023
        line = f"   {n:>8d} particles, {g.size} points:"
        for p, cgn in paths.items():
            tracemalloc.start()
            cgn.compute(s)
            peak = tracemalloc.get_traced_memory()[1]
            tracemalloc.stop()
            t = np.array(times[p]) / n * 1e6
            line += f" {p} {np.median(t):.2f} us/particle ({t.min():.2f}-{t.max():.2f}), peak {peak / 1e6:.0f} MB;"
        ratios = np.array(times["reference"]) / np.array(times["compiled"])
        comp = np.median(times["compiled"]) / n * 1e6
        verdict = "target met" if comp <= target else f"target missed by {comp / target:.1f}x"
        print(line + f" reference/compiled {np.median(ratios):.1f} ({ratios.min():.1f}-{ratios.max():.1f}); {verdict}"
              + (f"; max difference {_check_equal(s, paths):.1e}" if n <= 10**4 else ""))


if __name__ == "__main__":
    raise SystemExit(main())
