"""The ahead-of-time module of the compiled loops (cgpost._aot): the JIT functions' own numbers, bit
for bit; its argument check sends what it cannot take to the JIT functions; a fresh process runs on
it without importing numba; where it cannot be built, the JIT loops serve; concurrent first uses
build it once."""
import os
import subprocess
import sys

import numpy as np
import pytest
from systems import random_system

import cgpost as cg
from cgpost import _aot, compiled

ROOT = __file__.rsplit("/tests/", 1)[0]


def _jit_functions():
    return _aot.jit_functions()


def test_the_module_is_built_and_in_use():
    """CI's machine has a C compiler: the module must build there (else every test below would test
    the JIT loops twice)."""
    compiled.warm_up()
    module = _aot.load()
    assert module is not None, _aot.reason
    assert os.path.exists(module.__file__) and os.path.basename(module.__file__).startswith(_aot.key())
    assert compiled._functions()["paths"].__globals__["_aot"] is module.paths


def test_signatures_are_the_jit_functions_own(monkeypatch):
    """Each declared signature is the one the callers give the JIT function: warm_up run through
    the JIT functions compiles exactly these (a caller that changed a type would show here, and in
    the FALLBACKS of the runs below)."""
    from numba.core import types

    monkeypatch.setattr(compiled, "_JIT", _jit_functions())
    compiled.warm_up()
    for mod, names in _aot.SIGNATURES.items():
        for name, spec in names.items():
            dispatcher = compiled._JIT[name]
            args = tuple(_aot._numba_type(t) for t in spec.split(" -> ")[0].split())
            assert args in dispatcher.signatures, (name, dispatcher.signatures)
            ret = spec.split(" -> ")[1]
            expected = types.none if ret == "-" else _aot._numba_type(ret)
            assert dispatcher.overloads[args].signature.return_type == expected, name


def _runs():
    """Fields of generated snapshots on every compiled path: depth profile (grouped and not), x–z
    map (the plane loop, walls, boundary particles), a 3D grid (the generic loop), gradients."""
    snap, g = random_system(seed=11, n_flow=400)
    # the coarse profile groups the points of one window start (the grouped products: BLAS)
    grids = {"depth": cg.Grid.linspace(z=(-1, 9, 121)), "depth, grouped": cg.Grid.linspace(z=(-1, 9, 11)),
             "xz": cg.Grid.linspace(x=(0, 4, 17), z=(-1, 9, 41)),
             "xyz": cg.Grid.linspace(x=(0, 4, 5), y=(0, 4, 5), z=(0, 8, 9))}
    out = {}
    for name, grid in grids.items():
        for kernel in (cg.Gaussian(0.25), cg.Lucy(0.6)):
            cgr = cg.CoarseGrainer(grid, kernel, gravity=g, compiled=True)
            out[name, kernel.name] = cgr.compute(snap)
    return out


def test_results_are_the_jit_functions_bit_for_bit(monkeypatch):
    """The module's functions call the @jit functions compiled with their own options: the same
    instructions, so the same bits, on every field of every path."""
    _aot.FALLBACKS.clear()
    monkeypatch.setattr(compiled, "_JIT", compiled._build())
    assert _aot.load() is not None
    a = _runs()
    assert _aot.FALLBACKS == {}  # every call matched its signature
    monkeypatch.setattr(compiled, "_JIT", _jit_functions())
    b = _runs()
    n = 0
    for key in a:
        for field in a[key]:
            np.testing.assert_array_equal(np.asarray(a[key][field]), np.asarray(b[key][field]), err_msg=str(key))
            n += 1
    assert n >= 8 * 15  # eight runs of the default fields


def test_a_dump_run_makes_no_call_the_module_cannot_take(tmp_path):
    """The reader's parser and every loop of whole ``cgpost`` runs on dump files (depth profile,
    x–z map, 3D grid, velocity gradient), through the module only: no call went to the JIT."""
    from cgpost import cli, read
    from cgpost.dump_write import DumpFiles

    files = DumpFiles(str(tmp_path / "run"))
    for seed in range(3):
        snap, g = random_system(seed=seed, n_flow=300)
        snap.timestep = seed
        files.write(snap, snap.contacts, {})
    atoms, contacts = files.close()[:2]
    _aot.FALLBACKS.clear()
    read._PARSER = None  # the parser taken afresh, as a new process would
    for i, grid in enumerate((["--grid", "z=-1:9:101"], ["--grid", "x=0:6:25", "--grid", "z=-1:9:41"],
                              ["--grid", "x=0:6:4", "--grid", "y=0:5:4", "--grid", "z=0:8:9"])):
        out = str(tmp_path / f"f{i}.h5")
        assert cli.main([atoms, contacts, "-o", out, *grid, "--width", "0.25", "--boundary-types", "2",
                         "--gravity", "0.3,0,-1", "--quiet"]) in (0, None)
        assert os.path.getsize(out) > 0
    assert compiled.loaded() is not None and _aot.FALLBACKS == {}


