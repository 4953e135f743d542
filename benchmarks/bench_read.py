"""Reading speed and the end-to-end time of cgpost on a 100-snapshot chute run.

Run:  python benchmarks/bench_read.py [--repeats N]

Writes a synthetic chute-like run (1000 flow + 48 boundary particles, ~3200
contacts, 100 snapshots; atoms with 13 columns and contacts with 11 columns at
%.17g, as the decks write them) to a temporary folder, then prints, measured
in this process (medians and ranges of repeats, the contenders round-robin):

* read throughput (MB/s of text, also for gzip) of cgpost's reader on the atom and contact
  dumps, plain and gzip, and side by side the baseline: pyarrow's CSV parser
  alone on the same rows (every frame's rows without the headers, already in
  memory), with the ratio of the times; targets (issue 12) >= 200 MB/s and
  within 1.5x of pyarrow.  Also MDAnalysis's LAMMPSDUMP reader on the same
  atom file (it stores float32 and shifts positions to the box origin, so
  cgpost uses it for selections only);
* the time average's sums of the 100 snapshots one by one and in stacks (as the command
  sums them: TimeAverage.add_stack), CPU time;
* the end-to-end time of ``cgpost ATOMS CONTACTS ...`` (depth profile, the
  default fields) in this process, --jobs 1 and 2; target (issue 12) <= 0.3 s
  for --jobs 1; and the same command as a fresh process (start-up included).

Wall times and CPU times (this process's, all threads; a child's own for
the fresh process): on this shared machine the wall time also holds the
waits for a core, and a single-threaded reader's CPU time is its wall time
on an idle core.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from chute_like import chute_like  # noqa: E402
from dumpfiles import write_atoms, write_contacts  # noqa: E402

from cgpost.cli import main as cgpost_main  # noqa: E402
from cgpost.read import read_frames  # noqa: E402


def make_run(folder, n_frames=100, gz=False):
    base = chute_like(1000, reach=0.12)
    rng = np.random.default_rng(1)
    snaps = []
    for k in range(n_frames):
        s = chute_like(1000, seed=0, reach=0.12)
        s.positions = base.positions + np.where(s.boundary[:, None], 0, rng.normal(0, 1e-3, base.positions.shape))
        s.velocities = rng.normal(size=s.velocities.shape)
        s.forces = rng.normal(size=s.velocities.shape)
        s.types = np.where(s.boundary, 2, 1)
        s.timestep = 1000 * k
        snaps.append(s)
    ext = ".gz" if gz else ""
    a = os.path.join(folder, "atoms.dump" + ext)
    c = os.path.join(folder, "contacts.dump" + ext)
    write_atoms(a, snaps)
    write_contacts(c, snaps, columns=("id1", "id2", "fnx", "fny", "fnz", "ftx", "fty", "ftz", "dx", "dy", "dz")
                   if snaps[0].contacts.branch is not None else ("id1", "id2", "fnx", "fny", "fnz", "ftx", "fty",
                                                                 "ftz", "fx", "fy", "fz"))
    return a, c


def frame_rows(path):
    """Each frame's rows (bytes, headers left out) and the number of columns."""
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    blocks, i = [], 0
    while i < len(lines) - 1:
        n = int(lines[i + 3])
        ncol = len(lines[i + 8].split()) - 2
        blocks.append((b"\n".join(lines[i + 9:i + 9 + n]) + b"\n", n, ncol))
        i += 9 + n
    return blocks


def text_size(path):
    """Bytes of text of a dump, plain or gzip."""
    import gzip

    with open(path, "rb") as f:
        gz = f.read(2) == b"\x1f\x8b"
    if not gz:
        return os.path.getsize(path)
    with gzip.open(path, "rb") as f:
        return sum(len(b) for b in iter(lambda: f.read(1 << 24), b""))


def pyarrow_parse(blocks):
    """The baseline: pyarrow's CSV parser on the rows, one frame at a time, single-threaded."""
    import pyarrow as pa
    import pyarrow.csv as pc

    options = {}
    for _, _, ncol in blocks:
        names = [f"c{k}" for k in range(ncol)]
        options[ncol] = dict(read_options=pc.ReadOptions(column_names=names, use_threads=False),
                             parse_options=pc.ParseOptions(delimiter=" "),
                             convert_options=pc.ConvertOptions(column_types={c: pa.float64() for c in names}))

    def run():
        for block, n, ncol in blocks:
            table = pc.read_csv(pa.py_buffer(block), **options[ncol])
            assert table.num_rows == n
    return run


def cgpost_read(path):
    def run():
        for _f in read_frames(path):
            pass
    return run


def timed(fn):
    """(wall time, CPU time of this process) of fn(); the CPU time (all threads) is what a
    single-threaded fn's wall time is on an idle core (this machine is shared)."""
    t, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - t, time.process_time() - c


def round_robin(fns, repeats):
    """name -> list of (wall, CPU) times, the functions timed in turn (after one warm-up each)."""
    for fn in fns.values():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            times[name].append(timed(fn))
    return times


def spread(ts, col=0):
    v = [t[col] for t in ts]
    return f"{np.median(v):.3f} s ({min(v):.3f}-{max(v):.3f})"


def both(ts):
    return f"wall {spread(ts)}, CPU {spread(ts, 1)}"


