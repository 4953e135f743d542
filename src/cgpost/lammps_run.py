"""Coarse-graining a LAMMPS run in situ, through the LAMMPS Python interface.

Any deck: :class:`LammpsRun` executes it as LAMMPS would, then finds what
cgpost needs in the running simulation — the dimension and box, the wall
fixes (``wall/gran``, ``wall/gran/region``), the frozen groups (``fix
freeze``), the gravity of ``fix gravity`` — and adds the two computes that
list the contacts (``compute property/local patom1 patom2`` and ``compute
pair/local fx fy fz p1 p2 p3``, both ``cutoff radius``).  Every K steps the
atoms (``extract_atom``) and the contacts are taken straight from LAMMPS and
added to a time average: no dump files.

**Forces as applied.**  ``compute pair/local`` evaluates every pair again
when it is invoked.  Invoked after a ``run`` it uses end-of-step velocities,
so with velocity-dependent damping it is *not* the force the pair style
applied in that step (0.45 % of the contact force in the flowing chute,
docs/LAMMPS-NOTES.md).  cgpost therefore reads the contacts inside the step:
a ``fix external pf/callback K 1`` (present in the PyPI build, which has no
PYTHON package) calls back in ``post_force`` of every sample step, after the
pair style, the wall fixes and ``fix gravity`` have acted, and the contact
list is taken there — with the positions and the state the pair style just
used.  The atoms are taken when ``run K`` returns: the same positions, the
end-of-step velocities, and ``f`` as it was applied.  The per-atom balance
f = Σ contact forces + m g then holds to round-off; it is checked on the
samples, and a force cgpost cannot see (a drag, a wall fix without
``contacts``) is reported instead of silently breaking the balance laws.

Facts used (docs/LAMMPS-NOTES.md and ../shared/LAMMPS-NOTES.md, checked on
this machine): the PyPI build needs MPICH's ``libmpi.so.12`` from
``<prefix>/lib`` loaded before LAMMPS starts; ``pair/local`` ``fx fy fz`` is
the normal force on patom1 from patom2 and ``p1 p2 p3`` the tangential one,
for ``pair granular`` and the ``gran/*`` styles; a boundary atom can be
patom1; wall fixes with ``contacts`` keep 8 per-atom values (flag, force on
the particle, contact point, radius).
"""
from __future__ import annotations

import contextlib
import ctypes
import math
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import mpi
from .average import TimeAverage
from .box import Box
from .snapshot import WALL, Contacts, Snapshot, _finite


def _shipped_decks() -> Path:
    """The decks folder shipped as package data (``cgpost/lammps_inputs``).

    Found through importlib.resources, so a wheel or a non-editable install
    finds it as well as a source checkout (where the top-level
    ``lammps_inputs`` is a link to it).  LAMMPS reads files by name, so the
    folder must be a real directory: it is, for every installed form pip makes."""
    from importlib.resources import files

    return Path(str(files("cgpost") / "lammps_inputs"))


#: where the decks live
DECKS = Path(os.environ.get("CGPOST_DECKS") or _shipped_decks())
#: the shipped steady-state restart of the paper's chute (its time: shipped_restart_time())
SHIPPED_RESTART = DECKS / "restarts" / "chute_t2000.restart"


def shipped_restart_time() -> float:
    """The time of the shipped chute restart, as its provenance file
    (``chute_t2000.json``, key ``t``) records it: the paper's t = 2000 when the
    full run reached it, else the time the run reached (the file's name stays)."""
    import json

    return float(json.loads(SHIPPED_RESTART.with_suffix(".json").read_text())["t"])

#: styles of the LAMMPS wall fixes whose per-atom ``contacts`` array cgpost reads
WALL_STYLES = ("wall/gran", "wall/gran/region")
#: the names cgpost gives what it adds to the simulation
_IDS, _PAIRS, _EXT = "cgpost_ids", "cgpost_pairs", "cgpost_ext"


class LammpsError(RuntimeError):
    """LAMMPS stopped with an error, or the simulation lacks what cgpost needs.
    ``str()`` is one line.  ``local``: under MPI, raised on this rank only
    (LAMMPS's one-rank errors, which it would end with MPI_Abort); the
    others are not told and wait.  ``collective``: raised on every rank
    alike (LAMMPS's errors on all ranks)."""

    local = False
    collective = False


def _from_lammps(text, err) -> LammpsError:
    out = LammpsError(text)
    out.local = type(err).__name__ == "MPIAbortException"
    out.collective = not out.local
    return out


def load_lammps(args=(), comm=None):
    """A ``lammps.lammps`` instance, with MPICH's library loaded first; over the
    ranks of ``comm`` (an mpi4py communicator) if given."""
    mpi.preload_mpich()
    from lammps import lammps

    if comm is not None:
        return lammps(comm=comm, cmdargs=["-screen", "none", "-nocite", *args])
    return lammps(cmdargs=["-screen", "none", "-nocite", *args])


#: seconds a rank that does not speak waits, on a signal, before it exits (rank 0 says the line first)
QUIET_RANK_WAIT = 1.0


