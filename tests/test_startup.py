"""Start-up: ``import cgpost`` and ``cgpost --version`` import no heavy module (issue 12).

Which modules a fresh interpreter holds is checked, not how long it takes (the time is
benchmarks/bench_startup.py's).  Each heavy module is imported by the code that uses it,
when it does: the checks below also show that using it still works."""
import json
import os
import subprocess
import sys

import pytest

HEAVY = ("scipy", "pyarrow", "pandas", "h5py", "MDAnalysis", "matplotlib", "tqdm", "lammps", "numba")
SRC = os.path.join(os.path.dirname(__file__), "..", "src")


def imported_after(code, **env):
    """The heavy top-level packages in sys.modules of a fresh interpreter after ``code`` (``env``:
    environment variables to set)."""
    probe = (f"import sys, json\ntry:\n    exec({code!r})\nexcept SystemExit:\n    pass\n"
             "print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))")
    env = dict(os.environ, PYTHONPATH=os.path.abspath(SRC) + os.pathsep + os.environ.get("PYTHONPATH", ""), **env)
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, check=True)
    return sorted(set(json.loads(out.stdout.strip().splitlines()[-1])) & set(HEAVY))


@pytest.mark.parametrize("code", [
    "import cgpost",
    "import cgpost; cgpost.__version__; dir(cgpost)",
    "import sys; sys.argv = ['cgpost', '--version']; from cgpost.cli import main; main()",
    "import sys; sys.argv = ['cgpost-lammps', '--version']; from cgpost.lammps_cli import main; main()",
    "import sys; sys.argv = ['cgpost', '--help']; from cgpost.cli import main; main()",
    # the library's light parts: boxes, grids, kernels, snapshots, the registry, the reader's module
    "import cgpost as cg; cg.Box; cg.Grid; cg.Gaussian(0.25); cg.Snapshot; cg.FIELDS; import cgpost.read, cgpost.dumps",
])
def test_no_heavy_import(code):
    assert imported_after(code) == []


def test_each_heavy_module_where_it_is_used(tmp_path):
    """Reading a frame takes the compiled parser from the ahead-of-time module (cgpost._aot, built
    by the session's warm-up): no numba, and never pyarrow or pandas; with the module turned off,
    numba's JIT parser.  Coarse-graining on the compiled loops needs neither numba nor scipy; on
    the reference path it imports scipy.  Writing imports h5py."""
    import numpy as np

    sys.path.insert(0, os.path.dirname(__file__))
    from dumpfiles import write_atoms

    import cgpost as cg
    from cgpost import compiled

    compiled.warm_up()
    box = cg.Box([0, 0, 0], [4, 4, 6], [True, True, False])
    snap = cg.Snapshot(box, ids=np.array([1, 2]), positions=np.array([[2, 2, 1.0], [1, 1, 2.0]]),
                       velocities=np.zeros((2, 3)), masses=np.ones(2), radii=np.full(2, 0.5), types=np.ones(2, int),
                       timestep=0)
    path = tmp_path / "atoms.dump"
    write_atoms(path, [snap], columns=("id", "type", "x", "y", "z", "vx", "vy", "vz", "mass", "radius"))
    code = ("import cgpost as cg, cgpost.read as r\n"
            f"frame = next(r.read_frames({str(path)!r}))\n"
            "assert frame.data.shape == (2, 10)\n")
    assert imported_after(code) == []
    assert imported_after(code, CGPOST_AOT="0") == ["numba", "scipy"]  # numba checks for BLAS: scipy.linalg
    code = ("import cgpost as cg, numpy as np\n"
            "box = cg.Box([0, 0, 0], [4, 4, 6], [True, True, False])\n"
            "s = cg.Snapshot(box, ids=np.array([1]), positions=np.array([[2, 2, 1.0]]), masses=np.ones(1))\n"
            "f = cg.CoarseGrainer(cg.Grid.linspace(z=(0, 6, 7)), cg.Gaussian(0.25), compiled=COMPILED).compute(s)\n"
            "assert f['density'].max() > 0\n")
    assert imported_after(code.replace("COMPILED", "None")) == []
    assert imported_after(code.replace("COMPILED", "False")) == ["scipy"]
    code = ("import cgpost as cg, numpy as np, cgpost.write as w\n"
            "g = cg.Grid.linspace(z=(0, 6, 7))\n"
            f"w.write_fields({str(tmp_path / 'f.h5')!r}, cg.Fields(g, {{'density': np.zeros(7)}}), {{}})\n")
    assert imported_after(code) == ["h5py"]


def test_bare_version_says_what_the_parser_says(capsys):
    """``cgpost --version`` alone is answered before the parser is built: the same line, exit 0."""
    from cgpost import __version__
    from cgpost.cli import build_parser, main

    assert main(["--version"]) == 0
    fast = capsys.readouterr().out
    with pytest.raises(SystemExit) as done:
        build_parser().parse_args(["--version"])
    assert done.value.code == 0
    assert capsys.readouterr().out == fast == f"cgpost {__version__}\n"
    assert main(["--version", "--quiet"]) == 0  # with other words, the parser's own --version
    assert capsys.readouterr().out == fast
