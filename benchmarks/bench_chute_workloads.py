"""cgpost end to end on issue 12's own workloads, the paper's chute, beside MercuryCG's figures quoted
from the issue.

Run:  python benchmarks/bench_chute_workloads.py [--repeats 7] [--fresh-repeats 3] [--big] [--big-repeats 3]
                                                 [--no-million]

Issue 12's first table compares cgpost with MercuryCG (the paper authors' C++ code) on "the same
chute data on this machine (101 snapshots, 1050 particles, ≈530 contacts each)".  MercuryCG is not
installed here (and cannot be), so its figures are QUOTED from the issue, never measured by this
script: depth profile, 240 points, end to end 0.52–0.55 s; x–z map, 80×48 points, 0.63 s;
10⁵ particles (tiled), 15 snapshots, 10.1 s and 95 MiB; 10⁶ particles, 2 snapshots, 15.8 s and
826 MiB.  The cgpost figures the issue had then (1.44 s, 7.1 s, 4.5 s/382 MiB, 8.0 s/1500 MiB) are
printed as quoted too, for reference.

The data: the paper's chute (lammps_inputs/chute.in, the authors' bed) continued with LAMMPS (the
PyPI lammps module, through cgpost.lammps_run.LammpsRun, in a child process) from the shipped
restart at t = 2000 for 101 frames every 25 steps (t_end = t + 0.25, sample 0.0025): the atoms,
contacts and floor-wall (OUT.walls, fix wall/gran ... contacts) dumps the deck writes as .gz at
%.17g, decompressed into a temporary folder, so that cgpost reads plain text as MercuryCG did.
Each frame holds 1114 atoms (1000 flow, 114 bed particles of type 2) and ~674 contacts: not the
issue's 1050 particles and ≈530 contacts (the issue does not say which bed it used), so the ratios
against the quoted figures compare slightly different data (6 % more particles, ~27 % more
contacts here) measured on different days.

The workloads (the issue gives neither width nor ranges: these are ours):

  cgpost ATOMS CONTACTS -o OUT.h5 GRID --width 0.25 --boundary-types 2 --wall-contacts WALLS
         --gravity 0.4384,0,-0.8988 --quiet [--fields ...]

  depth profile  GRID = --grid z=0:12:240                       (spacing 0.05 = w/5)
  x–z map        GRID = --grid x=0:19.75:80 --grid z=0:11.75:48  (spacing 0.25 = w)

each with two field sets: (a) MercuryCG's own, CGFields::StandardFields (MercuryDPM's
Kernel/CG/Fields/StandardFields.h: volume fraction, density, momentum, momentum flux, contact stress
— flow–flow and with walls or fixed particles, branch to the contact point — and interaction force
density): ``--fields volume_fraction,density,momentum,stress_kinetic,stress_contact,stress_boundary,ifd``;
(b) cgpost's default fields (no --fields: these add the extended stress, fabric, temperature,
pressure, friction coefficient, ...).  Only (a) is like for like, so only (a) gets MercuryCG's
figure and the ratio MercuryCG/cgpost (> 1: cgpost faster).

Two modes, each timed round-robin over the four (workload, set) pairs:

* in this process: ``cgpost.cli.main([...])`` after one untimed call of each pair (the compiled loops
  loaded, files in the page cache), --repeats times; wall time (perf_counter) and CPU time
  (time.process_time: this process, all threads — the reader's thread parses ahead);
* a fresh process: ``sys.executable -m cgpost.cli ...`` (start-up included, as MercuryCG's figure
  is a whole run of its program), after one untimed run of each pair, --fresh-repeats times; wall,
  CPU (the child's user + system time, from os.wait4) and peak resident memory (ru_maxrss).  The
  child is forked by a tiny launcher process (python -S, importing only os, sys and time): Linux
  carries the parent's peak RSS over into a child's ru_maxrss across exec, so a child of this
  process itself would report this process's peak instead of its own.  Each fresh run on the
  ahead-of-time module (cgpost._aot, the default) alternates with one on numba's JIT loops
  (CGPOST_AOT=0, loaded from numba's cache), and their ratio is printed.

cgpost is the one in this checkout's src/ (put first on sys.path and on the children's PYTHONPATH).
The output file is removed before every call (cgpost would overwrite it; removing it keeps every
call's work the same).  Every timed output is checked to hold the fields asked for.

--big adds the issue's rows 3 and 4: the chute's frames tiled in x and y (ids offset per tile; a
contact that crossed the periodic border joins the partner's copy in the neighbouring tile, so
branch vectors and forces are the tile's; the wall dump's rows too, contact points moved with their
tile; the box scaled) and written as dump text at %.17g: 9×10 tiles (100 260 particles), the first
15 frames, and 30×30 tiles (1 002 600 particles), the first 2 frames; depth profile, set (a), a
fresh process, --big-repeats times: wall, CPU and peak RSS against the issue's 10.1 s/95 MiB and
15.8 s/826 MiB (quoted).  --no-million leaves out the 10⁶ case.  Prints how long writing the
files took.

Medians (ranges) over the repeats; the machine is shared and noisy (±10–15 %): the load average is
printed at the start and the end.
"""
from __future__ import annotations

