"""Command-line options shared by ``cgpost`` and ``cgpost-lammps``.

Everything here speaks of command-line flags; the library modules do not.
Each problem with an option is an :class:`OptionError` whose text is one line
without the program prefix; the caller prints it with its own name
(:func:`error`), so ``cgpost`` says ``cgpost: error: …`` and ``cgpost-lammps``
says ``cgpost-lammps: error: …``.

How a command uses this module (``cgpost-lammps`` as an example; ``cli.main`` is the full
pattern)::

    from . import interrupt, options

    def build_parser():
        p = options.Parser(prog="cgpost-lammps")       # one-line usage errors
        ...                                            # its own options
        options.add_engine_options(p, defaults=dict(width=0.25, boundary=False))
        return p

    def main(argv=None):
        prog = "cgpost-lammps"
        as_command = argv is None
        argv = options.normalise_argv(sys.argv[1:] if argv is None else argv)
        try:
            args = build_parser().parse_args(argv)
        except SystemExit as done:
            return done.code
        with interrupt.handling(prog, then_ignore=as_command) as interrupted, \
                options.quiet_numerics():
            try:
                options.check_engine_options(args, prog)    # before any work
                options.check_outputs([("-o", args.output), ("--plot", args.plot)],
                                      inputs=[args.restart])
                ...                                         # run LAMMPS: box, dimension
                coarse = options.engine_from_args(args, box, dimension, prog=prog)
                ...                                         # sample, write_fields(...)
                interrupt.check()
                return 0
            except (options.OptionError, ValueError, OSError) as err:
                interrupt.remove_written()
                return options.error(prog, err)
        return interrupted.code

``interrupt.handling`` turns SIGINT/SIGTERM into :class:`~cgpost.interrupt.Interrupted` (raised
once, in the main thread); leaving the ``with`` block on it removes every temporary and every
output file this process has written (:mod:`cgpost.interrupt`; outputs go through
:func:`cgpost.write.atomic_output`), prints ``PROG: error: interrupted by SIGTERM; no output
written`` and sets ``interrupted.code`` to 128 + the signal number (130 for SIGINT, 143 for
SIGTERM).  Worker processes should use :func:`cgpost.interrupt.worker_init` as their ``Pool``
initializer, and long loops call :func:`cgpost.interrupt.check`.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import stat
import sys

import numpy as np

from . import interrupt
from .conventions import STYLES
from .fields import FIELDS, OPTIONAL, CoarseGrainer, estimate_memory, estimate_pairs
from .grid import Grid
from .kernels import make_kernel


class OptionError(Exception):
    """A one-line problem with the options (the program prefix is added by :func:`error`)."""


class Parser(argparse.ArgumentParser):
    """argparse with a one-line usage error: ``PROG: error: MESSAGE``, exit 2."""

    def error(self, message):
        print(f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def error(prog: str, err) -> int:
    """Print ``PROG: error: MESSAGE`` (one line) and return the exit code 2."""
    print(f"{prog}: error: {_one_line(err)}", file=sys.stderr)
    return 2


#: what a command reports as one line (a bad input, option or environment), not as an internal error
USER_ERRORS = (OptionError, ValueError, OSError, MemoryError, ArithmeticError)


def fail(prog: str, err) -> int:
    """The end of a command on an exception: remove what the run wrote, print
    one line (an internal error says so) and return exit code 2.

    If a signal arrived first, the exception is its consequence (a library
    that caught the interruption and raised its own error — matplotlib's
    "Invalid bounding box" was seen): the run ends as interrupted instead."""
    interrupt.check()
    interrupt.remove_written()
    if isinstance(err, MemoryError):
        err = "out of memory"
    elif isinstance(err, ArithmeticError):
        err = f"numbers out of the range of float64 ({err})"
    elif not isinstance(err, USER_ERRORS):  # never a traceback: a bug, reported as one line
        err = f"internal error (please report): {type(err).__name__}: {err}"
    return error(prog, err)


def warn(prog: str, text: str) -> None:
    """Print ``PROG: warning: TEXT`` (one line)."""
    print(f"{prog}: warning: {_one_line(text)}", file=sys.stderr)


def _one_line(text) -> str:
    return " ".join(str(text).split())


# -- argv ------------------------------------------------------------------------------------------------

_NUMBERISH = re.compile(r"^-[0-9.]")


def normalise_argv(argv):
    """``--gravity -1,0,0`` → ``--gravity=-1,0,0``: argparse takes a value that
    starts with ``-`` for an option unless it is a plain negative number; no
    option of these commands starts with a digit or a dot, so a word that
    does is always the value of the option before it."""
    argv = [os.fspath(a) if not isinstance(a, str) else a for a in argv]
    out = []
    k = 0
    while k < len(argv):
        a = argv[k]
        if (a.startswith("--") and "=" not in a and len(a) > 2 and k + 1 < len(argv)
                and _NUMBERISH.match(argv[k + 1])):
            out.append(f"{a}={argv[k + 1]}")
            k += 2
            continue
        out.append(a)
        k += 1
    return out


# -- the options --------------------------------------------------------------------------------------------

#: defaults of the engine options, the same for both commands unless a command overrides them
ENGINE_DEFAULTS = dict(width=None, cutoff=None, kernel="gaussian", grid=None, boundary_types=None,
                       boundary=None, gravity=None, fields=None, extended_lines="down", plot=None, quiet=False)


def add_engine_options(parser: argparse.ArgumentParser, *, defaults: dict | None = None):
    """Add the coarse-graining options to ``parser``.

    ``defaults`` overrides :data:`ENGINE_DEFAULTS` by destination name
    (``width=None`` makes ``--width`` required; ``boundary=False`` leaves out
    ``--boundary-types`` and ``--boundary``, for a command that knows its
    boundary)."""
    d = dict(ENGINE_DEFAULTS)
    d.update(defaults or {})
    if d["width"] is None:
        parser.add_argument("--width", type=str, required=True, help="kernel width W (Gaussian standard deviation)")
    else:
        parser.add_argument("--width", type=str, default=repr(d["width"]),
                            help=f"kernel width W (Gaussian standard deviation; default {d['width']:g})")
    parser.add_argument("--cutoff", type=str, default=d["cutoff"], help="kernel cutoff, absolute length (default 3W)")
    parser.add_argument("--kernel", default=d["kernel"], choices=["gaussian", "lucy", "heaviside"])
    parser.add_argument("--grid", action="append", metavar="AXIS=MIN:MAX:N|none", default=d["grid"],
                        help="resolved direction, N points from MIN to MAX inclusive; repeatable. Every other "
                             "direction is averaged over the box ('none': no resolved direction, one value per "
                             "field, the box average). Default: z (y in 2D) over the box extended by "
                             "the cutoff past each non-periodic face, at spacing at most W/5")
    if d["boundary"] is not False:
        parser.add_argument("--boundary-types", default=d["boundary_types"],
                            help="comma-separated atom types of fixed boundary particles")
        parser.add_argument("--boundary", metavar="SELECTION", default=d["boundary"],
                            help="MDAnalysis selection of boundary particles, evaluated on the first frame "
                                 "(e.g. \"type 2\", \"id 1:64\", \"prop z < 2\")")
    parser.add_argument("--gravity", default=d["gravity"], metavar="GX,GY,GZ",
                        help="gravity for the body-force density (default: zero)")
    parser.add_argument("--fields", default=d["fields"],
                        help="comma-separated fields, or the sets paper, rheology, default, all (default: default = "
                             + ",".join(FIELDS) + "); also " + ",".join(OPTIONAL))
    parser.add_argument("--extended-lines", default=d["extended_lines"], metavar="down|branch|DX,DY,DZ",
                        help="direction of the semi-infinite lines of the extended stress: 'down' (default) = "
                             "along +-r_ik, whichever points down (-z, or -y in 2D), so that every line ends in "
                             "the base and Eq. (27) holds even under overhanging boundary particles; 'branch' = "
                             "Eq. (24) as written (from the flow particle through the boundary particle's "
                             "centre); or a vector")
    parser.add_argument("--plot", metavar="FILE.png", default=d["plot"],
                        help="figure: depth profile (Fig. 3 style) or 2D contour maps; the format is the "
                             "extension's (png, pdf, svg, ...)")
    parser.add_argument("--units", choices=list(STYLES), default=None,
                        help="the LAMMPS unit style the data are in, for the CF 'units' of every dataset "
                             "(default: lj, reduced; cgpost-lammps: the deck's)")
    parser.add_argument("--vtk", action="store_true",
                        help="also write OUT.vtr beside OUT.h5, a VTK rectilinear grid ParaView opens (a series: "
                             "OUT_0000.vtr ... and the collection OUT.pvd with the times)")
    parser.add_argument("--quiet", action="store_true", default=d["quiet"], help="no progress bar, no summary")
    parser.set_defaults(_engine=None)
    return parser


def positive(text, flag):
    """A positive finite number, or an OptionError naming ``flag``."""
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise OptionError(f"{flag} {text!r} is not a number") from None
    if not (value > 0 and math.isfinite(value)):
        raise OptionError(f"{flag} must be positive and finite, not {text}")
    return value


def _length(text, flag):
    try:
        value = float(text)
    except (TypeError, ValueError):
        raise OptionError(f"{flag} {text!r} is not a number") from None
    if not (value > 0 and math.isfinite(value)):
        raise OptionError(f"{flag} must be a positive finite length, not {text}")
    if not 1e-100 <= value <= 1e100:  # a kernel's normalisation is length^-3: keep it in float64
        raise OptionError(f"{flag} {text} is outside the lengths a kernel can be evaluated at in float64 "
                          f"(1e-100 to 1e100)")
    return value


def floats(text, n, flag):
    """``"a,b,c"`` → n finite floats, or an OptionError naming ``flag``."""
    try:
        vals = [float(v) for v in str(text).split(",")]
    except ValueError:
        raise OptionError(f"{flag} {text!r} is not {n} comma-separated numbers") from None
    if len(vals) != n or not all(math.isfinite(v) for v in vals):
        raise OptionError(f"{flag} {text!r} is not {n} finite comma-separated numbers")
    return vals


def parse_grid(specs):
    """``["z=0:10:101", …]`` → {axis: (lo, hi, n)}, each axis once; ``["none"]``
    → "none" (no resolved direction: one value per field, the box average)."""
    if [s.strip().lower() for s in specs] == ["none"]:
        return "none"
    out = {}
    for spec in specs:
        m = re.fullmatch(r"\s*([A-Za-z]+)\s*=\s*([^:]+):([^:]+):([^:]+)\s*", spec)
        if m is None:
            raise OptionError(f"--grid {spec!r} is not AXIS=MIN:MAX:N")
        name = m.group(1).lower()
        if name not in ("x", "y", "z"):
            raise OptionError(f"--grid {spec!r}: unknown axis {name!r}; use x, y or z")
        if name in out:
            raise OptionError(f"--grid: axis {name} is given twice")
        try:
            lo, hi = float(m.group(2)), float(m.group(3))
        except ValueError:
            raise OptionError(f"--grid {spec!r}: MIN and MAX must be numbers") from None
        try:
            n = int(m.group(4))
        except ValueError:
            raise OptionError(f"--grid {spec!r}: N must be an integer") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise OptionError(f"--grid {spec!r}: MIN and MAX must be finite")
        if n < 1:
            raise OptionError(f"--grid {spec!r}: N must be at least 1")
        if n > 1 and not hi > lo:
            raise OptionError(f"--grid {spec!r}: MAX must exceed MIN")
        out[name] = (lo, hi, n)
    return out


def parse_fields(text):
    """``--fields`` → tuple of names, or None for the default set.  A named set
    (``paper``, ``rheology``, ``default``, ``all``) stands for its fields."""
    if text is None:
        return None
    from .fields import FIELD_SETS

    sets = dict(FIELD_SETS, default=FIELDS, all=FIELDS + OPTIONAL)
    names = []
    for f in (f.strip() for f in text.split(",")):
        if f:
            names.extend(sets.get(f, (f,)))
    if not names:
        raise OptionError("--fields is empty; name at least one of " + ",".join(FIELDS + OPTIONAL))
    unknown = [f for f in names if f not in FIELDS + OPTIONAL]
    if unknown:
        raise OptionError(f"--fields: unknown field(s) {', '.join(unknown)}; choose from {','.join(FIELDS + OPTIONAL)}")
    return tuple(dict.fromkeys(names))


def plot_formats():
    """File extensions matplotlib can write (without importing pyplot)."""
    from matplotlib.backend_bases import FigureCanvasBase

    return set(FigureCanvasBase.get_supported_filetypes())


def check_plot_path(path):
    ext = os.path.splitext(os.fspath(path))[1].lower().lstrip(".")
    formats = plot_formats()
    if ext not in formats:
        raise OptionError(f"--plot {path}: unknown figure format {ext or '(no extension)'!r}; "
                          f"use one of {', '.join(sorted(formats))}")
    return ext


def check_vtk(output):
    """``--vtk`` needs an output named OUT.h5 and the packages vtk and pyevtk (found, not imported)."""
    import importlib.util

    from .write_vtk import vtk_names

    try:
        vtk_names(output)
    except ValueError as err:
        raise OptionError(f"--vtk writes OUT.vtr beside -o OUT.h5: -o {err}") from None
    missing = [name for name, module in (("vtk", "vtkmodules"), ("pyevtk", "pyevtk"))
               if importlib.util.find_spec(module) is None]
    if missing:
        raise OptionError(f"--vtk needs the package(s) {' and '.join(missing)}: pip install \"cgpost[vtk]\"")


def output_paths(args) -> list:
    """The (flag, path) pairs of every file a command writes, for :func:`check_outputs`."""
    outs = [("-o", args.output), ("--plot", args.plot)]
    if getattr(args, "vtk", False):
        from .write_vtk import vtk_names

        outs += [("--vtk", p) for p in vtk_names(args.output)]
    return outs


def units_style(args, deck_style=None) -> str:
    """The unit style of the data: ``--units``, else the deck's (in situ), else lj.
    A deck in another style than ``--units``, or in one cgpost cannot label, is an OptionError."""
    if deck_style is None:
        return args.units or "lj"
    if deck_style not in STYLES:
        raise OptionError(f"the deck uses 'units {deck_style}', whose force unit is not mass length / time^2; "
                          f"cgpost labels units {', '.join(STYLES)} only")
    if args.units is not None and args.units != deck_style:
        raise OptionError(f"--units {args.units}: the deck uses 'units {deck_style}', so the fields are in "
                          f"{deck_style} units (leave --units out, or give --units {deck_style})")
    return deck_style


def write_vtk(prog, output) -> list:
    """Write the VTK files of the finished ``output`` (:mod:`cgpost.write_vtk`); warn
    about datasets that are not fields on the grid.  Returns the paths written."""
    from .write_vtk import write_vtk as convert

    done = convert(output)
    if done["left_out"]:
        warn(prog, f"--vtk: {', '.join(done['left_out'])} not on the grid, left out of the VTK file")
    return done["files"]


def check_engine_options(args, prog):
    """Validate the engine options before any work; returns nothing, sets
    ``args._engine`` (parsed values).  Errors: OptionError; warnings printed."""
    width = _length(args.width, "--width")
    cutoff = None if args.cutoff is None else _length(args.cutoff, "--cutoff")
    if cutoff is not None and cutoff < width:
        warn(prog, f"--cutoff {cutoff:g} is below --width {width:g}: the kernel is cut off inside its own width")
    grid = parse_grid(args.grid) if args.grid else None
    gravity = floats(args.gravity, 3, "--gravity") if args.gravity is not None else None
    fields = parse_fields(args.fields)
    lines = args.extended_lines
    if lines not in ("down", "branch"):
        vec = floats(lines, 3, "--extended-lines")
        if not any(vec):
            raise OptionError("--extended-lines vector must be non-zero")
    boundary_types = ()
    if getattr(args, "boundary_types", None):
        try:
            boundary_types = tuple(int(t) for t in args.boundary_types.split(","))
        except ValueError:
            raise OptionError(f"--boundary-types {args.boundary_types!r} is not a comma-separated list of "
                              f"integers") from None
    if args.plot:
        check_plot_path(args.plot)
    if args.vtk:
        check_vtk(args.output)
    try:
        kernel = make_kernel(args.kernel, width, cutoff)
    except ValueError as err:
        raise OptionError(f"--kernel {args.kernel}: {err}") from None
    args._engine = dict(width=width, cutoff=cutoff, kernel=kernel, grid=grid, gravity=gravity, fields=fields,
                        boundary_types=boundary_types)
    return args._engine


def ray_direction(args, dimension):
    if args.extended_lines == "down":
        return (0.0, 0.0, -1.0) if dimension == 3 else (0.0, -1.0, 0.0)
    if args.extended_lines == "branch":
        return None
    return floats(args.extended_lines, 3, "--extended-lines")


#: a run is refused when its estimated kernel evaluations exceed this (about a day here)
MAX_PAIRS = 1e13


def available_memory() -> float:
    """Bytes of memory available now (MemAvailable), or the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return math.inf


