"""``cgpost-lammps``: run a LAMMPS deck and coarse-grain it while it runs.

    cgpost-lammps run DECK.in [-var NAME VALUE ...] --run N --every K --width W -o OUT.h5 [options]
    cgpost-lammps chute -o chute.h5 [--t-end T]      # the paper's chute, from the shipped restart
    cgpost-lammps packing2d -o packing2d.h5          # the paper's 2D packing (Fig. 1), seconds
    cgpost-lammps heap -o heap.h5                    # a 3D heap at rest on the rough bed, a minute

``run`` executes DECK.in as ``lmp -in DECK.in -var ...`` would (in the current
folder), then runs N further steps and coarse-grains every K-th step (the
multiples of K, as LAMMPS's own output every K steps), with the contact forces
as the pair style applied them in that step.  It finds the deck's wall fixes
(wall/gran, wall/gran/region, which need the ``contacts`` keyword), frozen
groups (fix freeze: the boundary unless one is given) and gravity (fix
gravity, unless --gravity is given).  The output HDF5 file has the same
layout as ``cgpost``'s.

Under ``mpirun -np N`` LAMMPS runs over the N ranks and every rank
coarse-grains the atoms it owns and the contacts it lists; the partial sums
are added on rank 0, which alone writes (root attribute ``mpi_ranks``).

``chute`` starts from the shipped steady state at the time its provenance
(restarts/chute_t2000.json) records (the paper's t = 2000 if the full run got
there; an average over 100 time units every tc/2 is 40 001 snapshots, about
6 minutes on an idle core; the default --t-end t + 10 takes under a minute).  ``--restart none``
builds the system from scratch first: 2*10^7 steps, about 50 minutes on one
core.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import math
import os
import signal
import sys
import time

import numpy as np

from . import __version__, interrupt, mpi, options
from .analysis import profile_attributes
from .average import HeldSnapshots, StackSums
from .coarse_grain import CoarseGrain, LammpsSource
from .fields import CoarseGrainer
from .species import SpeciesCoarseGrainer
from .lammps_run import SHIPPED_RESTART, LammpsError, LammpsRun, force_balance, shipped_restart_time
from .options import OptionError
from .weights import SingularStressError
from .series import Recording, series_file
from .write import run_attributes, write_attributes, write_fields

PROG = "cgpost-lammps"
UsageError = OptionError
#: the fields that are infinite where a flow-boundary line has no component along a resolved direction
EXTENDED = ("stress_boundary_extended", "stress_extended")


class _SubParser(options.Parser):
    """A subcommand's usage error keeps the one-line form ``cgpost-lammps: error: …``."""

    def error(self, message):
        sub = self.prog.split()[-1]
        print(f"{PROG}: error: {sub}: {' '.join(str(message).split())} (see {self.prog} --help)", file=sys.stderr)
        raise SystemExit(2)


def _engine_options(p, width_default=None, boundary=True):
    p.add_argument("-o", "--output", required=True, help="output HDF5 file")
    options.add_engine_options(p, defaults=dict(width=width_default, boundary=None if boundary else False))
    for action in p._actions:
        if "--gravity" in action.option_strings:
            action.help = "gravity for the body-force density (default: the deck's fix gravity)"
    p.add_argument("--forces", choices=["applied", "end-of-step"], default="applied",
                   help="contact forces as the pair style applied them in the step (default), or re-evaluated "
                        "after the step, as compute pair/local gives them to a dump")
    options.add_time_options(p)
    p.add_argument("--sum-thread", choices=["auto", "yes", "no"], default="auto",
                   help="sum the samples in a thread of their own while LAMMPS runs its next steps (the same "
                        "sums, bit for bit); auto (default): when this process has a core to spare, at least "
                        "two cores for each rank on this node (OMP_NUM_THREADS + 1 with OpenMP)")
    p.add_argument("--dumps", metavar="PREFIX",
                   help="also write the coarse-grained samples as dumps, %%.17g: PREFIX.atoms.gz, "
                        "PREFIX.contacts.gz and PREFIX.wall-ID.gz per wall fix (inputs of cgpost)")


