"""Writing snapshots as LAMMPS dump files that ``cgpost`` reads back exactly.

``cgpost-lammps --dumps PREFIX`` writes what it coarse-grained in situ, so
that the same fields can be made again from files.  LAMMPS's own dumps of
``compute pair/local`` cannot carry the forces as applied (the dump evaluates
the pairs again at the end of the step), so the files are written here, from
the very arrays that were coarse-grained:

* ``PREFIX.atoms.gz`` — ``dump custom``: ``id type x y z vx vy vz fx fy fz mass radius``;
* ``PREFIX.contacts.gz`` — ``dump local``: ``id1 id2 fx fy fz`` (total force on id1 from id2);
* ``PREFIX.wall-ID.gz`` per wall fix — ``dump custom``: ``id f_ID[1]`` … ``f_ID[8]``
  as the fix's ``contacts`` array (rows of touching atoms only).

Numbers are printed with ``repr`` (shortest round-trip: float64 exactly).  The
files are written under temporary names and renamed by :meth:`DumpFiles.close`;
:meth:`DumpFiles.discard` removes them (a failed run leaves nothing).
"""
from __future__ import annotations

import gzip
import os

import numpy as np

from .snapshot import Contacts, Snapshot


def _flags(box):
    return " ".join("pp" if p else "ff" for p in box.periodic)


def _header(f, timestep, n, box, kind, columns):
    f.write(f"ITEM: TIMESTEP\n{timestep}\nITEM: NUMBER OF {kind}\n{n}\nITEM: BOX BOUNDS {_flags(box)}\n")
    for lo, hi in zip(box.lo, box.hi):
        f.write(f"{float(lo)!r} {float(hi)!r}\n")
    f.write(f"ITEM: {'ATOMS' if kind == 'ATOMS' else 'ENTRIES'} {' '.join(columns)}\n")


def _rows(f, ints, floats):
    """Rows of integer columns then float columns, floats as repr (exact)."""
    if not len(ints):
        return
    fl = np.asarray(floats, np.float64)
    text = [" ".join([*(str(int(v)) for v in i), *(repr(float(v)) for v in r)]) for i, r in zip(ints, fl)]
    f.write("\n".join(text) + "\n")


class DumpFiles:
    """Dump files for a sequence of snapshots (see the module docstring)."""

    def __init__(self, prefix, wall_ids=()):
        prefix = os.path.abspath(prefix)
        self.paths = {"atoms": prefix + ".atoms.gz", "contacts": prefix + ".contacts.gz"}
        for w in wall_ids:
            self.paths[w] = f"{prefix}.wall-{w}.gz"
        self._tmp = {k: p + ".part" for k, p in self.paths.items()}
        self._f = {k: gzip.open(t, "wt", compresslevel=3) for k, t in self._tmp.items()}
        self.walls = tuple(wall_ids)

    def write(self, snap: Snapshot, pairs, walls) -> None:
        """One sample: ``pairs`` the particle contacts, ``walls`` {fix id: wall Contacts}."""
        b = snap.box
        n = snap.n_particles
        f = self._f["atoms"]
        _header(f, snap.timestep, n, b, "ATOMS", "id type x y z vx vy vz fx fy fz mass radius".split())
        radii = snap.radii if snap.radii is not None else np.zeros(n)
        forces = snap.forces if snap.forces is not None else np.zeros((n, 3))
        types = snap.types if snap.types is not None else np.ones(n, np.int64)
        _rows(f, np.stack([snap.ids, types], 1),
              np.column_stack([snap.positions, snap.velocities, forces, snap.masses, radii]))
        f = self._f["contacts"]
        _header(f, snap.timestep, len(pairs), b, "ENTRIES", "id1 id2 fx fy fz".split())
        _rows(f, np.stack([pairs.id1, pairs.id2], 1), pairs.force)
        rad = dict(zip(snap.ids.tolist(), radii.tolist()))
        for w in self.walls:
            c = walls[w]
            if c.point is None:  # no contact this frame (e.g. no atoms yet): zero rows
                c = Contacts(c.id1, c.id2, c.force, point=np.zeros((len(c), 3)))
            f = self._f[w]
            _header(f, snap.timestep, len(c), b, "ATOMS", ["id"] + [f"f_{w}[{k}]" for k in range(1, 9)])
            r = np.array([rad.get(i, 0.0) for i in c.id1.tolist()])
            _rows(f, c.id1[:, None], np.column_stack([np.ones(len(c)), c.force, c.point, r]))

    def close(self) -> list:
        """Finish the files and give them their names."""
        for f in self._f.values():
            f.close()
        for k, t in self._tmp.items():
            os.replace(t, self.paths[k])
        return list(self.paths.values())

    def discard(self) -> None:
        for f in self._f.values():
            try:
                f.close()
            except OSError:
                pass
        for t in self._tmp.values():
            if os.path.exists(t):
                os.unlink(t)
