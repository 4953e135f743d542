"""``cgpost-lammps``'s console entry point: the signal handlers before the imports.

:mod:`cgpost.lammps_cli` imports numpy, h5py and the engine when it is
imported, a few tenths of a second in which a SIGINT would otherwise be
Python's KeyboardInterrupt and its traceback, and a SIGTERM a silent death.
This module uses the standard library only and enters
:func:`cgpost.interrupt.handling` first; the command's own handlers nest
inside it.  (``cgpost``'s :func:`cgpost.cli.main` does the same itself.)

Under mpirun an interrupted rank ends with ``os._exit`` (an MPI_Finalize at
the interpreter's exit would wait for ranks that are gone) and passes the
signal on to the job's other ranks on its node (:func:`cgpost.mpi.signal_siblings`).
"""
from __future__ import annotations

import os
import sys

PROG = "cgpost-lammps"


def lammps_main() -> int:
    from . import interrupt
    from .mpi import launched_ranks, launcher_rank, signal_siblings  # (the standard library only, as this module)

    # under mpirun every rank gets the signal: rank 0 alone says so (MPI may not be initialised yet,
    # so the launcher's environment tells the rank)
    mpi = launched_ranks() > 1
    with interrupt.handling(PROG, then_ignore=True, quiet=launcher_rank() != 0) as interrupted:
        from .lammps_cli import main

        return main()
    if mpi and interrupted.code:
        sys.stderr.flush()
        sys.stdout.flush()
        signal_siblings(interrupted.code - 128)
        os._exit(interrupted.code)  # not MPI_Finalize at exit: it waits for ranks that may be gone
    return interrupted.code
