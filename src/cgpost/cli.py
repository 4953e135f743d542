"""``cgpost``: coarse-grain LAMMPS/LIGGGHTS dump files into continuum fields.

    cgpost ATOMS CONTACTS -o OUT.h5 --width W [options]

See ``cgpost --help`` and the README.
"""
from __future__ import annotations

import contextlib
import glob
import os
import sys
import time

from . import __version__

PROG = "cgpost"


def _load():
    """Import the modules the command uses (numpy, the options, the engine), as
    globals of this module.  Not at the top: a bare ``cgpost --version`` is
    answered without them (issue 12's start-up target)."""
    global np, profile_attributes, interrupt, options, select_ids, CoarseGrain, liggghts_columns
    global parse_column_map, OptionError, DumpSource, Selection, first_frame, SpeciesCoarseGrainer
    global DumpError, SingularStressError, series_file, run_attributes, write_attributes, write_fields
    import numpy as np

    from . import interrupt, options
    from .analysis import profile_attributes
    from .classify import select_ids
    from .coarse_grain import CoarseGrain
    from .dumps import liggghts_columns, parse_column_map
    from .options import OptionError
    from .pipeline import DumpSource, Selection, first_frame
    from .read import DumpError
    from .series import series_file
    from .species import SpeciesCoarseGrainer
    from .weights import SingularStressError
    from .write import run_attributes, write_attributes, write_fields


