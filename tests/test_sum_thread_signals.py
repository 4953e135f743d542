"""Signals at seeded random moments over whole ``cgpost-lammps chute`` runs with the sum thread on
(its console entry point, cgpost._entry): every run ends with the one interruption line and 130/143
and no file, or completes (exit 0, the output and nothing else) — never a traceback, another code, a
hang or a leftover file, whether the signal comes in the imports, in LAMMPS, while the main thread
waits for the thread (stacks of one sample) or while the thread sums.  The moments count from the
installation of the handlers (as in test_hostile)."""
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import time

import pytest

from test_hostile import _handlers_installed

ROOT = Path(__file__).resolve().parents[1]
RUN = ("import sys, cgpost._entry as e\n"
       "import os\n"
       "if os.environ.get('CG_STACK'):\n"
       "    import importlib.abc, importlib.machinery\n"
       "    class Patch(importlib.abc.MetaPathFinder):  # STACK_ITEMS set as cgpost.lammps_cli is imported\n"
       "        def find_spec(self, name, path, target=None):\n"
       "            if name != 'cgpost.lammps_cli':\n"
       "                return None\n"
       "            sys.meta_path.remove(self)\n"
       "            spec = importlib.machinery.PathFinder.find_spec(name, path)\n"
       "            run = spec.loader.exec_module\n"
       "            def exec_module(module):\n"
       "                run(module)\n"
       "                module.STACK_ITEMS = int(os.environ['CG_STACK'])\n"
       "            spec.loader.exec_module = exec_module\n"
       "            return spec\n"
       "    sys.meta_path.insert(0, Patch())\n"
       "sys.exit(e.lammps_main())\n")


@pytest.mark.parametrize("stack", [None, 1])
def test_signals_at_random_moments_with_the_sum_thread(tmp_path, stack):
    rng = random.Random(12 if stack is None else 13)
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    if stack is not None:
        env["CG_STACK"] = str(stack)
    seen = []
    for k in range(5):
        work = tmp_path / f"r{k}"
        work.mkdir()
        sig = rng.choice([signal.SIGINT, signal.SIGTERM])
        proc = subprocess.Popen([sys.executable, "-c", RUN, "chute", "--t-end", "2000.4", "-o", "c.h5", "--quiet",
                                 "--sum-thread", "yes"], cwd=work, env=env, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)
        # from the handlers' installation on (before it, the interpreter's own start: not covered)
        while not _handlers_installed(proc.pid) and proc.poll() is None:
            time.sleep(0.0005)
        try:
            proc.communicate(timeout=rng.uniform(0.0, 2.7))
        except subprocess.TimeoutExpired:
            proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)  # a hang fails here
        left = sorted(p.name for p in work.iterdir())
        lines = err.splitlines()
        if proc.returncode == 0:
            assert left == ["c.h5"] and lines == [], (proc.returncode, err)
        else:
            assert proc.returncode == 128 + sig, (sig, proc.returncode, err)
            assert lines == [f"cgpost-lammps: error: interrupted by {sig.name}; no output written"], err
            assert left == [], left
        seen.append(proc.returncode)
    assert any(code != 0 for code in seen), seen  # the signals did land inside runs