def test_arguments_it_cannot_take_go_to_the_jit_function():
    """Another dtype, layout, number of dimensions, a read-only output or a float for an integer:
    the module would read the bytes as the declared type; the check sends the call to the JIT
    function instead, which gives its own result."""
    f = _aot.guarded(_aot.load())
    jit = _jit_functions()
    rng = np.random.default_rng(0)
    box_lo, box_len, periodic = np.zeros(3), np.array([2.0, 3.0, 4.0]), np.array([True, True, False])
    r = rng.normal(size=(50, 3)) * 5
    expected = np.empty_like(r)
    jit["wrap"](r, box_lo, box_len, periodic, expected)
    bad_inputs = [np.asfortranarray(r), r.astype(np.float32), r[::2], r.T.copy().T]
    for bad in bad_inputs:
        _aot.FALLBACKS.clear()
        out = np.empty(bad.shape)
        f["wrap"](bad, box_lo, box_len, periodic, out)
        ref = np.empty(bad.shape)
        jit["wrap"](bad, box_lo, box_len, periodic, ref)
        np.testing.assert_array_equal(out, ref)
        if not (bad.dtype == np.float64 and bad.flags.c_contiguous):
            assert _aot.FALLBACKS == {"wrap": 1}
    _aot.FALLBACKS.clear()
    out = np.empty_like(r)
    f["wrap"](r, box_lo, box_len, periodic, out)
    assert _aot.FALLBACKS == {}
    np.testing.assert_array_equal(out, expected)
    frozen = np.empty_like(r)
    frozen.flags.writeable = False
    with pytest.raises(Exception, match="readonly"):  # numba's own refusal to write into a read-only array
        f["wrap"](r, box_lo, box_len, periodic, frozen)
    assert _aot.FALLBACKS == {"wrap": 1}
    _aot.FALLBACKS.clear()
    buf = np.frombuffer(bytearray(b"1 2.5\n3 4\n"), np.uint8)
    out = np.zeros((2, 2))
    assert f["parse_rows"](buf, 0, 2.0, 2, out, 0) == jit["parse_rows"](buf, 0, 2.0, 2, np.zeros((2, 2)), 0)
    assert _aot.FALLBACKS == {"parse_rows": 1}


def test_a_fresh_process_runs_without_numba():
    """The point of the module: a command's process imports it, not numba, nor scipy.sparse or
    scipy.linalg (the depth profile's BLAS is loaded without it: blas_without_scipy_linalg), and
    still takes the compiled loops for a small job; the fields are the JIT loops' (the same as in
    this process, where the tests' imports made numba's usual BLAS import)."""
    code = ("import sys; sys.path.insert(0, 'tests'); import numpy as np; import cgpost as cg; "
            "from systems import random_system; from cgpost import compiled; s, g = random_system(seed=2, n_flow=400); "
            "a = cg.CoarseGrainer(cg.Grid.linspace(x=(0, 4, 9), z=(-1, 9, 101)), cg.Gaussian(0.25), gravity=g).compute(s); "
            "b = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 11)), cg.Gaussian(0.25), gravity=g).compute(s); "
            "print(compiled.loaded() is not None, 'numba' in sys.modules, 'scipy.sparse' in sys.modules, "
            "'scipy.linalg' in sys.modules, 'scipy.linalg.cython_blas' in sys.modules); "
            "np.save(sys.argv[1], np.r_[a['stress'].ravel(), b['stress'].ravel(), b['density'].ravel()])")
    import tempfile

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "f.npy")
        out = subprocess.run([sys.executable, "-c", code, path], capture_output=True, text=True, check=True, cwd=ROOT)
        assert out.stdout.split() == ["True", "False", "False", "False", "True"], out.stderr
        got = np.load(path)
    s, g = random_system(seed=2, n_flow=400)
    a = cg.CoarseGrainer(cg.Grid.linspace(x=(0, 4, 9), z=(-1, 9, 101)), cg.Gaussian(0.25), gravity=g).compute(s)
    b = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 11)), cg.Gaussian(0.25), gravity=g).compute(s)
    np.testing.assert_array_equal(got, np.r_[a["stress"].ravel(), b["stress"].ravel(), b["density"].ravel()])