def build_parser():
    p = options.Parser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="run|chute|packing2d|heap",
                           parser_class=_SubParser)

    r = sub.add_parser("run", help="your own deck, coarse-grained in situ",
                       description="Execute DECK as LAMMPS would, then run N more steps, coarse-graining every K.")
    r.add_argument("deck", help="LAMMPS input script")
    r.add_argument("-var", "--var", nargs="+", action="append", metavar=("NAME", "VALUE"), default=[],
                   help="a LAMMPS variable, as on lmp's command line; repeatable")
    r.add_argument("--run", type=int, required=True, metavar="N", help="steps to run after the deck")
    r.add_argument("--every", type=int, required=True, metavar="K", help="coarse-grain every K-th step")
    r.add_argument("--boundary-group", help="LAMMPS group(s) of the deck that are boundary particles (comma-separated)")
    r.add_argument("--species", metavar="types|NAME=SELECTION", action="append",
                   help="a mixture, as in cgpost: every field per species and ifd_partner; 'types' or "
                        "NAME=SELECTION (repeatable), evaluated on the first sample")
    _engine_options(r)

    c = sub.add_parser("chute", help="the paper's 3D chute (§3.3), from the shipped steady state",
                       description="The paper's chute at 26 degrees.  From the shipped restart (its time in restarts/chute_t2000.json) by "
                                   "default; --restart none builds it first (about 50 minutes).")
    c.add_argument("--restart", default="shipped",
                   help="'shipped' (default; its time in restarts/chute_t2000.json), a restart file of chute.in, or 'none' to build the system")
    c.add_argument("--t-avg", type=float, help="start of the averaging window (default: the restart's time)")
    c.add_argument("--t-end", type=float, help="end of the averaging window (default: t-avg + 10)")
    c.add_argument("--sample", type=float, default=0.0025, help="sampling interval (default tc/2 = 0.0025)")
    c.add_argument("--theta", type=float, default=26.0, help="inclination in degrees (building only)")
    c.add_argument("--n-flow", type=int, default=1000, help="number of flowing particles (building only)")
    c.add_argument("--seed", type=int, default=4711, help="random seed (building only)")
    _engine_options(c, width_default=0.25, boundary=False)

    h = sub.add_parser("heap", help="a 3D heap of 300 particles at rest on the chute's bed (theta = 0)")
    h.add_argument("--n-flow", type=int, default=300)
    h.add_argument("--seed", type=int, default=4711)
    h.add_argument("--ke-stop", type=float, default=1e-10,
                   help="relaxed when the kinetic energy per flowing particle is below this")
    _engine_options(h, width_default=0.25, boundary=False)

    k = sub.add_parser("packing2d", help="the paper's 2D packing (§3.2, Fig. 1)")
    k.add_argument("--ke-stop", type=float, default=1e-16,
                   help="relaxed when the kinetic energy per flowing particle is below this")
    _engine_options(k, width_default=0.125, boundary=False)
    return p


def main(argv=None) -> int:
    import threading

    from . import lammps_run

    as_command = argv is None  # the process's own command: ignore signals once the outputs are final
    argv = options.normalise_argv(sys.argv[1:] if argv is None else argv)
    comm = None
    if mpi.launched_ranks() > 1:
        interrupt.check()  # a signal whose exception an import dropped: not on into MPI_Init
        # a signal while MPI initialises (it waits for every rank) ends this rank too, with rank 0's line
        rank0 = mpi.launcher_rank() == 0
        init_stop = None
        if threading.current_thread() is threading.main_thread():
            init_stop = lammps_run.StopOnSignal(PROG, quiet=not rank0)
        try:
            comm = mpi.world(init_stop)
        except ImportError:
            if rank0:
                print(f"{PROG}: error: started as one of {mpi.launched_ranks()} MPI ranks, but mpi4py is not "
                      f"installed: pip install mpi4py", file=sys.stderr)
            return 2
        finally:
            if init_stop is not None:
                init_stop.restore()
        if comm.Get_size() == 1:
            comm = None
    if comm is None:
        return _main_process(argv, as_command)
    # under MPI: rank 0 speaks for every rank (the others' messages are the same, or agreed on);
    # an error on one rank alone is printed by that rank, which then ends the job (see _local_error)
    real_stderr, real_stdout = sys.stderr, sys.stdout
    if comm.Get_rank() != 0:
        import io

        sys.stderr = sys.stdout = io.StringIO()
    try:
        code = _main_process(argv, as_command, comm)
    finally:
        sys.stderr, sys.stdout = real_stderr, real_stdout
    if code:
        # ending with an error or a signal: do not wait in MPI_Finalize for ranks that may be gone
        sys.stderr.flush()
        sys.stdout.flush()
        if comm.Get_rank() != 0 and code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
            # a signal this silent rank may have had alone: rank 0, which speaks, is told (a rank that
            # had it too ignores it)
            mpi.signal_siblings(code - 128)
        _meet_before_exit(comm)
        os._exit(code)
    return code


def _meet_before_exit(comm, timeout=3.0):
    """Wait (at most ``timeout`` seconds, in case a rank is gone) until every rank is here.

    An error every rank meets alike ends every rank with the same code; but the
    first rank to exit with it makes mpirun (MPICH's hydra) kill the others,
    and if one is killed before it exits, mpirun returns 9, not the code
    (measured: 1 exit in 10 when rank 0 left 0.3 s after rank 1; 0 in 10
    with this wait).  Returns whether every rank came."""
    request = comm.Ibarrier()
    end = time.monotonic() + timeout
    while not request.Test():
        if time.monotonic() > end:
            return False
        time.sleep(0.001)
    return True


