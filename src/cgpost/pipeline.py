"""Dump files in, time-averaged fields out: read → select/classify → coarse-grain → average.

Streams the atom and contact dumps in step, frame by frame; memory does not
grow with the number of frames.  Frames are matched by timestep; a timestep
that one file has and the other lacks (within the selected range) is an
error naming it.  ``jobs > 1`` splits the selected frames into contiguous
blocks handled by worker processes whose averages are merged in order.
"""
from __future__ import annotations

import contextlib
import os
import signal
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from .average import STACK_ITEMS, HeldSnapshots, TimeAverage
from .dumps import atoms_snapshot, concat_contacts, contacts_from_frame, lammps_wall_contacts
from .fields import CoarseGrainer
from .interrupt import check as check_interrupt
from .read import DumpError, read_frames
from .weights import SingularStressError


class FrameRef(NamedTuple):
    """Where one frame starts: file, timestep, byte offset of its text and that line (1-based)."""

    path: str
    timestep: int
    offset: int
    line: int


def _segments(files) -> list:
    """One source's files: a path, or a list of paths (segments of one run)."""
    if files is None:
        return []
    if isinstance(files, (str, os.PathLike)):
        return [os.fspath(files)]
    return [os.fspath(f) for f in files]


@dataclass
class DumpSource:
    """Where the data come from and how to read them.

    ``atoms`` and ``contacts`` are each one path or a list of paths: the
    segments of one run (restarts), ordered by timestep whatever their order
    here; a timestep in two segments (a restarted run writes its restart step
    again) is read from the earlier segment (see :func:`scan`)."""

    atoms: str | list
    contacts: str | list | None = None
    #: wall-contact files: LIGGGHTS wall/gran/local dumps (ITEM: ENTRIES, read
    #: by ``wall_layout``) or LAMMPS dump custom files of wall-fix arrays
    #: (ITEM: ATOMS with f_ID[1..8]); one path, or a list with one item per
    #: wall source (each a path or a list of segments)
    wall_contacts: str | list | None = None
    column_map: dict = field(default_factory=dict)
    layout: list | None = None  # LIGGGHTS pair/gran/local column names by position
    wall_layout: list | None = None
    dimension: int = 3
    boundary_types: tuple = ()
    boundary_ids: np.ndarray | None = None
    density: float | None = None

    def wall_paths(self) -> list:
        w = self.wall_contacts
        return [] if w is None else [w] if isinstance(w, (str, os.PathLike)) else list(w)

    def sources(self) -> list:
        """Each source's list of files: atoms, pairs (if any), then each wall source."""
        out = [_segments(self.atoms)]
        if self.contacts is not None:
            out.append(_segments(self.contacts))
        return out + [_segments(w) for w in self.wall_paths()]

    def contact_paths(self) -> list:
        """The contact sources' files (pairs, then walls) in the order their frames are read."""
        return self.sources()[1:]

    def files(self) -> list:
        return [p for segs in self.sources() for p in segs]


@dataclass
class Selection:
    """Which timesteps: FIRST..LAST inclusive (None = open), every K-th selected frame."""

    first: int | None = None
    last: int | None = None
    every: int = 1
    #: the run ends after this timestep for every file (a file that ends inside a frame)
    stop: int | None = None
    #: path -> last timestep seen by :func:`scan`: a file still being written is read no further
    ends: dict = field(default_factory=dict)
    #: per source (:meth:`DumpSource.sources`), the :class:`FrameRef` of its frames in timestep
    #: order, one per timestep: the index :func:`scan` builds once, by which blocks read their frames
    index: list = field(default_factory=list)
    #: gzip files among the inputs (they cannot seek: a block reads them from its first frame on)
    compressed: set = field(default_factory=set)
    #: warnings of the scan (a timestep in two segments, a segment that ends inside a frame)
    notes: list = field(default_factory=list)

    def in_range(self, t):
        return ((self.first is None or t >= self.first) and (self.last is None or t <= self.last)
                and (self.stop is None or t <= self.stop))

    def for_block(self, steps) -> "Selection":
        """This selection with the index cut to the frames of ``steps``: what a worker needs."""
        lo, hi = min(steps), max(steps)
        return replace(self, index=[[r for r in refs if lo <= r.timestep <= hi] for refs in self.index],
                       ends=dict(self.ends), notes=[])