class StopOnSignal:
    """Make SIGINT and SIGTERM stop a process that is inside LAMMPS.

    Python runs its signal handlers only between bytecodes, so a signal that
    arrives while LAMMPS computes (a deck's hour-long build) would wait until
    LAMMPS returns.  The handlers' C-level part also writes the signal number
    to a wake-up fd (``signal.set_wakeup_fd``); a thread watching it, when the
    main thread is inside LAMMPS (``inside`` is set), calls ``cleanup``
    (remove what the run wrote), prints ``PROG: error: interrupted by SIG…;
    no output written`` and ends the process with 128 + the signal number.
    Outside LAMMPS the Python handlers (:mod:`cgpost.interrupt`) act as usual.
    ``grace`` (seconds, under MPI): outside LAMMPS too, if the process is
    still there that long after the signal — its main thread waits in an MPI
    call for a rank that is gone, where no Python handler runs.  ``quiet``:
    print nothing (an MPI rank other than 0).
    Use from the main thread, with Python-level handlers installed."""

    def __init__(self, prog, cleanup=None, quiet=False, grace=None):
        import signal
        import threading

        self.prog, self.cleanup, self.quiet, self.grace = prog, cleanup, quiet, grace
        self.inside = threading.Event()
        self._timers = []  # the grace's, cancelled by restore (the Python handlers act again by then)
        r, w = os.pipe()
        os.set_blocking(w, False)
        self._old_fd = signal.set_wakeup_fd(w, warn_on_full_buffer=False)
        self._fds = (r, w)
        threading.Thread(target=self._watch, daemon=True).start()

    def _watch(self):
        import signal

        while True:
            try:
                data = os.read(self._fds[0], 16)
            except OSError:
                return
            if not data:
                return
            signum = data[0]
            if signum not in (signal.SIGINT, signal.SIGTERM):
                continue
            if self.inside.is_set():
                self._stop(signum)
            elif self.grace is not None:
                import threading

                timer = threading.Timer(self.grace, self._stop, (signum,))
                self._timers.append(timer)
                timer.start()

    def _stop(self, signum):
        import signal

        from . import interrupt

        if not interrupt.claim_end("watcher"):
            return  # the Python handlers are ending the run: their clean-up and their line
        if self.cleanup is not None:
            with contextlib.suppress(Exception):
                self.cleanup()
        name = signal.Signals(signum).name
        if not self.quiet:  # (one MPI rank speaks for all)
            os.write(2, f"{self.prog}: error: interrupted by {name}; no output written\n".encode())
        else:
            # the rank that speaks may not have got the signal (sent to this rank alone: seen, no line at
            # all): pass it on to the job's ranks on this node (one that had it ignores it), then wait;
            # hydra ends every rank when one exits with an error, so a silent rank that left at once
            # could end rank 0 before its line (seen: 130, no line) — rank 0 may need its grace too
            mpi.signal_siblings(signum)
            time.sleep(QUIET_RANK_WAIT + (self.grace or 0.0))
        os._exit(128 + signum)

    def restore(self):
        import signal

        for timer in self._timers:  # a signal the Python handlers took: theirs is the line (not twice)
            timer.cancel()
        signal.set_wakeup_fd(self._old_fd)
        for fd in self._fds:
            with contextlib.suppress(OSError):
                os.close(fd)


#: the active StopOnSignal of this process, if any, and the runs it cleans up (set by the command line)
STOP = None
RUNS = []


@contextlib.contextmanager
def _inside_lammps():
    if STOP is not None:
        STOP.inside.set()
    try:
        yield
    finally:
        if STOP is not None:
            STOP.inside.clear()


def _one_line(err) -> str:
    """LAMMPS's error text, first line, without its source location."""
    raw = getattr(err, "message", None) or str(err)  # lammps's MPIAbortException keeps its text in .message
    text = str(raw).strip().splitlines()[0] if str(raw).strip() else type(err).__name__
    return re.sub(r"\s*\(src/[^)]*\)", "", text)


#: the ctypes of the numpy dtypes of LAMMPS's per-atom arrays
_CTYPES = {np.float64: ctypes.c_double, np.int32: ctypes.c_int32, np.int64: ctypes.c_int64}