def default_grid_spec(box, dimension, kernel, width) -> dict:
    """z (y in 2D) at spacing ≤ W/5 over the box, extended by the cutoff past
    a non-periodic face (the kernel of a particle touching the face spills
    past it: a grid that stops at the face loses mass and ∫σʷ)."""
    a = 2 if dimension == 3 else 1
    lo, hi = box.lo[a], box.hi[a]
    if not box.periodic[a]:
        lo, hi = lo - kernel.cutoff, hi + kernel.cutoff
    n = math.ceil((hi - lo) / (width / 5) - 1e-9) + 1  # spacing at most W/5
    return {"xyz"[a]: (lo, hi, n)}


def default_grid(box, dimension, kernel, width) -> Grid:
    return Grid.linspace(**default_grid_spec(box, dimension, kernel, width))


def grid_from_args(args, box, dimension, fields=None, n_species=0) -> Grid:
    """The grid of ``--grid`` (checked against the box) or the default grid;
    refused (OptionError) if its fields (for a mixture: also those of each of
    its ``n_species`` species) would not fit in memory."""
    e = getattr(args, "_engine", None)
    if e is None:
        raise RuntimeError("check_engine_options must run first")
    if e["grid"] == "none":
        return Grid.none()
    spec = e["grid"] or default_grid_spec(box, dimension, e["kernel"], e["width"])
    for name, (lo, hi, n) in spec.items():
        a = "xyz".index(name)
        if a >= box.dimension:
            raise OptionError(f"--grid resolves {name}, which a {box.dimension}D system does not have")
        if box.periodic[a]:
            tol = 1e-9 * box.lengths[a]
            if lo < box.lo[a] - tol or hi > box.hi[a] + tol:
                raise OptionError(f"--grid along {name} [{lo:g}, {hi:g}] is outside the box "
                                  f"[{box.lo[a]:g}, {box.hi[a]:g}], which is periodic along {name}: "
                                  f"stay within one period")
    size = math.prod(n for _, _, n in spec.values())
    from .species import NOT_PER_SPECIES

    fields = tuple(fields if fields is not None else e["fields"] or FIELDS)
    need = estimate_memory(size, fields, n_species, [f for f in fields if f not in NOT_PER_SPECIES])
    have = available_memory()
    if need > have:
        shape = "x".join(f"{n:.4g}" for _, _, n in spec.values())
        how = "--grid" if e["grid"] else "the default grid (spacing W/5)"
        mix = f" for the mixture and its {n_species} species" if n_species else ""
        raise OptionError(f"{how}: {shape} = {size:.3g} points would need about {need / 1e9:.3g} GB of memory{mix}, "
                          f"{have / 1e9:.3g} GB are available; use fewer points, a wider --width or fewer --fields")
    return Grid.linspace(**spec)