class _LocalError(Exception):
    """Under MPI, an error on this rank alone (the others are not told and would wait)."""

    def __init__(self, err):
        super().__init__(str(err))
        self.err = err


def _local_error(err, runs, comm):
    """End the whole MPI job from one rank: remove what this rank wrote, print
    the one line (this rank's own stderr, even if it is not rank 0) and exit
    with 2 without MPI_Finalize: mpirun (MPICH's hydra) then ends every other
    rank and returns 2 — or 9 when it records the kill of a busy rank before
    this exit (measured: 2 exits in 20 of a mock job; MPICH's own race,
    pmodels/mpich#7057).  (MPI_Abort would add a line of its own.)"""
    for r in runs:
        r.discard_partial()
    if comm.Get_rank() != 0 and _meet_before_exit(comm, timeout=2.0):
        # rank 0 met an error too (an option, walls on both sides) and is at its exit: the word is
        # its own, and both ranks end together (see _meet_before_exit)
        os._exit(2)
    sys.stderr = sys.__stderr__
    options.fail(PROG, OptionError(str(err)) if isinstance(err, LammpsError) else err)
    sys.stderr.flush()
    os._exit(2)


def _main_process(argv, as_command, comm=None) -> int:
    import threading

    from . import lammps_run

    try:
        args = build_parser().parse_args(argv)
    except SystemExit as done:  # --help, --version, or a one-line usage error (options.Parser)
        return done.code if isinstance(done.code, int) else 2
    args._comm = comm
    runs = []
    lammps_run.RUNS = runs
    with interrupt.handling(PROG, then_ignore=as_command) as interrupted, options.quiet_numerics():
        # a signal while LAMMPS computes is seen by the watcher at once (see StopOnSignal)
        watcher = None
        if threading.current_thread() is threading.main_thread():
            watcher = lammps_run.STOP = lammps_run.StopOnSignal(
                PROG, cleanup=lambda: (interrupt.remove_written(), [r.discard_partial() for r in runs]),
                quiet=comm is not None and comm.Get_rank() != 0, grace=None if comm is None else 1.0)
        try:
            return _main(args)
        except interrupt.Interrupted:
            for r in runs:
                r.discard_partial()
            raise
        except _LocalError as err:
            _local_error(err.err, runs, comm)
        except LammpsError as err:
            if comm is not None and (err.local or comm.Get_rank() != 0):
                _local_error(err, runs, comm)
            return options.fail(PROG, OptionError(str(err)))
        except Exception as err:  # DumpError, SingularStressError are ValueErrors: one line each
            if comm is not None and comm.Get_rank() != 0:
                # an error every rank meets is rank 0's to say (its exit ends this rank first); one
                # this rank met alone is said here, after the wait, rather than lost
                _local_error(err, runs, comm)
            return options.fail(PROG, err)
        finally:
            try:
                for r in runs:
                    r.close()
            finally:  # a signal's exception out of a close must not leave the grace timer running
                if watcher is not None:
                    watcher.restore()
                    lammps_run.STOP = None
    return interrupted.code


def _positive(value, what):
    if value is None or not (np.isfinite(value) and value > 0):
        raise UsageError(f"{what} must be a positive number, not {value}")


def _check_common(args, inputs=()):
    options.check_engine_options(args, PROG)
    args._time = options.check_time_options(args)
    outs = options.output_paths(args)
    if args.dumps:
        outs += [("--dumps", args.dumps + ext) for ext in (".atoms.gz", ".contacts.gz")]
    options.check_outputs(outs, inputs=[i for i in inputs if i])


def _coarse(args, box, gravity, top=None, n_species=0):
    """The CoarseGrainer of the options, with the deck's gravity unless one was given."""
    e = args._engine
    if e["gravity"] is None and gravity is not None:
        e["gravity"] = list(gravity)
    if e["grid"] is None and top is not None:  # a deep box: the default grid stops at ``top``
        spec = options.default_grid_spec(box, box.dimension, e["kernel"], e["width"])
        (axis, (lo, hi, n)), = spec.items()
        hi = min(hi, top)
        e["grid"] = {axis: (lo, hi, int(np.ceil((hi - lo) / (e["width"] / 5) - 1e-9)) + 1)}
    return options.engine_from_args(args, box, box.dimension, prog=PROG, n_species=n_species)


#: samples from which an in-situ run takes the compiled loops (cgpost.compiled) whatever the size of a
#: snapshot: the chute's 1000 particles sum 1.26x faster, for a second or so of loading once
_COMPILED_SAMPLES = 200


#: particles + contacts of the samples an in-situ time average stacks into one snapshot before
#: coarse-graining them (:func:`cgpost.snapshot.stack_snapshots`): the chute's ~1800 a sample make
#: stacks of 18, whose sums cost about half of 18 single ones (the Python of a coarse-graining is paid
#: once, and the compiled depth-profile loop sums the points of a grid point's window as one matrix
#: product: 260 against 420 ns a point).  Once the classification's flow–boundary half was compiled,
#: stacks of 18 beat stacks of 9 in four alternated in-situ runs (ratio 0.331–0.342 against
#: 0.349–0.361); stacks of 36 were no faster (their arrays outgrow the caches that LAMMPS's steps
#: between the samples leave).  A snapshot of this size or more is summed alone
STACK_ITEMS = 1 << 15


