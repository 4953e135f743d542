"""Running the paper's decks through the LAMMPS Python interface, coarse-graining in situ.

Every K steps the atoms (``extract_atom``) and the per-contact forces of
``compute pair/local`` + ``compute property/local`` (``extract_compute``, local
arrays) are taken straight from LAMMPS and added to the time average — no
dump files, so the paper's 40 000 snapshots cost no disk.  The same decks run
unchanged under ``mpirun -np N lmp -in ...``.

Facts used (../shared/LAMMPS-NOTES.md, checked on this machine): the PyPI
build needs MPICH's ``libmpi.so.12`` from ``<prefix>/lib`` loaded before
LAMMPS starts; ``pair/local`` ``fx fy fz`` is the normal force on patom1 from
patom2 and ``p1 p2 p3`` the tangential one; ``p10 p11 p12`` is
x(patom1) − x(patom2), minimum image (pair granular); a boundary atom can be
patom1.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from pathlib import Path

import numpy as np

from .average import TimeAverage
from .box import Box
from .snapshot import Contacts, Snapshot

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
#: the shipped steady-state restart of the paper's chute (t = 2000)
SHIPPED_RESTART = DECKS / "restarts" / "chute_t2000.restart"
BOUNDARY_TYPE = 2


def load_lammps(args=()):
    """A ``lammps.lammps`` instance, with MPICH's library loaded first."""
    lib = os.path.join(sys.prefix, "lib", "libmpi.so.12")
    if os.path.exists(lib):
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)
    from lammps import lammps

    return lammps(cmdargs=["-log", "none", "-screen", "none", "-nocite", *args])


@contextlib.contextmanager
def _cwd(path):
    old = os.getcwd()
    os.chdir(path)
    try:
        yield
    finally:
        os.chdir(old)


class LammpsRun:
    """One LAMMPS instance running a deck from ``DECKS``.

    Parameters
    ----------
    deck : str
        File name in the decks folder (``chute.in``, ``packing2d.in``).
    variables : dict
        ``-var NAME VALUE`` pairs; ``out`` (the output prefix) is made absolute.
    dimension : {2, 3}
    """

    def __init__(self, deck, variables=None, dimension=3, decks=DECKS):
        self.decks = Path(decks)
        self.deck = self.decks / deck
        if not self.deck.is_file():
            raise FileNotFoundError(f"{self.deck}: no such deck")
        self.dimension = dimension
        args = []
        for k, v in (variables or {}).items():
            if k in ("out", "restart") and v not in (None, "none"):
                v = os.path.abspath(v)
            args += ["-var", str(k), str(v)]
        self.lmp = load_lammps(args)

    def run_deck(self):
        with _cwd(self.decks):  # the decks include each other by relative name
            self.lmp.file(str(self.deck))
        return self

    def command(self, text):
        with _cwd(self.decks):
            self.lmp.command(text)

    @property
    def timestep(self) -> int:
        return int(self.lmp.extract_global("ntimestep"))

    @property
    def dt(self) -> float:
        return float(self.lmp.extract_global("dt"))

    def box(self) -> Box:
        lo, hi, _xy, _yz, _xz, periodic, _change = self.lmp.extract_box()
        return Box(lo, hi, [bool(p) for p in periodic], dimension=self.dimension)

    def snapshot(self, with_contacts=True) -> Snapshot:
        """The current state as a Snapshot (atoms and contacts, float64)."""
        from lammps import LMP_STYLE_LOCAL, LMP_TYPE_ARRAY

        nl = self.lmp.extract_global("nlocal")
        ex = self.lmp.numpy.extract_atom
        ids = np.array(ex("id")[:nl], np.int64)
        types = np.array(ex("type")[:nl], np.int64)
        snap = Snapshot(
            self.box(),
            ids=ids,
            types=types,
            positions=np.array(ex("x")[:nl], np.float64),
            velocities=np.array(ex("v")[:nl], np.float64),
            forces=np.array(ex("f")[:nl], np.float64),
            masses=np.array(ex("rmass")[:nl], np.float64),
            radii=np.array(ex("radius")[:nl], np.float64),
            boundary=types == BOUNDARY_TYPE,
            timestep=self.timestep,
        )
        if with_contacts:
            pid = self.lmp.numpy.extract_compute("cg_ids", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
            pf = self.lmp.numpy.extract_compute("cg_f", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
            if pid is None or pf is None or len(pid) == 0:
                snap.contacts = Contacts.empty()
            else:
                # copies: these arrays are views of LAMMPS memory, reused or freed by the next run
                pid = np.array(pid, np.int64).reshape(-1, 2)
                pf = np.array(pf, np.float64).reshape(-1, 9)
                snap.contacts = Contacts(pid[:, 0].astype(np.int64), pid[:, 1].astype(np.int64),
                                         pf[:, 0:3] + pf[:, 3:6], branch=pf[:, 6:9])
        return snap

    def kinetic_energy_per_flow_particle(self) -> float:
        snap = self.snapshot(with_contacts=False)
        flow = ~snap.boundary
        return float(0.5 * np.sum(snap.masses[flow, None] * snap.velocities[flow] ** 2) / max(1, flow.sum()))

    def relax(self, ke_stop, chunk=1000, max_steps=2_000_000):
        """Run in chunks until the flow's kinetic energy per particle < ke_stop."""
        steps = 0
        while self.kinetic_energy_per_flow_particle() >= ke_stop:
            if steps >= max_steps:
                raise RuntimeError(f"not relaxed after {steps} steps: kinetic energy per particle "
                                   f"{self.kinetic_energy_per_flow_particle():.3g} >= {ke_stop:g}")
            self.command(f"run {chunk} post no")
            steps += chunk
        return steps

    def sample(self, coarse, every, n_samples, average=None, progress=None) -> TimeAverage:
        """Add the current state and then every ``every`` steps to a time
        average, ``n_samples`` snapshots in all."""
        avg = TimeAverage(coarse) if average is None else average
        # one setup run: computes forces and neighbour lists for the restart state, and writes the
        # first frame of any dump the deck defined (later runs skip setup: "pre no")
        self.command("run 0 post no")
        for k in range(n_samples):
            if k:
                self.command(f"run {every} pre no post no")
            avg.add(self.snapshot())
            if progress is not None:
                progress(1)
        return avg

    def close(self):
        self.lmp.close()