def engine_from_args(args, box, dimension, *, prog="cgpost", fields=None, n_particles=None,
                     n_contacts=None, n_species=0) -> CoarseGrainer:
    """The CoarseGrainer the options ask for (after :func:`check_engine_options`).

    ``fields`` overrides ``--fields`` (e.g. a default set without the
    extended stress).  Refuses (OptionError) a grid that does not fit in
    memory; warns when the grid spacing exceeds the kernel cutoff (the field
    is then sampled more coarsely than it varies: sums over the grid are not
    integrals)."""
    e = args._engine
    fields = fields if fields is not None else e["fields"]
    grid = grid_from_args(args, box, dimension, fields, n_species)
    kernel = e["kernel"]
    for a, g in zip(grid.axes, grid.coords):
        if g.size > 1 and (g[-1] - g[0]) / (g.size - 1) > kernel.cutoff:
            warn(prog, f"grid spacing along {'xyz'[a]} ({(g[-1] - g[0]) / (g.size - 1):g}) exceeds the kernel "
                       f"cutoff ({kernel.cutoff:g}): particles between grid points are missed by the samples")
            break
    return CoarseGrainer(grid, kernel, fields=fields, gravity=e["gravity"], ray_direction=ray_direction(args, dimension))


def check_work(coarse, box, n_particles, n_contacts, n_snapshots):
    """Refuse (OptionError) a run whose estimated kernel evaluations exceed :data:`MAX_PAIRS`."""
    pairs = estimate_pairs(coarse.grid, coarse.kernel, box, n_particles, n_contacts, coarse.fields)
    if getattr(coarse, "per_species", None) is not None or getattr(coarse, "partner_cg", None) is not None:
        # a mixture (cgpost.species): every contact is seen from both of its ends
        if coarse.per_species is not None:
            pairs += estimate_pairs(coarse.grid, coarse.kernel, box, n_particles, 2 * n_contacts,
                                    coarse.species_fields)
        if coarse.partner_cg is not None:
            pairs += estimate_pairs(coarse.grid, coarse.kernel, box, 0, 2 * n_contacts, ("ifd",))
    pairs *= n_snapshots
    if pairs > MAX_PAIRS:
        raise OptionError(f"the run would need about {pairs:.2g} kernel evaluations ({n_snapshots} snapshots of "
                          f"{n_particles} particles and {n_contacts} contacts on {coarse.grid.size} grid points; "
                          f"limit {MAX_PAIRS:.0e}): use fewer grid points, a smaller --width, --every or --steps")