def first_frame(path):
    """The first frame of a dump (parsed); of a list of segments, the earliest one's."""
    paths = _segments(path)
    if len(paths) > 1:
        heads = []
        for p in paths:
            for frame in read_frames(p, keep=lambda t: False, on_truncated=lambda cut: None):
                heads.append((frame.timestep, p))
                break
        if not heads:
            raise DumpError(paths[0], "", "no frame in any of the files")
        paths = [min(heads)[1]]
    for frame in read_frames(paths[0]):
        return frame
    raise DumpError(paths[0], "", "no frame in file")


def timesteps(path, selection: Selection, on_truncated=None):
    """Timesteps of the frames in range, reading headers only."""
    out = []
    for frame in read_frames(path, keep=lambda t: False, on_truncated=on_truncated):
        if selection.in_range(frame.timestep):
            out.append(frame.timestep)
    return out


def _index_file(path):
    """(refs, truncation or None) of one file, reading headers only."""
    cuts = []
    refs = [FrameRef(frame.path, frame.timestep, frame.offset, frame.start_line)
            for frame in read_frames(path, keep=lambda t: False, on_truncated=cuts.append)]
    return refs, (cuts[0] if cuts else None)


def _index_source(paths, selection: Selection):
    """One source's frames over its segments, in timestep order, each timestep once.

    Segments are ordered by their first timestep, then by their last (a
    segment that a restart from its own first step cut short comes before
    the one that goes on).  A frame whose timestep is
    not after the end of the segments before it is left out, with a note: a
    run restarted from a restart file writes the restart's step again (the
    same state), and a run restarted from an earlier restart repeats a stretch
    that was written already; the earlier segment's frames are kept, so that
    the source is the run as first written.  A segment that ends inside a
    frame (the crash that made the restart necessary) is read to its last
    complete frame with a note, and the next segment continues; only the
    last segment's truncation ends the run.  Returns (refs, truncation of the
    last segment or None)."""
    per = []
    for path in paths:
        refs, cut = _index_file(path)
        selection.ends[path] = refs[-1].timestep if refs else None
        if cut is not None and cut.last_timestep is None and len(paths) == 1:
            raise DumpError(cut.path, cut.line, f"{cut.what} (truncated), and the file has no complete frame")
        if not refs:
            if cut is not None:
                raise DumpError(cut.path, cut.line, f"{cut.what} (truncated), and the file has no complete frame")
            if len(paths) > 1:
                selection.notes.append(f"{path}: no frame in the file; it adds nothing to the run")
            continue
        per.append(((refs[0].timestep, refs[-1].timestep), path, refs, cut))
    per.sort(key=lambda item: item[0])  # stable: segments alike in both keep the order given
    out, last_cut = [], None
    for k, (_, path, refs, cut) in enumerate(per):
        if out and refs[0].timestep <= out[-1].timestep:
            end = out[-1]
            dup = [r for r in refs if r.timestep <= end.timestep]
            span = f"timestep {dup[0].timestep}" if len(dup) == 1 else \
                f"{len(dup)} frames, timesteps {dup[0].timestep}..{dup[-1].timestep},"
            selection.notes.append(f"{path}: {span} already in {end.path} (which reaches timestep {end.timestep}; "
                                   f"a restarted run writes its restart step again): the frames of {end.path} "
                                   f"are used")
            refs = refs[len(dup):]
        out.extend(refs)
        if cut is not None:
            if k == len(per) - 1:
                last_cut = cut
            else:
                selection.notes.append(f"{cut.message()}; the run goes on with {per[k + 1][1]}")
    return out, last_cut


