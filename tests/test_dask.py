"""Dask for dump files (issue 12): blocks of frames on a dask.distributed cluster, the frame
index they read by, and several dump files of one run as one source.

Equality with the serial run is checked to 1e-12 of each field's largest value: the blocks'
partial sums are the serial run's sums added in another order, so they differ by rounding
(a few 1e-16 relative per addition over a handful of frames), far below 1e-12, while any
frame read twice, missed or taken from the wrong segment changes the fields by O(1e-2)
or more (the frames are independent random systems)."""
import json
import os
import signal
import socket
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.cli import main
from cgpost.dask_backend import DaskBackend
from cgpost.pipeline import DumpSource, Selection, scan
from dumpfiles import write_atoms, write_contacts, write_pair
from compare import assert_fields_close
from test_cli import snapshots

W = 0.3
FIELDS_TOL = 1e-12
SRC_DIR = os.path.dirname(os.path.dirname(os.path.abspath(cg.__file__)))  # workers import this cgpost


@pytest.fixture(scope="module")
def cluster():
    """One local cluster for the module: a real scheduler and two single-threaded workers
    talking over TCP (arguments and results are serialised as on a cluster), in threads of
    this process (processes=False: start-up in milliseconds, not seconds)."""
    from distributed import LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, protocol="tcp",
                      dashboard_address=None) as c:
        yield c


@pytest.fixture(scope="module")
def run8(tmp_path_factory):
    d = tmp_path_factory.mktemp("run8")
    snaps = snapshots(8, seed=200)
    write_pair(d, snaps, "a.dump", "c.dump.gz")  # a gzip file: blocks decompress up to their first frame
    return d, snaps


def _fields(path):
    with h5py.File(path) as h5:
        return {k: h5[k][()] for k in h5 if k not in ("x", "y", "z", "alpha", "beta")}, dict(h5.attrs)


def _assert_same(a, b):
    assert a.keys() == b.keys()
    assert_fields_close(b, a, rtol=0, atol=FIELDS_TOL)


def _cli(args, capsys=None):
    code = main([str(a) for a in args])
    err = capsys.readouterr().err if capsys is not None else ""
    return code, [ln for ln in err.splitlines() if ln.strip()]


COMMON = ["--width", W, "--boundary-types", "2", "--gravity", "0.3,0,-1", "--quiet"]


# -- the cluster equals the serial run -----------------------------------------------------------

def test_two_workers_equal_the_serial_run(cluster, run8, tmp_path, capsys):
    """cgpost --scheduler on a 2-worker cluster writes the serial run's fields, for every
    selection of frames (all, a range, every 3rd, a single frame)."""
    d, snaps = run8
    for extra in ([], ["--steps", "1200:1600"], ["--every", "3"], ["--steps", "1300:1300"]):
        code, lines = _cli([d / "a.dump", d / "c.dump.gz", "-o", tmp_path / "s.h5", *COMMON, *extra], capsys)
        assert code == 0 and not lines, lines
        code, lines = _cli([d / "a.dump", d / "c.dump.gz", "-o", tmp_path / "d.h5", *COMMON, *extra,
                            "--scheduler", cluster.scheduler_address], capsys)
        assert code == 0 and not lines, lines
        (serial, sa), (dask, da) = _fields(tmp_path / "s.h5"), _fields(tmp_path / "d.h5")
        _assert_same(serial, dask)
        assert list(sa["timesteps"]) == list(da["timesteps"]) and sa["n_snapshots"] == da["n_snapshots"]
    # and the engine on the snapshots themselves (not only serial == dask, both could read wrongly)
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 41)), cg.Gaussian(W), gravity=(0.3, 0, -1))
    avg = cg.TimeAverage(coarse)
    for s in snaps:
        avg.add(s)
    src = DumpSource(str(d / "a.dump"), str(d / "c.dump.gz"), boundary_types=(2,))
    with DaskBackend(address=cluster.scheduler_address) as backend:
        assert backend.n_workers == 2
        run = cg.CoarseGrain(src, coarse=coarse).run(backend=backend, verbose=False)
    ref = avg.result()
    _assert_same({k: ref[k] for k in ref}, {k: run.results[k] for k in ref})
    assert run.results.meta["backend"] == "dask" and run.results.meta["timesteps"] == [s.timestep for s in snaps]


