"""MPI in situ (issue 12, point 1): every rank coarse-grains its own atoms and
the contacts LAMMPS lists there, with ghost copies of the partners it does not
own (``Snapshot.owned``), and the partial sums add up to the serial ones.

The principle is tested on generated systems split into fake ranks (no MPI);
then ``mpirun -np 2 python -m cgpost.lammps_cli …`` against the one-process
command, where LAMMPS's own 1- and 2-rank trajectories agree: the 2D packing
(split in x: both atoms and contacts split), the chute's first ten samples
(split in z: the second rank owns nothing), a lattice on a fix wall/gran floor
(split in x: wall contacts on both ranks, the forces as applied per rank).
Tolerance 1e-12 of each field's largest value: the ranks add the same terms in
another order (1e-15 relative each), and LAMMPS's 2-rank forces differ from the
1-rank ones by summation order too; measured: 1e-16 to 3e-13.
"""
import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost import mpi
from cgpost.fields import FIELD_SETS
from systems import random_system

ROOT = Path(__file__).resolve().parents[1]
MPIRUN = Path(sys.prefix) / "bin" / "mpirun"
#: mpirun's exit when one rank alone ends the job with 2 while the others are busy: 2, or 9 when MPICH's
#: hydra records its kill of a busy rank before that exit (2 in 20 runs of a mock job; pmodels/mpich#7057).
#: The rank's own code is 2 and the one line is checked as always; errors every rank meets exit 2 only.
HYDRA_ONE_RANK_EXIT = (2, 9)

#: fields that are ratios with a denominator that vanishes in the empty parts of the grid (μ = |τ|/p):
#: compared where the denominator is well above its round-off
RATIOS = {"friction_coefficient": "pressure", "inertial_number": "pressure"}


# -- the principle, without MPI ---------------------------------------------------------------------

def split_into_ranks(snap, n_ranks, axis=0, seed=0):
    """``snap`` as ``n_ranks`` slabs along ``axis``: each owns the particles in
    its slab and lists each contact once (on a random one of its two owners'
    ranks, as LAMMPS's tag parity does), with one ghost copy (``owned`` False,
    shifted by a box length where periodic, as a ghost image is) of every
    partner it does not own."""
    rng = np.random.default_rng(seed)
    box = snap.box
    lo, hi = box.lo[axis], box.hi[axis]
    rank_of = np.minimum(((snap.positions[:, axis] - lo) / (hi - lo) * n_ranks).astype(int), n_ranks - 1)
    row = {int(i): k for k, i in enumerate(snap.ids)}
    con = snap.contacts
    r1 = rank_of[[row[int(i)] for i in con.id1]]
    r2 = np.array([rank_of[row[int(i)]] if i != 0 else -1 for i in con.id2])
    on = np.where((r2 < 0) | (rng.random(len(con)) < 0.5), r1, r2)
    parts = []
    for rank in range(n_ranks):
        mine = np.flatnonzero(rank_of == rank)
        keep = np.flatnonzero(on == rank)
        ends = np.r_[con.id1[keep], con.id2[keep]]
        partners = sorted({int(i) for i in ends if i != 0} - {int(snap.ids[k]) for k in mine})
        ghosts = np.array([row[i] for i in partners], int)
        rows = np.r_[mine, ghosts].astype(int)
        pos = snap.positions[rows].copy()
        if box.periodic[axis] and ghosts.size:  # a periodic image, as LAMMPS's ghosts are
            pos[mine.size:, axis] += (hi - lo) * rng.choice([-1.0, 1.0], ghosts.size)
        sub = lambda a: None if a is None else a[keep]  # noqa: E731
        parts.append(cg.Snapshot(
            box, ids=snap.ids[rows], positions=pos, masses=snap.masses[rows], velocities=snap.velocities[rows],
            radii=snap.radii[rows], types=snap.types[rows], forces=snap.forces[rows], boundary=snap.boundary[rows],
            contacts=cg.Contacts(con.id1[keep], con.id2[keep], con.force[keep], branch=sub(con.branch),
                                 point=sub(con.point)),
            timestep=snap.timestep, owned=np.arange(rows.size) < mine.size))
    return parts