def scan(src: DumpSource, selection: Selection):
    """Read the headers of every input file once, before any work, and build
    the index of frames (``selection.index``, byte offsets by timestep).

    A file that ends inside a frame (a crashed or still running simulation)
    is read up to its last complete frame: ``selection.stop`` is set to that
    timestep (the earliest over such files), so the run ends there for every
    file, and later timesteps of the other files are not an error.  Several
    files of one source are segments of one run (:func:`_index_source`; its
    warnings go to ``selection.notes``).  A timestep in the selected range
    that one source has and another lacks is an error naming it.  Returns
    the list of :class:`~cgpost.read.Truncation` that end the run (the caller
    warns)."""
    cuts = []
    selection.index, selection.notes = [], []
    for paths in src.sources():
        refs, cut = _index_source(paths, selection)
        selection.index.append(refs)
        if cut is not None:
            cuts.append(cut)
        for path in paths:
            with open(path, "rb") as f:
                if f.read(2) == b"\x1f\x8b":
                    selection.compressed.add(path)
    if cuts:
        selection.stop = min(c.last_timestep for c in cuts)
    _check_in_step(src, selection)
    return cuts


def _check_in_step(src: DumpSource, selection: Selection):
    """Every timestep in the selected range is in every source, or an error names the first that is not."""
    have = [{r.timestep: r for r in refs} for refs in selection.index]
    every = sorted(t for t in set().union(*have) if selection.in_range(t))
    for t in every:
        if all(t in h for h in have):
            continue
        ref = next(h[t] for h in have if t in h)
        k = next(k for k, h in enumerate(have) if t not in h)
        refs = selection.index[k]
        nxt = next((r for r in refs if r.timestep > t), None)
        lack = nxt.path if nxt is not None else refs[-1].path if refs else src.sources()[k][0]
        after = "it ends" if nxt is None else f"its next frame is timestep {nxt.timestep}"
        raise DumpError(lack, "", f"timestep {t} of {ref.path} is missing here ({after})")


def _read_source(refs, wanted, compressed):
    """The ``wanted`` frames of one source, whose index is ``refs`` (timestep order).

    Each run of wanted frames of a file is read from the first one's offset
    to the last one's timestep; a plain file seeks past unwanted frames, a
    gzip file reads on through them (skipping their numbers), since it can
    only seek by decompressing."""
    runs, gap = [], False
    for r in refs:
        if r.timestep not in wanted:
            gap = gap or r.path not in compressed
            continue
        if runs and runs[-1][0] == r.path and not gap:
            runs[-1][2] = r.timestep
        else:
            runs.append([r.path, r, r.timestep])
        gap = False
    keep = wanted.__contains__
    for path, first, last in runs:
        for frame in read_frames(path, keep=keep, start=(first.offset, first.line), until=last):
            if frame.data is not None:
                yield frame


def _frames_in_step(src: DumpSource, wanted: set, selection: Selection, on_progress=None):
    """Yield (atoms frame, [contact frames]) of every wanted timestep, in step,
    read by the index of :func:`scan` (which checked that every source has them)."""
    wanted = {int(t) for t in wanted}
    if not wanted:
        return
    lo, hi = min(wanted), max(wanted)
    streams = [_read_source([r for r in refs if lo <= r.timestep <= hi], wanted, selection.compressed)
               for refs in selection.index]
    for frames in zip(*streams):
        t = frames[0].timestep
        for frame in frames[1:]:
            if frame.timestep != t:
                raise DumpError(frame.path, frame.start_line, f"timestep {frame.timestep} where the index of the "
                                                              f"scan has {t}: the file changed during the run")
        yield frames[0], list(frames[1:])