def test_a_backend_that_starts_its_own_cluster(run8):
    """DaskBackend without an address starts a local cluster (threads here) and closes it."""
    d, snaps = run8
    src = DumpSource(str(d / "a.dump"), str(d / "c.dump.gz"), boundary_types=(2,))
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 41)), cg.Gaussian(W), gravity=(0.3, 0, -1))
    serial = cg.CoarseGrain(src, coarse=coarse).run(verbose=False).results
    with DaskBackend(n_workers=2, processes=False) as backend:
        assert backend.cluster is not None and backend.n_workers == 2
        run = cg.CoarseGrain(src, coarse=coarse).run(backend=backend, verbose=False)
    assert backend.client is None and backend.cluster is None
    _assert_same({k: serial[k] for k in serial}, {k: run.results[k] for k in serial})


def test_blocks_read_only_their_byte_ranges(run8, monkeypatch):
    """Each block is handed the index of its own frames and starts reading at their offsets:
    no block opens a file at its beginning except the one whose first frame is there."""
    from cgpost import pipeline, read

    d, snaps = run8
    src = DumpSource(str(d / "a.dump"), str(d / "c.dump.gz"), boundary_types=(2,))
    selection = Selection()
    scan(src, selection)
    steps = [s.timestep for s in snaps]
    starts = []
    real = read.read_frames

    def spy(path, *a, start=None, **kw):
        starts.append((os.path.basename(path), start))
        return real(path, *a, start=start, **kw)

    monkeypatch.setattr(pipeline, "read_frames", spy)
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 21)), cg.Gaussian(W))
    for block in (steps[:3], steps[3:6], steps[6:]):
        starts.clear()
        part = selection.for_block(block)
        assert [r.timestep for r in part.index[0]] == block
        avg = pipeline.run_serial(src, coarse, block, part)
        assert avg.timesteps == block
        first = {r.path: (r.offset, r.line) for r in part.index[0][:1] + part.index[1][:1]}
        assert starts == [(os.path.basename(p), s) for p, s in first.items()], starts


def test_a_task_that_finds_bad_data_is_one_line_and_no_file(cluster, run8, tmp_path, capsys):
    """A number only the worker parses (the scan reads headers only) is the serial run's error."""
    d, _ = run8
    text = open(d / "a.dump").read().splitlines()
    rows = [k for k, ln in enumerate(text) if ln.startswith("ITEM: TIMESTEP")]
    bad_line = rows[6] + 12  # a data row of the 7th frame: in the second block
    words = text[bad_line].split()
    words[3] = "nan"
    text[bad_line] = " ".join(words)
    (tmp_path / "bad.dump").write_text("\n".join(text) + "\n")
    out = tmp_path / "o.h5"
    code, lines = _cli([tmp_path / "bad.dump", d / "c.dump.gz", "-o", out, *COMMON,
                        "--scheduler", cluster.scheduler_address], capsys)
    assert code == 2 and len(lines) == 1, lines
    assert lines[0].startswith("cgpost: error: ") and f"bad.dump:{bad_line + 1}:" in lines[0], lines
    assert "non-finite" in lines[0]
    assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith("o.h5")]


# -- several files of one run ------------------------------------------------------------------

def _segments(snaps, cuts, rng, perturb_repeats=True):
    """Split ``snaps`` at ``cuts``; each later segment starts with a repeat of the frame before
    its first (the restart step, written again), its data changed when ``perturb_repeats`` so
    that the result shows which copy was read."""
    parts, lo = [], 0
    for hi in list(cuts) + [len(snaps)]:
        seg = list(snaps[lo:hi])
        if lo > 0:
            again = snaps[lo - 1]
            if perturb_repeats:
                again = _moved(again, rng)
            seg = [again] + seg
        parts.append(seg)
        lo = hi
    return parts


def _moved(s, rng):
    import copy

    s = copy.deepcopy(s)
    s.velocities = s.velocities + rng.normal(0, 1.0, s.velocities.shape)
    return s


