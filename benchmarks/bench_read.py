"""Reading speed and the end-to-end time of cgpost on a 100-snapshot chute run.

Run:  python benchmarks/bench_read.py

Writes a synthetic chute-like run (1000 flow + 48 boundary particles, ~3000
contacts, 100 snapshots; atoms with 13 columns and contacts with 11 columns at
%.17g, as the decks write them) to a temporary folder, then prints, measured
in this process (medians of repeats):

* read throughput (MB/s of file) of cgpost's reader on the atom and contact
  dumps, plain and gzip; the baseline is MDAnalysis's LAMMPSDUMP reader on the
  same atom file (it stores float32 and shifts positions to the box origin,
  so cgpost uses it for selections only); targets >= 50 MB/s;
* the end-to-end time of ``cgpost ATOMS CONTACTS ...`` (depth profile, all
  fields); target < 1 s.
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


def throughput(path, repeats=5):
    size = os.path.getsize(path)
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _f in read_frames(path):
            pass
        ts.append(time.perf_counter() - t)
    return size / 1e6 / float(np.median(ts)), float(np.median(ts))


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


def main():
    with tempfile.TemporaryDirectory() as d:
        for gz in (False, True):
            sub = os.path.join(d, "gz" if gz else "plain")
            os.makedirs(sub)
            a, c = make_run(sub, gz=gz)
            ra, ta = throughput(a)
            rc, tc = throughput(c)
            label = "gzip " if gz else "plain"
            print(f"{label}: atoms {os.path.getsize(a) / 1e6:6.1f} MB at {ra:6.1f} MB/s ({ta:.2f} s); "
                  f"contacts {os.path.getsize(c) / 1e6:6.1f} MB at {rc:6.1f} MB/s ({tc:.2f} s)")
            if not gz:
                rm = mda_throughput(a)
                print(f"       baseline MDAnalysis LAMMPSDUMP on the same atoms file: {rm:6.1f} MB/s; "
                      f"cgpost/MDAnalysis = {ra / rm:.1f}")
            for jobs in (1, 2):
                ts = []
                for _ in range(3):
                    t = time.perf_counter()
                    code = cgpost_main([a, c, "-o", os.path.join(sub, "out.h5"), "--width", "0.25",
                                        "--boundary-types", "2", "--gravity", "0.4384,0,-0.8988", "--quiet",
                                        "--jobs", str(jobs)])
                    ts.append(time.perf_counter() - t)
                    assert code == 0
                print(f"       end to end, cgpost on 100 snapshots, --jobs {jobs}: {np.median(ts):.2f} s "
                      f"(target < 1 s)")


if __name__ == "__main__":
    main()