class _Library:
    """LAMMPS's C library calls that cgpost makes every sample, through
    function objects of its own (lammps.py's set their return type on every
    call) returning plain addresses: a per-atom array's view costs ~1 µs
    instead of ~8 through ``lmp.numpy.extract_atom``."""

    def __init__(self, lmp):
        self.handle = lmp.lmp
        lib = lmp.lib

        def fn(name, args, res):
            f = lib[name]  # a new function object, not the one lammps.py keeps
            f.argtypes, f.restype = args, res
            return f

        vp = ctypes.c_void_p
        self._atom = fn("lammps_extract_atom", [vp, ctypes.c_char_p], vp)
        self._global = fn("lammps_extract_global", [vp, ctypes.c_char_p], vp)
        self._setting = fn("lammps_extract_setting", [vp, ctypes.c_char_p], ctypes.c_int)
        d3 = ctypes.c_double * 3
        self._box_args = (d3(), d3(), ctypes.c_double(), ctypes.c_double(), ctypes.c_double(), (ctypes.c_int * 3)(),
                          ctypes.c_int())
        self._box = fn("lammps_extract_box", [vp, d3, d3, ctypes.POINTER(ctypes.c_double),
                                              ctypes.POINTER(ctypes.c_double), ctypes.POINTER(ctypes.c_double),
                                              ctypes.c_int * 3, ctypes.POINTER(ctypes.c_int)], None)
        self._compute = fn("lammps_extract_compute", [vp, ctypes.c_char_p, ctypes.c_int, ctypes.c_int], vp)
        self._fix = fn("lammps_extract_fix", [vp, ctypes.c_char_p, ctypes.c_int, ctypes.c_int, ctypes.c_int,
                                              ctypes.c_int], vp)
        self._lmp = lmp
        self._names = {}
        self._bigint = ctypes.c_int64 if lmp.extract_setting("bigint") == 8 else ctypes.c_int32  # the build's timestep

    def _name(self, name):
        b = self._names.get(name)
        if b is None:
            b = self._names[name] = name.encode()
        return b

    def nlocal(self) -> int:
        return int(self._setting(self.handle, b"nlocal"))

    def timestep(self) -> int:
        return self._bigint.from_address(self._global(self.handle, b"ntimestep")).value

    def box(self):
        """(boxlo, boxhi, xy, yz, xz, periodicity) as lmp.extract_box() gives them."""
        lo, hi, xy, yz, xz, per, change = self._box_args
        self._box(self.handle, lo, hi, ctypes.byref(xy), ctypes.byref(yz), ctypes.byref(xz), per,
                  ctypes.byref(change))
        return lo[:], hi[:], xy.value, yz.value, xz.value, per[:]

    @staticmethod
    def _rows(table, n, columns):
        """(n, columns) float64 view of a LAMMPS ``double **`` array (one block, row pointers)."""
        addr = ctypes.c_void_p.from_address(table).value
        if not addr:
            return None
        return np.frombuffer((ctypes.c_double * (n * columns)).from_address(addr), np.float64).reshape(n, columns)

    def local_array(self, cid, columns):
        """The (rows, columns) array of local compute ``cid`` now (LAMMPS
        evaluates the compute when first asked at a step) as a view of
        LAMMPS's memory, or None (no rows).  An error of LAMMPS's while
        evaluating it is raised as lammps.py raises it."""
        from lammps import LMP_SIZE_ROWS, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY

        name = self._name(cid)
        table = self._compute(self.handle, name, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
        if not table:  # no array, or LAMMPS failed: lammps.py's own call raises its error, if any
            self._lmp.extract_compute(cid, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
            return None
        rows = ctypes.c_int.from_address(self._compute(self.handle, name, LMP_STYLE_LOCAL, LMP_SIZE_ROWS)).value
        return self._rows(table, rows, columns) if rows else None

    def atom_fix_array(self, fid, n, columns):
        """The first ``n`` rows of fix ``fid``'s per-atom array, a view, or None."""
        from lammps import LMP_STYLE_ATOM, LMP_TYPE_ARRAY

        table = self._fix(self.handle, self._name(fid), LMP_STYLE_ATOM, LMP_TYPE_ARRAY, 0, 0)
        return self._rows(table, n, columns) if table and n else None

    def set_callback(self, fix_id, function):
        """Make ``function(ntimestep, nlocal, tag)`` (``tag`` a view of the
        owned atoms' ids) the callback of ``fix external`` ``fix_id``: called
        with the pointers themselves (lammps.py's own wrapper makes three numpy
        arrays a call, ~25 µs)."""
        tag_type = _CTYPES[np.int64 if ctypes.sizeof(self._lmp.c_tagint) == 8 else np.int32]
        np_tag = np.int64 if ctypes.sizeof(self._lmp.c_tagint) == 8 else np.int32

        def raw(_caller, ntimestep, nlocal, tag_ptr, _x, _fext):
            addr = ctypes.cast(tag_ptr, ctypes.c_void_p).value
            tag = (np.frombuffer((tag_type * nlocal).from_address(addr), np_tag) if addr and nlocal
                   else np.zeros(0, np_tag))
            function(ntimestep, nlocal, tag)

        c_function = self._lmp.FIX_EXTERNAL_CALLBACK_FUNC(raw)
        self._lmp.callback[fix_id] = {"function": c_function, "caller": None}  # kept alive as lammps.py keeps its own
        self._lmp.lib.lammps_set_fix_external_callback(self.handle, fix_id.encode(), c_function, None)

    def atom_view(self, name, n, dtype, columns):
        """The first ``n`` (> 0) rows of per-atom array ``name`` (LAMMPS's
        ``dtype``: np.float64, np.int32 or np.int64; ``columns`` 1 for a
        vector) as a view of LAMMPS's memory (valid until LAMMPS next runs),
        or None if the atom style has no such array."""
        addr = self._atom(self.handle, self._name(name))
        if not addr:
            return None
        if columns > 1:  # a 2D array: a table of row pointers to one contiguous block
            addr = ctypes.c_void_p.from_address(addr).value
            if not addr:
                return None
        flat = np.frombuffer((_CTYPES[dtype] * (n * columns)).from_address(addr), dtype)
        return flat.reshape(n, columns) if columns > 1 else flat


@dataclass(frozen=True)
class FixInfo:
    id: str
    style: str
    group: str


class LammpsRun:
    """One LAMMPS instance running a deck, with cgpost reading it in situ.

    Parameters
    ----------
    deck : str or Path
        The input script.  A bare name of a shipped deck (``chute.in``,
        ``packing2d.in``) is found in :data:`DECKS`.
    variables : dict, optional
        ``-var NAME VALUE`` pairs, as on LAMMPS's command line.
    workdir : str or Path, optional
        Folder LAMMPS runs in (relative file names in the deck are resolved
        there, as by ``lmp -in``).  Default: the current folder for a user's
        deck, the decks folder for a shipped one.
    comm : mpi4py communicator, optional
        Run LAMMPS over its ranks (``mpirun -np N``): every rank then gives
        the atoms it owns and the contacts it lists, with the ghost atoms
        those contacts reach (:meth:`snapshot`), and collective questions
        (gravity, fixes, kinetic energy) get one answer on every rank.  The
        methods are then collective: every rank calls them in the same order.
    """

    def __init__(self, deck, variables=None, workdir=None, comm=None):
        deck = Path(deck)
        shipped = not deck.is_file() and deck.parent == Path(".") and (DECKS / deck).is_file()
        if shipped:
            deck = DECKS / deck
        if not deck.is_file():
            raise FileNotFoundError(f"{deck}: no such deck")
        self.deck = deck.resolve()
        self.workdir = Path(workdir) if workdir is not None else (DECKS if shipped else Path.cwd())
        self.comm = comm if comm is not None and comm.Get_size() > 1 else None
        self.rank = 0 if self.comm is None else self.comm.Get_rank()
        self.ranks = 1 if self.comm is None else self.comm.Get_size()
        # LAMMPS writes its log and info output on rank 0 only: the scratch folder is rank 0's
        self._scratch = mpi.on_root(self.comm, lambda: tempfile.mkdtemp(prefix="cgpost-lammps-"))
        # the log echoes every command after variable substitution: that is where the
        # deck's fix gravity is read from (LAMMPS offers no query for a fix's arguments)
        self.log = os.path.join(self._scratch, "log.lammps")
        args = ["-log", self.log, "-echo", "log"]
        for k, v in (variables or {}).items():
            args += ["-var", str(k), str(v)]
        self.lmp = load_lammps(args, comm)
        RUNS.append(self)
        self._hooked = False
        self._invoked = None  # the timestep at which cgpost's computes last evaluated the pairs
        self.dump_files = None
        self.walls = []
        self._applied = None  # contacts read inside the last sample step: (timestep, Contacts)
        self._callback_error = None
        self.deck_ran = False
        self._group_bits = {}  # group name -> its bit in LAMMPS's per-atom mask (see group_mask)
        self._atom_kinds = {}  # per-atom array name -> (LAMMPS data type, columns): fixed by the atom style
        self._box = None  # (LAMMPS's box values, the Box made of them): a Box is made when they change
        self._wall_columns = {}  # wall fix id -> the columns of its per-atom array
        self._lib = _Library(self.lmp)

    # --- running -------------------------------------------------------------------------
    @contextlib.contextmanager
    def _in_workdir(self):
        old = os.getcwd()
        os.chdir(self.workdir)
        try:
            with _inside_lammps():
                yield
        except Exception as err:  # LAMMPS raises plain Exception with its ERROR text
            if isinstance(err, (LammpsError, KeyboardInterrupt, mpi.RemoteError)):
                raise
            raise _from_lammps(f"LAMMPS: {_one_line(err)}", err) from None
        finally:
            os.chdir(old)

    def run_deck(self):
        """Execute the whole deck."""
        self._group_bits.clear()
        with self._in_workdir():
            try:
                self.lmp.file(str(self.deck))
            except Exception as err:
                raise _from_lammps(f"{self.deck}: LAMMPS stopped: {_one_line(err)}", err) from None
        self.deck_ran = True
        return self

    def command(self, text):
        if not text.startswith("run "):
            self._group_bits.clear()  # a command may define, delete or redefine groups: found again
        with self._in_workdir():
            self.lmp.command(text)

    # --- what the simulation is ----------------------------------------------------------
    @property
    def timestep(self) -> int:
        return self._lib.timestep()

    @property
    def dt(self) -> float:
        return float(self.lmp.extract_global("dt"))

    @property
    def dimension(self) -> int:
        return int(self.lmp.extract_setting("dimension"))

    def units_style(self) -> str:
        """The deck's ``units`` style (lj, si, cgs, micro, nano, real, metal, electron)."""
        style = self.lmp.extract_global("units")
        return style.decode() if isinstance(style, bytes) else str(style)

    @property
    def natoms(self) -> int:
        return int(self.lmp.get_natoms())

    def box(self) -> Box:
        """The box now; the same Box object as last time while LAMMPS's values
        (bounds, tilts, periodicity) are the same."""
        lo, hi, xy, yz, xz, periodic = raw = self._lib.box()
        if self._box is not None and self._box[0] == raw:
            return self._box[1]
        if any(abs(t) > 0 for t in (xy, yz, xz)):
            raise LammpsError("the box is triclinic; cgpost resolves orthogonal boxes only")
        box = Box(lo, hi, [bool(p) for p in periodic], dimension=self.dimension)
        self._box = (raw, box)
        return box

    def fixes(self) -> list:
        """The fixes defined now, in definition order (from LAMMPS's ``info fixes``,
        which rank 0 writes)."""
        path = os.path.join(self._scratch, "info.txt")
        self.lmp.command(f"info fixes out overwrite {path}")

        def read():
            out = []
            for line in open(path):
                m = re.match(r"Fix\[\s*\d+\]:\s+(\S+),\s+style = (\S+),\s+group = (\S+)", line)
                if m:
                    out.append(FixInfo(*m.groups()))
            return out

        return mpi.on_root(self.comm, read)

    def wall_fixes(self) -> list:
        """The wall fixes whose contacts cgpost reads.  A wall fix without the
        ``contacts`` keyword exerts forces cgpost cannot see: an error."""
        walls = [f for f in self.fixes() if f.style in WALL_STYLES]
        for f in walls:
            # a rank that owns no atom may have no array: some rank must
            if not mpi.any_rank(self.comm, self._wall_array(f.id) is not None):
                raise LammpsError(f"fix {f.id} ({f.style}) has no 'contacts' keyword, so its wall forces cannot be "
                                  f"read: add 'contacts' at the end of its fix command")
        return walls

    def frozen_groups(self) -> list:
        return sorted({f.group for f in self.fixes() if f.style == "freeze"})

    def gravity(self):
        """(g, source): the acceleration of the deck's ``fix gravity`` (magnitude
        times unit direction, in the deck's force/mass units), read from the
        commands LAMMPS echoed to its log; g is None if there is none.

        Styles ``vector``, ``chute`` and ``spherical``, as FixGravity computes
        them (2D: the x–y plane).  Several gravity fixes add up, as in LAMMPS.
        Refused (one line: give the gravity) where the log cannot be trusted or
        b = ρg would be wrong: a magnitude or direction that is a variable, a
        deck that switches LAMMPS's log or echo, a gravity fix whose group
        leaves out atoms that are not frozen (then not every flow particle
        feels the same g)."""
        fixes = self.fixes()
        live = {f.id: f.group for f in fixes if f.style == "gravity"}
        if not live:
            return None, "no fix gravity in the deck"
        self.lmp.flush_buffers()  # the log is buffered: an unflushed last line would be read cut short
        found = mpi.on_root(self.comm, self._gravity_commands)  # rank 0 writes the log
        frozen = None
        total = np.zeros(3)
        for fid, group in sorted(live.items()):
            args = found.get(fid)
            g = _gravity_vector(args, self.dimension) if args else None
            if g is None:
                raise LammpsError(f"cannot read the acceleration of fix {fid} gravity "
                                  f"({' '.join(args) if args else 'its command is not in the log'}): give the gravity")
            if group != "all":
                if frozen is None:
                    frozen = np.zeros(self.lmp.extract_global("nlocal"), bool)
                    for fg in {f.group for f in fixes if f.style == "freeze"}:
                        frozen |= self.group_mask(fg)
                if not mpi.all_ranks(self.comm, np.all(self.group_mask(group) | frozen)):
                    raise LammpsError(f"fix {fid} gravity acts on group {group} only, which leaves out atoms that are "
                                      f"not frozen: not every flow particle feels the same gravity; give the "
                                      f"gravity (and the boundary)")
            total += g
        return total, f"fix {', '.join(sorted(live))} gravity"

    def _gravity_commands(self):
        """{fix id: arguments after 'gravity'} of the fix gravity commands in the log."""
        found = {}
        for line in open(self.log, errors="replace"):
            words = line.split("#", 1)[0].split()
            if words and words[0] in ("log", "echo"):
                # later commands go to another log, or are not echoed: what the log says of
                # fix gravity may be out of date
                raise LammpsError(f"the deck runs '{' '.join(words)}', so cgpost cannot read its fix gravity from "
                                  f"LAMMPS's log: give the gravity")
            if len(words) >= 5 and words[0] == "fix" and words[3] == "gravity":
                found[words[1]] = words[4:]
            elif len(words) >= 2 and words[0] == "unfix":
                found.pop(words[1], None)
        return found

    @property
    def nlocal(self) -> int:
        return self._lib.nlocal()

    def group_mask(self, name, n=None):
        """(n,) bool: atoms in LAMMPS group ``name``, for the first ``n`` of the
        owned then ghost atoms (default: the owned ones).

        The group's bit in LAMMPS's per-atom ``mask``, which is what ``gmask()``
        reads and which LAMMPS sends with every ghost atom: one array read a
        sample, right also for a dynamic group and after atoms are re-sorted,
        lost or added.  The bit (the group's index, :meth:`_group_bit`) is found
        once and kept until a command other than a run (collective under MPI)."""
        bit = self._group_bits.get(name)
        if bit is None:
            bit = self._group_bits[name] = self._group_bit(name)
        n = self.nlocal if n is None else n
        if n == 0:
            return np.zeros(0, bool)
        return (self._atom_view("mask", n) & (np.int64(1) << bit)) != 0  # one pass over the view

    def _group_bit(self, name):
        """The bit of group ``name`` in LAMMPS's per-atom mask: its index among
        LAMMPS's group slots (``available_ids``, deleted groups' slots None),
        checked once against ``gmask()`` on the owned atoms of every rank."""
        from lammps import LMP_VAR_ATOM

        slots = list(self.lmp.available_ids("group"))
        groups = [g for g in slots if g]
        if name not in groups:
            raise LammpsError(f"no group {name!r} in the deck (groups: {', '.join(groups)})")
        bit = slots.index(name)
        self.lmp.command(f"variable cgpost_gmask atom gmask({name})")
        nl = self.nlocal
        vals = self.lmp.numpy.extract_variable("cgpost_gmask", "all", LMP_VAR_ATOM)
        local = np.asarray(vals[:nl] if nl else np.zeros(0)) != 0
        mask = self._atom_array("mask", nl).astype(np.int64)
        if not mpi.all_ranks(self.comm, bool(np.array_equal((mask >> bit) & 1 == 1, local))):
            raise LammpsError(f"cannot tell the atoms of group {name!r}: its bit ({bit}) in LAMMPS's atom masks "
                              f"disagrees with gmask({name})")
        return bit

    def _atom_array(self, name, n):
        """The first ``n`` entries (owned, then ghost atoms) of a per-atom array, a copy."""
        if n == 0:
            shape = {"x": (0, 3), "v": (0, 3), "f": (0, 3)}.get(name, (0,))
            return np.zeros(shape)
        return np.array(self._atom_view(name, n))

    def _owned_copy(self, name, n, dtype):
        """The first ``n`` entries of a per-atom array as a copy of ``dtype``, or
        None if the atom style has no such array."""
        if n == 0:
            kind = self._atom_kind(name)
            if self.lmp.extract_atom(name, kind[0]) is None:
                return None
            return np.zeros((0, kind[1]) if kind[1] > 1 else 0, dtype)
        view = self._atom_view(name, n)
        return None if view is None else np.array(view, dtype)

    def _atom_kind(self, name):
        """(LAMMPS data type, columns, numpy dtype) of a per-atom array: fixed by the atom style, asked once."""
        kind = self._atom_kinds.get(name)
        if kind is None:
            from lammps import (
                LAMMPS_DOUBLE,
                LAMMPS_DOUBLE_2D,
                LAMMPS_INT,
                LAMMPS_INT64,
                LAMMPS_INT64_2D,
                LAMMPS_INT_2D,
                LMP_SIZE_COLS,
            )

            dtype = self.lmp.extract_atom_datatype(name)
            two_d = dtype in (LAMMPS_DOUBLE_2D, LAMMPS_INT_2D, LAMMPS_INT64_2D)
            np_type = {LAMMPS_DOUBLE: np.float64, LAMMPS_DOUBLE_2D: np.float64, LAMMPS_INT: np.int32,
                       LAMMPS_INT_2D: np.int32, LAMMPS_INT64: np.int64, LAMMPS_INT64_2D: np.int64}.get(dtype)
            kind = self._atom_kinds[name] = (dtype, self.lmp.extract_atom_size(name, LMP_SIZE_COLS) if two_d else 1,
                                             np_type)
        return kind

    def _atom_view(self, name, n):
        """The first ``n`` (> 0) entries of a per-atom array as a view of
        LAMMPS's memory (valid until LAMMPS next runs), or None if the atom
        style has no such array."""
        kind = self._atom_kind(name)
        if kind[2] is None:  # not an array of numbers (LAMMPS_AUTODETECT's -1 for an unknown name)
            return None
        return self._lib.atom_view(name, n, kind[2], kind[1])

    # --- reading the state ---------------------------------------------------------------
    def _wall_array(self, fid):
        from lammps import LMP_STYLE_ATOM, LMP_TYPE_ARRAY

        try:
            return self.lmp.numpy.extract_fix(fid, LMP_STYLE_ATOM, LMP_TYPE_ARRAY)
        except Exception:  # noqa: BLE001 - no per-atom array: the fix was defined without contacts
            return None

    def attach(self, every, applied=True):
        """Find the wall fixes, add the contact computes, and (``applied``) the
        ``fix external`` whose callback reads the contacts inside every step
        that is a multiple of ``every``."""
        self.walls = self.wall_fixes()
        self._wall_columns.clear()
        self.applied = applied
        self._every = None
        self._hook(every)
        self._hooked = True

    def _hook(self, every):
        """(Re)define the computes and the callback fix for sampling every ``every`` steps.

        The computes are made anew: a compute invoked before at this same
        timestep (by a dump, or an earlier sample) would hand back its cached
        pairs instead of evaluating the state of the coming step."""
        if not self.lmp.has_id("compute", _IDS) or self._invoked == self.timestep:
            for cid in (_IDS, _PAIRS):
                if self.lmp.has_id("compute", cid):
                    self.lmp.command(f"uncompute {cid}")
            self.lmp.command(f"compute {_IDS} all property/local patom1 patom2 cutoff radius")
            self.lmp.command(f"compute {_PAIRS} all pair/local fx fy fz p1 p2 p3 cutoff radius")
            self._invoked = None
        if self.applied and self._every != every:
            if self.lmp.has_id("fix", _EXT):
                self.lmp.command(f"unfix {_EXT}")
            self.lmp.command(f"fix {_EXT} all external pf/callback {int(every)} 1")
            self._lib.set_callback(_EXT, self._callback)
            self._every = every
        self._applied = None

    def write_dumps(self, prefix):
        """Also write every sample as dump files (:mod:`cgpost.dump_write`):
        the arrays coarse-grained, forces as applied included.  Call after
        ``attach``; the files get their names when :meth:`close` is called
        after a complete run, and are removed otherwise."""
        from .dump_write import DumpFiles

        self.dump_files = DumpFiles(prefix, [f.id for f in self.walls])
        return list(self.dump_files.paths.values())

    def _callback(self, ntimestep, nlocal, tag):
        # inside post_force: the pair style, walls and gravity have acted; nothing raised here
        # reaches Python's caller (ctypes prints and drops it), so errors are kept for later
        try:
            self._applied = (int(ntimestep), self._read_contacts(tag[:nlocal].astype(np.int64)))
            self._invoked = int(ntimestep)
        except BaseException as err:  # noqa: BLE001
            self._callback_error = err

    def _read_contacts(self, ids):
        """(particle contacts, {wall fix id: wall contacts}, all of them joined)
        as LAMMPS has them now, not checked (the snapshot does: :func:`_checked`).

        Copies (LAMMPS's arrays are reused or freed by the next step), made
        once, into the rows of the joined arrays: the particles' contacts
        first, then each wall fix's, whose parts are views of those rows."""
        pid, pf = self._local_rows(_IDS, 2), self._local_rows(_PAIRS, 6)
        mp = len(pid) if pid is not None and pf is not None else 0
        arrays, touching = {}, {}
        for f in self.walls:
            arr = self._wall_rows(f.id, ids.size)
            if arr is not None and len(arr):
                arrays[f.id] = arr
                touching[f.id] = np.flatnonzero(arr[:, 0] != 0)  # flag 0: no contact
        m = mp + sum(t.size for t in touching.values())
        id1, id2, force = np.empty(m, np.int64), np.empty(m, np.int64), np.empty((m, 3))
        # a point column where some wall fix has its array (rows of NaN for the particles' contacts: not given)
        point = np.empty((m, 3)) if arrays else None
        if mp:
            id1[:mp] = pid[:, 0]  # LAMMPS's ids as doubles, cast as astype(np.int64) would
            id2[:mp] = pid[:, 1]
            np.add(pf[:, 0:3], pf[:, 3:6], out=force[:mp])  # normal + tangential
            if point is not None:
                point[:mp] = np.nan
        whole = Contacts.unchecked(id1, id2, force, point=point)
        walls, at = {}, mp
        for f in self.walls:
            rows = touching.get(f.id)
            if rows is None:
                walls[f.id] = Contacts.empty()
                continue
            part = slice(at, at + rows.size)
            np.take(ids, rows, out=id1[part])
            id2[part] = WALL
            values = arrays[f.id][rows]
            force[part] = values[:, 1:4]
            point[part] = values[:, 4:7]
            walls[f.id] = Contacts.unchecked(id1[part], id2[part], force[part], point=point[part])
            at += rows.size
        pairs = Contacts.unchecked(id1[:mp], id2[:mp], force[:mp])  # (no points: the rows of NaN)
        return pairs, walls, whole

    def _local_rows(self, cid, columns):
        """The (rows, columns) array of local compute ``cid`` at this step (LAMMPS
        evaluates it when first asked at a step), a view of LAMMPS's memory, or
        None.  Its columns are the values cgpost defined it with (_hook)."""
        return self._lib.local_array(cid, columns)

    def _wall_rows(self, fid, n):
        """The first ``n`` rows of wall fix ``fid``'s per-atom array (its columns
        asked once), a view of LAMMPS's memory, or None."""
        from lammps import LMP_SIZE_COLS, LMP_STYLE_ATOM

        if fid not in self._wall_columns:
            self._wall_columns[fid] = self.lmp.extract_fix(fid, LMP_STYLE_ATOM, LMP_SIZE_COLS, 0, 0)
        return self._lib.atom_fix_array(fid, n, self._wall_columns[fid])

    def snapshot(self, boundary=None, with_contacts=True) -> Snapshot:
        """The current state as a :class:`Snapshot` (float64 copies).

        ``boundary``: callable(run, ids, types) -> bool mask, or None.

        Under MPI: the atoms this rank owns, the contacts it lists, and, for
        each contact whose partner another rank owns, one copy of that ghost
        atom (``owned`` False: position, radius, type and boundary flag as
        LAMMPS sent them, for the contact's branch vector and contact point;
        the minimum image makes any periodic copy right)."""
        if self.comm is not None:
            return self._rank_snapshot(boundary, with_contacts)
        nl = self.nlocal

        def own(name, dtype=np.float64):
            # the one copy of a sample's array, into fresh memory: malloc hands back the rows of the
            # samples just summed, still in cache (cutting them from one long buffer instead, so that
            # a stack's samples lie end to end, made the callback and the sums slower)
            return self._owned_copy(name, nl, dtype)

        ids, types = own("id", np.int64), own("type", np.int64)
        _check_ids(ids)
        masses = own("rmass")
        if masses is None:
            masses = np.asarray(self.lmp.numpy.extract_atom("mass"), np.float64)[types]
        mask = None
        if boundary is not None:
            mask = np.asarray(boundary(self, ids, types), bool).reshape(-1)
            if mask.size != nl:
                raise ValueError(f"boundary mask must have {nl} entries, not {mask.size}")
        whole = None
        if with_contacts:
            pairs, walls, whole = self.contacts_now(ids)
            _checked(whole, len(pairs))
        velocities = own("v")
        snap = Snapshot.trusted(  # LAMMPS keeps its atom IDs unique; the values are checked finite
            self.box(), ids, own("x"), masses, np.zeros((nl, 3)) if velocities is None else velocities,
            radii=own("radius"), types=types, forces=own("f"), boundary=mask, contacts=whole, timestep=self.timestep)
        if with_contacts and self.dump_files is not None:
            self.dump_files.write(snap, pairs, walls)
        return snap

    def _rank_snapshot(self, boundary, with_contacts):
        nl = self.nlocal
        ids = self._atom_array("id", nl).astype(np.int64)
        _check_ids(ids)
        pairs, _, whole = self.contacts_now(ids) if with_contacts else (Contacts.empty(), {}, None)
        rows = np.arange(nl)
        if len(pairs):
            nall = nl + int(self.lmp.extract_global("nghost"))
            tags = self._atom_array("id", nall).astype(np.int64)
            ends = np.concatenate([pairs.id1, pairs.id2])
            foreign = np.setdiff1d(ends[ends != 0], ids)  # partners owned by another rank
            if foreign.size:
                ghost_ids, first = np.unique(tags[nl:], return_index=True)
                at = np.searchsorted(ghost_ids, foreign)
                ok = (at < ghost_ids.size) & (ghost_ids[np.minimum(at, ghost_ids.size - 1)] == foreign)
                if not np.all(ok):
                    raise LammpsError(f"step {self.timestep}: a contact names atom {int(foreign[~ok][0])}, which is "
                                      f"neither owned nor a ghost on rank {self.rank}")
                rows = np.concatenate([rows, nl + first[at]])
        n = int(rows.max()) + 1 if rows.size else 0
        ex = lambda name: self._atom_array(name, n)[rows]  # noqa: E731
        types = ex("type").astype(np.int64)
        if self.lmp.extract_atom("rmass") is not None or n == 0:
            masses = ex("rmass").astype(np.float64) if n else np.zeros(0)
        else:
            masses = np.asarray(self.lmp.numpy.extract_atom("mass"), np.float64)[types]
        has_radius = self.lmp.extract_atom("radius") is not None or n == 0
        owned = rows < nl
        forces = ex("f").astype(np.float64)
        forces[~owned] = 0.0  # a ghost's force is its owner's business
        all_ids = ex("id").astype(np.int64)
        mask = None
        if boundary is not None:
            mask = np.asarray(boundary(self, self._atom_array("id", n).astype(np.int64),
                                       self._atom_array("type", n).astype(np.int64)), bool)[rows]
        snap = Snapshot(
            self.box(), ids=all_ids, types=types, positions=ex("x").astype(np.float64).reshape(-1, 3),
            velocities=ex("v").astype(np.float64).reshape(-1, 3), forces=forces.reshape(-1, 3), masses=masses,
            radii=ex("radius").astype(np.float64) if has_radius and n else (np.zeros(0) if has_radius else None),
            boundary=mask, timestep=self.timestep, owned=owned,
        )
        if with_contacts:
            _checked(whole, len(pairs))
            snap.contacts = whole
        return snap

    def balance_rows(self, snap):
        """(n,) bool: the rows of ``snap`` whose contacts are all in it.  Serial:
        every row.  Under MPI, a contact with an atom of another rank may be
        listed there instead (LAMMPS lists it once): the owned atoms that
        overlap no such ghost atom, for checking the per-atom force balance."""
        if self.comm is None:
            return np.ones(snap.n_particles, bool)
        nl = self.nlocal
        owned = np.zeros(snap.n_particles, bool)
        owned[:nl] = True
        nall = nl + int(self.lmp.extract_global("nghost"))
        if nl == 0 or nall == nl:
            return owned
        tags = self._atom_array("id", nall).astype(np.int64)
        foreign = ~np.isin(tags[nl:], snap.ids[:nl])
        if not foreign.any():
            return owned
        from scipy.spatial import cKDTree

        gx = self._atom_array("x", nall)[nl:][foreign]
        gr = self._atom_array("radius", nall)[nl:][foreign]
        reach = snap.radii[:nl] + gr.max()  # any overlap with a foreign ghost: the contact may be elsewhere
        hits = cKDTree(gx).query_ball_point(snap.positions[:nl], reach, return_length=True)
        owned[:nl] = hits == 0
        return owned

    def contacts_now(self, ids):
        """The contacts of the current step: as applied (read in the step's
        callback) when attached with ``applied``, else re-evaluated now."""
        if not self._hooked:
            raise LammpsError("attach() first")
        if self._callback_error is not None:
            err, self._callback_error = self._callback_error, None
            raise LammpsError(f"reading the contacts inside step failed: {_one_line(err)}")
        if not self.applied:
            self._invoked = self.timestep
            return self._read_contacts(ids)
        if self._applied is None or self._applied[0] != self.timestep:
            got = "none" if self._applied is None else f"step {self._applied[0]}"
            raise LammpsError(f"no contacts were read inside step {self.timestep} (last: {got}); "
                              f"samples must be multiples of the sampling interval")
        return self._applied[1]

    def snapshot_now(self, boundary=None) -> Snapshot:
        """The present state with its contacts: a ``run 0`` (forces recomputed
        from this state, the contacts read inside it), then the snapshot."""
        if not self._hooked:
            self.attach(1)
        self._hook(1)
        self.command("run 0 post no")
        return self.snapshot(boundary=boundary)

    def kinetic_energy_per_flow_particle(self, boundary=None) -> float:
        """Of all flow atoms (summed over the ranks under MPI: one value on every rank)."""
        snap = self.snapshot(boundary=boundary, with_contacts=False)
        flow = ~snap.boundary & (True if snap.owned is None else snap.owned)
        ke, count = mpi.total(self.comm, [0.5 * np.sum(snap.masses[flow, None] * snap.velocities[flow] ** 2),
                                          flow.sum()])
        return float(ke / max(1.0, count))

    # --- sampling --------------------------------------------------------------------------
    def relax(self, ke_stop, chunk=1000, max_steps=2_000_000, boundary=None):
        """Run in chunks until the flow's kinetic energy per particle < ke_stop."""
        steps = 0
        while self.kinetic_energy_per_flow_particle(boundary) >= ke_stop:
            if steps >= max_steps:
                raise LammpsError(f"not relaxed after {steps} steps: kinetic energy per particle "
                                  f"{self.kinetic_energy_per_flow_particle(boundary):.3g} >= {ke_stop:g}")
            self.command(f"run {chunk} post no")
            steps += chunk
        return steps

    def sample_steps(self, n_steps, every):
        """The timesteps that ``sample`` visits: multiples of ``every`` in
        [now, now + n_steps], as LAMMPS's own output every N steps."""
        t0 = self.timestep
        first = -(-t0 // every) * every
        return list(range(first, t0 + n_steps + 1, every))

    def samples(self, n_steps, every, boundary=None):
        """Run ``n_steps`` further steps and yield the state at every multiple
        of ``every`` as a Snapshot, one at a time (the simulation advances as
        the caller asks for the next one: memory is that of one snapshot)."""
        steps = self.sample_steps(n_steps, every)
        if not steps:
            raise LammpsError(f"no timestep that is a multiple of {every} in the {n_steps} steps after "
                              f"step {self.timestep}")
        end = self.timestep + n_steps
        if not self._hooked:
            self.attach(every)
        self._hook(every)
        # one setup run: forces and neighbour lists for the current state (and the callback at
        # this step if it is a sample step); later runs skip setup ("pre no")
        self.command("run 0 post no")
        for t in steps:
            if t > self.timestep:
                self.command(f"run {t - self.timestep} pre no post no")
            yield self.snapshot(boundary=boundary)
        if end > self.timestep:
            self.command(f"run {end - self.timestep} pre no post no")

    def sample(self, average: TimeAverage, n_steps, every, boundary=None, progress=None, check=None):
        """Add the snapshots of :meth:`samples` to ``average``; ``check(snapshot)``
        is called on each (e.g. the force balance)."""
        for snap in self.samples(n_steps, every, boundary):
            if check is not None:
                check(snap)
            average.add(snap)
            if progress is not None:
                progress(1)
        return average

    def discard_partial(self):
        """Remove what an unfinished run leaves (called from a signal watcher)."""
        if self.dump_files is not None:
            self.dump_files.discard()
        if self.rank == 0:  # rank 0's folder: the others only know its name
            shutil.rmtree(self._scratch, ignore_errors=True)

    def close(self, complete=False):
        """End LAMMPS; the dump files are kept (renamed) only if ``complete``."""
        if self.dump_files is not None:
            if complete:
                self.dump_files.close()
            else:
                self.dump_files.discard()
            self.dump_files = None
        with contextlib.suppress(Exception):
            self.lmp.close()
        if self.rank == 0:
            shutil.rmtree(self._scratch, ignore_errors=True)


def _check_ids(ids) -> None:
    """Refuse atoms without IDs.  :meth:`Snapshot.trusted` takes LAMMPS's ids
    unchecked, since LAMMPS keeps them unique and positive — but only when it
    has them: with ``atom_modify id no`` every id is 0, the contacts' patom1
    and patom2 too, and no contact could be matched to its particles (every
    one would look like a wall's).  One pass over the ids (~1 µs a sample)."""
    if ids.size and int(ids.min()) < 1:
        raise LammpsError("the atoms have no atom IDs (atom_modify id no): cgpost needs them to match each "
                          "contact to its two particles")


def _checked(contacts, n_pairs) -> None:
    """Check the contacts of a sample, the particles' (the first ``n_pairs``,
    without points) then the walls' (all with theirs), as
    :class:`~cgpost.snapshot.Contacts` would check them: finite forces, and
    the walls' points finite — each a sum or two (the whole's points, the
    pairs' rows of NaN, would be looked at row by row)."""
    _finite("contact force", contacts.force)
    if contacts.point is not None and len(contacts) > n_pairs:
        walls = contacts.point[n_pairs:]
        if not math.isfinite(walls.sum()):
            _finite("contact point", walls[~np.all(np.isnan(walls), axis=1)])


def _gravity_vector(args, dimension):
    """FixGravity's acceleration from its arguments (magnitude style ...), or None."""
    def num(w):
        try:
            v = float(w)
        except ValueError:
            return None
        return v if math.isfinite(v) else None

    if len(args) < 2:
        return None
    mag = num(args[0])
    style = args[1]
    vals = [num(w) for w in args[2:5]]
    if mag is None:
        return None
    rad = math.pi / 180.0
    if style == "chute" and len(vals) >= 1 and vals[0] is not None:
        phi, theta = 0.0, 180.0 - vals[0]
        style = "spherical"
        vals = [phi, theta]
    if style == "spherical" and len(vals) >= 2 and None not in vals[:2]:
        phi, theta = vals[0] * rad, vals[1] * rad
        if dimension == 3:
            d = (math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi), math.cos(theta))
        else:
            d = (math.sin(theta), math.cos(theta), 0.0)
    elif style == "vector" and len(vals) == 3 and None not in vals:
        x, y, z = vals if dimension == 3 else (vals[0], vals[1], 0.0)
        n = math.sqrt(x * x + y * y + z * z)
        if n == 0:
            return None
        d = (x / n, y / n, z / n)
    else:
        return None
    return np.array(d) * mag


def force_balance(snap: Snapshot, gravity, rows=None) -> tuple:
    """How well LAMMPS's per-atom force of flow particles equals the sum of
    their contact forces plus m g: (largest |residual|, its atom id, largest
    contact force or weight, whichever is larger).  Zero to round-off when
    cgpost sees every force.  ``rows``: (n,) bool, the particles to check
    (default all; under MPI those whose contacts are all in ``snap``)."""
    from .classify import classify_contacts

    cc = classify_contacts(snap)
    n = snap.n_particles
    total = np.zeros((n, 3))
    for k in range(3):
        total[:, k] += np.bincount(cc.ff_i, cc.ff_force[:, k], n) - np.bincount(cc.ff_j, cc.ff_force[:, k], n)
        total[:, k] += np.bincount(cc.fb_i, cc.fb_force[:, k], n)
    g = np.zeros(3) if gravity is None else np.asarray(gravity, np.float64)
    resid = snap.forces - total - snap.masses[:, None] * g
    flow = ~snap.boundary if rows is None else ~snap.boundary & rows
    if not flow.any():
        return 0.0, None, 0.0
    r = np.linalg.norm(resid[flow], axis=1)
    k = int(np.argmax(r))
    weight = float(np.abs(snap.masses[flow, None] * g).max())
    scale = max(np.abs(cc.ff_force).max(initial=0.0), np.abs(cc.fb_force).max(initial=0.0), weight)
    return float(r[k]), int(snap.ids[flow][k]), float(scale)