def snapshot_from(src: DumpSource, atoms_frame, contact_frames):
    snap = atoms_snapshot(atoms_frame, dimension=src.dimension, boundary_types=src.boundary_types,
                          boundary_ids=src.boundary_ids, density=src.density)
    parts = []
    n_pair_files = 1 if src.contacts is not None else 0
    for k, frame in enumerate(contact_frames):
        path = frame.path
        if not _same_bounds(frame.lo, atoms_frame.lo) or not _same_bounds(frame.hi, atoms_frame.hi) or \
                frame.flags != atoms_frame.flags:
            raise DumpError(path, frame.line - 5, f"timestep {frame.timestep}: the box differs from the one in "
                                                 f"{atoms_frame.path} ({frame.lo.tolist()}..{frame.hi.tolist()} vs "
                                                 f"{atoms_frame.lo.tolist()}..{atoms_frame.hi.tolist()})")
        wall = k >= n_pair_files
        if wall and frame.item == "ATOMS":  # LAMMPS dump custom of wall-fix arrays
            parts.append(lammps_wall_contacts(frame, snap.ids))
            continue
        layout = src.wall_layout if wall else src.layout
        parts.append(contacts_from_frame(frame, column_map=src.column_map, layout=layout, wall=wall))
    if parts:
        snap.contacts = concat_contacts(parts, checked=False)  # each part checked
    return snap


def _same_bounds(a, b):
    """np.allclose(a, b, rtol=1e-12, atol=0) for a box's three bounds, in Python floats (numpy's
    call costs ~50 µs, four of them a frame)."""
    return all(x == y or abs(x - y) <= 1e-12 * abs(y) for x, y in zip(a.tolist(), b.tolist()))


def select_steps(src: DumpSource, selection: Selection):
    """The timesteps that will be averaged (in range, every K-th), from the atoms file
    (after :func:`scan`, which sets where the run ends)."""
    if not selection.index:
        scan(src, selection)
    steps = [r.timestep for r in selection.index[0] if selection.in_range(r.timestep)]
    return steps[:: max(1, selection.every)]


def _prefetch(iterator, depth=2, size=None, budget=0):
    """Run ``iterator`` in a background thread, ``depth`` items ahead, or more
    while the items waiting hold at most ``budget`` by ``size(item)``.

    Parsing (the compiled parser, gzip) releases the GIL, so the next frames are read
    while these are coarse-grained; the bound keeps memory at a few frames, or at
    a stack's worth of small ones (the consumer sums those in stacks: a reader
    two frames ahead would wait while a stack is summed, and the stack for the
    reader).  Exceptions are re-raised in the consumer, after the items before them."""
    import collections
    import threading

    waiting = collections.deque()  # (item, its size)
    cond = threading.Condition()
    state = {"held": 0, "done": False, "error": None, "stop": False}

    def work():
        try:
            for item in iterator:
                n = size(item) if size is not None else 0
                with cond:
                    while not state["stop"] and not (len(waiting) < depth or state["held"] + n <= budget):
                        cond.wait(0.1)
                    if state["stop"]:
                        return
                    waiting.append((item, n))
                    state["held"] += n
                    cond.notify_all()
        except BaseException as err:  # handed to the consumer
            with cond:
                state["error"] = err
                cond.notify_all()
            return
        with cond:
            state["done"] = True
            cond.notify_all()

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    try:
        while True:
            with cond:
                while not waiting and not state["done"] and state["error"] is None:
                    cond.wait()
                if waiting:
                    item, n = waiting.popleft()
                    state["held"] -= n
                    cond.notify_all()
                elif state["error"] is not None:
                    raise state["error"]
                else:
                    return
            yield item
    finally:
        with cond:
            state["stop"] = True
            cond.notify_all()
        # let the thread leave the parser before the caller goes on (or the process ends): a thread
        # still parsing at interpreter exit aborts it ("terminate called without an active
        # exception", exit -6, seen after a one-line error); bounded, so an interruption is prompt
        thread.join(timeout=5.0)