class _Average(Recording):
    """A time average (and its recorders: series, standard errors) that, with
    the default fields, leaves the extended stress out (one warning) when it is
    infinite for this geometry (side walls: a flow–boundary line with no
    component along a resolved direction, §2.5).  The other linear sums are
    independent of it, so what was averaged before stays exact.

    Without recorders (which need each sample's own sums) the samples are
    coarse-grained in stacks of up to :data:`STACK_ITEMS` particles and
    contacts (:meth:`add` holds them, :meth:`flush` sums them): the same
    sums, to rounding.  A stack that fails is summed sample by sample, so an
    error or warning names its own sample, as without stacking.
    ``threaded``: the stacks are summed in a thread of their own
    (:class:`~cgpost.average.StackSums`) while LAMMPS goes on."""

    def __init__(self, coarse, explicit, recorders=(), dt=1.0, threaded=False):
        super().__init__(coarse, recorders, dt)
        self.explicit = explicit
        self.left_out = None  # the warning, once the extended stress is left out
        self._held = HeldSnapshots()  # the samples waiting to be summed as one stack
        self.threaded = threaded
        self._sums = None  # the thread, from the first stack on

    def _summed(self, held):
        """Sum a stack now, or hand it to the thread."""
        if not self.threaded:
            self._sum_stack(held)
            return
        if self._sums is None:
            import weakref

            self._sums = StackSums()
            weakref.finalize(self, self._sums.stop)  # a run that ends in an error leaves no idle thread
        self._sums.submit(functools.partial(self._sum_stack, held))

    def can_stack(self):
        # recorders need each sample's own sums; a mixture labels particles by id
        return not self.recorders and type(self.cg) is CoarseGrainer

    def add(self, snap):
        if not self.can_stack():
            self._add_one(snap)
            return
        for stack in self._held.add(snap, STACK_ITEMS):
            self._summed([s for s, _ in stack])

    def flush(self):
        """Sum the samples held (one stack) into the average, and wait for the thread's."""
        held = [s for s, _ in self._held.take()]
        if held:
            self._summed(held)
        if self._sums is not None:
            self._sums.wait()

    def _sum_stack(self, held):
        if len(held) == 1:
            self._add_one(held[0])
        elif held and not self.add_stack(held):
            # the samples alone say what failed, and where; an infinite extended stress is left out
            # (the first such sample's warning) and the stack summed as if it had never had the rays
            said = self._first_singular(held)
            if said is not None:
                self._leave_out_extended(said)
            if said is None or not self.add_stack(held):
                for snap in held:
                    self._add_one(snap)  # raises at the sample that fails

    def earlier_error(self):
        """The error of a stack the thread summed (or was summing) when the main
        thread failed, or None: those samples came before, so without the
        thread that error would have ended the run first (the same message
        with --sum-thread yes as no)."""
        return None if self._sums is None else self._sums.settle()

    def raise_earlier_error(self):
        """Raise :meth:`earlier_error`'s error, if any: before the main thread says
        something of a later sample (a warning) that the run without the thread
        would not have reached."""
        err = self.earlier_error()
        if err is not None:
            raise err

    def result(self):
        self.flush()
        if self._sums is not None:
            self._sums.stop()
            self._sums = None
        return super().result()

    def mean_sums(self):
        self.flush()
        return super().mean_sums()

    def _first_singular(self, held):
        """The warning of the first sample of ``held`` whose extended stress is
        infinite, if the default fields may leave it out (else None)."""
        if self.explicit or not any(f in self.cg.fields for f in EXTENDED):
            return None
        for snap in held:
            try:
                self.cg.linear_sums(snap)
            except SingularStressError as err:
                return f"step {snap.timestep}: {err}: {' and '.join(EXTENDED)} left out"
            except (ValueError, ArithmeticError):
                return None  # another error: summed one by one, its sample's add says it
        return None

    def _add_one(self, snap):
        try:
            super().add(snap)
        except SingularStressError as err:
            if self.explicit or not any(f in self.cg.fields for f in EXTENDED):
                raise SingularStressError(f"step {snap.timestep}: {err}; or leave {' and '.join(EXTENDED)} out of "
                                          f"--fields", err.items) from None
            self._leave_out_extended(f"step {snap.timestep}: {err}: {' and '.join(EXTENDED)} left out")
            super().add(snap)

    def _leave_out_extended(self, warning):
        options.warn(PROG, warning)
        self.left_out = warning
        cg = self.cg
        old = cg.coarse if isinstance(cg, SpeciesCoarseGrainer) else cg
        mix = CoarseGrainer(old.grid, old.kernel, fields=[f for f in old.fields if f not in EXTENDED],
                            gravity=old.gravity, ray_direction=old.ray_direction,
                            compiled=getattr(old, "compiled", None))
        self.cg = SpeciesCoarseGrainer(mix, cg.names, cg.labeller) if isinstance(cg, SpeciesCoarseGrainer) else mix
        drop = set(old.linear) - set(mix.linear)  # the rays' sums; every other sum stays exact
        self.drop_sums(drop)

    def reduce_ranks(self, comm, root=0):
        """As TimeAverage's, after agreeing on the fields: if the extended stress
        was infinite on some rank (its contacts), every rank leaves it out, and
        rank 0 warns with the first such rank's words."""
        self.flush()
        said = comm.allgather(self.left_out)
        first = next((w for w in said if w is not None), None)
        if first is not None and self.left_out is None:
            self._leave_out_extended(first)
        return super().reduce_ranks(comm, root)