import argparse
import gzip
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
SRC = os.path.abspath(os.path.join(HERE, "..", "src"))
sys.path.insert(0, SRC)

from cgpost.cli import main as cgpost_main  # noqa: E402

MERCURY_FIELDS = "volume_fraction,density,momentum,stress_kinetic,stress_contact,stress_boundary,ifd"
GRAVITY = "0.4384,0,-0.8988"
WIDTH = "0.25"
WORKLOADS = {
    "depth profile, 240 points": ["--grid", "z=0:12:240"],
    "x–z map, 80×48 points": ["--grid", "x=0:19.75:80", "--grid", "z=0:11.75:48"],
}
SETS = {
    "(a) MercuryCG's StandardFields": ["--fields", MERCURY_FIELDS],
    "(b) cgpost's default fields": [],
}
# Quoted from issue 12's first table (MercuryCG's wall times, a range where the issue gives one; and
# cgpost's of then).  Not measured by this script.
QUOTED = {
    "depth profile, 240 points": dict(mercury=(0.52, 0.55), cgpost_then="1.44 s"),
    "x–z map, 80×48 points": dict(mercury=(0.63, 0.63), cgpost_then="7.1 s"),
}
QUOTED_BIG = {
    "1e5": dict(mercury_s=10.1, mercury_mib=95, cgpost_then="4.5 s, 382 MiB"),
    "1e6": dict(mercury_s=15.8, mercury_mib=826, cgpost_then="8.0 s, 1500 MiB"),
}

GENERATE = """
import sys
from cgpost.lammps_run import LammpsRun, SHIPPED_RESTART, shipped_restart_time
t0 = shipped_restart_time()
run = LammpsRun("chute.in", {"t_avg": t0, "t_end": t0 + 0.25, "sample": 0.0025, "restart": str(SHIPPED_RESTART),
                             "dump": "yes", "out": sys.argv[1]})
run.run_deck()
run.close(complete=True)
"""

# Forks the command, waits for it and prints its wall time, CPU time (user + system), peak resident
# memory (KiB) and exit status as the last line of its stdout.  It is small (python -S, no imports
# but os, sys, time), so the child's ru_maxrss starts from ~10 MB, not from this benchmark's peak.
LAUNCHER = """
import os, sys, time
t = time.perf_counter()
pid = os.fork()
if pid == 0:
    try:
        os.execv(sys.argv[1], sys.argv[1:])
    finally:
        os._exit(127)
_, status, ru = os.wait4(pid, 0)
wall = time.perf_counter() - t
sys.stdout.write("\\nLAUNCHER %r %r %d %d\\n" % (wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss,
                                              os.waitstatus_to_exitcode(status)))
"""


def child_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = SRC + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


# --- the data --------------------------------------------------------------------------------------

def build_chute(folder):
    """The chute's 101 frames (atoms, contacts, walls) as plain text in ``folder``; returns the paths
    and the seconds LAMMPS took."""
    prefix = os.path.join(folder, "chute")
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", GENERATE, prefix], check=True, env=child_env(), cwd=folder,
                   stdout=subprocess.DEVNULL)
    took = time.perf_counter() - t
    paths = {}
    for kind in ("atoms", "contacts", "walls"):
        paths[kind] = prefix + "." + kind
        with gzip.open(paths[kind] + ".gz", "rb") as src, open(paths[kind], "wb") as dst:
            shutil.copyfileobj(src, dst, 1 << 24)
        os.unlink(paths[kind] + ".gz")
    return paths, took