# -- outputs ----------------------------------------------------------------------------------------------

def _same(a, b):
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_outputs(outputs, inputs=()):
    """Refuse, before any work, an output path that is one of the inputs, equals
    another output, is a folder or an existing non-regular file (a device,
    a pipe), or lies in a folder that does not exist or cannot be written.
    ``outputs``: (flag, path) pairs, path None to skip; ``inputs``: paths."""
    seen = []
    for flag, path in outputs:
        if path is None:
            continue
        path = os.fspath(path)
        for other_flag, other in seen:
            if _same(path, other):
                raise OptionError(f"{flag} {path} is the same file as {other_flag} {other}")
        for inp in inputs:
            if inp is not None and _same(path, os.fspath(inp)):
                raise OptionError(f"{flag} {path} is an input file; refusing to overwrite it")
        if os.path.lexists(path):
            try:
                mode = os.stat(path).st_mode
            except OSError as err:
                raise OptionError(f"{flag} {path}: cannot write: {err.strerror or err}") from None
            if stat.S_ISDIR(mode):
                raise OptionError(f"{flag} {path}: cannot write: it is a folder")
            if not stat.S_ISREG(mode):
                raise OptionError(f"{flag} {path}: cannot write: it exists and is not a regular file")
        folder = os.path.dirname(os.path.abspath(path)) or "."
        if not os.path.isdir(folder):
            raise OptionError(f"{flag} {path}: cannot write: folder {folder} does not exist")
        if not os.access(folder, os.W_OK | os.X_OK):
            raise OptionError(f"{flag} {path}: cannot write: folder {folder} is not writable")
        seen.append((flag, path))


