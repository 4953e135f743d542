"""``cgpost``: coarse-grain LAMMPS/LIGGGHTS dump files into continuum fields.

    cgpost ATOMS CONTACTS -o OUT.h5 --width W [options]

See ``cgpost --help`` and the README.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from . import __version__
from .analysis import profile_attributes
from .classify import select_ids
from .dumps import liggghts_columns, parse_column_map
from .fields import FIELDS, OPTIONAL, CoarseGrainer
from .grid import Grid
from .kernels import make_kernel
from .pipeline import DumpSource, Selection, first_frame, run, select_steps
from .read import DumpError
from .weights import SingularStressError
from .progress import progress_bar
from .write import check_writable, write_fields


class CLIError(Exception):
    """A one-line error for the user."""


def _floats(text, n, what):
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise CLIError(f"{what} {text!r} is not {n} comma-separated numbers") from None
    if len(vals) != n or not all(np.isfinite(vals)):
        raise CLIError(f"{what} {text!r} is not {n} finite comma-separated numbers")
    return vals


def _steps(text):
    if text is None:
        return None, None
    if ":" not in text:
        raise CLIError(f"--steps {text!r} is not FIRST:LAST")
    a, b = text.split(":", 1)
    try:
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise CLIError(f"--steps {text!r}: FIRST and LAST must be integers (or empty)") from None


def build_parser():
    p = argparse.ArgumentParser(
        prog="cgpost",
        description="Coarse-grain LAMMPS/LIGGGHTS dumps into continuum fields (Weinhart et al. 2012): "
                    "density, momentum, velocity, kinetic/contact/boundary stresses, the boundary "
                    "interaction force density and the extended stress, averaged over the selected "
                    "snapshots. Sign convention: the paper's, compression negative.",
    )
    p.add_argument("atoms", help="LAMMPS dump custom file (plain or .gz): id type x y z [vx vy vz fx fy fz mass radius]")
    p.add_argument("contacts", nargs="?", help="dump local file of contacts (plain or .gz)")
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    p.add_argument("--width", type=float, required=True, help="kernel width W (Gaussian standard deviation)")
    p.add_argument("--cutoff", type=float, help="kernel cutoff, absolute length (default 3W)")
    p.add_argument("--kernel", default="gaussian", choices=["gaussian", "lucy", "heaviside"])
    p.add_argument("--grid", action="append", metavar="AXIS=MIN:MAX:N",
                   help="resolved direction, N points from MIN to MAX inclusive; repeatable. Every other "
                        "direction is averaged over the box. Default: z (y in 2D) over the box at spacing W/5")
    p.add_argument("--boundary-types", help="comma-separated atom types of fixed boundary particles")
    p.add_argument("--boundary", metavar="SELECTION",
                   help="MDAnalysis selection of boundary particles, evaluated on the first frame "
                        "(e.g. \"type 2\", \"id 1:64\", \"prop z < 2\")")
    p.add_argument("--gravity", help="GX,GY,GZ for the body-force density (default: zero)")
    p.add_argument("--steps", metavar="FIRST:LAST", help="timesteps to use, inclusive; either side may be empty")
    p.add_argument("--every", type=int, default=1, help="use every K-th selected snapshot")
    p.add_argument("--fields", help="comma-separated subset of fields (default all): " + ",".join(FIELDS + OPTIONAL))
    p.add_argument("--dimension", choices=["auto", "2", "3"], default="auto",
                   help="system dimension; auto = 2 if every z coordinate of the first frame is 0")
    p.add_argument("--density", type=float, help="particle material density, to get masses from radii "
                                                 "when the dump has no mass column")
    p.add_argument("--contact-columns", metavar="MAP",
                   help="map raw column names to cgpost's: id1=c_pp[1],id2=c_pp[2],fnx=c_pl[1],...")
    p.add_argument("--liggghts", metavar="KEYWORDS", nargs="?", const="",
                   help="CONTACTS is a LIGGGHTS compute pair/gran/local dump with these keywords "
                        "(empty: the compute's default set)")
    p.add_argument("--liggghts-history", type=int, default=3, help="history values per contact (default 3)")
    p.add_argument("--wall-contacts", metavar="FILE", action="append",
                   help="wall contacts, repeatable: a LAMMPS dump custom with id and f_ID[1]..f_ID[8] of "
                        "fix wall/gran(/region) ... contacts (dump custom ... id f_ID[*]; several fixes per file "
                        "allowed), or a LIGGGHTS compute wall/gran/local dump local (mesh walls, see --wall-keywords)")
    p.add_argument("--wall-keywords", default="pos id force",
                   help="keywords of the LIGGGHTS wall/gran/local compute (default: pos id force)")
    p.add_argument("--extended-lines", default="branch", metavar="branch|down|DX,DY,DZ",
                   help="direction of the semi-infinite lines of the extended stress: 'branch' = Eq. (24) "
                        "as written (from the flow particle through the boundary particle's centre); 'down' = "
                        "along +-r_ik, whichever points down (-z, or -y in 2D), so that every line ends in the "
                        "base and Eq. (27) holds even under overhanging boundary particles; or a vector")
    p.add_argument("--plot", metavar="FILE.png", help="figure: depth profile (Fig. 3 style) or 2D contour maps")
    p.add_argument("--jobs", type=int, default=1, help="worker processes (results equal to the serial run)")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no summary")
    p.add_argument("--version", action="version", version=f"cgpost {__version__}")
    return p



def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return _main(args)
    except (CLIError, DumpError, SingularStressError, ValueError, OSError) as err:
        msg = str(err).replace("\n", " ")
        print(f"cgpost: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("cgpost: interrupted; no output written", file=sys.stderr)
        return 130


def _main(args) -> int:
    t0 = time.perf_counter()
    if not (args.width > 0 and np.isfinite(args.width)):
        raise CLIError(f"--width must be a positive length, not {args.width:g}")
    if args.cutoff is not None and not (args.cutoff > 0 and np.isfinite(args.cutoff)):
        raise CLIError(f"--cutoff must be a positive length, not {args.cutoff:g}")
    if args.every < 1:
        raise CLIError(f"--every must be at least 1, not {args.every}")
    if args.jobs < 1:
        raise CLIError(f"--jobs must be at least 1, not {args.jobs}")
    if args.contacts is None and args.wall_contacts is None:
        print("cgpost: warning: no contact file: only density, momentum, velocity and kinetic stress "
              "have meaning", file=sys.stderr)
    for path in (args.atoms, args.contacts, *(args.wall_contacts or ())):
        if path is not None and not os.path.isfile(path):
            raise CLIError(f"{path}: no such file")
    check_writable(args.output)
    if args.plot:
        check_writable(args.plot)
    kernel = make_kernel(args.kernel, args.width, args.cutoff)
    gravity = _floats(args.gravity, 3, "--gravity") if args.gravity else None
    first, last = _steps(args.steps)
    selection = Selection(first, last, args.every)
    fields = None
    if args.fields:
        fields = [f.strip() for f in args.fields.split(",") if f.strip()]

    frame = first_frame(args.atoms)
    if not frame.has("id", "type"):
        raise DumpError(args.atoms, frame.line - 1, f"timestep {frame.timestep}: no 'id' and 'type' columns")
    dimension = int(args.dimension) if args.dimension != "auto" else _guess_dimension(frame)
    boundary_types = ()
    if args.boundary_types:
        try:
            boundary_types = tuple(int(t) for t in args.boundary_types.split(","))
        except ValueError:
            raise CLIError(f"--boundary-types {args.boundary_types!r} is not a comma-separated list of integers") from None
    boundary_ids = None
    if args.boundary:
        from .dumps import atoms_snapshot

        snap0 = atoms_snapshot(frame, dimension=dimension, density=args.density)
        boundary_ids = select_ids(args.boundary, snap0.ids, snap0.types, snap0.positions, snap0.masses, snap0.radii)
    box = frame.box(dimension)
    grid = _grid(args, box, dimension)
    try:
        grid.check_in(box)
    except ValueError as err:
        raise CLIError(f"--grid: {err}") from None

    layout = wall_layout = None
    if args.liggghts is not None:
        layout = liggghts_columns(args.liggghts, history=args.liggghts_history)
    if args.wall_contacts:
        wall_layout = liggghts_columns(args.wall_keywords, history=args.liggghts_history, wall=True)
    src = DumpSource(args.atoms, args.contacts, args.wall_contacts, column_map=parse_column_map(args.contact_columns),
                     layout=layout, wall_layout=wall_layout, dimension=dimension, boundary_types=boundary_types,
                     boundary_ids=boundary_ids, density=args.density)
    ray = None
    if args.extended_lines == "down":
        ray = (0.0, 0.0, -1.0) if dimension == 3 else (0.0, -1.0, 0.0)
    elif args.extended_lines != "branch":
        ray = _floats(args.extended_lines, 3, "--extended-lines")
    coarse = CoarseGrainer(grid, kernel, fields=fields, gravity=gravity, ray_direction=ray)
    steps = select_steps(src, selection)
    if not steps:
        raise CLIError(f"{args.atoms}: no frame in the selected timesteps {args.steps or 'all'}")

    update, bar = progress_bar(len(steps), args.quiet)
    try:
        avg = run(src, coarse, steps, selection, jobs=args.jobs, progress=update)
    finally:
        if bar is not None:
            bar.close()
    result = avg.result()
    attrs = dict(coarse.describe())
    attrs.update(
        cgpost_version=__version__,
        paper="Weinhart, Thornton, Luding, Bokhove (2012) Granular Matter 14:289-294",
        averaged_axes=",".join("xyz"[a] for a in grid.averaged_axes(box)),
        box_lo=box.lo.tolist(), box_hi=box.hi.tolist(), box_lengths=box.lengths.tolist(),
        periodic=",".join("xyz"[a] for a in range(3) if box.periodic[a]) or "none",
        dimension=dimension,
        timesteps=np.asarray(result.meta["timesteps"], np.int64),
        n_snapshots=result.meta["n_snapshots"],
        gravity_note="given on the command line" if gravity else "not given: zero, so body_force_density is zero",
        input_atoms=os.path.abspath(args.atoms),
        input_contacts=os.path.abspath(args.contacts) if args.contacts else "none",
        input_wall_contacts=[os.path.abspath(p) for p in args.wall_contacts] if args.wall_contacts else "none",
        boundary=(f"types {args.boundary_types}" if args.boundary_types else "") +
                 (f" selection '{args.boundary}'" if args.boundary else "") or "none",
        time_average="linear sums averaged; velocity and kinetic stress derived from the averages",
    )
    attrs.update(profile_attributes(result))
    write_fields(args.output, result, attrs)
    if grid.dim == 1 and "stress_extended" in result and ray is None:
        a = grid.axes[0]
        col = result["stress_extended"][:, a, a]
        if abs(col[-1]) > 1e-6 * np.abs(col).max():
            print("cgpost: warning: the extended stress does not vanish at the top of the grid: some flow "
                  "particles sit below a boundary particle's centre, so their Eq. (24) lines run up through "
                  "the flow (paper Sec. 2.5); --extended-lines down sends every line into the base",
                  file=sys.stderr)
    if args.plot:
        from . import plot

        if grid.dim == 1:
            plot.depth_profile(result, args.plot, title=os.path.basename(args.atoms))
        elif grid.dim == 2:
            plot.maps(result, args.plot, title=os.path.basename(args.atoms))
        else:
            print("cgpost: warning: --plot draws 1D and 2D grids only; no figure for a 3D grid", file=sys.stderr)
    if not args.quiet:
        print(f"cgpost: {result.meta['n_snapshots']} snapshots -> {args.output} "
              f"({grid.size} grid points, {time.perf_counter() - t0:.2f} s)", file=sys.stderr)
    return 0


def _guess_dimension(frame) -> int:
    for c in ("z", "zu", "zs", "zsu"):
        if c in frame.columns:
            return 2 if np.all(frame.column(c) == 0) and frame.data.shape[0] > 0 else 3
    return 3


def _grid(args, box, dimension) -> Grid:
    if args.grid:
        try:
            return Grid.parse(args.grid)
        except ValueError as err:
            raise CLIError(f"--grid: {err}") from None
    a = 2 if dimension == 3 else 1
    lo, hi = box.lo[a], box.hi[a]
    n = int(np.ceil((hi - lo) / (args.width / 5) - 1e-9)) + 1  # spacing at most W/5
    return Grid.linspace(**{"xyz"[a]: (lo, hi, n)})


if __name__ == "__main__":
    raise SystemExit(main())
