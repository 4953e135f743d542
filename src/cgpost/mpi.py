"""MPI in situ: the collectives cgpost needs on top of LAMMPS's own (mpi4py).

Under ``mpirun -np N``, LAMMPS splits the box into N subdomains, one per rank.
Every rank coarse-grains the atoms it owns and the contacts it lists (LAMMPS's
``compute pair/local`` lists a pair that straddles two ranks on one of them
only, with ``newton off`` as with ``newton on``), time-sums its partial
linear sums, and the partial sums are added at the end (:func:`reduce_average`):
the fields are linear in particles and contacts, so the sum over ranks is the
serial sum, to rounding.  No rank sees the others' particles.

mpi4py must use the MPI library LAMMPS was built with: the PyPI ``lammps``
wheel's ``[mpi]`` extra brings MPICH (the ``mpich`` wheel, ``libmpi.so.12`` in
``<prefix>/lib``); :func:`world` loads it before mpi4py initialises MPI.
"""
from __future__ import annotations

import ctypes
import os
import sys

#: environment variables by which the MPI launchers tell a process its job's size, and its rank
_SIZE_VARIABLES = ("PMI_SIZE", "OMPI_COMM_WORLD_SIZE", "MPI_LOCALNRANKS", "PMIX_SIZE")
_RANK_VARIABLES = ("PMI_RANK", "OMPI_COMM_WORLD_RANK", "PMIX_RANK")


def launched_ranks() -> int:
    """The size of the MPI job this process was started in (1 outside mpirun),
    from the launcher's environment: known before MPI is initialised."""
    return _launcher_says(_SIZE_VARIABLES, 1)


def launcher_rank() -> int:
    """This process's rank in its MPI job (0 outside mpirun), from the launcher's
    environment: known before MPI is initialised.  (This module imports only the
    standard library at its top, so that the command's entry point can ask.)"""
    return _launcher_says(_RANK_VARIABLES, 0)


def _launcher_says(variables, default) -> int:
    """The first of the launchers' ``variables`` set to an integer, else ``default``."""
    for var in variables:
        try:
            return int(os.environ[var])
        except (KeyError, ValueError):
            continue
    return default


def signal_siblings(signum):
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


def preload_mpich() -> None:
    """Load the ``mpich`` wheel's libmpi globally, so that LAMMPS and mpi4py bind to it."""
    lib = os.path.join(sys.prefix, "lib", "libmpi.so.12")
    if os.path.exists(lib):
        ctypes.CDLL(lib, mode=ctypes.RTLD_GLOBAL)


def _init_without_the_gil() -> bool:
    """MPI_Init_thread through ctypes, which releases the GIL: MPI_Init waits for
    every rank, and inside mpi4py's import it holds the GIL, so that a signal
    there (a rank already gone on it) could be acted on by no thread and the
    rank waited for ever.  Returns whether this call initialised MPI (then it
    is finalised at exit, as mpi4py would have: mpi4py is told not to initialise)."""
    import importlib.util

    path = os.path.join(sys.prefix, "lib", "libmpi.so.12")
    if not os.path.exists(path) or importlib.util.find_spec("mpi4py") is None:
        return False
    lib = ctypes.CDLL(path, mode=ctypes.RTLD_GLOBAL)
    done = ctypes.c_int(0)
    lib.MPI_Initialized(ctypes.byref(done))
    if done.value:
        return False
    provided = ctypes.c_int(0)
    lib.MPI_Init_thread(None, None, 3, ctypes.byref(provided))  # MPICH's MPI_THREAD_MULTIPLE, mpi4py's default
    # mpi4py does not finalise an MPI it did not initialise (rc.finalize or not: checked), and a rank that
    # exits without MPI_Finalize makes hydra kill the others: a rank 0 still writing lost its output, exit 0
    import atexit

    def finalize():
        done = ctypes.c_int(0)
        lib.MPI_Finalized(ctypes.byref(done))
        if not done.value:
            lib.MPI_Finalize()

    atexit.register(finalize)  # before mpi4py's import: runs after its exit hook
    return True