CASES = {
    "depth profile": dict(grid=dict(z=(-1, 9, 101)), system={}),
    "x-z map, periodic split": dict(grid=dict(x=(0, 6, 25), z=(-1, 9, 41)), system={}),
    "2D, contact points given": dict(grid=dict(y=(-1, 6, 71)), system=dict(dimension=2, lengths=(8.0, 7.0, 1.0),
                                                                             periodic=(True, False, True),
                                                                             give_points=True)),
    "no resolved direction": dict(grid={}, system={}),
    "wall contacts": dict(grid=dict(z=(-1, 9, 101)), system={}, walls=12),
}


def with_walls(snap, n, seed):
    """``snap`` plus ``n`` wall contacts (id2 = 0) of random flow particles, the
    contact point half a diameter below the centre, random forces."""
    rng = np.random.default_rng(seed)
    flow = np.flatnonzero(~snap.boundary)
    who = rng.choice(flow, n, replace=False)
    con = snap.contacts
    point = np.full((len(con) + n, 3), np.nan)
    if con.point is not None:
        point[:len(con)] = con.point
    point[len(con):] = snap.positions[who] - [0.0, 0.0, 0.5]
    snap.contacts = cg.Contacts(np.r_[con.id1, snap.ids[who]], np.r_[con.id2, np.zeros(n, int)],
                                np.r_[con.force, rng.normal(size=(n, 3))], point=point)
    return snap


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("n_ranks", [2, 3])
@pytest.mark.parametrize("seed", [1, 2])
def test_the_ranks_partial_sums_add_up_to_the_serial_ones(case, n_ranks, seed):
    """Σ over fake ranks of each linear sum = the serial sum, to 1e-12 of its
    scale (the same terms in another order), for every path kind (points,
    gradients, segments, rays, contact points), on generated systems whose
    contacts straddle the ranks; a ghost copy adds nothing of its own."""
    spec = CASES[case]
    snap, g = random_system(seed=seed, **spec["system"])
    if spec.get("walls"):
        snap = with_walls(snap, spec["walls"], seed)
    fields = list(FIELD_SETS["paper"]) + ["fabric", "volume_fraction", "velocity_gradient", "force_density"]
    if not spec["grid"]:
        fields = [f for f in fields if "extended" not in f and f != "velocity_gradient"]
    grid = cg.Grid.linspace(**spec["grid"]) if spec["grid"] else cg.Grid.linspace()
    coarse = cg.CoarseGrainer(grid, cg.Gaussian(0.4), fields=fields, gravity=g, ray_direction=(0, 0, -1))
    whole = coarse.linear_sums(snap)
    parts = [coarse.linear_sums(p) for p in split_into_ranks(snap, n_ranks, axis=0, seed=seed)]
    assert sum(p.n_particles for p in split_into_ranks(snap, n_ranks, seed=seed)) > snap.n_particles  # ghosts
    assert sum(len(p.contacts) for p in split_into_ranks(snap, n_ranks, seed=seed)) == len(snap.contacts)
    for name, value in whole.items():
        total = sum(p[name] for p in parts)
        scale = np.abs(value).max()
        assert scale > 0, name
        np.testing.assert_allclose(total, value, rtol=0, atol=1e-12 * scale, err_msg=name)


def test_a_ghost_copy_counts_nothing_of_its_own():
    """A snapshot of one particle's ghost copy alone (no contacts): every sum zero."""
    snap, g = random_system(seed=3)
    ghost = cg.Snapshot(snap.box, ids=snap.ids[:5], positions=snap.positions[:5], masses=snap.masses[:5],
                        velocities=snap.velocities[:5], radii=snap.radii[:5], forces=snap.forces[:5],
                        owned=np.zeros(5, bool))
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 41)), cg.Gaussian(0.4),
                              fields=["density", "momentum", "volume_fraction", "velocity_gradient", "force_density"])
    for name, value in coarse.linear_sums(ghost).items():
        assert np.all(value == 0), name
    with pytest.raises(ValueError, match="owned mask must have 5 entries"):
        cg.Snapshot(snap.box, ids=snap.ids[:5], positions=snap.positions[:5], masses=snap.masses[:5],
                    owned=np.ones(4, bool))