@contextlib.contextmanager
def quiet_numerics():
    """No Python or numpy warnings on stderr (overflow, MDAnalysis notes …): a command prints
    only its own one-line messages, and checks its results for non-finite values itself."""
    import warnings

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        yield


# -- species ------------------------------------------------------------------------------------------------

def species_from_args(specs, snap0, boundary):
    """``--species`` (a list of its values) → (names, labeller), checked on the
    first frame ``snap0`` with its boundary mask: ``types`` (each flow type a
    species, by type number) or NAME=SELECTION each (MDAnalysis, via
    :func:`~cgpost.classify.select_ids`); every flow particle in exactly one
    species.  Problems: OptionError (one line).  Shared by both commands."""
    from .classify import select_ids
    from .species import BOUNDARY, SpeciesById, SpeciesByType

    flow = ~boundary
    types0 = np.unique(snap0.types)
    if "types" in [s.strip() for s in specs]:
        if len(specs) != 1:
            raise OptionError("--species types cannot be combined with other --species")
        flow_types = np.unique(snap0.types[flow])
        if flow_types.size == 0:
            raise OptionError("--species types: the first frame has no flow particle")
        return [str(int(t)) for t in flow_types], SpeciesByType(flow_types)
    names, members = [], []
    for spec in specs:
        if "=" not in spec:
            raise OptionError(f"--species {spec!r} is not 'types' or NAME=SELECTION")
        name, sel = (part.strip() for part in spec.split("=", 1))
        if not name or any(c.isspace() for c in name):
            raise OptionError(f"--species {spec!r}: NAME must be a word")
        if name == BOUNDARY:
            raise OptionError(f"--species {spec!r}: the name {BOUNDARY!r} is the boundary partner of ifd_partner; "
                              f"choose another")
        if name in names:
            raise OptionError(f"--species: the species {name} is given twice")
        if not sel:
            raise OptionError(f"--species {spec!r}: the selection is empty")
        try:
            ids = select_ids(sel, snap0.ids, snap0.types, snap0.positions, snap0.masses, snap0.radii)
        except ValueError as err:
            raise OptionError(f"--species {name}: {err}") from None
        member = np.isin(snap0.ids, ids)
        if not np.any(member & flow):
            what = "no particle" if not np.any(member) else "only boundary particles"
            raise OptionError(f"--species {name}={sel!r} selects {what} in the first frame (its atom types: "
                              f"{', '.join(str(int(t)) for t in types0)})")
        names.append(name)
        members.append(member & flow)
    count = np.sum(members, axis=0)
    for k in np.flatnonzero(flow & (count != 1))[:1]:
        if count[k] == 0:
            raise OptionError(f"--species: flow particle {snap0.ids[k]} (type {snap0.types[k]}) is in no species; "
                              f"every flow particle must be in exactly one")
        both = [n for n, m in zip(names, members) if m[k]]
        raise OptionError(f"--species: flow particle {snap0.ids[k]} (type {snap0.types[k]}) is in species "
                          f"{' and '.join(both)}; every flow particle must be in exactly one")
    return names, SpeciesById([snap0.ids[m] for m in members], names)


