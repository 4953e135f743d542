"""Interruptions (SIGINT, SIGTERM) that leave no file behind.

While :func:`catching` is active, the first SIGINT or SIGTERM raises
:class:`Interrupted` in the main thread; later ones are ignored, so that
clean-up code cannot itself be interrupted.  Files are registered before they
can exist (:func:`track_temp`) and outputs when they come into being
(:func:`track_output`, inside :func:`deferred`, which holds a signal back until
the registration is done), so :func:`remove_written` can remove everything this
run wrote, whatever statement the signal arrived at.
"""
from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
import time


class Interrupted(KeyboardInterrupt):
    """A SIGINT or SIGTERM arrived."""

    def __init__(self, signum):
        super().__init__(signum)
        self.signum = int(signum)
        self.name = signal.Signals(signum).name


class State:
    def __init__(self):
        self.code = 0
        self.fired = False  # a signal has been turned into Interrupted
        self.signum = None
        self.caught = False  # ... and that reached the top (handling)
        self.defer = 0
        self.pending = None


_state = State()
_temps: set = set()
_outputs: list = []


def _handler(signum, frame):
    st = _state
    if st.fired:
        return  # already on the way out: let the clean-up finish
    if st.defer:
        st.pending = signum
        return
    st.fired, st.signum = True, signum
    raise Interrupted(signum)


def check():
    """Raise Interrupted again if a signal fired but its exception was lost.

    Python runs a signal handler between any two bytecodes, also inside a
    weakref callback or a finaliser, where an exception is only reported
    ("Exception ignored in …") and dropped; the checkpoints of a run (every
    frame, before an output is renamed into place, before a successful exit)
    call this so that such a signal still ends the run."""
    st = _state
    if st.fired and not st.caught:
        raise Interrupted(st.signum)


def caught():
    """Mark the interruption as handled (by the top level)."""
    _state.caught = True


_end_lock = threading.Lock()
_end = {"by": None}  # who ends this run on its interruption: None, "handler" or "watcher" (claim_end)
_depth = 0  # catching() blocks open: the outermost one starts a run's claim afresh


def claim_end(by: str = "handler") -> bool:
    """Whether the caller is the one to end this run on its interruption: True for the first caller only.

    Two paths can end a run on a signal: the Python handlers, through :func:`handling` (``by``
    "handler"), and, while the main thread is inside LAMMPS or waits in MPI, the watcher's thread of
    :class:`cgpost.lammps_run.StopOnSignal` ("watcher"). A signal that arrives as LAMMPS returns
    reaches both (seen: the line printed twice, the watcher still removing files while the main
    thread said it). The first to claim removes the files, says the one line and sets the exit
    status; the other does neither. One claim for the whole run, whatever :func:`handling` blocks
    are nested (a command's entry point and its run each open one): a watcher that claims late, or a
    grace timer that fires after the inner block said the line, finds it taken."""
    with _end_lock:
        if _end["by"] is not None:
            return False
        _end["by"] = by
        return True


def end_claimed_by():
    """Who claimed the end of this run (:func:`claim_end`), or None."""
    return _end["by"]


#: how long handling() waits for the watcher's thread that claimed the end to end the process
WATCHER_WAIT = 30.0


def _unraisable(hook):
    def quiet(unraisable):
        if isinstance(unraisable.exc_value, Interrupted):
            return  # check() raises it again at the next checkpoint
        hook(unraisable)
    return quiet


@contextlib.contextmanager
def catching(state: State | None = None, then_ignore=False):
    """Install the SIGINT/SIGTERM handlers for the duration (main thread only).

    ``then_ignore``: afterwards ignore both signals instead of restoring the
    previous handlers — for a process that exits next: its outputs are final,
    and a signal between here and the exit must not kill it (exit status of
    a signal, outputs present)."""
    global _state, _depth
    old_state = _state
    _state = state or State()
    if _depth == 0:
        _end["by"] = None  # a new run (a process may run several, one after the other)
    _depth += 1
    _temps.clear()
    _outputs.clear()
    installed = {}
    old_hook = sys.unraisablehook
    if threading.current_thread() is threading.main_thread():
        sys.unraisablehook = _unraisable(old_hook)
        for sig in (signal.SIGINT, signal.SIGTERM):
            installed[sig] = signal.signal(sig, _handler)
    try:
        yield _state
    finally:
        for sig, old in installed.items():
            signal.signal(sig, signal.SIG_IGN if then_ignore else old)
        if installed:
            sys.unraisablehook = old_hook
        _state = old_state
        _depth -= 1


@contextlib.contextmanager
def deferred():
    """Hold SIGINT/SIGTERM back until the block is done (then raise)."""
    st = _state
    st.defer += 1
    try:
        yield
    finally:
        st.defer -= 1
        if not st.defer and st.pending is not None and not st.fired:
            signum, st.pending = st.pending, None
            st.fired, st.signum = True, signum
            raise Interrupted(signum)


def track_temp(path):
    _temps.add(os.fspath(path))


def untrack_temp(path):
    _temps.discard(os.fspath(path))


def track_output(path):
    _outputs.append(os.fspath(path))


def remove_written():
    """Remove every tracked temporary and output file (those that exist)."""
    for path in list(_temps) + list(_outputs):
        try:
            os.unlink(path)
        except OSError:
            pass
    _temps.clear()
    _outputs.clear()


@contextlib.contextmanager
def handling(prog, then_ignore=False, quiet=False):
    """SIGINT and SIGTERM → :class:`Interrupted`, once; on it, every temporary
    and output file of this process is removed, one line is printed and
    ``state.code`` is 128 + signal.  ``then_ignore=True`` (a command run as its
    own process) ignores both signals after the block, until the process exits;
    ``quiet``: no line (an MPI rank whose rank 0 says it).

    Standard library only, so that a command can enter it before its heavy
    imports (numpy, h5py, the compiled loops): a signal during them is one line
    too, not a KeyboardInterrupt's traceback."""
    state = State()
    with catching(state, then_ignore=then_ignore):
        try:
            yield state
        except BaseException as err:
            # after a signal, whatever ends the block is its consequence: the signal's exception can
            # come out as another one (numpy's import, in C, turns it into an ImportError: seen)
            if not (isinstance(err, Interrupted) or state.fired):
                raise
            signum = err.signum if isinstance(err, Interrupted) else state.signum
            caught()
            if not claim_end("handler"):
                # said already (an inner block), or the watcher's thread is ending the process (its
                # clean-up, its line, os._exit): wait for that rather than say the line twice; should
                # it not come, end quietly with the code
                if end_claimed_by() == "watcher":
                    end = time.monotonic() + WATCHER_WAIT
                    while time.monotonic() < end:
                        time.sleep(0.05)
                state.code = 128 + signum
                return
            remove_written()
            if not quiet:
                print(f"{prog}: error: interrupted by {signal.Signals(signum).name}; no output written",
                      file=sys.stderr)
            state.code = 128 + signum


def worker_init():
    """Pool initializer: workers ignore SIGINT (the parent handles it) and die
    on SIGTERM (the parent's Pool.terminate), writing nothing."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