def _boundary_rule(args, run):
    """callable(run, ids, types) -> mask, and its description."""
    types = ()
    if getattr(args, "boundary_types", None):
        try:
            types = tuple(int(t) for t in args.boundary_types.split(","))
        except ValueError:
            raise UsageError(f"--boundary-types {args.boundary_types!r} is not a comma-separated list of integers") from None
    groups = [g.strip() for g in (getattr(args, "boundary_group", None) or "").split(",") if g.strip()]
    selection = getattr(args, "boundary", None)
    if selection is not None and not selection.strip():
        raise UsageError("--boundary is empty: give an MDAnalysis selection, e.g. \"type 2\"")
    said = []
    if types:
        said.append(f"types {','.join(map(str, types))}")
    if groups:
        said.append(f"groups {','.join(groups)}")
    if selection:
        said.append(f"selection '{selection}' (first sample)")
    if not said:
        groups = run.frozen_groups()
        said.append(f"frozen groups {','.join(groups)} (fix freeze)" if groups else "none")
    for g in groups:
        run.group_mask(g)  # an unknown group is an error now, not at the first sample
    chosen = {}

    def rule(r, ids, tps):
        mask = np.isin(tps, np.asarray(types, np.int64)) if types else np.zeros(ids.size, bool)
        for g in groups:
            mask |= r.group_mask(g, n=ids.size)  # under MPI the ghost atoms too
        if selection:
            if "ids" not in chosen:
                from .classify import select_ids

                snap = r.snapshot(with_contacts=False)
                chosen["ids"] = select_ids(selection, snap.ids, snap.types, snap.positions, snap.masses, snap.radii)
            mask |= np.isin(ids, chosen["ids"])
        return mask

    return rule, "; ".join(said)


class _BalanceCheck:
    """Warn once if LAMMPS's force on a flow atom is not its contacts plus m g.

    Under MPI every rank checks the atoms whose contacts it holds all of
    (:meth:`LammpsRun.balance_rows`) and the worst over the ranks is taken
    (collective: every rank checks the same samples)."""

    def __init__(self, gravity, every_nth=100, tolerance=1e-9, given=False, run=None):
        self.g, self.nth, self.tol, self.k, self.worst, self.warned = gravity, every_nth, tolerance, 0, 0.0, False
        self.given, self.run = given, run
        #: called before the warning is printed (the sum thread's earlier error, if any, comes first)
        self.before_warning = None

    def __call__(self, snap):
        self.k += 1
        if self.warned or (self.k - 1) % self.nth:
            return
        comm = None if self.run is None else self.run.comm
        rows = None if comm is None else self.run.balance_rows(snap)
        r, atom, scale = force_balance(snap, self.g, rows)
        rel = r / scale if scale > 0 else 0.0
        if comm is not None:
            rel, r, atom = max(comm.allgather((rel, r, atom)), key=lambda t: t[0])
        self.worst = max(self.worst, rel)
        if rel > self.tol:
            if self.before_warning is not None:
                self.before_warning()
            self.warned = True
            print(f"{PROG}: warning: step {snap.timestep}: the force LAMMPS applied to atom {atom} differs from its "
                  f"contact forces plus m g by {r:.3g} ({rel:.2g} of the largest contact force): a force cgpost does "
                  f"not see acts (a drag, a field, a fix that is not a contact"
                  f"{', or --gravity is not the gravity of the deck' if self.given else ''}), so the balance laws "
                  f"get that residual", file=sys.stderr)