def read_dump(path, n_frames=None):
    """The frames of a plain dump (custom or local) as (timestep, box flags, [(lo, hi)] * 3, column
    names, rows as float64 (n, k)); ids and types are exact in float64."""
    with open(path, "rb") as f:
        lines = f.read().split(b"\n")
    frames, i = [], 0
    while i < len(lines) - 1 and (n_frames is None or len(frames) < n_frames):
        assert lines[i].startswith(b"ITEM: TIMESTEP"), (path, i)
        step = int(lines[i + 1])
        n = int(lines[i + 3])
        flags = lines[i + 4].split()[3:]
        bounds = [tuple(float(v) for v in lines[i + 5 + a].split()[:2]) for a in range(3)]
        names = [c.decode() for c in lines[i + 8].split()[2:]]
        rows = np.array(b" ".join(lines[i + 9:i + 9 + n]).split(), dtype=np.float64).reshape(n, len(names))
        frames.append((step, [f.decode() for f in flags], bounds, names, rows))
        i += 9 + n
    return frames


def describe(paths):
    atoms = read_dump(paths["atoms"])
    contacts = read_dump(paths["contacts"])
    walls = read_dump(paths["walls"])
    types = atoms[0][4][:, 1]
    touching = sum(int((w[4][:, 1] != 0).sum()) for w in walls)
    m = np.array([len(c[4]) for c in contacts])
    mb = {k: os.path.getsize(p) / 1e6 for k, p in paths.items()}
    return (f"{len(atoms)} frames, steps {atoms[0][0]}-{atoms[-1][0]}; {len(types)} atoms a frame "
            f"({int((types == 1).sum())} flow, {int((types == 2).sum())} bed of type 2); contacts a frame "
            f"{m.mean():.0f} ({m.min()}-{m.max()}); wall contacts in all frames: {touching}; text: atoms "
            f"{mb['atoms']:.1f} MB, contacts {mb['contacts']:.1f} MB, walls {mb['walls']:.1f} MB"), len(atoms)


def _fmt(names, ints):
    return " ".join("%d" if c in ints else "%.17g" for c in names)


