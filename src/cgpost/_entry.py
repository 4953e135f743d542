"""``cgpost-lammps``'s console entry point: the signal handlers before the imports.

:mod:`cgpost.lammps_cli` imports numpy, h5py and the engine when it is
imported, a few tenths of a second in which a SIGINT would otherwise be
Python's KeyboardInterrupt and its traceback, and a SIGTERM a silent death.
This module uses the standard library only and enters
:func:`cgpost.interrupt.handling` first; the command's own handlers nest
inside it.  (``cgpost``'s :func:`cgpost.cli.main` does the same itself.)

Under mpirun an interrupted rank ends with ``os._exit`` (an MPI_Finalize at
the interpreter's exit would wait for ranks that are gone) and passes the
signal on to the job's other ranks on its node (:func:`_signal_siblings`).
"""
from __future__ import annotations

import os
import sys

PROG = "cgpost-lammps"


def lammps_main() -> int:
    from . import interrupt
    from .mpi import launched_ranks, launcher_rank  # (the standard library only, as this module)

    # under mpirun every rank gets the signal: rank 0 alone says so (MPI may not be initialised yet,
    # so the launcher's environment tells the rank)
    mpi = launched_ranks() > 1
    with interrupt.handling(PROG, then_ignore=True, quiet=launcher_rank() != 0) as interrupted:
        from .lammps_cli import main

        return main()
    if mpi and interrupted.code:
        sys.stderr.flush()
        sys.stdout.flush()
        _signal_siblings(interrupted.code - 128)
        os._exit(interrupted.code)  # not MPI_Finalize at exit: it waits for ranks that may be gone
    return interrupted.code


def _signal_siblings(signum):
    """Send ``signum`` to the other children of this process's parent: the launcher's proxy on this
    node, whose children are this job's other ranks here.  hydra forwards a Ctrl-C to the ranks it
    knows of; one still starting may not hear of it, go on into MPI_Init and wait there for the
    ranks that have ended.  A rank that did get the signal ignores this second one
    (:mod:`cgpost.interrupt`: once)."""
    me, parent = os.getpid(), os.getppid()
    try:
        entries = os.listdir("/proc")
    except OSError:
        return
    for entry in entries:
        if not entry.isdigit() or int(entry) == me:
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid == parent:
                os.kill(int(entry), signum)
        except (OSError, IndexError, ValueError):
            continue