def world(stop=None):
    """``MPI.COMM_WORLD`` (mpi4py), MPICH preloaded; ImportError if mpi4py is missing.
    ``stop``: a :class:`~cgpost.lammps_run.StopOnSignal` that ends the process on
    a signal while MPI initialises (its ``inside`` set for the time)."""
    preload_mpich()
    if stop is not None:
        stop.inside.set()
    try:
        ours = _init_without_the_gil()
    finally:
        if stop is not None:
            stop.inside.clear()
    if ours:
        import mpi4py

        mpi4py.rc.initialize = False
    from mpi4py import MPI

    return MPI.COMM_WORLD


class RemoteError(RuntimeError):
    """An error raised on another rank, agreed by all: ``str()`` is its one line."""


def on_root(comm, fn, root=0):
    """``fn()`` evaluated on ``root`` only (it reads files only the root rank
    has: LAMMPS writes its log and ``info`` output there), its value
    broadcast; an exception there is raised on every rank (the same type
    where it can be rebuilt from its message, else :class:`RemoteError`).
    Collective."""
    if comm is None:
        return fn()
    value, err = None, None
    if comm.rank == root:
        try:
            value = fn()
        except Exception as e:  # noqa: BLE001 - sent to every rank
            err = (type(e), str(e))
    value, err = comm.bcast((value, err), root=root)
    if err is not None:
        kind, text = err
        try:
            exc = kind(text)
        except Exception:  # noqa: BLE001 - a type that takes other arguments
            exc = RemoteError(text)
        raise exc
    return value


def all_ranks(comm, flag: bool) -> bool:
    """Whether ``flag`` holds on every rank (collective)."""
    if comm is None:
        return bool(flag)
    from mpi4py import MPI

    return bool(comm.allreduce(bool(flag), op=MPI.LAND))


def any_rank(comm, flag: bool) -> bool:
    """Whether ``flag`` holds on some rank (collective)."""
    if comm is None:
        return bool(flag)
    from mpi4py import MPI

    return bool(comm.allreduce(bool(flag), op=MPI.LOR))


def total(comm, values):
    """Sum over ranks of a float64 array (or scalar), on every rank (collective)."""
    import numpy as np

    a = np.asarray(values, np.float64)
    if comm is None:
        return a
    from mpi4py import MPI

    out = np.empty_like(a)
    comm.Allreduce(np.ascontiguousarray(a), out, op=MPI.SUM)
    return out


def reduce_sums(comm, sums: dict, root=0):
    """{name: Σ over ranks of sums[name]} on ``root`` (None elsewhere): every
    array, float64, packed into one buffer in name order and added by one
    ``MPI_Reduce`` — one message of 8·Σ size bytes per tree edge, log₂ N
    levels.  Every rank must hold the same names and shapes.  Collective."""
    import numpy as np
    from mpi4py import MPI

    names = sorted(sums)
    arrays = [np.ascontiguousarray(sums[n], np.float64) for n in names]
    buf = np.concatenate([a.ravel() for a in arrays]) if arrays else np.zeros(0)
    out = np.empty_like(buf) if comm.rank == root else None
    comm.Reduce(buf, out, op=MPI.SUM, root=root)
    if comm.rank != root:
        return None
    result, k = {}, 0
    for n, a in zip(names, arrays):
        result[n] = out[k:k + a.size].reshape(a.shape)
        k += a.size
    return result


def reduce_average(avg, comm, root=0):
    """Add every rank's partial time average into ``avg`` on ``root`` (in place):
    the partial linear sums of :class:`~cgpost.average.TimeAverage` are summed
    over ranks (:func:`reduce_sums`); the count and timesteps are each rank's
    own (every rank visits the same samples; checked).  Sums that some rank
    dropped (an average that left a field out on the way) are dropped on all.
    Returns True on ``root``.  Collective."""
    mine = None if avg._sum is None else sorted(avg._sum)
    every = comm.allgather((avg.count, list(avg.timesteps), mine))
    counts = {(c, tuple(t)) for c, t, _ in every}
    if len(counts) != 1:
        raise RuntimeError(f"the ranks visited different samples: {sorted(c for c, _ in counts)} snapshots")
    keys = [set(k) for _, _, k in every if k is not None]
    if avg.count and keys:
        common = set.intersection(*keys)
        avg._sum = {k: v for k, v in avg._sum.items() if k in common}
        summed = reduce_sums(comm, avg._sum, root)
        if comm.rank == root:
            avg._sum = summed
    return comm.rank == root