# -- mpirun ------------------------------------------------------------------------------------------

def _env():
    # the mpich wheel's mpirun finds its libraries in <prefix>/lib
    # on shared or oversubscribed cores a rank waiting for another yields the core instead of spinning
    # (MPICH's busy wait made the packing twice as slow on this machine's 2 loaded cores)
    lib = str(Path(sys.prefix) / "lib")
    return dict(os.environ, PYTHONPATH=str(ROOT / "src"),
                LD_LIBRARY_PATH=lib + os.pathsep + os.environ.get("LD_LIBRARY_PATH", ""),
                MPIR_CVAR_ENABLE_HEAVY_YIELD="1", MPIR_CVAR_POLLS_BEFORE_YIELD="1")


def lammps_cli(args, cwd, ranks=None, timeout=240):
    """``[mpirun -np ranks] python -m cgpost.lammps_cli ARGS``; the CompletedProcess."""
    cmd = [sys.executable, "-m", "cgpost.lammps_cli", *map(str, args)]
    if ranks is not None:
        cmd = [str(MPIRUN), "-np", str(ranks), *cmd]
    return subprocess.run(cmd, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)


def assert_same_fields(a_path, b_path, tol=1e-12):
    with h5py.File(a_path) as a, h5py.File(b_path) as b:
        assert sorted(a) == sorted(b)
        assert list(a.attrs["timesteps"]) == list(b.attrs["timesteps"])
        compared = 0
        for name in a:
            x, y = a[name][()], b[name][()]
            if name in a.attrs.get("resolved_axes", "").split(",") or x.dtype.kind != "f":
                continue
            atol = tol * np.abs(x).max()
            if name in RATIOS:  # a ratio's error is its numerator's over the denominator
                den = np.abs(a[RATIOS[name]][()])
                ok = den > 1e-3 * den.max()
                x, y, atol = x[ok], y[ok], atol * den.max() / den[ok]
            assert np.all(np.abs(y - x) <= atol), (name, np.abs(y - x).max())
            compared += 1
        assert compared >= 10
        return dict(a.attrs), dict(b.attrs)


def test_packing2d_on_two_ranks_equals_one_process(tmp_path):
    """The 2D packing splits in x (4 and 6 atoms, 3 and 7 contacts): np 2 =
    the one-process command; only rank 0 writes; the output says 2 ranks."""
    one = lammps_cli(["packing2d", "-o", "one.h5", "--quiet"], tmp_path)
    two = lammps_cli(["packing2d", "-o", "two.h5", "--quiet"], tmp_path, ranks=2)
    assert one.returncode == 0 and two.returncode == 0, one.stderr + two.stderr
    assert two.stderr == "" and two.stdout == ""
    a, b = assert_same_fields(tmp_path / "one.h5", tmp_path / "two.h5")
    assert a["mpi_ranks"] == 1 and b["mpi_ranks"] == 2
    # each rank's stacks summed in a thread of its own (forced: auto keeps it off with a rank per core)
    threaded = lammps_cli(["packing2d", "-o", "thr.h5", "--quiet", "--sum-thread", "yes"], tmp_path, ranks=2)
    assert threaded.returncode == 0 and threaded.stderr == "", threaded.stderr
    with h5py.File(tmp_path / "two.h5") as x, h5py.File(tmp_path / "thr.h5") as y:
        assert sorted(x) == sorted(y)
        for k in x:  # bit for bit: the same stacks added in the same order on each rank
            assert np.array_equal(x[k][()], y[k][()], equal_nan=x[k].dtype.kind == "f"), k
    assert sorted(p.name for p in tmp_path.iterdir()) == ["one.h5", "thr.h5", "two.h5"]