def _sha256(path):
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def _in_situ(args, run, *, n_steps, every, boundary_rule=None, boundary_note=None, extra=None, top=None):
    """Attach to a run whose deck has executed, sample it, return (result, attrs, box, coarse)."""
    if every < 1:
        raise UsageError(f"the sampling interval must be at least one step, not {every}")
    if n_steps < 0:
        raise UsageError(f"the number of steps must not be negative, not {n_steps}")
    units = options.units_style(args, run.units_style())
    box = run.box()
    if args._engine["gravity"] is not None:
        gravity, g_source = np.asarray(args._engine["gravity"]), "given on the command line"
    else:
        gravity, g_source = run.gravity()
    if boundary_rule is None:
        boundary_rule, boundary_note = _boundary_rule(args, run)
    species = None
    if getattr(args, "species", None):
        # checked on the state before the first sample (ids then label the later ones)
        snap0 = run.snapshot(boundary=boundary_rule, with_contacts=False)
        species = options.species_from_args(args.species, snap0, snap0.boundary)
    coarse = _coarse(args, box, gravity, top, n_species=len(species[0]) if species else 0)
    if species is not None:
        coarse = SpeciesCoarseGrainer(coarse, *species)
    applied = args.forces == "applied"
    run.attach(every, applied=applied)
    files = run.write_dumps(args.dumps) if args.dumps else []
    if files:  # the wall dumps' names are known only now
        options.check_outputs(options.output_paths(args) + [("--dumps", f) for f in files],
                              inputs=[run.deck])
    steps = run.sample_steps(n_steps, every)
    if not steps:
        raise UsageError(f"no multiple of {every} among the steps {run.timestep}..{run.timestep + n_steps}: nothing "
                         f"to coarse-grain")
    if isinstance(coarse, CoarseGrainer) and coarse.compiled is None and len(steps) >= _COMPILED_SAMPLES:
        coarse.compiled = True  # many samples repay loading the compiled loops once, however small each is
    check = _BalanceCheck(gravity, given=g_source == "given on the command line", run=run) if applied else None
    options.check_work(coarse, box, run.natoms, 6 * run.natoms, len(steps))
    # the run API does the work; this command finds, checks and reports
    time_opts = args._time
    if run.comm is not None and (time_opts["series"] or time_opts["sem"]):
        raise UsageError(f"--series, --window and --sem do not work under mpirun ({run.ranks} ranks): the ranks' "
                         f"sums are added up once, at the end of the run")
    options.sampling_warning(PROG, time_opts, every * run.dt)
    options.check_time_memory(coarse, time_opts, np.asarray(steps, np.float64) * run.dt)
    # a series is written as LAMMPS runs (the file complete, renamed into place, only at the end)
    with (series_file(args.output) if time_opts["series"] else contextlib.nullcontext()) as h5:
        avg = options.recording(time_opts, coarse, h5, run.dt, average_class=_Average, units=units,
                                dimension=box.dimension, explicit=args._engine["fields"] is not None,
                                threaded=_sum_thread(args.sum_thread, run.comm))
        if check is not None and isinstance(avg, _Average):
            check.before_warning = avg.raise_earlier_error
        job = CoarseGrain(LammpsSource(run, n_steps, every, boundary=boundary_rule, applied=applied, check=check),
                          coarse=coarse, average=avg)
        try:
            try:
                job.run(verbose=not args.quiet and run.rank == 0)
            except Exception:  # noqa: BLE001 - a stack summed in the thread may have failed first
                earlier = avg.earlier_error() if isinstance(avg, _Average) else None
                if earlier is None:
                    raise
                raise earlier from None
        except LammpsError as err:
            if run.comm is not None and not err.collective:
                raise _LocalError(err) from None
            raise
        except (interrupt.Interrupted, KeyboardInterrupt):
            raise
        except Exception as err:  # noqa: BLE001 - under MPI, this rank's data: the others do not know
            if run.comm is not None:
                raise _LocalError(err) from None
            raise
        result, attrs, coarse = _run_attributes(args, run, job, box, every, files, gravity, g_source, boundary_note,
                                                check, applied, extra, units)
        if h5 is not None:
            write_attributes(h5, attrs, units, box.dimension)
    if result is not None:
        options.time_warnings(PROG, time_opts, result)
    return result, attrs, box, coarse


def _sum_thread(choice, comm) -> bool:
    """Whether the stacks are summed in a thread of their own (--sum-thread):
    ``auto`` when this process may run on a core more than LAMMPS keeps busy
    on its node: its ranks there times (1 + the OpenMP threads each,
    $OMP_NUM_THREADS, 1 if unset) cores at least.  Collective under MPI (the
    ranks of a node are counted)."""
    if choice != "auto":
        return choice == "yes"
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    local = 1
    if comm is not None:
        from mpi4py import MPI

        node = comm.Split_type(MPI.COMM_TYPE_SHARED)
        local = node.Get_size()
        node.Free()
    try:
        threads = max(1, int(os.environ.get("OMP_NUM_THREADS", "1").split(",")[0]))
    except ValueError:
        threads = 1
    return cores >= local * (threads + 1)