def _rows(frames):
    """Rows of an (atoms frame, [contact frames]) pair that were parsed."""
    atoms, contacts = frames
    return sum(f.data.shape[0] for f in (atoms, *contacts) if f.data is not None)


def _still(first, last):
    """Ids (sorted) and positions of the particles that did not move between two
    snapshots (identical positions; one snapshot cannot tell: none)."""
    if first is last:
        return np.zeros(0, np.int64), np.zeros((0, 3))
    ids, i0, i1 = np.intersect1d(first.ids, last.ids, assume_unique=True, return_indices=True)
    same = np.all(first.positions[i0] == last.positions[i1], axis=1)
    return ids[same], first.positions[i0][same]


def _merge_still(parts):
    """Particles still in every block, at the same place in all."""
    ids, pos = parts[0]
    for other_ids, other_pos in parts[1:]:
        common, i0, i1 = np.intersect1d(ids, other_ids, assume_unique=True, return_indices=True)
        same = np.all(pos[i0] == other_pos[i1], axis=1)
        ids, pos = common[same], pos[i0][same]
    return ids, pos


def run_serial(src: DumpSource, coarse: CoarseGrainer, steps, selection: Selection,
               progress=None, average=None) -> TimeAverage:
    """Average ``coarse`` over the frames with the given timesteps (into
    ``average``, an empty TimeAverage, if given).

    The result carries ``still``: ids and positions of the particles that
    did not move over these frames (for a warning when no boundary is set)."""
    avg = TimeAverage(coarse) if average is None else average
    frames = _prefetch(_frames_in_step(src, set(steps), selection), size=_rows, budget=2 * STACK_ITEMS)
    try:
        first, last = _fill(src, avg, frames, progress)
    finally:
        frames.close()  # now, not when a traceback that holds the generator is gone: stops the reader thread
    avg.still = _still(first, last) if first is not None else None
    return avg


def _fill(src, avg, frames, progress):
    """Add the snapshots of ``frames`` to ``avg``; the first and last added (or None).

    Small snapshots are summed in stacks of up to :data:`~cgpost.average.STACK_ITEMS`
    particles and contacts (:meth:`~cgpost.average.TimeAverage.add_stack`: the
    same sums, to rounding, for the Python of one coarse-graining); a stack that
    cannot be summed as one is added snapshot by snapshot, so that an error
    names its own frame."""
    first = last = None
    held = HeldSnapshots()
    stacking = avg.can_stack()

    def add(atoms, snap):
        try:
            avg.add(snap)
        except SingularStressError as err:
            raise SingularStressError(f"{atoms.path}: timestep {atoms.timestep}: {err}", err.items) from None
        except ValueError as err:
            raise DumpError(atoms.path, "", f"timestep {atoms.timestep}: {err}") from None

    def flush(stack):
        if not (len(stack) > 1 and avg.add_stack([snap for snap, _ in stack])):
            for snap, atoms in stack:
                add(atoms, snap)
        if progress is not None and stack:
            progress(len(stack))

    for atoms, contacts in frames:
        check_interrupt()
        if atoms.data is None:
            continue
        snap = snapshot_from(src, atoms, contacts)
        first = snap if first is None else first
        last = snap
        if not stacking:
            flush([(snap, atoms)])
            continue
        for stack in held.add(snap, STACK_ITEMS, atoms):
            flush(stack)
    check_interrupt()
    flush(held.take())
    return first, last


def _worker(args):
    src, coarse, steps, selection = args
    try:
        avg = run_serial(src, coarse, steps, selection)
    except SingularStressError as err:
        return ("singular", (str(err), err.items))
    except (DumpError, ValueError) as err:
        return ("error", str(err))
    return ("ok", avg)


