"""Dump files in, time-averaged fields out: read → select/classify → coarse-grain → average.

Streams the atom and contact dumps in step, frame by frame; memory does not
grow with the number of frames.  Frames are matched by timestep; a timestep
that one file has and the other lacks (within the selected range) is an
error naming it.  ``jobs > 1`` splits the selected frames into contiguous
blocks handled by worker processes whose averages are merged in order.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .average import TimeAverage
from .dumps import atoms_snapshot, concat_contacts, contacts_from_frame, lammps_wall_contacts
from .fields import CoarseGrainer
from .read import DumpError, read_frames


@dataclass
class DumpSource:
    """Where the data come from and how to read them."""

    atoms: str
    contacts: str | None = None
    #: wall-contact files: LIGGGHTS wall/gran/local dumps (ITEM: ENTRIES, read
    #: by ``wall_layout``) or LAMMPS dump custom files of wall-fix arrays
    #: (ITEM: ATOMS with f_ID[1..8]); one path or a list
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

    def contact_paths(self) -> list:
        """The contact files (pairs, then walls) in the order their frames are read."""
        return ([self.contacts] if self.contacts is not None else []) + self.wall_paths()


@dataclass
class Selection:
    """Which timesteps: FIRST..LAST inclusive (None = open), every K-th selected frame."""

    first: int | None = None
    last: int | None = None
    every: int = 1

    def in_range(self, t):
        return (self.first is None or t >= self.first) and (self.last is None or t <= self.last)


def first_frame(path):
    """The first frame of a dump (parsed)."""
    for frame in read_frames(path):
        return frame
    raise DumpError(path, "", "no frame in file")


def timesteps(path, selection: Selection):
    """Timesteps of the frames in range, reading headers only."""
    out = []
    for frame in read_frames(path, keep=lambda t: False):
        if selection.in_range(frame.timestep):
            out.append(frame.timestep)
    return out


def _frames_in_step(src: DumpSource, wanted: set, selection: Selection, on_progress=None):
    """Yield (atoms frame, [contact frames]) of every timestep, in step.

    Frames whose timestep is not in ``wanted`` come with ``data`` None.  A
    timestep in the selected range that one file has and another lacks is an
    error naming it and both files; outside the range it is skipped."""
    keep = wanted.__contains__
    paths = [src.atoms] + src.contact_paths()
    streams = [read_frames(p, keep=keep, on_progress=on_progress if k == 0 else None)
               for k, p in enumerate(paths)]
    frames = [next(s, None) for s in streams]
    while any(f is not None for f in frames):
        ts = [f.timestep if f is not None else None for f in frames]
        present = [t for t in ts if t is not None]
        t = min(present)
        if all(x == t for x in ts):
            yield frames[0], frames[1:]
            frames = [next(s, None) for s in streams]
            continue
        if selection.in_range(t):
            have = paths[ts.index(t)]
            lack = next(p for p, x in zip(paths, ts) if x != t)
            nxt = next(x for x in ts if x != t)
            after = "it ends" if nxt is None else f"its next frame is timestep {nxt}"
            raise DumpError(lack, "", f"timestep {t} of {have} is missing here ({after})")
        frames = [next(s, None) if x == t else f for s, f, x in zip(streams, frames, ts)]


def snapshot_from(src: DumpSource, atoms_frame, contact_frames):
    snap = atoms_snapshot(atoms_frame, dimension=src.dimension, boundary_types=src.boundary_types,
                          boundary_ids=src.boundary_ids, density=src.density)
    parts = []
    n_pair_files = 1 if src.contacts is not None else 0
    for k, (frame, path) in enumerate(zip(contact_frames, src.contact_paths())):
        if not np.allclose(frame.lo, atoms_frame.lo, rtol=1e-12, atol=0) or \
                not np.allclose(frame.hi, atoms_frame.hi, rtol=1e-12, atol=0) or frame.flags != atoms_frame.flags:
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
        snap.contacts = concat_contacts(parts)
    return snap


def select_steps(src: DumpSource, selection: Selection):
    """The timesteps that will be averaged (in range, every K-th), from the atoms file."""
    steps = timesteps(src.atoms, selection)
    return steps[:: max(1, selection.every)]


def _prefetch(iterator, depth=2):
    """Run ``iterator`` in a background thread, ``depth`` items ahead.

    Parsing (pyarrow, gzip) releases the GIL, so the next frames are read
    while this one is coarse-grained; the bounded queue keeps memory at a few
    frames.  Exceptions are re-raised in the consumer."""
    import queue
    import threading

    q = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def work():
        try:
            for item in iterator:
                while not stop.is_set():
                    try:
                        q.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as err:  # handed to the consumer
            q.put(err)

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()


def run_serial(src: DumpSource, coarse: CoarseGrainer, steps, selection: Selection,
               progress=None) -> TimeAverage:
    """Average ``coarse`` over the frames with the given timesteps."""
    avg = TimeAverage(coarse)
    for atoms, contacts in _prefetch(_frames_in_step(src, set(steps), selection)):
        if atoms.data is None:
            continue
        snap = snapshot_from(src, atoms, contacts)
        try:
            avg.add(snap)
        except ValueError as err:
            raise DumpError(atoms.path, "", f"timestep {atoms.timestep}: {err}") from None
        if progress is not None:
            progress(1)
    return avg


def _worker(args):
    src, coarse, steps, selection = args
    try:
        avg = run_serial(src, coarse, steps, selection)
    except (DumpError, ValueError) as err:
        return ("error", str(err))
    return ("ok", avg)


def run(src: DumpSource, coarse: CoarseGrainer, steps, selection: Selection, jobs=1,
        progress=None) -> TimeAverage:
    """Average over ``steps``, in ``jobs`` processes (contiguous blocks, merged in order)."""
    if jobs <= 1 or len(steps) < 2:
        return run_serial(src, coarse, steps, selection, progress)
    import multiprocessing as mp

    jobs = min(jobs, len(steps))
    blocks = [list(b) for b in np.array_split(np.asarray(steps), jobs)]
    ctx = mp.get_context("fork" if hasattr(os, "fork") else "spawn")
    total = TimeAverage(coarse)
    with ctx.Pool(jobs) as pool:
        for status, result in pool.imap(_worker, [(src, coarse, b, selection) for b in blocks]):
            if status == "error":
                raise DumpError.relay(result)
            total.merge(result)
            if progress is not None:
                progress(result.count)
    return total