# -- fields in time: series, windows, smoothing, standard errors ------------------------------------------

def add_time_options(parser, dt=False):
    """``--series``, ``--window K``, ``--time-width TAU``, ``--sem`` (and ``--dt``
    for a command whose input does not know the time step)."""
    parser.add_argument("--series", action="store_true",
                        help="write the fields of every selected snapshot, with a leading time dimension (the "
                             "time average's linear sums per snapshot, fields derived from them), instead of "
                             "their time average")
    parser.add_argument("--window", type=str, metavar="K",
                        help="write the average of each block of K consecutive selected snapshots, with a leading "
                             "time dimension (the blocks' mean times)")
    parser.add_argument("--time-width", type=str, metavar="TAU",
                        help="with --series or --window: smooth in time with a Gaussian of standard deviation TAU "
                             "(cut at 3 TAU, renormalised at the ends of the time range), applied to the linear sums, "
                             "evaluated at the output times")
    parser.add_argument("--sem", action="store_true",
                        help="add <field>_sem for every field: the standard error of the time average, by blocking "
                             "(correlated snapshots; derived fields from the same blocks); root attributes "
                             "sem_block_size and sem_n_eff")
    if dt:
        parser.add_argument("--dt", type=str, metavar="DT",
                            help="the simulation's time step: time = timestep x DT for --series, --window and "
                                 "--time-width (default: 1, times in timesteps)")
    return parser