def map_in_processes(fn, args_list):
    """Yield ``fn(args)`` for each item of ``args_list``, in order, each computed
    in its own forked process that inherits ``fn`` and its data (no pickling of
    the inputs; only the result comes back through the process's own pipe).

    Not a multiprocessing.Pool: a Pool shares queues and their locks among its
    workers, and terminating it after a worker's error could hang on them (seen
    here in the generated-input test).  Here nothing is shared, and leaving
    early (an error, an interruption) kills the other workers at once.  An
    exception in a worker is raised here."""
    import multiprocessing as mp

    from .interrupt import worker_init

    ctx = mp.get_context("fork" if hasattr(os, "fork") else "spawn")
    procs = []
    try:
        for args in args_list:
            recv, send = ctx.Pipe(duplex=False)
            proc = ctx.Process(target=_process_entry, args=(send, fn, args, worker_init), daemon=True)
            # Until worker_init has run, a new worker has the parent's handlers: a SIGTERM then (the
            # parent ending after its own interruption) would raise in the worker and print its
            # traceback.  So the worker starts with both signals blocked and unblocks them itself.
            with _signals_blocked():
                proc.start()
            send.close()
            procs.append((proc, recv))
        for proc, recv in procs:
            try:
                status, value = recv.recv()
            except EOFError:
                raise RuntimeError(f"a worker process ended without a result (exit code {proc.exitcode})") from None
            if status == "raised":
                raise value
            yield value
    finally:
        for proc, recv in procs:
            if proc.is_alive():
                proc.kill()
            proc.join()
            recv.close()


_STOP_SIGNALS = {getattr(signal, n) for n in ("SIGINT", "SIGTERM") if hasattr(signal, n)}


@contextlib.contextmanager
def _signals_blocked():
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def _process_entry(conn, fn, args, init):
    init()
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _STOP_SIGNALS)
    try:
        try:
            conn.send(("ok", fn(args)))
        except Exception as err:  # noqa: BLE001 - raised again in the parent
            try:
                conn.send(("raised", err))
            except Exception:  # noqa: BLE001 - an exception that does not pickle
                conn.send(("raised", RuntimeError(f"{type(err).__name__}: {err}")))
    except OSError:
        # the parent has gone (interrupted, or ended after another worker's error): nobody reads
        # the result, and the parent alone reports
        os._exit(1)
    finally:
        conn.close()


def run(src: DumpSource, coarse: CoarseGrainer, steps, selection: Selection, jobs=1,
        progress=None, average=None, mapper=None) -> TimeAverage:
    """Average over ``steps`` in ``jobs`` contiguous blocks, merged in order.

    Each block gets the index of its own frames only (:meth:`Selection.for_block`)
    and reads their byte ranges.  ``mapper(fn, args_list)`` yields ``fn(args)``
    in order; default :func:`map_in_processes` (one forked process per block),
    or e.g. :meth:`cgpost.dask_backend.DaskBackend.map_blocks`.  ``average``: an
    empty TimeAverage to fill, in this process (one that records every snapshot
    cannot be split)."""
    if average is not None and (mapper is not None or jobs > 1) and len(steps) > 1:
        raise ValueError("a given average is filled in this process: run with one job")
    if mapper is None and (jobs <= 1 or len(steps) < 2):
        return run_serial(src, coarse, steps, selection, progress, average=average)
    jobs = max(1, min(jobs, len(steps)))
    blocks = [list(b) for b in np.array_split(np.asarray(steps), jobs)]
    total = TimeAverage(coarse)
    still = []
    args = [(src, coarse, b, selection.for_block(b)) for b in blocks]
    for status, result in (mapper or map_in_processes)(_worker, args):
        if status == "singular":
            raise SingularStressError(*result)
        if status == "error":
            raise DumpError.relay(result)
        if result.count:
            total.merge(result)
            still.append(result.still)
        if progress is not None:
            progress(result.count)
    total.still = _merge_still(still) if still else None
    return total
