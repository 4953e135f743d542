"""Where a depth profile's time goes: CPU time per particle in each compiled loop and the rest.

Run:  python benchmarks/profile_phases.py [--particles 1e6] [--order spatial|random] [--repeats 5]
      [--block N]

Builds a chute-like snapshot (benchmarks/chute_like.py), coarse-grains it on a 200-point depth
profile with the default fields and the compiled loops (after one warm-up call), and prints the
median over repeats of the whole computation per particle, then the share of each compiled loop
(timed by wrapping it) and of the Python and numpy around them.  A diagnosis, not a target: the
issue-12 figures come from bench_engine.py, which alternates with the reference path.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
from chute_like import chute_like  # noqa: E402

import cgpost as cg  # noqa: E402
from cgpost import compiled  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--particles", type=float, default=1e6)
    ap.add_argument("--order", choices=("spatial", "random"), default="spatial")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--map", choices=("z", "xz"), default="z",
                    help="z: a 200-point depth profile; xz: bench_engine case 4's x-z map at spacing w")
    ap.add_argument("--block", type=int, default=None, help="CoarseGrainer(block=...) (default fields.BLOCK)")
    args = ap.parse_args(argv)
    n = int(args.particles)
    snap = chute_like(n, reach=0.12, order=args.order)
    kernel = cg.Gaussian(0.25)
    L = snap.box.lengths
    grid = (cg.Grid.linspace(z=(0, snap.box.hi[2], 200)) if args.map == "z" else
            cg.Grid.linspace(x=(0, L[0] - kernel.width, int(round(L[0] / kernel.width))),
                             z=(0, L[2], int(round(L[2] / kernel.width)) + 1)))
    coarse = cg.CoarseGrainer(grid, kernel,
                              gravity=(np.sin(np.radians(26)), 0, -np.cos(np.radians(26))), compiled=True,
                              block=args.block)
    coarse.compute(snap)
    loops = compiled._functions()
    spent = defaultdict(list)
    now = defaultdict(float)

    def timed(name, fn):
        def call(*a):
            t = time.process_time()
            try:
                return fn(*a)
            finally:
                now[name] += time.process_time() - t
        return call

    saved = dict(loops)
    for name in saved:
        loops[name] = timed(name, saved[name])
    totals = []
    try:
        for _ in range(args.repeats):
            now.clear()
            t = time.process_time()
            coarse.compute(snap)
            totals.append(time.process_time() - t)
            for name in saved:
                spent[name].append(now[name])
    finally:
        loops.update(saved)
    us = lambda v: float(np.median(v)) / n * 1e6  # noqa: E731
    total = np.array(totals)
    print(f"{n:.0e} flow particles ({snap.n_particles} in all, {len(snap.contacts)} contacts), {args.order} order, "
          f"load {os.getloadavg()[0]:.1f}: {'depth profile' if args.map == 'z' else 'x-z map'} {us(total):.3f} us/particle "
          f"({total.min() / n * 1e6:.3f}-{total.max() / n * 1e6:.3f}), median of {args.repeats}")
    rest = total.copy()
    for name in sorted(saved, key=lambda k: -np.median(spent[k])):
        if np.median(spent[name]) > 0:
            print(f"  {name:18s} {us(spent[name]):.3f} us/particle")
            rest -= np.array(spent[name])
    print(f"  {'python and numpy':18s} {us(rest):.3f} us/particle")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