def build_parser():
    _load()
    p = options.Parser(
        prog=PROG,
        description="Coarse-grain LAMMPS/LIGGGHTS dumps into continuum fields (Weinhart et al. 2012): "
                    "density, momentum, velocity, kinetic/contact/boundary stresses, the boundary "
                    "interaction force density and the extended stress, averaged over the selected "
                    "snapshots. Sign convention: the paper's, compression negative.",
    )
    p.add_argument("atoms", help="LAMMPS dump custom file (plain or .gz): id type x y z [vx vy vz fx fy fz mass "
                                 "radius]; or the segments of one run (restarts): a quoted glob pattern "
                                 "('atoms.*.dump') or FILE,FILE,..., ordered by timestep")
    p.add_argument("contacts", nargs="?", help="dump local file of contacts (plain or .gz), or its segments as for "
                                               "ATOMS")
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    options.add_engine_options(p, defaults=dict(width=None))
    p.add_argument("--steps", metavar="FIRST:LAST", help="timesteps to use, inclusive; either side may be empty")
    p.add_argument("--every", type=int, default=1, help="use every K-th selected snapshot")
    p.add_argument("--dimension", choices=["auto", "2", "3"], default="auto",
                   help="system dimension; auto = 2 if every z coordinate of the first frame is 0")
    p.add_argument("--density", type=str, help="particle material density, to get masses from radii "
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
    p.add_argument("--species", metavar="types|NAME=SELECTION", action="append",
                   help="a mixture: also every field per species (<field>_species, a leading species dimension) "
                        "and, with ifd, ifd_partner (species, partner, grid..., 3). 'types': each atom type of the "
                        "flow particles is a species, named by its number; or NAME=SELECTION, repeatable, an "
                        "MDAnalysis selection evaluated on the first frame (each flow particle in exactly one)")
    options.add_time_options(p, dt=True)
    p.add_argument("--jobs", type=int, default=1, help="worker processes (results equal to the serial run; "
                                                        "not with --series, --window, --sem)")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run the blocks of frames on a running dask.distributed scheduler (tcp://host:8786); its "
                        "workers read the files at the same paths (results equal to the serial run); needs "
                        "cgpost[dask]; dask's connect timeout applies (DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT); "
                        "not with --series, --window, --sem")
    p.add_argument("--version", action="version", version=f"cgpost {__version__}")
    return p


def _steps(text):
    if text is None:
        return None, None
    if ":" not in text:
        raise OptionError(f"--steps {text!r} is not FIRST:LAST")
    a, b = text.split(":", 1)
    try:
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise OptionError(f"--steps {text!r}: FIRST and LAST must be integers (or empty)") from None


def main(argv=None) -> int:
    as_command = argv is None  # the process's own command: ignore signals once the outputs are final
    argv = sys.argv[1:] if argv is None else argv
    if list(argv) == ["--version"]:  # what the parser's --version prints, without building it
        print(f"{PROG} {__version__}")
        return 0
    from . import interrupt as signals  # standard library only: the handlers come before the imports

    with signals.handling(PROG, then_ignore=as_command) as interrupted:
        _load()
        argv = options.normalise_argv(argv)
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as done:  # --help, --version, or a one-line usage error (options.Parser)
            return done.code if isinstance(done.code, int) else 2
        with options.quiet_numerics():
            try:
                return _main(args)
            except Exception as err:  # DumpError, SingularStressError are ValueErrors: one line each
                return options.fail(PROG, err)
    return interrupted.code


def _main(args) -> int:
    t0 = time.perf_counter()
    warn = lambda text: options.warn(PROG, text)  # noqa: E731
    engine = options.check_engine_options(args, PROG)
    if args.every < 1:
        raise OptionError(f"--every must be at least 1, not {args.every}")
    if args.jobs < 1:
        raise OptionError(f"--jobs must be at least 1, not {args.jobs}")
    time_opts = args._time = options.check_time_options(args)
    if args.scheduler is not None and (time_opts["series"] or time_opts["sem"]):
        raise OptionError("--scheduler splits the frames into blocks: not with --series, --window or --sem, which "
                          "take the snapshots in time order in one process")
    if args.jobs > 1 and (time_opts["series"] or time_opts["sem"]):
        raise OptionError("--series, --window and --sem take the snapshots in time order in one process: "
                          "--jobs 1")
    if args.liggghts_history < 0:
        raise OptionError(f"--liggghts-history must be at least 0, not {args.liggghts_history}")
    density = None
    if args.density is not None:
        density = options.positive(args.density, "--density")
    first, last = _steps(args.steps)
    selection = Selection(first, last, args.every)
    if args.scheduler is not None and args.jobs != 1:
        raise OptionError("--jobs and --scheduler: the scheduler's workers do the work; give one of them")
    if args.scheduler is not None and not args.scheduler.strip():
        raise OptionError("--scheduler is empty: give the scheduler's address, e.g. tcp://host:8786")
    atoms_files = _files(args.atoms, "ATOMS")
    contact_files = _files(args.contacts, "CONTACTS") if args.contacts is not None else None
    wall_files = [_files(w, "--wall-contacts") for w in args.wall_contacts or ()]
    inputs = atoms_files + (contact_files or []) + [p for w in wall_files for p in w]
    for path in inputs:
        if not os.path.exists(path):
            raise OptionError(f"{path}: no such file")
        if os.path.isdir(path):
            raise OptionError(f"{path}: is a folder, not a dump file")
    options.check_outputs(options.output_paths(args), inputs=inputs)
    if args.contacts is None and args.wall_contacts is None:
        warn("no contact file: only density, momentum, velocity and kinetic stress have meaning")
    if args.scheduler is not None:  # before any work: an unreachable scheduler is found at once
        from .dask_backend import DaskBackend

        backend = _connect(DaskBackend(address=args.scheduler.strip()))
        try:
            return _run(args, t0, engine, density, selection, (atoms_files, contact_files, wall_files), backend)
        finally:
            backend.close()
    return _run(args, t0, engine, density, selection, (atoms_files, contact_files, wall_files), None)


def _files(arg, what) -> list:
    """The files of one source: a path, a glob pattern (quoted, so that cgpost
    expands it), or several of these joined by commas; a path that exists is
    taken as it is, whatever it contains."""
    if os.path.exists(arg):
        return [arg]
    parts = [p for p in arg.split(",")] if "," in arg else [arg]
    out = []
    for part in parts:
        if not part.strip():
            raise OptionError(f"{what} {arg!r}: an empty file name between commas")
        if any(c in part for c in "*?[") and not os.path.exists(part):
            found = sorted(glob.glob(part))
            if not found:
                raise OptionError(f"{what} {part!r}: no file matches the pattern")
            out.extend(found)
        else:
            out.append(part)
    seen = {}
    for path in out:
        key = os.path.realpath(path)
        if key in seen:
            raise OptionError(f"{what}: {path} is given twice" + (f" (as {seen[key]})" if seen[key] != path else ""))
        seen[key] = path
    return out


def _connect(backend):
    """Connect to the scheduler with dask's own connect timeout
    (distributed.comm.timeouts.connect, e.g. DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT=5s);
    distributed's log lines are silenced: the command speaks in one line."""
    import logging

    import dask
    import distributed  # noqa: F401 - loads distributed's part of dask.config
    from dask.utils import parse_timedelta

    for name in ["distributed", "tornado", *logging.root.manager.loggerDict]:  # distributed.client has its own level
        if name.split(".")[0] in ("distributed", "tornado"):
            logging.getLogger(name).setLevel(logging.CRITICAL)
    backend.timeout = parse_timedelta(dask.config.get("distributed.comm.timeouts.connect"), default="s")
    return backend.connect()


def _one(files):
    return files[0] if files is not None and len(files) == 1 else files


def _note_build() -> None:
    """One line before the first frame when the compiled loops are yet to be built on this machine
    (:mod:`cgpost._aot`, once per machine and version; about a minute): a first run would otherwise
    sit silent that long on a job of a second."""
    from . import _aot

    if _aot.load(build=False) is None and _aot.reason == "not built yet":
        print(f"{PROG}: compiling its loops for this machine, once (about a minute)", file=sys.stderr, flush=True)


def _run(args, t0, engine, density, selection, files, dask_backend) -> int:
    """The run, once the options are checked: ``files`` are the (atoms, contacts
    or None, [walls]) sources' lists of files; ``dask_backend`` a connected
    :class:`~cgpost.dask_backend.DaskBackend` or None."""
    warn = lambda text: options.warn(PROG, text)  # noqa: E731
    atoms_files, contact_files, wall_files = files
    time_opts = args._time
    if dask_backend is not None:  # the workers may run elsewhere, in another folder
        atoms_files = [os.path.abspath(p) for p in atoms_files]
        contact_files = [os.path.abspath(p) for p in contact_files] if contact_files is not None else None
        wall_files = [[os.path.abspath(p) for p in w] for w in wall_files]
    atoms_name = atoms_files[0]
    if not args.quiet:
        _note_build()
    frame = first_frame(atoms_files)
    if not frame.has("id", "type"):
        raise DumpError(frame.path, frame.line - 1, f"timestep {frame.timestep}: no 'id' and 'type' columns")
    if density is not None and frame.has("mass"):
        warn(f"--density {density:g} is not used: {frame.path} has a mass column")
    dimension = int(args.dimension) if args.dimension != "auto" else _guess_dimension(frame)
    boundary_ids = None
    if args.boundary is not None and not args.boundary.strip():
        raise OptionError("--boundary is empty: give an MDAnalysis selection, e.g. \"type 2\"")
    if args.boundary or args.species:
        from .dumps import atoms_snapshot

        snap0 = atoms_snapshot(frame, dimension=dimension, density=density)
    if args.boundary:
        boundary_ids = select_ids(args.boundary, snap0.ids, snap0.types, snap0.positions, snap0.masses, snap0.radii)
        if boundary_ids.size == 0:
            warn(f"--boundary {args.boundary!r} selects no particle in the first frame: no boundary")
    species = None
    if args.species:
        boundary0 = np.isin(snap0.types, engine["boundary_types"]) if engine["boundary_types"] else \
            np.zeros(snap0.n_particles, bool)
        if boundary_ids is not None:
            boundary0 |= np.isin(snap0.ids, boundary_ids)
        species = options.species_from_args(args.species, snap0, boundary0)
    try:
        box = frame.box(dimension)
    except ValueError as err:
        raise DumpError(frame.path, frame.line - 5, f"timestep {frame.timestep}: {err}") from None
    n_contacts = 0
    if contact_files is not None:
        n_contacts = first_frame(contact_files).data.shape[0]
    explicit_fields = engine["fields"] is not None
    n_species = len(species[0]) if species is not None else 0
    coarse = options.engine_from_args(args, box, dimension, prog=PROG,
                                      n_particles=frame.data.shape[0], n_contacts=n_contacts, n_species=n_species)
    if species is not None:
        coarse = SpeciesCoarseGrainer(coarse, *species)
    grid = coarse.grid

    layout = wall_layout = None
    if args.liggghts is not None:
        layout = liggghts_columns(args.liggghts, history=args.liggghts_history)
    if args.wall_contacts:
        wall_layout = liggghts_columns(args.wall_keywords, history=args.liggghts_history, wall=True)
    try:
        column_map = parse_column_map(args.contact_columns)
    except ValueError as err:
        raise OptionError(f"--contact-columns: {err}") from None
    src = DumpSource(_one(atoms_files), _one(contact_files), [_one(w) for w in wall_files] or None,
                     column_map=column_map,
                     layout=layout, wall_layout=wall_layout, dimension=dimension,
                     boundary_types=engine["boundary_types"], boundary_ids=boundary_ids, density=density)
    # the run API does the work; this command chooses, checks and reports
    job = CoarseGrain(src, coarse=coarse)
    steps = job.frames(selection=selection)
    for note in job.scan_notes:
        warn(note)
    for cut in job.truncations:
        warn(cut.message() + "; the run ends there for every file")
    if not steps:
        raise OptionError(f"{atoms_name}: no frame in the selected timesteps {args.steps or 'all'}")
    options.check_work(coarse, box, frame.data.shape[0], n_contacts, len(steps))
    backend = dask_backend or ("multiprocessing" if args.jobs > 1 else "serial")
    dt = time_opts["dt"]
    if time_opts["series"] and dt is None:
        warn("no --dt: the series' time is in timesteps (dt = 1)")
    if time_opts["series"] and len(steps) > 1:
        options.sampling_warning(PROG, time_opts, float(np.min(np.diff(steps))) * (dt or 1.0))
    options.check_time_memory(coarse, time_opts, np.asarray(steps, np.float64) * (dt or 1.0))

    units = options.units_style(args)

    def run_with(coarse, frames):
        """One run into the output: a series is written as the run goes (the file is complete, renamed into
        place, only at the end), a time average after it."""
        with (series_file(args.output) if time_opts["series"] else contextlib.nullcontext()) as h5:
            job.coarse = coarse
            job.run(frames=frames, backend=backend, n_workers=args.jobs, verbose=not args.quiet,
                    average=options.recording(time_opts, coarse, h5, dt or 1.0, units=units, dimension=dimension))
            attrs = _attributes(args, job, engine, box, time_opts, dt, (atoms_files, contact_files, wall_files))
            if h5 is not None:
                write_attributes(h5, attrs, units, dimension)
            else:
                write_fields(args.output, job.results, attrs, units=units)
        return job

    try:
        job = run_with(coarse, steps)
    except SingularStressError as err:
        if explicit_fields:
            raise SingularStressError(f"{err}; or leave stress_boundary_extended and stress_extended out of "
                                      f"--fields", err.items) from None
        warn(f"the extended stress is left out: {err}")
        fields = [f for f in coarse.fields if f not in ("stress_boundary_extended", "stress_extended")]
        coarse = options.engine_from_args(args, box, dimension, prog=PROG, fields=fields, n_species=n_species)
        if species is not None:
            coarse = SpeciesCoarseGrainer(coarse, *species)
        job = run_with(coarse, job.frames(selection=selection))
    result = job.results
    ray = coarse.ray_direction
    options.time_warnings(PROG, time_opts, result)
    if args.vtk:
        options.write_vtk(PROG, args.output)
    if grid.dim == 1 and "stress_extended" in result and ray is None:
        a = grid.axes[0]
        col = result["stress_extended"][:, a, a]
        if abs(col[-1]) > 1e-6 * np.abs(col).max():
            warn("the extended stress does not vanish at the top of the grid: some flow particles sit below a "
                 "boundary particle's centre, so their Eq. (24) lines run up through the flow (paper Sec. 2.5); "
                 "--extended-lines down sends every line into the base")
    if args.plot:
        from . import plot

        if grid.dim == 1:
            if "body_force_density" in result and not np.any(coarse.gravity):
                warn(f"--plot {args.plot}: the weight of the flow above is drawn as zero: no --gravity given")
            plot.depth_profile(result, args.plot, title=os.path.basename(atoms_name))
        elif grid.dim == 2:
            plot.maps(result, args.plot, title=os.path.basename(atoms_name))
        else:
            warn(f"--plot draws 1D and 2D grids only; no figure for a grid of {grid.dim} resolved directions")
    interrupt.check()
    if not args.quiet:
        print(f"cgpost: {result.meta['n_snapshots']} snapshots -> {args.output} "
              f"({grid.size} grid points, {time.perf_counter() - t0:.2f} s)", file=sys.stderr)
    return 0


def _attributes(args, job, engine, box, time_opts, dt, files) -> dict:
    """Check the run's result (finite, particles that never move) and the output's root attributes."""
    warn = lambda text: options.warn(PROG, text)  # noqa: E731
    avg, result, coarse = job.average, job.results, job.coarse
    atoms_files, contact_files, wall_files = files
    for name, data in result.items():
        if not np.all(np.isfinite(data)):
            raise DumpError(atoms_files[0], "", f"the field {name} is not finite (float64 overflow): the dumps hold "
                                            f"values too large to coarse-grain")
    gravity = engine["gravity"]
    no_boundary = not engine["boundary_types"] and not args.boundary
    still = getattr(avg, "still", None)
    if no_boundary and still is not None and still[0].size:
        warn(f"{still[0].size} particle(s) never move in the {result.meta['n_snapshots']} selected frames (first: id "
             f"{still[0][0]}) but no boundary is selected: are they a fixed base? (--boundary-types, --boundary)")
    attrs = run_attributes(coarse, result, box)
    attrs.update(
        gravity_note="given on the command line" if gravity else "not given: zero, so body_force_density is zero",
        input_atoms=_abs(atoms_files),
        input_contacts=_abs(contact_files) if contact_files else "none",
        input_wall_contacts=[p for w in wall_files for p in map(os.path.abspath, w)] if wall_files else "none",
        species_option=" ".join(f"--species {v}" for v in args.species) if args.species else "none",
        boundary=(f"types {args.boundary_types}" if args.boundary_types else "") +
                 (f" selection '{args.boundary}'" if args.boundary else "") or "none",
    )
    if time_opts["series"]:
        attrs.update(dt=dt or 1.0, time_units="time (timestep x dt)" if dt else "timesteps (no --dt given)")
    attrs.update(profile_attributes(result))
    return attrs


def _abs(files):
    """The absolute path of a one-file source, the list of them for segments."""
    paths = [os.path.abspath(p) for p in files]
    return paths[0] if len(paths) == 1 else paths


def _guess_dimension(frame) -> int:
    for c in ("z", "zu", "zs", "zsu"):
        if c in frame.columns:
            return 2 if np.all(frame.column(c) == 0) and frame.data.shape[0] > 0 else 3
    return 3


if __name__ == "__main__":
    raise SystemExit(main())