def test_where_it_cannot_be_built_the_jit_loops_serve(monkeypatch, tmp_path):
    """No compiler, no pycc, a read-only folder: load() gives None and why; the loops are the JIT
    functions, with the same numbers."""
    monkeypatch.setenv("CGPOST_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(_aot, "_MODULE", None)

    def no_compiler(name, where):
        raise OSError("no C compiler (cc) on this machine")

    monkeypatch.setattr(_aot, "build", no_compiler)
    assert _aot.load() is None
    assert "no C compiler" in _aot.reason
    functions = compiled._build()
    assert functions["wrap"] is _jit_functions()["wrap"]
    monkeypatch.setenv("CGPOST_AOT", "0")
    assert _aot.load() is None and "CGPOST_AOT=0" in _aot.reason
    assert not any(p.endswith(".so") for p in os.listdir(tmp_path / "cache"))


def test_the_key_names_what_the_module_was_built_from(monkeypatch):
    """Another source, numba, numpy, Python or CPU is another module: a stale one is never imported."""
    k = _aot.key()
    assert k == _aot.key() and k.startswith("_cgpost_loops_")
    monkeypatch.setattr(_aot, "_cpu", lambda: "another CPU")
    assert _aot.key() != k
    monkeypatch.undo()
    monkeypatch.setattr(_aot, "_versions", lambda: "numba 0.99")
    assert _aot.key() != k
    monkeypatch.undo()
    monkeypatch.setattr(_aot, "_SOURCES", _aot._SOURCES[:-1])
    assert _aot.key() != k


def test_concurrent_first_uses_build_once(tmp_path):
    """Two processes on an empty cache folder (two MPI ranks, say): one builds, the other waits on
    the lock and imports the same module; both then compute the same numbers."""
    env = dict(os.environ, CGPOST_CACHE_DIR=str(tmp_path))
    code = ("import sys; sys.path.insert(0, 'tests'); import numpy as np; import cgpost as cg; "
            "from cgpost import _aot; from systems import random_system; s, g = random_system(seed=4); "
            "f = cg.CoarseGrainer(cg.Grid.linspace(x=(0, 4, 9), z=(-1, 9, 41)), cg.Gaussian(0.25), gravity=g, "
            "compiled=True).compute(s); assert _aot.reason is None, _aot.reason; "
            "sys.stdout.write(repr(float(np.sum(np.abs(f['stress'])))))")
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True, env=env, cwd=ROOT) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], [o[1][-2000:] for o in outs]
    assert outs[0][0] == outs[1][0] and float(outs[0][0]) > 0
    built = [p for p in os.listdir(tmp_path) if p.endswith(".so")]
    assert len(built) == 1 and built[0].startswith(_aot.key())
    assert not [p for p in os.listdir(tmp_path) if os.path.isdir(tmp_path / p)]  # no build folder left


def test_a_first_run_says_it_is_compiling(monkeypatch, capsys):
    """cgpost (not --quiet) says so in one line before a first frame that will build the module;
    nothing once it is built (or where it is turned off)."""
    from cgpost import cli

    monkeypatch.setattr(_aot, "_MODULE", None)
    monkeypatch.setenv("CGPOST_CACHE_DIR", "/nonexistent/cgpost-cache")  # not built there
    cli._note_build()
    err = capsys.readouterr().err
    assert err == "cgpost: compiling its loops for this machine, once (about a minute)\n"
    monkeypatch.undo()
    cli._note_build()
    monkeypatch.setenv("CGPOST_AOT", "0")
    monkeypatch.setattr(_aot, "_MODULE", None)
    cli._note_build()
    assert capsys.readouterr().err == ""


def test_the_module_can_be_built_ahead_of_a_job():
    """``python -m cgpost.compiled`` builds it (here: finds it built by the session's warm-up) and
    says where; exit 1 and why where it is not in use."""
    compiled.warm_up()
    out = subprocess.run([sys.executable, "-m", "cgpost.compiled"], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 0 and out.stdout.startswith("cgpost: compiled loops ready in ") and _aot.key() in out.stdout
    out = subprocess.run([sys.executable, "-m", "cgpost.compiled"], capture_output=True, text=True, cwd=ROOT,
                         env=dict(os.environ, CGPOST_AOT="0"))
    assert out.returncode == 1 and "CGPOST_AOT=0" in out.stderr and out.stderr.count("\n") == 1


def test_a_failed_build_is_not_tried_by_every_process(monkeypatch, tmp_path):
    """A build fails late (after numba's compilation, tens of seconds): the failure is remembered in
    the cache folder, so that later processes take the JIT loops at once and say why, for a day or
    until ``python -m cgpost.compiled`` (forget_failure) asks for another try."""
    monkeypatch.setenv("CGPOST_CACHE_DIR", str(tmp_path))
    tries = []

    def no_compiler(name, where):
        tries.append(name)
        raise OSError("no C compiler (cc) on this machine")

    monkeypatch.setattr(_aot, "build", no_compiler)
    for _ in range(3):
        monkeypatch.setattr(_aot, "_MODULE", None)
        assert _aot.load() is None
    assert len(tries) == 1
    assert "could not be built here (OSError: no C compiler" in _aot.reason
    assert _aot.load(build=False) is None and "could not be built" in _aot.reason
    _aot.forget_failure()
    assert _aot.load() is None and len(tries) == 2
    marker = tmp_path / (_aot.key() + ".failed")
    day_ago = os.path.getmtime(marker) - _aot._RETRY_AFTER - 1
    os.utime(marker, (day_ago, day_ago))
    assert _aot.load() is None and len(tries) == 3  # a day later: tried again
