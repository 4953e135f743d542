"""Time averaging of the fields (paper §3.3: average over t ∈ [2000, 2100]).

Only the linear sums (ρ, p, Σ mᵢvᵢvᵢWᵢ, σᵇ, σʷ, σʷ′, t, Σ fᵢWᵢ) are averaged;
V and σᵏ are derived from the averages afterwards, so that the averaged
fields satisfy the balance laws themselves (V = ⟨p⟩/⟨ρ⟩, a density-weighted
mean, not ⟨p/ρ⟩).  Memory is that of one set of fields, whatever the number
of snapshots.
"""
from __future__ import annotations

import numpy as np

from .fields import CoarseGrainer, Fields
from .snapshot import Snapshot, stack_snapshots, stackable

#: particles + contacts up to which :meth:`TimeAverage.add_stack` callers gather small snapshots
#: into one: 100 frames of 1048 particles and 3220 contacts sum in 0.16 s one by one, 0.11 s in
#: stacks of 4, 0.086 s in stacks of 8 or 9, 0.089 s in stacks of 16 (the Python of a
#: coarse-graining is paid once a stack; bigger stacks outgrow the caches)
STACK_ITEMS = 1 << 15


class HeldSnapshots:
    """Snapshots held until they make a stack for :meth:`TimeAverage.add_stack`:
    a stack holds at most ``limit`` particles + contacts, and only snapshots
    :func:`~cgpost.snapshot.stackable` with its first; a snapshot of ``limit``
    items or more is a stack of its own, never copied into a bigger one.  Each
    snapshot may carry a ``tag`` (what the caller needs to name it in an error)."""

    def __init__(self):
        self.held = []  # (snapshot, tag)
        self.items = 0

    def add(self, snap, limit, tag=None) -> list:
        """Hold ``snap``; returns the stacks it completed, oldest first, each a
        list of (snapshot, tag) to be summed (or added one by one) in that order."""
        done = []
        size = snap.n_particles + len(snap.contacts)
        if self.held and (self.items + size > limit or not stackable(self.held[0][0], snap)):
            done.append(self.take())
        self.held.append((snap, tag))
        self.items += size
        if self.items >= limit:
            done.append(self.take())
        return done

    def take(self) -> list:
        """The snapshots held (a stack, possibly empty), no longer held."""
        held, self.held, self.items = self.held, [], 0
        return held


class StackSums:
    """One thread that sums stacks of snapshots (any job, in fact) while the
    caller's thread goes on: in situ, running LAMMPS's next steps.  The
    compiled loops and LAMMPS's library calls release the GIL, so on a spare
    core the sums cost little wall time.  (Beside the dump reader it did not
    pay: frames become snapshots in Python, which holds the GIL, and the
    reader's thread takes the second core already — 1.00–1.05 of the time in
    an in-process A/B on the chute's workloads.)

    Jobs run one at a time in the order given, so an average fed by them adds
    the same stacks in the same order as without the thread: bit for bit the
    same sums.  At most one job waits while one runs (the memory of two
    stacks): :meth:`submit` blocks until the thread has caught up.  An
    exception of a job is raised in the caller's thread by the next
    :meth:`submit` or :meth:`wait`; the jobs after it are not run."""

    def __init__(self):
        import queue
        import threading

        self._jobs = queue.Queue()
        self._slots = threading.Semaphore(2)  # the job running and one waiting
        self._error = None
        self._cancelled = False  # after an error: nothing more runs
        self._thread = threading.Thread(target=self._work, args=(self._jobs, self._slots), name="cgpost-sums",
                                        daemon=True)
        self._thread.start()

    def _work(self, jobs, slots):
        while True:
            job = jobs.get()
            try:
                if job is None:
                    return
                if self._error is None and not self._cancelled:
                    job()
            except BaseException as err:  # noqa: BLE001 - the caller's thread raises it
                self._error = err
            finally:
                if job is not None:
                    slots.release()
                jobs.task_done()

    def _take(self):
        """The first job's error, now taken (not raised again), or None."""
        err, self._error = self._error, None
        if err is not None:
            self._cancelled = True  # nothing runs after an error: a later one must not replace it
        return err

    def _raise(self):
        err = self._take()
        if err is not None:
            raise err

    def submit(self, job):
        """Run ``job()`` after the jobs before it (blocks while two are outstanding)."""
        self._raise()
        self._slots.acquire()
        self._jobs.put(job)

    def wait(self):
        """Return when every job submitted has run (raising the first one's error)."""
        self._jobs.join()
        self._raise()

    def settle(self):
        """Wait until every job submitted has run and return the first one's error
        (taken), or None.  For a caller that has failed itself: a job's error
        came first (its stack holds earlier samples), so it is the one a run
        without the thread would have met."""
        self._jobs.join()
        return self._take()

    def stop(self):
        """End the thread once the jobs already submitted have run (without waiting for it)."""
        self._jobs.put(None)