def test_chute_first_ten_samples_on_two_ranks_the_second_owning_nothing(tmp_path):
    """The chute splits in z at 19.5, above the flow: rank 1 owns no atom and
    lists no contact, and the first ten samples equal the one-process run."""
    args = ["chute", "--t-end", "2000.0225", "--quiet"]
    one = lammps_cli(args + ["-o", "one.h5"], tmp_path)
    two = lammps_cli(args + ["-o", "two.h5"], tmp_path, ranks=2)
    assert one.returncode == 0 and two.returncode == 0, one.stderr + two.stderr
    a, b = assert_same_fields(tmp_path / "one.h5", tmp_path / "two.h5")
    assert a["n_snapshots"] == b["n_snapshots"] == 10 and b["mpi_ranks"] == 2
    assert 0 < b["force_balance_worst"] < 1e-9


FLOOR = """units lj
atom_style sphere
dimension 3
newton off
boundary {bx} p fm
lattice sc 0.9995 origin 0.5 0.5 0.5
region box block 0 10 0 4 0 6 units box
create_box 1 box
region low block 0.4 9.6 0 4 0.4 3.3 units box
create_atoms 1 region low
set type 1 diameter 1.0
set type 1 density 1.909859317102744
velocity all create 0.05 7 dist gaussian loop geom
pair_style granular
pair_coeff * * hooke 2e5 50 tangential linear_history 57142.857 1.0 0.5 damping mass_velocity
comm_modify vel yes
timestep 1e-4
neighbor 0.3 bin
neigh_modify delay 0 every 1 check yes
fix move all nve/sphere
fix down all gravity 1.0 vector 0 0 -1
fix floor all wall/gran granular hooke 2e5 50 tangential linear_history 57142.857 1.0 0.5 damping mass_velocity zplane 0 NULL contacts
{extra}
run 20
"""


def test_a_users_deck_with_a_wall_on_two_ranks(tmp_path):
    """``run`` on a lattice of 120 grains squeezed onto a fix wall/gran floor
    (a box split in x: wall contacts, particle contacts and atoms on both
    ranks; forces as applied, read in every rank's callback; the deck's
    gravity): np 2 = one process over 4 samples, and the per-atom force
    balance holds on each rank's atoms whose contacts it holds."""
    (tmp_path / "floor.in").write_text(FLOOR.format(bx="p", extra=""))
    args = ["run", "floor.in", "--run", "100", "--every", "25", "--width", "0.3", "--quiet"]
    one = lammps_cli(args + ["-o", "one.h5"], tmp_path)
    two = lammps_cli(args + ["-o", "two.h5"], tmp_path, ranks=2)
    assert one.returncode == 0 and two.returncode == 0, one.stderr + two.stderr
    a, b = assert_same_fields(tmp_path / "one.h5", tmp_path / "two.h5")
    assert b["wall_fixes"] == "floor (wall/gran)" and b["gravity_note"] == "fix down gravity"
    assert 0 < b["force_balance_worst"] < 1e-9
    with h5py.File(tmp_path / "two.h5") as h5:
        assert np.abs(h5["ifd"][()]).max() > 1.0  # the floor carries the grains


def test_a_side_wall_on_one_rank_is_agreed_on_by_all(tmp_path):
    """A fix wall/gran xplane at x = 0 touches rank 0's grains only: their
    flow–wall lines are horizontal, so σʷ′ is infinite in a depth profile
    (§2.5).  With the default fields every rank leaves it out, one warning,
    and the rest equals one process; asked for, it is one line from the rank
    that met it and exit 2 (the other rank does not hang), no file."""
    wall = ("fix side all wall/gran granular hooke 2e5 50 tangential linear_history 57142.857 1.0 0.5 damping "
            "mass_velocity xplane 0.45 NULL contacts")
    (tmp_path / "side.in").write_text(FLOOR.format(bx="f", extra=wall))
    args = ["run", "side.in", "--run", "50", "--every", "25", "--width", "0.3", "--quiet"]
    one = lammps_cli(args + ["-o", "one.h5"], tmp_path)
    two = lammps_cli(args + ["-o", "two.h5"], tmp_path, ranks=2)
    assert one.returncode == 0 and two.returncode == 0, one.stderr + two.stderr
    lines = two.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cgpost-lammps: warning: ") and "left out" in lines[0], lines
    assert_same_fields(tmp_path / "one.h5", tmp_path / "two.h5")
    with h5py.File(tmp_path / "two.h5") as h5:
        assert "stress_extended" not in h5 and "ifd" in h5
    t0 = time.perf_counter()
    bad = lammps_cli(args + ["-o", "bad.h5", "--fields", "stress,stress_extended"], tmp_path, ranks=2, timeout=120)
    assert bad.returncode in HYDRA_ONE_RANK_EXIT, bad.stderr
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cgpost-lammps: error: ") and "stress_extended" in lines[0], lines
    assert not (tmp_path / "bad.h5").exists() and time.perf_counter() - t0 < 60