def _run_attributes(args, run, job, box, every, files, gravity, g_source, boundary_note, check, applied, extra,
                    units):
    result, coarse = job.results, job.coarse
    if result is None:  # an MPI rank other than 0
        return None, {}, coarse
    ts = np.asarray(result.meta["timesteps"], np.int64)
    dt = run.dt
    attrs = run_attributes(coarse, result, box)
    attrs.update(
        source=f"LAMMPS in situ ({PROG})", lammps_version=int(run.lmp.version()),
        deck=str(run.deck), deck_sha256=_sha256(run.deck), dumps=" ".join(files) or "none", dt=dt,
        time_first=float(ts[0] * dt), time_last=float(ts[-1] * dt), sample_steps=every,
        gravity_note=g_source if gravity is not None else "none found in the deck: zero",
        boundary=boundary_note,
        wall_fixes=",".join(f"{f.id} ({f.style})" for f in run.walls) or "none",
        contact_forces=("as applied in the step (read in post_force through fix external pf/callback)" if applied
                        else "re-evaluated at the end of the step (compute pair/local after the run)"),
        force_balance_worst=check.worst if check is not None else -1.0,
        species_option=" ".join(f"--species {v}" for v in args.species) if getattr(args, "species", None) else "none",
        mpi_ranks=run.ranks,
        units_style=units,
    )
    if args._time["series"]:
        attrs.update(time_units="time (timestep x dt)")
    attrs.update(profile_attributes(result))
    attrs.update(extra or {})
    return result, attrs, coarse


def _finish(args, result, attrs, t0, particles=None, title=None):
    if result is None:  # an MPI rank other than 0: its sums are in rank 0's result
        return 0
    if not args._time["series"]:  # a series is written while it runs
        write_fields(args.output, result, attrs, units=attrs["units_style"])
    if args.vtk:
        options.write_vtk(PROG, args.output)
    if args.plot:
        from . import plot

        if result.grid.dim == 1:
            plot.depth_profile(result, args.plot, title=title)
        elif result.grid.dim == 2:
            plot.maps(result, args.plot, particles=particles, title=title)
        else:
            print(f"{PROG}: warning: --plot draws 1D and 2D grids only; no figure for a grid of {result.grid.dim} "
                  f"resolved directions", file=sys.stderr)
    if not args.quiet:
        print(f"{PROG}: {attrs['n_snapshots']} snapshots -> {args.output} ({time.perf_counter() - t0:.1f} s)",
              file=sys.stderr)
    return 0


def _check_mpi(args):
    """Under MPI, refuse what needs every particle in one place."""
    if args._comm is None:
        return
    n = args._comm.Get_size()
    for flag, given in (("--species", getattr(args, "species", None)), ("--dumps", args.dumps),
                        ("--boundary", getattr(args, "boundary", None))):
        if given:
            why = {"--dumps": "each rank holds only its own atoms",
                   "--boundary": "a selection is evaluated on all particles at once; use --boundary-types or "
                                 "--boundary-group",
                   "--species": "mixtures are coarse-grained in one process only"}[flag]
            raise UsageError(f"{flag} does not work under mpirun ({n} ranks): {why}")


def _main(args) -> int:
    t0 = time.perf_counter()
    _check_mpi(args)
    cmd = {"run": _cmd_run, "chute": _cmd_chute, "heap": _cmd_heap, "packing2d": _cmd_packing2d}[args.command]
    return cmd(args, t0)


def _variables(pairs):
    out = {}
    for item in pairs:
        if len(item) < 2:
            raise UsageError(f"-var {' '.join(item)}: give NAME VALUE")
        out[item[0]] = " ".join(item[1:])
    return out


def _cmd_run(args, t0):
    if args.every < 1:
        raise UsageError(f"--every must be at least 1, not {args.every}")
    if args.run < 0:
        raise UsageError(f"--run must not be negative, not {args.run}")
    if not os.path.isfile(args.deck):
        raise UsageError(f"{args.deck}: no such deck")
    _check_common(args, [args.deck])
    run = LammpsRun(args.deck, _variables(args.var), workdir=os.getcwd(), comm=args._comm)
    try:
        run.run_deck()
        result, attrs, box, _ = _in_situ(args, run, n_steps=args.run, every=args.every,
                                         extra=dict(variables=" ".join(f"{k}={v}" for k, v in _variables(args.var).items())
                                                    or "none", run_steps=args.run))
        run.close(complete=True)
    finally:
        run.close()
    return _finish(args, result, attrs, t0, title=os.path.basename(args.deck))


