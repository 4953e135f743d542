"""In situ: what cgpost costs per sample of the chute, against LAMMPS's own time.

Run:  python benchmarks/bench_insitu.py [--t-end 2001] [--repeats 3]

Runs ``cgpost-lammps chute`` (the shipped restart at t = 2000, a sample every
25 steps, the default depth profile and fields) in this process, with timers
around its phases:

* LAMMPS: the ``run N pre no post no`` commands between samples, less the
  time spent in cgpost's callback inside them;
* extraction: the callback reading the contacts inside the step
  (``LammpsRun._callback``, which LAMMPS calls with its pointers), and taking
  the snapshot out of LAMMPS (``LammpsRun.snapshot``);
* sums: coarse-graining the snapshot into the time average (``add``, and the
  flush of the last stack of samples before the result), with the
  force-balance check every 100th sample.

Alternately with the compiled loops (forced: ``fields.COMPILED_ABOVE = 0``)
and with the reference path (numba reported unavailable, so every
CoarseGrainer takes ``compiled=False``'s path); medians and ranges over the
repeats, per sample, in wall time and in this process's CPU time (which the
lead's benchmarks on the other core do not inflate as much).  Issue 12's target:
extraction + sums ≤ 0.25 × LAMMPS.

Each round also runs the compiled loops with ``--sum-thread yes`` (the
stacks summed in a thread of their own while LAMMPS runs on): its cost is
the wall time of the main thread's loop per sample beyond LAMMPS's own time
in that run, over that LAMMPS time, printed with LAMMPS's slow-down beside
the thread (its time against the serial run's of the same round).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from contextlib import contextmanager

import numpy as np


@contextmanager
def timers():
    """Patch timers around the phases; yields the dict of accumulated seconds."""
    from cgpost import lammps_cli, lammps_run

    keys = ("run", "callback", "snapshot", "add", "check")
    acc = {**{k: 0.0 for k in keys}, **{"cpu_" + k: 0.0 for k in keys}, "samples": 0}
    run_cls = lammps_run.LammpsRun
    saved = {name: getattr(run_cls, name) for name in ("command", "_callback", "snapshot")}
    saved_add = lammps_cli._Average.add
    saved_check = lammps_cli._BalanceCheck.__call__

    def timed(fn, key, only=None):
        def wrapper(*a, **kw):
            if only is not None and not only(*a, **kw):
                return fn(*a, **kw)
            t, c = time.perf_counter(), time.process_time()
            try:
                return fn(*a, **kw)
            finally:
                acc[key] += time.perf_counter() - t
                acc["cpu_" + key] += time.process_time() - c
        return wrapper

    run_cls.command = timed(saved["command"], "run", only=lambda self, text: text.startswith("run ") and " pre no" in text)
    run_cls._callback = timed(saved["_callback"], "callback")
    run_cls.snapshot = timed(saved["snapshot"], "snapshot")

    def add(self, snap):
        acc["samples"] += 1
        t, c = time.perf_counter(), time.process_time()
        try:
            return saved_add(self, snap)
        finally:
            acc["add"] += time.perf_counter() - t
            acc["cpu_add"] += time.process_time() - c

    saved_result = lammps_cli._Average.result

    def result(self):
        t, c = time.perf_counter(), time.process_time()
        self.flush()  # the samples still held in the last stack: their sums are the samples' too
        acc["add"] += time.perf_counter() - t
        acc["cpu_add"] += time.process_time() - c
        return saved_result(self)

    lammps_cli._Average.add = add
    lammps_cli._Average.result = result
    lammps_cli._BalanceCheck.__call__ = timed(saved_check, "check")
    try:
        yield acc
    finally:
        for name, fn in saved.items():
            setattr(run_cls, name, fn)
        lammps_cli._Average.add = saved_add
        lammps_cli._Average.result = saved_result
        lammps_cli._BalanceCheck.__call__ = saved_check


def one_run(t_end, compiled_loops, sum_thread="no"):
    """Per-sample milliseconds of one ``cgpost-lammps chute`` run (``--sum-thread``)."""
    from cgpost import compiled, fields, lammps_cli

    saved, saved_above = compiled.available, fields.COMPILED_ABOVE
    if compiled_loops:
        fields.COMPILED_ABOVE = 0  # the chute's ~1800 items per sample are below the automatic threshold
    else:
        compiled.available = lambda: False
    try:
        with tempfile.TemporaryDirectory() as tmp, timers() as acc:
            rc = lammps_cli.main(["chute", "--t-end", str(t_end), "-o", os.path.join(tmp, "chute.h5"), "--quiet",
                                  "--sum-thread", sum_thread])
            assert rc == 0
    finally:
        compiled.available, fields.COMPILED_ABOVE = saved, saved_above
    n = acc["samples"]
    out = {"samples": n}
    for clock in ("", "cpu_"):  # wall time, and this process's CPU time (LAMMPS runs on one thread here)
        lammps = (acc[clock + "run"] - acc[clock + "callback"]) / n
        extraction = (acc[clock + "callback"] + acc[clock + "snapshot"]) / n
        sums = (acc[clock + "add"] + acc[clock + "check"]) / n
        out.update({clock + "lammps": lammps * 1e3, clock + "extraction": extraction * 1e3,
                    clock + "callback": acc[clock + "callback"] / n * 1e3,
                    clock + "snapshot": acc[clock + "snapshot"] / n * 1e3, clock + "sums": sums * 1e3,
                    clock + "ratio": (extraction + sums) / lammps,
                    # everything the main thread does per sample: LAMMPS with its callback, the snapshot, the
                    # sums (with --sum-thread, handing a stack over and waiting for the thread), the check
                    clock + "loop": (acc[clock + "run"] + acc[clock + "snapshot"] + acc[clock + "add"]
                                     + acc[clock + "check"]) / n * 1e3})
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--t-end", type=float, default=2001.0, help="end of the window (default 2001: 400 samples)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    one_run(2000.05, True)  # warm-up: the compiled loops loaded, the restart in the page cache
    runs = {True: [], False: []}
    threaded = []
    for _ in range(args.repeats):
        for flag in (True, False):
            runs[flag].append(one_run(args.t_end, flag))
        threaded.append(one_run(args.t_end, True, "yes"))
    target = 0.25
    for flag, label in ((True, "compiled loops"), (False, "reference path")):
        rs = runs[flag]

        def fmt(key, unit=" ms", rs=rs):
            v = np.array([r[key] for r in rs])
            return f"{np.median(v):.2f}{unit} ({v.min():.2f}-{v.max():.2f})"

        for clock, what in (("", "wall time"), ("cpu_", "CPU time")):
            med = float(np.median([r[clock + "ratio"] for r in rs]))
            verdict = "target met" if med <= target else f"target missed by {med / target:.2f}x"
            c = clock
            print(f"{label}, {what}: {rs[0]['samples']} samples per run, {args.repeats} runs; per sample: LAMMPS "
                  f"{fmt(c + 'lammps')}, extraction {fmt(c + 'extraction')} (callback {fmt(c + 'callback')}, snapshot "
                  f"{fmt(c + 'snapshot')}), sums {fmt(c + 'sums')}; (extraction + sums) / LAMMPS {fmt(c + 'ratio', '')} "
                  f"(target <= {target}: {verdict})")
    ratio = np.median([r["sums"] for r in runs[False]]) / np.median([r["sums"] for r in runs[True]])
    print(f"sums, reference / compiled: {ratio:.2f}")
    # --sum-thread yes: the sums on another core while LAMMPS runs on. What the run costs beyond LAMMPS:
    # the main thread's loop per sample less LAMMPS's own time in the same run (extraction, handing the
    # stacks over, waiting for the thread), over that LAMMPS time; and, since a thread beside LAMMPS may
    # slow it down (memory, caches), LAMMPS's time in the threaded run over the serial run's of the
    # same round, and the loop less the serial run's LAMMPS (both across runs: noisier)
    v = lambda key, rs=threaded: np.array([r[key] for r in rs])  # noqa: E731
    within = (v("loop") - v("lammps")) / v("lammps")
    slower = v("lammps") / np.array([s["lammps"] for s in runs[True]])
    across = np.array([(t["loop"] - s["lammps"]) / s["lammps"] for t, s in zip(threaded, runs[True])])
    serial = np.array([(s["loop"] - s["lammps"]) / s["lammps"] for s in runs[True]])
    r = lambda a: f"{np.median(a):.2f} ({a.min():.2f}-{a.max():.2f})"  # noqa: E731
    med = float(np.median(within))
    verdict = "target met" if med <= target else f"target missed by {med / target:.2f}x"
    print(f"compiled loops, --sum-thread yes (cores here: {len(os.sched_getaffinity(0))}), wall time per sample: "
          f"main thread's loop {r(v('loop'))} ms, of it LAMMPS {r(v('lammps'))} ms, extraction {r(v('extraction'))} "
          f"ms, handing over and waiting for the sums {r(v('sums'))} ms; (loop - LAMMPS) / LAMMPS {r(within)} "
          f"(target <= {target}: {verdict}) against {r(serial)} serial; LAMMPS beside the thread / LAMMPS serial "
          f"{r(slower)}; (loop - serial LAMMPS) / serial LAMMPS {r(across)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