def stacked_sums(atoms, contacts, repeats):
    """(one by one, in stacks) timings of the time average of the run's snapshots on a 351-point
    depth profile (the command's grid here) with the default fields: TimeAverage.add per snapshot,
    and what the command does — snapshots held up to average.STACK_ITEMS particles + contacts and
    summed by TimeAverage.add_stack; and the frames a stack held."""
    import cgpost as cg
    from cgpost import pipeline
    from cgpost.average import STACK_ITEMS

    src = pipeline.DumpSource(atoms, contacts, boundary_types=(2,))
    sel = pipeline.Selection()
    pipeline.scan(src, sel)
    steps = pipeline.select_steps(src, sel)
    snaps = [pipeline.snapshot_from(src, a, c) for a, c in pipeline._frames_in_step(src, set(steps), sel)]
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(0, snaps[0].box.hi[2], 351)), cg.Gaussian(0.25),
                              gravity=(0.4384, 0, -0.8988))
    per = snaps[0].n_particles + len(snaps[0].contacts)
    k = max(1, STACK_ITEMS // per)

    def one_by_one():
        avg = cg.TimeAverage(coarse)
        for s in snaps:
            avg.add(s)

    def stacked():
        avg = cg.TimeAverage(coarse)
        for i in range(0, len(snaps), k):
            assert avg.add_stack(snaps[i:i + k])

    return round_robin({"one by one": one_by_one, "stacks": stacked}, repeats), k


def mda_throughput(path, repeats=3):
    import MDAnalysis as mda

    size = os.path.getsize(path)
    ts = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(repeats):
            t = time.perf_counter()
            u = mda.Universe(path, format="LAMMPSDUMP", additional_columns=["mass", "radius"])
            for _ts in u.trajectory:
                pass
            ts.append(time.perf_counter() - t)
    return size / 1e6 / float(np.median(ts))


def main(argv=None):
    import argparse
    import subprocess

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    rep = args.repeats
    print(f"{rep} repeats, medians (ranges); load average {os.getloadavg()[0]:.2f}")
    with tempfile.TemporaryDirectory() as d:
        for gz in (False, True):
            sub = os.path.join(d, "gz" if gz else "plain")
            os.makedirs(sub)
            a, c = make_run(sub, gz=gz)
            label = "gzip " if gz else "plain"
            for what, path in (("atoms", a), ("contacts", c)):
                size = text_size(path) / 1e6  # MB of text (the unit), also for a gzip file
                fns = {"cgpost": cgpost_read(path)}
                if not gz:
                    fns["pyarrow"] = pyarrow_parse(frame_rows(path))
                ts = round_robin(fns, rep)
                rate = [size / np.median([t[k] for t in ts["cgpost"]]) for k in (0, 1)]
                packed = f" (gzip {os.path.getsize(path) / 1e6:.1f} MB)" if gz else ""
                line = (f"{label}: {what:8s} {size:6.1f} MB of text{packed}: cgpost {both(ts['cgpost'])}: {rate[0]:5.0f} MB/s of wall "
                        f"time, {rate[1]:5.0f} MB/s of CPU time (target >= 200)")
                if not gz:
                    ratio = [np.array([t[k] for t in ts["cgpost"]]) / np.array([t[k] for t in ts["pyarrow"]])
                             for k in (0, 1)]
                    line += (f"\n         pyarrow's CSV parser on the same rows {both(ts['pyarrow'])}; cgpost/pyarrow "
                             f"{np.median(ratio[0]):.2f} ({ratio[0].min():.2f}-{ratio[0].max():.2f}) of wall time, "
                             f"{np.median(ratio[1]):.2f} ({ratio[1].min():.2f}-{ratio[1].max():.2f}) of CPU time "
                             f"(target <= 1.5)")
                print(line)
            if not gz:
                rm = mda_throughput(a)
                print(f"       MDAnalysis LAMMPSDUMP on the same atoms file: {rm:6.1f} MB/s")
                ts, k = stacked_sums(a, c, rep)
                ratio = np.array([t[1] for t in ts["stacks"]]) / np.array([t[1] for t in ts["one by one"]])
                print(f"       the time average's sums of the 100 snapshots (351-point profile, default fields): one by "
                      f"one CPU {spread(ts['one by one'], 1)}, in stacks of {k} (as the command sums them) "
                      f"{spread(ts['stacks'], 1)}; stacks/one by one {np.median(ratio):.2f} "
                      f"({ratio.min():.2f}-{ratio.max():.2f})")
            command = [a, c, "-o", os.path.join(sub, "out.h5"), "--width", "0.25", "--boundary-types", "2",
                       "--gravity", "0.4384,0,-0.8988", "--quiet"]
            for jobs in (1, 2):
                ts = []
                for _ in range(rep if jobs == 1 else 3):
                    ts.append(timed(lambda: cgpost_main(command + ["--jobs", str(jobs)])))  # noqa: B023
                print(f"       end to end in this process, cgpost on 100 snapshots, --jobs {jobs}: wall {spread(ts)}"
                      + (f" (target <= 0.3 s); CPU time of this process {spread(ts, 1)} (both threads: the "
                         f"next frames are parsed while one is coarse-grained)" if jobs == 1 else ""))
            env = dict(os.environ, PYTHONPATH=os.path.join(os.path.dirname(__file__), "..", "src"))
            ts = []
            for _ in range(3):
                t = time.perf_counter()
                proc = subprocess.Popen([sys.executable, "-m", "cgpost.cli", *command], env=env)
                _, status, usage = os.wait4(proc.pid, 0)
                proc.returncode = os.waitstatus_to_exitcode(status)
                assert proc.returncode == 0
                ts.append((time.perf_counter() - t, usage.ru_utime + usage.ru_stime))
            print(f"       end to end as a fresh process (python -m cgpost.cli, start-up included), --jobs 1: "
                  f"{both(ts)}")


if __name__ == "__main__":
    main()