def check_time_options(args):
    """The time options, checked before any work: dict(series, window,
    time_width, sem, dt) (``series`` True for --series or --window; ``dt``
    None if the command has no --dt or it was not given)."""
    window = None
    if args.window is not None:
        try:
            window = int(args.window)
        except ValueError:
            raise OptionError(f"--window {args.window!r} is not a whole number of snapshots") from None
        if window < 1:
            raise OptionError(f"--window must be at least 1 snapshot, not {window}")
        if args.series:
            raise OptionError("--series and --window are two kinds of series: give one")
    time_width = None
    if args.time_width is not None:
        time_width = positive(args.time_width, "--time-width")
        if not args.series and window is None:
            raise OptionError("--time-width smooths a series: give --series or --window K as well")
    if args.sem and (args.series or window is not None):
        raise OptionError("--sem is the standard error of the time average, which --series and --window do not "
                          "write (cgpost.sem.blocking_sem takes a series' values)")
    dt = getattr(args, "dt", None)
    if dt is not None:
        dt = positive(dt, "--dt")
    return dict(series=bool(args.series or window is not None), window=window, time_width=time_width,
                sem=bool(args.sem), dt=dt)


def recording(time_options, coarse, h5, dt, average_class=None, units="lj", dimension=3, **kw):
    """The time average a run fills: a :class:`~cgpost.series.Recording` with
    the recorders the time options ask for (the series written to the open
    file ``h5``), or None (a plain time average) when none is asked for.
    ``average_class``: a subclass of Recording to use (e.g. cgpost-lammps's)."""
    from .series import Recording, SeriesOutput, SeriesWriter, StandardError

    recorders = []
    if time_options["series"]:
        recorders.append(SeriesOutput(SeriesWriter(h5, units, dimension), window=time_options["window"],
                                      time_width=time_options["time_width"]))
    if time_options["sem"]:
        recorders.append(StandardError())
    if average_class is None:
        return Recording(coarse, recorders, dt) if recorders else None
    return average_class(coarse, recorders=recorders, dt=dt, **kw)