def test_segments_equal_the_concatenated_file(run8, tmp_path):
    """Random splits of one run into restart segments (each restart step written twice, the
    second copy different), given in shuffled order, some gzip: the same fields and timesteps as
    the one file, the earlier segment's copy of a repeated step, one note per repeat; serial and
    in processes."""
    d, snaps = run8
    rng = np.random.default_rng(5)
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 41)), cg.Gaussian(W), gravity=(0.3, 0, -1))
    whole = cg.CoarseGrain(DumpSource(str(d / "a.dump"), str(d / "c.dump.gz"), boundary_types=(2,)),
                           coarse=coarse).run(verbose=False).results
    for trial in range(4):
        cuts = sorted(rng.choice(np.arange(1, len(snaps)), size=rng.integers(1, 4), replace=False))
        parts = _segments(snaps, cuts, rng)
        order = rng.permutation(len(parts))
        atoms, pairs = [], []
        for k in order:
            ext = ".gz" if rng.random() < 0.5 else ""
            a, c = tmp_path / f"t{trial}.a.{k}.dump{ext}", tmp_path / f"t{trial}.c.{k}.dump"
            write_atoms(a, parts[k])
            write_contacts(c, parts[k])
            atoms.append(str(a))
            pairs.append(str(c))
        src = DumpSource(atoms, pairs, boundary_types=(2,))
        for backend in ("serial", "multiprocessing"):
            job = cg.CoarseGrain(src, coarse=coarse)
            job.run(backend=backend, n_workers=2, verbose=False)
            _assert_same({k: whole[k] for k in whole}, {k: job.results[k] for k in whole})
            assert job.results.meta["timesteps"] == [s.timestep for s in snaps]
            assert len(job.scan_notes) == 2 * len(cuts), job.scan_notes  # one per repeat, atoms and pairs
            assert all("a restarted run writes its restart step again" in n for n in job.scan_notes)


def test_segments_on_the_command_line(cluster, run8, tmp_path, capsys):
    """ATOMS as a quoted glob whose name order is not the timestep order, CONTACTS as a comma
    list, with --scheduler: the concatenated file's output, one warning per repeated step."""
    d, snaps = run8
    parts = _segments(snaps, [3, 5], np.random.default_rng(9))
    names = ["300", "2000", "10000"]  # name order (glob sorts) is the reverse of timestep order
    for name, seg in zip(names, parts):
        write_atoms(tmp_path / f"atoms.{name}.dump", seg)
        write_contacts(tmp_path / f"pairs.{name}.dump", seg)
    code, lines = _cli([d / "a.dump", d / "c.dump.gz", "-o", tmp_path / "one.h5", *COMMON], capsys)
    assert code == 0 and not lines
    pairs = ",".join(str(tmp_path / f"pairs.{n}.dump") for n in reversed(names))
    for extra in ([], ["--scheduler", cluster.scheduler_address]):
        code, lines = _cli([tmp_path / "atoms.*.dump", pairs, "-o", tmp_path / "seg.h5", *COMMON, *extra], capsys)
        assert code == 0, lines
        assert len(lines) == 4 and all(ln.startswith("cgpost: warning: ") for ln in lines), lines
        assert sum(f"timestep {snaps[2].timestep} already in" in ln for ln in lines) == 2, lines
        (one, oa), (seg, sa) = _fields(tmp_path / "one.h5"), _fields(tmp_path / "seg.h5")
        _assert_same(one, seg)
        assert list(oa["timesteps"]) == list(sa["timesteps"])
        assert sorted(os.path.basename(p) for p in sa["input_atoms"]) == sorted(f"atoms.{n}.dump" for n in names)


def test_a_segment_cut_by_a_crash_is_followed_by_the_next(run8, tmp_path):
    """The crash that made a restart necessary leaves the first segment's last frame half
    written; the next segment (restarted from the last restart step) goes on: the run is the
    whole run, with a note, and only a cut last segment ends the run."""
    d, snaps = run8
    write_atoms(tmp_path / "a.1.dump", snaps[:5], truncate=True)   # frame 5 half written
    write_contacts(tmp_path / "c.1.dump", snaps[:4])
    write_atoms(tmp_path / "a.2.dump", snaps[3:])                  # restarted from frame 4's step
    write_contacts(tmp_path / "c.2.dump", snaps[3:])
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 41)), cg.Gaussian(W))
    src = DumpSource([str(tmp_path / "a.1.dump"), str(tmp_path / "a.2.dump")],
                     [str(tmp_path / "c.1.dump"), str(tmp_path / "c.2.dump")], boundary_types=(2,))
    job = cg.CoarseGrain(src, coarse=coarse)
    job.run(verbose=False)
    assert job.results.meta["timesteps"] == [s.timestep for s in snaps] and not job.truncations
    assert any("a.1.dump" in n and "goes on with" in n for n in job.scan_notes), job.scan_notes
    whole = cg.CoarseGrain(DumpSource(str(d / "a.dump"), str(d / "c.dump.gz"), boundary_types=(2,)),
                           coarse=coarse).run(verbose=False).results
    _assert_same({k: whole[k] for k in whole}, {k: job.results[k] for k in whole})