def test_a_lammps_error_on_one_rank_ends_every_rank(tmp_path):
    """A LAMMPS error that one rank meets alone (a neighbour-list overflow in
    the dense half of the box; LAMMPS would MPI_Abort): one line, exit 2, no
    hang, no file."""
    deck = FLOOR.format(bx="p", extra="").replace("region low block 0.4 9.6", "region low block 0.4 4.6")
    deck = deck.replace("neigh_modify delay 0 every 1 check yes", "neigh_modify delay 0 every 1 check yes one 3")
    (tmp_path / "dense.in").write_text(deck)
    proc = lammps_cli(["run", "dense.in", "--run", "50", "--every", "25", "--width", "0.3", "-o", "o.h5", "--quiet"], tmp_path,
                      ranks=2, timeout=120)
    assert proc.returncode in HYDRA_ONE_RANK_EXIT, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cgpost-lammps: error: ") and "overflow" in lines[0], lines
    assert "ERROR on proc " in lines[0] and "\\n" not in lines[0]  # one rank's error, its first line
    assert list(tmp_path.iterdir()) == [tmp_path / "dense.in"]


@pytest.mark.parametrize("case", ["usage", "deck", "refused"])
def test_errors_every_rank_meets_are_said_once(tmp_path, case):
    """An error that every rank meets alike (a bad option, a deck LAMMPS stops
    on everywhere, an option that needs all particles in one process) is
    said once, by rank 0: one line, exit 2."""
    (tmp_path / "bad.in").write_text("units lj\nno_such_command 1\n")
    args = {"usage": ["packing2d", "-o", "o.h5", "--width", "-1"],
            "deck": ["run", "bad.in", "--run", "10", "--every", "5", "-o", "o.h5"],
            "refused": ["packing2d", "-o", "o.h5", "--dumps", "d"]}[case]
    proc = lammps_cli(args, tmp_path, ranks=2, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("cgpost-lammps: error: "), lines
    assert not (tmp_path / "o.h5").exists()


def _descendants(pid):
    """The pids of the processes below ``pid`` (Linux /proc)."""
    children = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for c in children.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def communicate_or_kill(proc, timeout):
    """proc.communicate(timeout); on a timeout (a hung job) every process below mpirun is killed
    first, so that no rank stays behind spinning in MPI for the rest of the test run (seen: two
    ranks left over from a hung job took a core each for the rest of CI), and the test fails."""
    try:
        return proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        hung = _describe([proc.pid, *_descendants(proc.pid)])
        for pid in _descendants(proc.pid):
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f"the job did not end in {timeout} s; its processes then:\n{hung}\nstderr:\n{err}")


def _describe(pids):
    """One line per process: pid, state, kernel wait channel, MPI rank, command (what hung, next time)."""
    lines = []
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                state = f.read().rsplit(")", 1)[1].split()[0]
            with open(f"/proc/{pid}/wchan") as f:
                wchan = f.read()
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                cmd = f.read().replace(b"\0", b" ").decode(errors="replace")[:120]
            with open(f"/proc/{pid}/environ", "rb") as f:
                env = f.read()
            rank = env.split(b"PMI_RANK=", 1)[1].split(b"\0", 1)[0].decode() if b"PMI_RANK=" in env else "-"
        except OSError as e:
            lines.append(f"  {pid}: gone ({e.strerror})")
            continue
        lines.append(f"  {pid}: state {state}, wchan {wchan or '-'}, rank {rank}: {cmd}")
    return "\n".join(lines)