def sampling_warning(prog, time_options, sample_interval):
    """One line if the smoothing is narrower than the interval between snapshots."""
    tau = time_options["time_width"]
    if tau is not None and sample_interval is not None and tau < sample_interval:
        warn(prog, f"--time-width {tau:g} is below the interval between snapshots ({sample_interval:g}): the "
                   f"smoothing averages hardly more than one snapshot")


def time_warnings(prog, time_options, result):
    """One-line warnings about a run's standard errors (too short a run) and
    its last window (shorter than K)."""
    from .sem import MIN_BLOCKS

    meta = result.meta
    if time_options["sem"] and not meta.get("sem_reliable", 1):
        levels, g = list(meta["sem_levels_block_size"]), list(meta["sem_levels_inefficiency"])
        warn(prog, f"--sem: the run is too short for a reliable standard error: in {meta['sem_n_snapshots']} "
                   f"snapshots no block size with at least {MIN_BLOCKS} blocks passes the blocking rule (at "
                   f"{meta['sem_block_size']} snapshots per block the statistical inefficiency is "
                   f"{g[levels.index(meta['sem_block_size'])]:.3g}), so the snapshots may be correlated beyond the "
                   f"blocks and the standard errors underestimated: sample a longer run")
    if meta.get("series_partial_window"):
        warn(prog, f"--window {time_options['window']}: the last window has only {meta['series_partial_window']} "
                   f"snapshot(s) (n_snapshots tells)")


def check_time_memory(coarse, time_options, times):
    """Refuse (OptionError), before the run, standard errors or a smoothing whose
    buffers would not fit in memory: blocking keeps log₂N + 1 levels of one
    pending block and three copies of the fields; smoothing the snapshots
    within 6τ (+ a batch of 16 outputs).  ``times``: the snapshots' times, in
    order.  Estimated per set of fields with :func:`cgpost.fields.estimate_memory`
    (a mixture: times the species and the mixture)."""
    n = len(times)
    if not n or not (time_options["sem"] or time_options["time_width"]):
        return
    base = getattr(coarse, "coarse", coarse)  # a SpeciesCoarseGrainer wraps the mixture's
    sets = 1 + len(getattr(coarse, "names", ()))
    per_copy = (estimate_memory(base.grid.size, base.fields) - 64e6) * sets
    need = 0.0
    what = []
    if time_options["sem"]:
        need += (math.ceil(math.log2(max(n, 1))) + 1) * per_copy
        what.append(f"--sem ({math.ceil(math.log2(max(n, 1))) + 1} block levels)")
    tau = time_options["time_width"]
    if tau:
        t = np.asarray(times, np.float64)
        inside = int(np.max(np.searchsorted(t, t + 6 * tau, side="right") - np.arange(n)))
        need += (inside + 16) * per_copy / 3
        what.append(f"--time-width ({inside} snapshots within 6 TAU)")
    have = available_memory()
    if need > have:
        raise OptionError(f"{' and '.join(what)} would need about {need / 1e9:.3g} GB of memory on "
                          f"{base.grid.size} grid points, {have / 1e9:.3g} GB are available: use fewer grid points or "
                          f"fields, or a smaller --time-width")