def test_bad_segment_lists_are_one_line_errors(run8, tmp_path, capsys):
    d, _ = run8
    a, c = str(d / "a.dump"), str(d / "c.dump.gz")
    out = tmp_path / "o.h5"
    for files, expect in (([str(tmp_path / "nothing.*.dump"), c], "no file matches"),
                          ([f"{a},{a}", c], "given twice"),
                          ([f"{a},", c], "empty file name"),
                          ([a, f"{c},{tmp_path / 'missing.dump'}"], "no such file"),
                          ([a, c, "--jobs", "2", "--scheduler", "tcp://127.0.0.1:1"], "--jobs and --scheduler")):
        code, lines = _cli([*files, "-o", out, "--width", W], capsys)
        assert code == 2 and len(lines) == 1 and lines[0].startswith("cgpost: error: "), lines
        assert expect in lines[0], lines
        assert not os.listdir(tmp_path)


# -- an unreachable scheduler, a worker that dies, an interruption --------------------------------

def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_unreachable_scheduler_is_one_line_and_no_file(run8, tmp_path):
    d, _ = run8
    out = tmp_path / "o.h5"
    for address in (f"tcp://127.0.0.1:{_free_port()}", "no-port-here"):
        proc = subprocess.run([sys.executable, "-m", "cgpost.cli", str(d / "a.dump"), str(d / "c.dump.gz"),
                               "-o", str(out), "--width", str(W), "--scheduler", address],
                              capture_output=True, text=True, timeout=120,
                              env={**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "1s"})
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        assert proc.returncode == 2 and len(lines) == 1, proc.stderr
        assert lines[0].startswith("cgpost: error: cannot reach the dask scheduler at " + address), lines
        assert "Traceback" not in proc.stderr and not os.listdir(tmp_path)


@pytest.fixture()
def scheduler(tmp_path):
    """A dask scheduler in its own process (one failed task is fatal: allowed-failures 0)."""
    info = tmp_path / "scheduler.json"
    env = {**os.environ, "PYTHONPATH": SRC_DIR + os.pathsep + os.environ.get("PYTHONPATH", ""),
           "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": "0"}
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                               "--port", "0", "--no-dashboard", "--scheduler-file", str(info)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)]

    def worker():
        proc = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(info),
                                 "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        procs.append(proc)
        return proc

    try:
        deadline = time.monotonic() + 60
        while not info.exists() or not info.read_text().strip():
            assert time.monotonic() < deadline, "the scheduler did not start"
            time.sleep(0.1)
        yield json.loads(info.read_text())["address"], worker
    finally:
        for proc in procs:
            proc.kill()
            proc.wait()


@pytest.fixture(scope="module")
def long_run(tmp_path_factory):
    """64 frames: a block of 32 on an x-z map takes seconds even on an idle machine, so a
    worker seen running one is still running it when it is killed (the run is cut short, so
    its length costs the test nothing)."""
    d = tmp_path_factory.mktemp("long")
    snaps = snapshots(64, seed=300)
    write_pair(d, snaps, "a.dump", "c.dump.gz")
    return d, snaps


def _slow_run(d, out, address):
    """cgpost --scheduler on an x-z map."""
    return subprocess.Popen([sys.executable, "-m", "cgpost.cli", str(d / "a.dump"), str(d / "c.dump.gz"),
                             "-o", str(out), "--width", "0.1", "--boundary-types", "2", "--quiet",
                             "--grid", "x=0:4:81", "--grid", "z=-1:9:201", "--scheduler", address],
                            stderr=subprocess.PIPE, text=True)