def write_frame(f, step, kind, flags, bounds, names, rows, ints):
    f.write(f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF {kind}\n{len(rows)}\nITEM: BOX BOUNDS {' '.join(flags)}\n")
    for lo, hi in bounds:
        f.write(f"{lo:.17g} {hi:.17g}\n")
    f.write(f"ITEM: {'ATOMS' if kind == 'ATOMS' else 'ENTRIES'} {' '.join(names)}\n")
    row = _fmt(names, ints) + "\n"
    for s in range(0, len(rows), 20000):  # one % per chunk of rows, not one per row
        block = rows[s:s + 20000]
        f.write((row * len(block)) % tuple(block.ravel().tolist()))


def tile_frames(paths, folder, nx, ny, n_frames):
    """The first ``n_frames`` frames tiled nx × ny in x and y (see the module docstring), written as
    plain dumps at %.17g in ``folder``; returns the paths and the number of particles."""
    atoms = read_dump(paths["atoms"], n_frames)
    contacts = read_dump(paths["contacts"], n_frames)
    walls = read_dump(paths["walls"], n_frames)
    out = {k: os.path.join(folder, f"tiled{nx}x{ny}.{k}") for k in paths}
    tiles = [(a, b) for b in range(ny) for a in range(nx)]
    with open(out["atoms"], "w") as fa, open(out["contacts"], "w") as fc, open(out["walls"], "w") as fw:
        for (step, flags, bounds, an, A), (cstep, _, _, cn, C), (wstep, _, _, wn, W) in zip(atoms, contacts, walls):
            assert step == cstep == wstep
            L = np.array([hi - lo for lo, hi in bounds])
            big = [(bounds[0][0], bounds[0][0] + nx * L[0]), (bounds[1][0], bounds[1][0] + ny * L[1]), bounds[2]]
            ids = A[:, an.index("id")].astype(np.int64)
            off = int(ids.max())
            where = np.full(off + 1, -1, np.int64)
            where[ids] = np.arange(len(ids))
            xy = A[:, [an.index("x"), an.index("y")]]
            i1 = where[C[:, cn.index("id1")].astype(np.int64)]
            i2 = where[C[:, cn.index("id2")].astype(np.int64)]
            assert (i1 >= 0).all() and (i2 >= 0).all()
            # the tile of id2's image nearest id1: the contact crossed the periodic border there
            shift = np.round((xy[i1] - xy[i2]) / L[:2]).astype(np.int64)
            touching = W[:, 1] != 0  # f_ID[1]: 1 where the atom touches the wall; [5..7] the contact point
            rows_a, rows_c, rows_w = [], [], []
            for a, b in tiles:
                t = a + nx * b
                R = A.copy()
                R[:, an.index("id")] += t * off
                R[:, an.index("x")] += a * L[0]
                R[:, an.index("y")] += b * L[1]
                rows_a.append(R)
                R = C.copy()
                R[:, cn.index("id1")] += t * off
                R[:, cn.index("id2")] += (((a + shift[:, 0]) % nx) + nx * ((b + shift[:, 1]) % ny)) * off
                rows_c.append(R)
                R = W.copy()
                R[:, 0] += t * off
                R[touching, 5] += a * L[0]
                R[touching, 6] += b * L[1]
                rows_w.append(R)
            write_frame(fa, step, "ATOMS", flags, big, an, np.concatenate(rows_a), ("id", "type"))
            write_frame(fc, step, "ENTRIES", flags, big, cn, np.concatenate(rows_c), ("id1", "id2"))
            write_frame(fw, step, "ATOMS", flags, big, wn, np.concatenate(rows_w), ("id",))
    return out, len(atoms[0][4]) * len(tiles)


def tiling_check(paths, folder):
    """The largest difference between the fields of 3 × 2 tiles of the first 3 frames and the tile's own
    (depth profile, default fields), relative to each field's largest value."""
    import h5py

    sub = os.path.join(folder, "check")
    os.makedirs(sub)
    tiled, _ = tile_frames(paths, sub, 3, 2, 3)
    res = {}
    for name, p in (("tile", paths), ("tiled", tiled)):
        out = os.path.join(sub, name + ".h5")
        step = read_dump(p["atoms"], 3)[-1][0]
        assert cgpost_main(command(p, out, WORKLOADS["depth profile, 240 points"], []) + ["--steps", f":{step}"]) == 0
        with h5py.File(out, "r") as f:
            assert int(f.attrs["n_snapshots"]) == 3
            res[name] = {k: f[k][()] for k in f if k != "friction_coefficient" and f[k].dtype.kind == "f"}
    shutil.rmtree(sub)
    a, b = res["tile"], res["tiled"]
    assert a.keys() == b.keys()
    return max(float(np.nanmax(np.abs(a[k] - b[k])) / max(float(np.nanmax(np.abs(a[k]))), 1e-300)) for k in a)


# --- the runs --------------------------------------------------------------------------------------

def command(paths, out, grid, fields):
    return [paths["atoms"], paths["contacts"], "-o", out, *grid, "--width", WIDTH, "--boundary-types", "2",
            "--wall-contacts", paths["walls"], "--gravity", GRAVITY, "--quiet", *fields]


def check_output(out, fields):
    import h5py

    want = MERCURY_FIELDS.split(",") if fields else ["density", "stress", "stress_extended", "fabric",
                                                      "temperature"]
    with h5py.File(out, "r") as f:
        missing = [k for k in want if k not in f]
        n = int(f.attrs["n_snapshots"])
    if missing:
        raise RuntimeError(f"{out}: fields {missing} missing")
    return n


def in_process(argv, out, fields):
    if os.path.exists(out):
        os.unlink(out)
    t, c = time.perf_counter(), time.process_time()
    code = cgpost_main(list(argv))
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    if code != 0:
        raise RuntimeError(f"cgpost {' '.join(argv)} exited with {code}")
    check_output(out, fields)
    return wall, cpu, None


def fresh(argv, out, fields, jit=False):
    """(wall, CPU, peak RSS in MiB) of ``python -m cgpost.cli ARGV`` run by the launcher; ``jit``:
    with the ahead-of-time module turned off (CGPOST_AOT=0: numba's JIT loops from its cache)."""
    if os.path.exists(out):
        os.unlink(out)
    env = dict(child_env(), CGPOST_AOT="0") if jit else child_env()
    proc = subprocess.run([sys.executable, "-S", "-c", LAUNCHER, sys.executable, "-m", "cgpost.cli", *argv],
                          env=env, stdout=subprocess.PIPE, text=True, check=True)
    tag, wall, cpu, rss, code = proc.stdout.strip().splitlines()[-1].split()
    assert tag == "LAUNCHER"
    if int(code) != 0:
        raise RuntimeError(f"python -m cgpost.cli {' '.join(argv)} exited with {code}")
    check_output(out, fields)
    return float(wall), float(cpu), int(rss) / 1024


def round_robin(run, cases, repeats):
    """key -> list of (wall, CPU, RSS) of ``run(argv, out, fields)``, one untimed call of each case
    first, then ``repeats`` rounds over the cases in turn."""
    for argv, out, fields in cases.values():
        run(argv, out, fields)
    times = {k: [] for k in cases}
    for _ in range(repeats):
        for k, (argv, out, fields) in cases.items():
            times[k].append(run(argv, out, fields))
    return times


def med(ts, col, unit="s", digits=3):
    v = np.array([t[col] for t in ts])
    return f"{np.median(v):.{digits}f} {unit} ({v.min():.{digits}f}-{v.max():.{digits}f})"


def ratio(quoted, ts, col):
    m = float(np.median([t[col] for t in ts]))
    lo, hi = quoted[0] / m, quoted[1] / m
    return f"{lo:.2f}" if abs(hi - lo) < 0.005 else f"{lo:.2f}-{hi:.2f}"


def quoted_range(q):
    return f"{q[0]:.2f} s" if q[0] == q[1] else f"{q[0]:.2f}-{q[1]:.2f} s"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=7, help="timed calls in this process per case (default 7)")
    ap.add_argument("--fresh-repeats", type=int, default=3, help="timed fresh processes per case (default 3)")
    ap.add_argument("--big", action="store_true", help="also the issue's 10^5 and 10^6 particle rows")
    ap.add_argument("--big-repeats", type=int, default=3, help="fresh processes per big case (default 3)")
    ap.add_argument("--no-million", action="store_true", help="with --big: leave out the 10^6 case")
    args = ap.parse_args(argv)
    import cgpost

    print(f"cgpost {cgpost.__version__} from {os.path.dirname(cgpost.__file__)}; {sys.executable}; "
          f"load average {os.getloadavg()[0]:.2f}")
    print("MercuryCG is not installed here: its figures are QUOTED from issue 12 (its first table), not measured.")
    with tempfile.TemporaryDirectory(prefix="bench_chute_") as d:
        paths, took = build_chute(d)
        summary, n_frames = describe(paths)
        print(f"data: LAMMPS chute.in from the shipped restart, {took:.1f} s; {summary}")
        print(f"common options: --width {WIDTH} --boundary-types 2 --wall-contacts WALLS --gravity {GRAVITY} "
              f"--quiet (width and grids ours: the issue gives neither)")
        cases = {}
        for w, grid in WORKLOADS.items():
            for s, fields in SETS.items():
                out = os.path.join(d, "out.h5")
                cases[(w, s)] = (command(paths, out, grid, fields), out, bool(fields))
        argv_, out, fields = next(iter(cases.values()))
        if cgpost_main(list(argv_)) != 0 or check_output(out, fields) != n_frames:
            raise RuntimeError("cgpost did not average the run's every frame")
        t_in = round_robin(in_process, cases, args.repeats)
        # fresh processes on the ahead-of-time module and on numba's JIT loops, alternated: the ratio
        # of the two is the steadier figure on this shared machine
        both = {**cases, **{(w, s, "jit"): c for (w, s), c in cases.items()}}
        t_both = {k: [] for k in both}
        for argv, out, fields in cases.values():
            fresh(argv, out, fields)
            fresh(argv, out, fields, jit=True)
        for _ in range(args.fresh_repeats):
            for k, (argv, out, fields) in both.items():
                t_both[k].append(fresh(argv, out, fields, jit=len(k) == 3))
        t_fresh = {k: v for k, v in t_both.items() if len(k) == 2}
        t_jit = {k[:2]: v for k, v in t_both.items() if len(k) == 3}
        for w, grid in WORKLOADS.items():
            q = QUOTED[w]
            print(f"\n{w} ({' '.join(grid)}), {n_frames} snapshots, end to end; issue 12 (quoted): MercuryCG "
                  f"{quoted_range(q['mercury'])}, cgpost then {q['cgpost_then']}")
            for s, fields in SETS.items():
                a, b = t_in[(w, s)], t_fresh[(w, s)]
                print(f"  {s}" + (f" (--fields {MERCURY_FIELDS})" if fields else " (no --fields)"))
                print(f"    in this process ({len(a)} runs): wall {med(a, 0)}, CPU {med(a, 1)}")
                print(f"    fresh process   ({len(b)} runs): wall {med(b, 0)}, CPU {med(b, 1)}, "
                      f"peak RSS {med(b, 2, 'MiB', 0)}; fresh minus in this process (start-up: imports, "
                      f"the compiled loops' module): wall {np.median([t[0] for t in b]) - np.median([t[0] for t in a]):.3f} s")
                j = t_jit[(w, s)]
                r = np.array([t[0] for t in b]) / np.array([t[0] for t in j])
                print(f"    fresh, JIT loops ({len(j)} runs, CGPOST_AOT=0, alternated with the above): wall {med(j, 0)}, "
                      f"peak RSS {med(j, 2, 'MiB', 0)}; ahead-of-time/JIT {np.median(r):.2f} ({r.min():.2f}-{r.max():.2f})")
                if fields:
                    print(f"    MercuryCG (quoted) {quoted_range(q['mercury'])}; MercuryCG/cgpost (> 1: cgpost faster): "
                          f"in this process {ratio(q['mercury'], a, 0)} of wall, {ratio(q['mercury'], a, 1)} of CPU "
                          f"time; fresh process {ratio(q['mercury'], b, 0)} of wall, {ratio(q['mercury'], b, 1)} "
                          f"of CPU time")
        if args.big:
            print(f"\ncheck of the tiling: {tiling_check(paths, d):.1e} (the largest difference between the fields of "
                  f"3x2 tiles and the tile's own, first 3 frames, default fields on the depth profile, relative to "
                  f"each field's largest value; friction coefficient, a ratio, left out)")
            big = [("1e5", 9, 10, 15)] + ([] if args.no_million else [("1e6", 30, 30, 2)])
            for key, nx, ny, frames in big:
                q = QUOTED_BIG[key]
                sub = os.path.join(d, key)
                os.makedirs(sub)
                t = time.perf_counter()
                tiled, n = tile_frames(paths, sub, nx, ny, frames)
                wrote = time.perf_counter() - t
                mb = sum(os.path.getsize(p) for p in tiled.values()) / 1e6
                out = os.path.join(sub, "out.h5")
                argv_ = command(tiled, out, WORKLOADS["depth profile, 240 points"], SETS["(a) MercuryCG's StandardFields"])
                ts = [fresh(argv_, out, True) for _ in range(args.big_repeats)]
                print(f"\n{n:,} particles ({nx}x{ny} tiles of the chute), {frames} snapshots, depth profile, set (a), "
                      f"fresh process; files {mb:,.0f} MB of text, written in {wrote:.1f} s")
                print(f"    cgpost ({len(ts)} runs): wall {med(ts, 0, digits=2)}, CPU {med(ts, 1, digits=2)}, "
                      f"peak RSS {med(ts, 2, 'MiB', 0)}")
                mw = float(np.median([t_[0] for t_ in ts]))
                mc = float(np.median([t_[1] for t_ in ts]))
                mr = float(np.median([t_[2] for t_ in ts]))
                print(f"    issue 12 (quoted): MercuryCG {q['mercury_s']} s, {q['mercury_mib']} MiB; cgpost then "
                      f"{q['cgpost_then']}. MercuryCG/cgpost: {q['mercury_s'] / mw:.2f} of wall, "
                      f"{q['mercury_s'] / mc:.2f} of CPU time; cgpost/MercuryCG peak memory "
                      f"{mr / q['mercury_mib']:.2f}")
                shutil.rmtree(sub)
    print(f"\nload average at the end {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