class TimeAverage:
    """Running mean of the linear sums of a :class:`CoarseGrainer`.

    >>> avg = TimeAverage(cg)              # doctest: +SKIP
    >>> for snap in snapshots: avg.add(snap)
    >>> fields = avg.result()
    """

    def __init__(self, coarse_grainer: CoarseGrainer):
        self.cg = coarse_grainer
        self._sum = None
        self.count = 0
        self.timesteps = []
        self.dimension = 3  # of the snapshots added (temperature, deviators and traces use it)

    def add(self, snap: Snapshot) -> None:
        """Coarse-grain one snapshot and add it to the average."""
        self.dimension = snap.box.dimension
        if getattr(self, "box", None) is None:
            self.box = snap.box  # the first snapshot's, for the output's attributes
        self.add_sums(self.cg.linear_sums(snap), snap.timestep)

    def can_stack(self) -> bool:
        """Whether snapshots may be summed as stacks (:meth:`add_stack`): with a
        plain :class:`~cgpost.fields.CoarseGrainer` (a mixture's labels
        particles by id), into this class itself — a subclass may do more with
        each snapshot (record its sums, say) and opts in by overriding this."""
        return type(self) is TimeAverage and type(self.cg) is CoarseGrainer

    def add_stack(self, snaps) -> bool:
        """Add ``snaps`` coarse-grained as one snapshot (:func:`~cgpost.snapshot.stack_snapshots`):
        the same sums to rounding (every linear sum is over particles and
        contacts, each term depending on its own item and the box), for the
        Python overhead of one.  Returns False, having added nothing, where
        that is not possible (:meth:`can_stack`, :func:`~cgpost.snapshot.stackable`)
        or the stack's sums raised: the caller then adds them one by one, so
        that an error names its own snapshot."""
        snaps = list(snaps)
        if not snaps or not self.can_stack() or not all(stackable(snaps[0], s) for s in snaps[1:]):
            return False
        span = max((int(s.ids.max()) for s in snaps if s.ids.size), default=0) + 1
        if span * len(snaps) >= 2**62:  # the stack's ids (id + k·span) would overflow int64
            return False
        try:
            sums = self.cg.linear_sums(stack_snapshots(snaps))
        except (ValueError, ArithmeticError):  # SingularStressError, a bad snapshot: its own add says which
            return False
        self.dimension = snaps[0].box.dimension
        if getattr(self, "box", None) is None:
            self.box = snaps[0].box
        self.add_sums(sums, [s.timestep for s in snaps], count=len(snaps))
        return True

    def add_sums(self, sums: dict, timestep=None, count: int = 1) -> None:
        """Add precomputed linear sums (``count`` snapshots' worth, summed)."""
        if self._sum is None:
            self._sum = {k: np.array(v, dtype=np.float64, copy=True) for k, v in sums.items()}
        else:
            for k, v in sums.items():
                self._sum[k] += v
        self.count += count
        if timestep is not None:
            if np.ndim(timestep):
                self.timesteps.extend(int(t) for t in timestep)
            else:
                self.timesteps.append(int(timestep))

    def merge(self, other: "TimeAverage") -> None:
        """Fold in another average's sums (e.g. from a worker process)."""
        if other.count:
            self.dimension = other.dimension
            if getattr(self, "box", None) is None:
                self.box = getattr(other, "box", None)
            self.add_sums(other._sum, other.timesteps, other.count)

    def reduce_ranks(self, comm, root=0) -> bool:
        """Sum the partial averages of every MPI rank of ``comm`` into this one
        on ``root`` (each rank coarse-grained its own atoms and contacts over
        the same samples; :func:`cgpost.mpi.reduce_average`).  True on root,
        where :meth:`result` is then the whole system's.  Collective."""
        from .mpi import reduce_average

        return reduce_average(self, comm, root)

    def mean_sums(self) -> dict:
        if not self.count:
            raise ValueError("no snapshot was added to the average")
        return {k: v / self.count for k, v in self._sum.items()}

    def result(self) -> Fields:
        """The time-averaged fields."""
        out = self.cg.derive(self.mean_sums(), self.dimension)
        out.meta["n_snapshots"] = self.count
        out.meta["timesteps"] = list(self.timesteps)
        return out