def _wait_processing(client, n, timeout=120):
    """The workers that are running tasks, once ``n`` of them are."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        busy = [w for w, tasks in client.processing().items() if tasks]
        if len(busy) >= n:
            return busy
        time.sleep(0.05)
    raise AssertionError("no task started")


def test_a_worker_that_dies_or_an_interruption_leaves_no_file(scheduler, long_run, tmp_path):
    """A worker killed while it runs a block: one line, exit 2, no output. SIGINT while the
    cluster (the worker left) works: exit 130, one line, no output, and the cluster's tasks
    are cancelled."""
    from distributed import Client

    address, worker = scheduler
    d, _ = long_run
    workers = [worker(), worker()]
    out = tmp_path / "o.h5"
    with Client(address, timeout="60s") as client:
        client.wait_for_workers(2, timeout=120)
        pids = client.run(os.getpid)
        proc = _slow_run(d, out, address)
        busy = _wait_processing(client, 1)
        victim = next(p for p in workers if p.pid == pids[busy[0]])
        victim.kill()
        _, err = proc.communicate(timeout=120)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert proc.returncode == 2 and len(lines) == 1, err
        assert lines[0].startswith("cgpost: error: dask: the workers running block") and "died" in lines[0], lines
        assert "Traceback" not in err and not out.exists() and not [p for p in os.listdir(tmp_path)
                                                                      if p.startswith("o.h5")]
        proc = _slow_run(d, out, address)  # on the worker left
        _wait_processing(client, 1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert proc.returncode == 130 and lines == ["cgpost: error: interrupted by SIGINT; no output written"], err
        assert not out.exists() and not [p for p in os.listdir(tmp_path) if p.startswith("o.h5")]
        deadline = time.monotonic() + 30  # the client cancelled its tasks on the way out
        while any(client.processing().values()):
            assert time.monotonic() < deadline, client.processing()
            time.sleep(0.1)


def test_a_lammps_restart_in_segments_equals_the_run_in_one_piece(tmp_path, capsys):
    """LAMMPS itself: a run of 3000 steps in one piece, and the same run as two segments (1500
    steps, write_restart; read_restart, 1500 more). LAMMPS writes step 1500 in both segments; the
    restarted trajectory is the uninterrupted one (same numbers in the dumps here), so
    cgpost on the segments (a glob) equals cgpost on the one piece to 1e-12, with one warning
    per source for the repeated step."""
    from cgpost.lammps_run import load_lammps

    decks = os.path.join(os.path.dirname(__file__), "decks")
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        for stage, n, out, rst in (("new", 1500, "run.1", "r1.restart"), ("again", 1500, "run.2", "r1.restart"),
                                   ("new", 3000, "whole", "w.restart")):
            lmp = load_lammps(["-log", "none", "-var", "stage", stage, "-var", "n", str(n), "-var", "out", out,
                               "-var", "rst", rst, "-var", "decks", decks])
            lmp.file(os.path.join(decks, "restart3d.in"))
            lmp.close()
    finally:
        os.chdir(cwd)
    from cgpost.read import read_frames

    first, again = (list(read_frames(tmp_path / f"run.{k}.atoms")) for k in (1, 2))
    assert first[-1].timestep == again[0].timestep == 1500
    order = lambda f: f.data[np.argsort(f.column("id"))]  # noqa: E731
    assert np.array_equal(order(first[-1]), order(again[0]))  # the same state, written twice
    common = ["--width", "0.5", "--gravity", "0,0,-1", "--quiet"]
    code, lines = _cli([tmp_path / "whole.atoms", tmp_path / "whole.contacts", "-o", tmp_path / "w.h5", *common],
                       capsys)
    assert code == 0 and not lines, lines
    code, lines = _cli([tmp_path / "run.*.atoms", tmp_path / "run.*.contacts", "-o", tmp_path / "s.h5", *common],
                       capsys)
    assert code == 0 and len(lines) == 2 and all("timestep 1500 already in" in ln for ln in lines), lines
    (whole, wa), (seg, sa) = _fields(tmp_path / "w.h5"), _fields(tmp_path / "s.h5")
    _assert_same(whole, seg)
    assert list(sa["timesteps"]) == list(range(0, 3001, 500)) == list(wa["timesteps"])


@pytest.mark.parametrize("time_option", [["--series"], ["--window", "2"], ["--sem"]])
def test_scheduler_with_time_options_is_one_line(run8, tmp_path, capsys, time_option):
    """--scheduler splits the frames into blocks; series, windows and standard errors take the
    snapshots in time order in one process: a one-line error before any connection, no file."""
    d, _ = run8
    out = tmp_path / "o.h5"
    code = main([str(d / "a.dump"), str(d / "c.dump.gz"), "-o", str(out), "--width", "0.3",
                 "--boundary-types", "2", "--quiet", "--scheduler", "tcp://127.0.0.1:9"] + time_option)
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert code == 2 and len(err) == 1 and err[0].startswith("cgpost: error: --scheduler") and not out.exists(), err
