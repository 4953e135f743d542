"""``cgpost-lammps``: run the paper's examples in LAMMPS and coarse-grain them while they run.

    cgpost-lammps chute -o chute.h5 [--restart R] [--t-avg 2000 --t-end 2100 --sample 0.0025]
    cgpost-lammps packing2d -o packing2d.h5 [--width 0.125] [--plot fig1.png]
    cgpost-lammps heap -o heap.h5            # 3D heap at rest on the rough bed (theta = 0)

The output HDF5 file has the same layout as ``cgpost``'s.
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import time

import numpy as np

from . import __version__
from .analysis import profile_attributes
from .fields import CoarseGrainer
from .grid import Grid
from .kernels import make_kernel
from .lammps_run import LammpsRun
from .progress import progress_bar
from .write import check_writable, write_fields


def build_parser():
    p = argparse.ArgumentParser(prog="cgpost-lammps", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("example", choices=["chute", "packing2d", "heap"])
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    p.add_argument("--width", type=float, help="Gaussian width (default d/4 for the chute and heap, d/8 for packing2d)")
    p.add_argument("--grid", action="append", metavar="AXIS=MIN:MAX:N", help="resolved directions (see cgpost)")
    p.add_argument("--restart", help="chute: start from this restart file instead of building the system")
    p.add_argument("--t-avg", type=float, default=2000.0, help="chute: start of the averaging window")
    p.add_argument("--t-end", type=float, default=2100.0, help="chute: end of the averaging window")
    p.add_argument("--sample", type=float, default=0.0025, help="chute: sampling interval (default tc/2)")
    p.add_argument("--theta", type=float, default=26.0, help="chute: inclination in degrees")
    p.add_argument("--n-flow", type=int, help="number of flowing particles (chute 1000, heap 300)")
    p.add_argument("--seed", type=int, default=4711)
    p.add_argument("--ke-stop", type=float,
                   help="heap/packing2d: relaxed when the kinetic energy per flowing particle is below this "
                        "(default 1e-10 for the heap, 1e-16 for packing2d)")
    p.add_argument("--extended-lines", default="down", choices=["down", "branch"],
                   help="lines of the extended stress: into the base (default; Eq. 27 holds) or Eq. (24) as written")
    p.add_argument("--dumps", metavar="PREFIX", help="also write dumps (PREFIX.atoms.gz, PREFIX.contacts.gz)")
    p.add_argument("--plot", metavar="FILE.png")
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (ValueError, OSError, RuntimeError) as err:
        print(f"cgpost-lammps: error: {err}".replace("\n", " "), file=sys.stderr)
        return 2



def _main(args) -> int:
    t0 = time.perf_counter()
    check_writable(args.output)
    if args.plot:
        check_writable(args.plot)
    if args.example == "packing2d":
        result, attrs, extra = run_packing2d(args)
    else:
        result, attrs, extra = run_chute(args)
    write_fields(args.output, result, attrs)
    if args.plot:
        from . import plot

        if result.grid.dim == 1:
            plot.depth_profile(result, args.plot, title=extra.get("title"))
        else:
            plot.maps(result, args.plot, particles=extra.get("particles"), title=extra.get("title"))
    if not args.quiet:
        print(f"cgpost-lammps: {attrs['n_snapshots']} snapshots -> {args.output} "
              f"({time.perf_counter() - t0:.1f} s)", file=sys.stderr)
    return 0


def _attrs(coarse, result, box, extra):
    a = dict(coarse.describe())
    a.update(cgpost_version=__version__, source="LAMMPS in situ (cgpost-lammps)",
             averaged_axes=",".join("xyz"[k] for k in coarse.grid.averaged_axes(box)),
             box_lo=box.lo.tolist(), box_hi=box.hi.tolist(), box_lengths=box.lengths.tolist(),
             periodic=",".join("xyz"[k] for k in range(3) if box.periodic[k]) or "none",
             dimension=box.dimension, timesteps=np.asarray(result.meta["timesteps"], np.int64),
             n_snapshots=result.meta["n_snapshots"], boundary="type 2 (fix freeze)",
             time_average="linear sums averaged; velocity and kinetic stress derived from the averages")
    a.update(extra)
    return a


def run_packing2d(args):
    w = args.width or 1.0 / 8.0
    ke_stop = 1e-16 if args.ke_stop is None else args.ke_stop
    variables = {"dump": "yes" if args.dumps else "no", "out": args.dumps or "packing2d", "ke_stop": ke_stop}
    run = LammpsRun("packing2d.in", variables, dimension=2).run_deck()
    snap = run.snapshot()
    grid = Grid.parse(args.grid) if args.grid else Grid.linspace(x=(-0.8, 4.84, 226), y=(-0.7, 2.45, 127))
    coarse = CoarseGrainer(grid, make_kernel("gaussian", w), gravity=(0, -1, 0),
                           ray_direction=(0, -1, 0) if args.extended_lines == "down" else None)
    from .average import TimeAverage

    avg = TimeAverage(coarse)
    avg.add(snap)
    result = avg.result()
    ke = run.kinetic_energy_per_flow_particle()
    run.close()
    attrs = _attrs(coarse, result, snap.box, dict(deck="lammps_inputs/packing2d.in", relaxed_ke_per_particle=ke,
                                                  ke_stop=ke_stop, gravity_note="g = 1 along -y"))
    return result, attrs, dict(particles=(snap.positions, snap.radii, snap.boundary),
                               title=f"2D packing, w = {w:g} (paper Fig. 1)")


def run_chute(args):
    heap = args.example == "heap"
    theta = 0.0 if heap else args.theta
    n_flow = args.n_flow or (300 if heap else 1000)
    w = args.width or 0.25
    dt = 1e-4
    every = max(1, int(round(args.sample / dt)))
    t_avg = args.t_avg if not heap else 20.0
    t_end = args.t_end if not heap else t_avg
    if not heap and not t_end >= t_avg:
        raise ValueError(f"--t-end {t_end:g} is before --t-avg {t_avg:g}")
    # the deck writes a restart at t_avg next to its "out" prefix: keep that out of the user's way
    scratch = tempfile.mkdtemp(prefix="cgpost-lammps-")
    variables = {"t_avg": t_avg, "t_end": t_avg, "sample": every * dt, "seed": args.seed, "theta": theta,
                 "n_flow": n_flow, "restart": args.restart or "none", "dump": "yes" if args.dumps else "no",
                 "out": args.dumps or os.path.join(scratch, "chute")}
    if args.restart and not os.path.isfile(args.restart):
        raise OSError(f"{args.restart}: no such restart file")
    run = LammpsRun("chute.in", variables, dimension=3).run_deck()
    box = run.box()
    relax_steps = 0
    ke_stop = 1e-10 if args.ke_stop is None else args.ke_stop
    if heap:
        relax_steps = run.relax(ke_stop)
        box = run.box()
    grid = Grid.parse(args.grid) if args.grid else Grid.linspace(z=(box.lo[2], min(box.hi[2], 30.0), 621))
    g = (math.sin(math.radians(theta)), 0.0, -math.cos(math.radians(theta)))
    coarse = CoarseGrainer(grid, make_kernel("gaussian", w), gravity=g,
                           ray_direction=(0, 0, -1) if args.extended_lines == "down" else None)
    n_samples = 1 if heap else int(round((t_end - t_avg) / (every * dt))) + 1
    update, bar = progress_bar(n_samples, args.quiet)
    try:
        avg = run.sample(coarse, every, n_samples, progress=update)
    finally:
        if bar is not None:
            bar.close()
    ke = run.kinetic_energy_per_flow_particle()
    run.close()
    shutil.rmtree(scratch, ignore_errors=True)
    result = avg.result()
    extra = dict(deck="lammps_inputs/chute.in", theta_degrees=theta, n_flow=n_flow, seed=args.seed,
                 t_avg=t_avg, t_end=t_end, sample_steps=every, dt=dt, restart=args.restart or "none",
                 final_ke_per_flow_particle=ke, gravity_note=f"g = 1 tilted by {theta:g} degrees")
    if heap:
        extra.update(ke_stop=ke_stop, relax_steps=relax_steps)
    extra.update(profile_attributes(result))
    title = ("3D heap at rest, theta = 0" if heap else f"chute, theta = {theta:g}, t in [{t_avg:g}, {t_end:g}]") + \
        f", w = {w:g}"
    return result, _attrs(coarse, result, box, extra), dict(title=title)


if __name__ == "__main__":
    raise SystemExit(main())
