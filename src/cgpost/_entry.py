"""``cgpost-lammps``'s console entry point: the signal handlers before the imports.

:mod:`cgpost.lammps_cli` imports numpy, h5py and the engine when it is
imported, a few tenths of a second in which a SIGINT would otherwise be
Python's KeyboardInterrupt and its traceback, and a SIGTERM a silent death.
This module uses the standard library only and enters
:func:`cgpost.interrupt.handling` first; the command's own handlers nest
inside it.  (``cgpost``'s :func:`cgpost.cli.main` does the same itself.)
"""
from __future__ import annotations

import os

PROG = "cgpost-lammps"


def lammps_main() -> int:
    from . import interrupt

    # under mpirun every rank gets the signal: rank 0 alone says so (MPI may not be initialised yet,
    # so the launcher's environment tells the rank)
    rank = os.environ.get("PMI_RANK", os.environ.get("OMPI_COMM_WORLD_RANK", "0"))
    with interrupt.handling(PROG, then_ignore=True, quiet=rank != "0") as interrupted:
        from .lammps_cli import main

        return main()
    return interrupted.code