def _cmd_chute(args, t0):
    import tempfile

    restart = {"shipped": str(SHIPPED_RESTART), "none": "none"}.get(args.restart, args.restart)
    if restart != "none" and not os.path.isfile(restart):
        raise UsageError(f"--restart {args.restart}: no such file")
    _check_common(args, [restart if restart != "none" else None])
    _positive(args.sample, "--sample")
    dt = 1e-4  # the deck's (tc/50)
    every = int(round(args.sample / dt))
    if every < 1 or abs(every * dt - args.sample) > 1e-9 * args.sample:
        raise UsageError(f"--sample {args.sample:g} is not a whole number of time steps ({dt:g})")
    scratch = tempfile.mkdtemp(prefix="cgpost-chute-")  # the deck writes a restart at t_avg: keep it out of the way
    t_avg = args.t_avg
    if t_avg is None:
        # the shipped restart's time from its provenance; a build runs to the paper's 2000; else the restart's own
        t_avg = shipped_restart_time() if restart == str(SHIPPED_RESTART) else 2000.0 if restart == "none" else None
    variables = {"t_avg": t_avg if t_avg is not None else 0, "t_end": t_avg if t_avg is not None else 0,
                 "sample": every * dt, "seed": args.seed, "theta": args.theta, "n_flow": args.n_flow,
                 "restart": os.path.abspath(restart) if restart != "none" else "none",
                 "dump": "no", "out": os.path.join(scratch, "chute")}
    run = LammpsRun("chute.in", variables, comm=args._comm)
    try:
        run.run_deck()
        t_start = run.timestep * run.dt
        if t_avg is not None and abs(t_start - t_avg) > 0.5 * dt:
            raise UsageError(f"--t-avg {t_avg:g}: the run is at t = {t_start:g} after the deck "
                             f"(the restart's time); the window cannot start before it")
        t_end = args.t_end if args.t_end is not None else t_start + 10.0
        if not t_end >= t_start:
            raise UsageError(f"--t-end {t_end:g} is before the start of the window, t = {t_start:g}")
        n_steps = int(round((t_end - t_start) / dt))
        g = run.gravity()[0]
        theta = math.degrees(math.atan2(g[0], -g[2]))
        # default grid: the chute's deep box (z up to 40) holds the flow below z = 16
        result, attrs, box, _ = _in_situ(args, run, n_steps=n_steps, every=every, top=16.0, extra=dict(
            restart=restart, theta_degrees=theta, t_avg=t_start, t_end=t_end))
        run.close(complete=True)
    finally:
        run.close()
        import shutil

        shutil.rmtree(scratch, ignore_errors=True)
    if result is None:  # an MPI rank other than 0
        return 0
    title = f"chute, theta = {attrs['theta_degrees']:.3g}, t in [{attrs['time_first']:g}, {attrs['time_last']:g}], " \
            f"w = {args._engine['width']:g}"
    return _finish(args, result, attrs, t0, title=title)


def _cmd_heap(args, t0):
    import shutil
    import tempfile

    _check_common(args)
    scratch = tempfile.mkdtemp(prefix="cgpost-heap-")
    # the random bed (no floor under it): on the authors' bed, with its floor, the heap was not at rest after
    # 2e6 steps (kinetic energy 8.9e-7 per particle; a sphere rolling in the pores on the flat floor, we think)
    variables = {"t_avg": 20.0, "t_end": 20.0, "theta": 0.0, "n_flow": args.n_flow, "seed": args.seed,
                 "restart": "none", "dump": "no", "out": os.path.join(scratch, "heap"), "bed": "random"}
    run = LammpsRun("chute.in", variables, comm=args._comm)
    try:
        run.run_deck()
        rule, note = _boundary_rule(args, run)
        relax_steps = run.relax(args.ke_stop, boundary=rule)
        result, attrs, box, _ = _in_situ(args, run, n_steps=0, every=1, boundary_rule=rule, boundary_note=note, top=12.0,
                                         extra=dict(ke_stop=args.ke_stop, relax_steps=relax_steps, n_flow=args.n_flow))
        run.close(complete=True)
    finally:
        run.close()
        shutil.rmtree(scratch, ignore_errors=True)
    return _finish(args, result, attrs, t0, title=f"3D heap at rest, theta = 0, w = {args._engine['width']:g}")


def _cmd_packing2d(args, t0):
    variables = {"dump": "no", "ke_stop": args.ke_stop}
    if not args.grid:
        args.grid = ["x=-0.8:4.84:226", "y=-0.7:2.45:127"]
    _check_common(args)
    run = LammpsRun("packing2d.in", variables, comm=args._comm)
    try:
        run.run_deck()
        ke = run.kinetic_energy_per_flow_particle(lambda r, ids, types: types == 2)
        result, attrs, box, _ = _in_situ(args, run, n_steps=0, every=1, extra=dict(
            relaxed_ke_per_particle=ke, ke_stop=args.ke_stop))
        # the figure's discs: one process has them all (under MPI no rank gathers the others')
        snap = run.snapshot(boundary=lambda r, ids, types: types == 2, with_contacts=False) if run.comm is None else None
        run.close(complete=True)
    finally:
        run.close()
    return _finish(args, result, attrs, t0, particles=None if snap is None else (snap.positions, snap.radii,
                                                                                 snap.boundary),
                   title=f"2D packing, w = {args._engine['width']:g} (paper Fig. 1)")


if __name__ == "__main__":
    raise SystemExit(main())