def _ranks(pid):
    """The Python processes below mpirun ``pid`` (hydra's proxy between them catches signals too)."""
    out = []
    for p in _descendants(pid):
        try:
            with open(f"/proc/{p}/cmdline", "rb") as f:
                if b"cgpost" in f.read():
                    out.append(p)
        except OSError:
            pass
    return out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_in_the_start_up_of_two_ranks(tmp_path, sig):
    """A signal to mpirun while its two ranks of the console script import numpy, mpi4py and LAMMPS
    (or run the first steps), counted from the moment both ranks have their handlers (before that,
    mpirun's own start and the interpreters' are not covered): rank 0's one line, 128 + the signal,
    no file."""
    from test_hostile import _handlers_installed, lammps_command

    for delay in (0.0, 0.03, 0.1, 0.2, 0.4):
        proc = subprocess.Popen([str(MPIRUN), "-np", "2", *lammps_command(), "packing2d", "-o", "p.h5", "--quiet"],
                                cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        end = time.monotonic() + 30
        while sum(map(_handlers_installed, _ranks(proc.pid))) < 2 and time.monotonic() < end:
            time.sleep(0.001)
        time.sleep(delay)
        proc.send_signal(sig)
        _, err = communicate_or_kill(proc, 60)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert proc.returncode == 128 + sig, (delay, proc.returncode, lines)
        assert lines == [f"cgpost-lammps: error: interrupted by {signal.Signals(sig).name}; no output written"], lines
        assert list(tmp_path.iterdir()) == []


def test_a_signal_to_mpirun_leaves_no_file(tmp_path):
    """SIGTERM to mpirun while the chute runs on two ranks (forwarded to both):
    one line, exit 143, no output, no leftover."""
    proc = subprocess.Popen([str(MPIRUN), "-np", "2", sys.executable, "-m", "cgpost.lammps_cli", "chute",
                             "--t-end", "2010", "-o", "c.h5", "--quiet"], cwd=tmp_path, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(8.0)  # inside the 40 000-sample run (start-up takes 1-3 s here)
    proc.send_signal(signal.SIGTERM)
    out, err = communicate_or_kill(proc, 60)
    assert proc.returncode == 143, err
    lines = err.strip().splitlines()
    assert lines == ["cgpost-lammps: error: interrupted by SIGTERM; no output written"], lines
    assert list(tmp_path.iterdir()) == []


def test_launched_ranks_reads_the_launchers_environment(monkeypatch):
    for var in mpi._SIZE_VARIABLES:
        monkeypatch.delenv(var, raising=False)
    assert mpi.launched_ranks() == 1
    monkeypatch.setenv("PMI_SIZE", "4")
    assert mpi.launched_ranks() == 4


SLOW_RANK_1 = """import os, sys, time
import cgpost.mpi as m
world = m.world
def slow(*a):
    if os.environ.get("PMI_RANK") == "1":
        time.sleep(25)  # rank 1 late to MPI_Init: rank 0 waits inside it
    return world(*a)
m.world = slow
from cgpost._entry import lammps_main
sys.exit(lammps_main())
"""


def _slow_ranks(pid):
    out = []
    for p in _descendants(pid):
        with contextlib.suppress(OSError):
            if b"slow.py" in Path(f"/proc/{p}/cmdline").read_bytes():
                out.append(p)
    return out


def test_a_signal_while_mpi_initialises_ends_the_rank(tmp_path):
    """SIGTERM to rank 0 while it waits in MPI_Init for a rank that is late (or already gone on the
    same signal, as a loaded machine made it: the rank then spun in MPI_Init for ever, mpirun with
    it): MPI_Init ran inside mpi4py's import holding the GIL, where neither the Python handler nor
    the watcher thread could act; it must end at once with the one line and 143."""
    (tmp_path / "slow.py").write_text(SLOW_RANK_1)
    proc = subprocess.Popen([str(MPIRUN), "-np", "2", sys.executable, "slow.py", "packing2d", "-o", "p.h5",
                             "--quiet"], cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        rank0, end = None, time.monotonic() + 20
        while rank0 is None and time.monotonic() < end:
            for pid in _slow_ranks(proc.pid):
                with contextlib.suppress(OSError):
                    if (b"PMI_RANK=0\0" in Path(f"/proc/{pid}/environ").read_bytes()
                            and "libmpi" in Path(f"/proc/{pid}/maps").read_text()):
                        rank0 = pid
            time.sleep(0.05)
        assert rank0 is not None
        time.sleep(1.5)  # in MPI_Init by now (rank 1 sleeps 25 s before it)
        os.kill(rank0, signal.SIGTERM)
        # it ends in ~0.3 s here; 20 s for a CI machine under load (one run there took 3x this one's
        # time and this job did not end in 8 s), still short of rank 1's 25 s: a rank 0 left spinning in
        # MPI_Init fails it
        out, err = communicate_or_kill(proc, 20)
    finally:
        if proc.poll() is None:
            for pid in _slow_ranks(proc.pid):
                with contextlib.suppress(OSError):
                    os.kill(pid, signal.SIGKILL)
            proc.kill()
            proc.communicate()
    assert proc.returncode == 143, (proc.returncode, err)
    assert "cgpost-lammps: error: interrupted by SIGTERM; no output written" in err.splitlines(), err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["slow.py"]


GRACE_THEN_PYTHON = """import os, signal, sys, time
from cgpost import interrupt, lammps_run
with interrupt.handling("cgpost-lammps", then_ignore=True) as state:
    stop = lammps_run.StopOnSignal("cgpost-lammps", grace=0.3)
    try:
        os.kill(os.getpid(), signal.SIGTERM)  # outside LAMMPS: the Python handler takes it
        time.sleep(5)
    finally:
        time.sleep(0.1)  # the watcher has read the signal and started its timer
        stop.restore()
time.sleep(1.0)  # the way out waits (as _meet_before_exit, for a rank that is gone)
sys.exit(state.code)
"""


def test_the_grace_timer_does_not_say_the_line_again():
    """Under MPI the watcher starts a grace timer on a signal that comes outside LAMMPS; when the
    Python handler takes the signal and says the line, and the way out then waits for the other rank
    (up to 3 s), the timer fired 1 s later and said it a second time (seen under mpirun): restore()
    cancels it. One line, 143."""
    proc = subprocess.run([sys.executable, "-c", GRACE_THEN_PYTHON], env=_env(), capture_output=True, text=True,
                          timeout=30)
    assert proc.returncode == 143, proc.stderr
    assert proc.stderr.splitlines() == ["cgpost-lammps: error: interrupted by SIGTERM; no output written"]


@pytest.mark.parametrize("rank", [1, 0])
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_to_one_rank_alone_is_said_once(tmp_path, rank, sig):
    """A signal sent to one rank only (not to mpirun), inside the packing's run: rank 0 speaks for
    every rank, so a silent rank that got the signal alone passes it on (to the job's ranks on its
    node); it ended with 128 + the signal and no line at all (rank 1 alone: 9 runs of 9 at random
    moments over the run)."""
    from test_hostile import _handlers_installed, lammps_command

    proc = subprocess.Popen([str(MPIRUN), "-np", "2", *lammps_command(), "packing2d", "-o", "p.h5", "--quiet"],
                            cwd=tmp_path, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    end = time.monotonic() + 30
    ranks = []
    while time.monotonic() < end:
        ranks = _ranks(proc.pid)
        if len(ranks) == 2 and all(map(_handlers_installed, ranks)):
            break
        time.sleep(0.001)
    pid, = [p for p in ranks if f"PMI_RANK={rank}\0".encode() in Path(f"/proc/{p}/environ").read_bytes()]
    time.sleep(1.5)  # inside the packing's run (3-4 s on two ranks here)
    os.kill(pid, sig)
    _, err = communicate_or_kill(proc, 60)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 128 + sig, (proc.returncode, lines)
    assert lines == [f"cgpost-lammps: error: interrupted by {signal.Signals(sig).name}; no output written"], lines
    assert list(tmp_path.iterdir()) == []
