"""The ahead-of-time module's cache folder and argument check under what goes wrong: a module file
cut short, folders shared by other installations or CPUs, killed builds, sources changed under a
running process, numba's code-generation settings, scipy's BLAS loaded by hand, and arguments of
every kind for every entry point.  No test here compiles: a build is pycc's compiler replaced by a
copy of the session's module (tests/conftest.py builds it once)."""
import os
import pickle
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from cgpost import _aot

ROOT = __file__.rsplit("/tests/", 1)[0]


@pytest.fixture(scope="module")
def built():
    """The session's module file (built by conftest's warm_up, or here)."""
    module = _aot.load()
    if module is None:
        pytest.skip(f"no ahead-of-time module here: {_aot.reason}")
    return module.__file__


class _CopyingCC:
    """numba.pycc.CC whose compile() copies an already built module: build()'s own steps (the
    temporary folder, the rename, the pruning) without compiling."""

    source = None

    def __init__(self, name):
        self.name, self.output_dir = name, None

    def export(self, name, sig):
        return lambda fn: fn

    def compile(self):
        shutil.copyfile(self.source, _aot._path(self.name, self.output_dir))


def _fake_build(monkeypatch, source):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending deprecation
        import numba.pycc

    monkeypatch.setattr(_CopyingCC, "source", source)
    monkeypatch.setattr(numba.pycc, "CC", _CopyingCC)


# -- a module file cut short ---------------------------------------------------------------------------

def test_a_file_cut_short_is_not_complete(built, tmp_path):
    """Truncated at sizes spread over the file, and a file of zeros (what a crash before the data
    reached the disk leaves): never taken for a module."""
    data = open(built, "rb").read()
    assert _aot._complete(built)
    cuts = sorted({0, 4, 52, 63, 64, 4096, len(data) - 1, *np.linspace(65, len(data) - 2, 25).astype(int)})
    p = str(tmp_path / "m.so")
    for n in cuts:
        with open(p, "wb") as f:
            f.write(data[:n])
        assert not _aot._complete(p), n
    with open(p, "wb") as f:
        f.write(bytes(len(data)))
    assert not _aot._complete(p)
    assert not _aot._complete(str(tmp_path / "missing.so"))


def test_a_module_file_cut_short_is_rebuilt_not_mapped(built, tmp_path):
    """The dynamic loader maps a truncated shared object and the process dies of SIGBUS at its
    first read past the end (every later run too, while the file stays): load() must rebuild it
    (here by a copy of the session's module), never import it."""
    cache = tmp_path / "cache"
    cache.mkdir()
    code = textwrap.dedent(f"""
        import shutil, sys
        from cgpost import _aot
        name, where = _aot.key(), {str(cache)!r}
        path = _aot._path(name, where)
        with open({built!r}, "rb") as f, open(path, "wb") as g:
            g.write(f.read()[:100000])
        def build(name, where):
            shutil.copyfile({built!r}, _aot._path(name, where) + ".tmp")
            import os; os.replace(_aot._path(name, where) + ".tmp", _aot._path(name, where))
        _aot.build = build
        m = _aot.load()
        print(m is not None, _aot.reason, _aot._complete(path))
    """)
    env = dict(os.environ, CGPOST_CACHE_DIR=str(cache), PYTHONPATH=os.path.join(ROOT, "src"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert out.stdout.split() == ["True", "None", "True"], out.stdout


# -- a build in a shared folder ------------------------------------------------------------------------

def test_a_build_prunes_only_its_own_installations_older_modules(built, tmp_path, monkeypatch):
    """A folder shared by another installation or CPU (a cluster's nodes on one home folder): its
    modules stay (removing them made each side rebuild after the other, and could delete a
    module another process was about to import); this installation's modules of older sources
    go, and so do build folders that killed builds left."""
    _fake_build(monkeypatch, built)
    where = str(tmp_path)
    name = _aot.key()
    env = name.rsplit("_", 1)[0]
    other_env = "_cgpost_loops_" + "f" * 12 + "_" + "0" * 16
    older = env + "_" + "0" * 16
    theirs = [_aot._path(other_env, where), os.path.join(where, other_env + ".lock")]
    ours = [_aot._path(older, where), os.path.join(where, older + ".lock")]
    for p in theirs + ours:
        open(p, "wb").close()
    for dead in (name + ".killed", older + ".killed", name + ".running"):  # what SIGKILL in a build leaves
        os.mkdir(os.path.join(where, dead))
        open(os.path.join(where, dead, "x.o"), "wb").close()
        if dead.endswith(".killed"):
            os.utime(os.path.join(where, dead), (1e9, 1e9))
    _aot._build_once(name, where, _aot._path(name, where))
    assert all(os.path.exists(p) for p in theirs)
    assert not any(os.path.exists(p) for p in ours)
    assert _aot._complete(_aot._path(name, where))
    # a build folder of the last hour may be a live build (where flock is not to be had)
    assert [p for p in os.listdir(where) if os.path.isdir(os.path.join(where, p))] == [name + ".running"]


def test_a_folder_without_flock_still_builds(built, tmp_path, monkeypatch):
    """flock fails on some cluster file systems (Lustre without -o flock: ENOSYS): the module is
    built all the same (a race of builds ends in one atomic rename), not never."""
    import errno
    import fcntl

    _fake_build(monkeypatch, built)

    def no_flock(fd, op):
        raise OSError(errno.ENOSYS, "Function not implemented")

    monkeypatch.setattr(fcntl, "flock", no_flock)
    monkeypatch.setattr(_aot, "_MODULE", None)
    monkeypatch.setenv("CGPOST_CACHE_DIR", str(tmp_path))
    assert _aot.load() is not None, _aot.reason
    assert _aot._complete(_aot._path(_aot.key(), str(tmp_path)))


def test_sources_changed_after_import_change_neither_key_nor_module(built, tmp_path):
    """A session that imported cgpost, then an upgrade on disk (git pull, pip install): the process
    keeps the key of the code it has (its SIGNATURES guard the module it imports), and a build
    from the changed files is refused, not published under the old key; a fresh process has the
    new key."""
    pkg = tmp_path / "pkg"
    shutil.copytree(os.path.join(ROOT, "src", "cgpost"), pkg / "cgpost", ignore=shutil.ignore_patterns("__pycache__"))
    cache = tmp_path / "cache"
    cache.mkdir()
    code = textwrap.dedent(f"""
        import os, sys
        sys.path.insert(0, {os.path.join(ROOT, 'tests')!r})
        from cgpost import _aot
        from test_aot_cache import _CopyingCC
        import numba.pycc
        _CopyingCC.source = {built!r}
        numba.pycc.CC = _CopyingCC
        k = _aot.key()
        with open(os.path.join(os.path.dirname(_aot.__file__), "_loops.py"), "a") as f:
            f.write("\\n# changed on disk\\n")
        assert _aot.key() == k, "the key follows the files on disk, not this process's code"
        try:
            _aot.build(k, {str(cache)!r})
        except RuntimeError as e:
            print("refused")
        print(k)
    """)
    env = dict(os.environ, PYTHONPATH=str(pkg))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    refused, k = out.stdout.split()
    assert refused == "refused" and not any(p.endswith(".so") for p in os.listdir(cache))
    fresh = subprocess.run([sys.executable, "-c", "from cgpost import _aot; print(_aot.key())"],
                           capture_output=True, text=True, env=env, timeout=60)
    assert fresh.stdout.strip() not in ("", k)


def test_numbas_code_generation_settings_are_in_the_key(monkeypatch):
    """NUMBA_OPT=0 once (a debugging session) must not leave every later run on an unoptimised
    module, nor NUMBA_CPU_NAME/NUMBA_CPU_FEATURES or bounds checks on code built without them;
    a setting that does not change the code (threads) keeps the key."""
    settings = (("NUMBA_OPT", "0"), ("NUMBA_CPU_NAME", "generic"), ("NUMBA_CPU_FEATURES", "+sse2"),
                ("NUMBA_BOUNDSCHECK", "1"), ("NUMBA_LOOP_VECTORIZE", "0"), ("NUMBA_DISABLE_INTEL_SVML", "1"))
    for var, _ in settings:
        monkeypatch.delenv(var, raising=False)
    k = _aot.key()
    for var, value in settings:
        monkeypatch.setenv(var, value)
        assert _aot.key() != k, var
        monkeypatch.delenv(var)
    monkeypatch.setenv("NUMBA_NUM_THREADS", "1")
    assert _aot.key() == k


def test_the_build_takes_the_hosts_cpu_features():
    """pycc's code generator takes all the features of the CPU's model; numba's JIT the host's: a
    virtual machine that masks some (AVX-512) would run into an illegal instruction.  During a
    build the AOT generator has the JIT's features; after, pycc's own again."""
    from numba.core.codegen import AOTCPUCodegen, JITCPUCodegen

    jit = JITCPUCodegen("jit")._tm_features
    with _aot._HostFeatures():
        assert AOTCPUCodegen("aot", "host")._tm_features == jit != ""
    assert AOTCPUCodegen("aot", "host")._tm_features == ""


# -- scipy's BLAS loaded by hand -------------------------------------------------------------------------

def test_scipy_linalg_imported_later_has_cython_blas():
    """After blas_without_scipy_linalg, a program's own ``import scipy.linalg.cython_blas`` then
    ``scipy.linalg.cython_blas`` works as without cgpost, and so do scipy.linalg and numba's np.dot."""
    code = textwrap.dedent("""
        import sys
        import numpy as np
        from cgpost import _aot
        _aot.blas_without_scipy_linalg()
        assert "scipy.linalg" not in sys.modules and "scipy.linalg.cython_blas" in sys.modules
        import importlib.util
        assert importlib.util.find_spec("scipy.linalg") is not None  # a look, not an import
        import scipy.linalg.cython_blas
        assert scipy.linalg.cython_blas is sys.modules["scipy.linalg.cython_blas"]
        assert "dgemm" in scipy.linalg.cython_blas.__pyx_capi__
        from scipy.linalg import cython_blas, solve
        a = np.random.default_rng(0).random((20, 20))
        assert np.allclose(a @ solve(a, np.eye(20)), np.eye(20))
        import numba
        dot = numba.njit(lambda x, y: np.dot(x, y))
        assert np.allclose(dot(a, a), a @ a)
        assert _aot._LinalgAttribute not in sys.meta_path  # the hook is gone once it served
        print("ok")
    """)
    env = dict(os.environ, PYTHONPATH=os.path.join(ROOT, "src"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.stdout.strip() == "ok", out.stderr[-2000:]


# -- the argument check, for every entry point ----------------------------------------------------------

_DT = {"f8": np.float64, "i8": np.int64, "u1": np.uint8, "b1": np.bool_}


class _Sub(np.ndarray):
    pass


def _unaligned(a):
    buf = np.zeros(a.nbytes + 1, np.uint8)
    out = buf[1:].view(a.dtype).reshape(a.shape)
    out[...] = a
    return out


def _array_variants(tok, rng):
    """(label, argument, whether the check may pass it to the module) for an array argument."""
    dt, ndim = np.dtype(_DT[tok[:2]]), int(tok[2])
    a = (rng.random((4,) * ndim) * 3).astype(dt)
    ro = a.copy()
    ro.flags.writeable = False
    same = [("itself", a), ("pickled (an equal dtype, not numpy's own object)", pickle.loads(pickle.dumps(a))),
            ("a copy", a.copy()), ("an equal dtype of another character", a.view(np.longlong if tok[:2] == "i8" else dt))]
    out = [(label, x, True) for label, x in same]
    out.append(("read only", ro, tok.endswith("r")))
    for other in (np.float64, np.int64, np.uint64, np.float32, np.int32, np.uint8, np.int8, np.bool_, np.complex128,
                  dt.newbyteorder()):
        if np.dtype(other) != dt:
            out.append((f"dtype {np.dtype(other).str}", a.astype(other), False))
    out += [("ndim + 1", a[None], False), ("0-d", a.reshape(-1)[0:1].reshape(()), False),
            ("strided", np.repeat(a, 2, axis=-1)[..., ::2], False), ("subclass", a.view(_Sub), False),
            ("one byte off", _unaligned(a), dt.itemsize == 1), ("list", a.tolist(), False), ("None", None, False)]
    if ndim >= 2:
        out += [("Fortran order", np.asfortranarray(a), False), ("raveled", a.ravel(), False)]
        if ndim == 2:
            out.append(("np.matrix", np.asmatrix(a), False))
    return out


def _scalar_variants(tok):
    """(label, argument, whether the check may pass it to the module: pycc converts by value, so
    only what converts exactly and means a number)."""
    if tok == "f8":
        return [("float", 0.75, True), ("np.float64", np.float64(0.75), True), ("np.float32", np.float32(0.75), True),
                ("np.int64", np.int64(3), True), ("np.longdouble", np.longdouble(1) / 3, False),
                ("np.timedelta64", np.timedelta64(3, "s"), False), ("int", 3, False), ("bool", True, False),
                ("np.bool_", np.bool_(True), False), ("0-d", np.array(0.75), False), ("complex", 1j, False),
                ("str", "1", False), ("None", None, False)]
    if tok == "i8":
        return [("int", 3, True), ("np.int64", np.int64(3), True), ("np.int32", np.int32(3), True),
                ("np.uint8", np.uint8(3), True), ("np.timedelta64", np.timedelta64(3, "s"), False),
                ("bool", True, False), ("np.bool_", np.bool_(True), False), ("float", 3.0, False),
                ("np.float64", np.float64(3), False), ("0-d", np.array(3), False), ("None", None, False)]
    return [("bool", True, True), ("np.bool_", np.bool_(False), True), ("int", 1, False),
            ("np.int64", np.int64(1), False), ("0-d", np.array(True), False), ("None", None, False)]


@pytest.mark.filterwarnings("ignore::PendingDeprecationWarning")  # np.matrix, one of the variants
def test_the_check_passes_the_module_only_its_declared_types(monkeypatch):
    """Every entry point of SIGNATURES, every argument, in every variant: the module (which reads
    what it is given as the declared type) gets exactly the arrays of the declared dtype (an equal
    one: a pickled array's), number of dimensions, C order, alignment and (outputs) writability,
    and scalars that convert to the declared type exactly; everything else goes to the JIT."""
    class Module:
        def __getattr__(self, fn):
            return lambda *a: "module"

    monkeypatch.setattr(_aot, "_jit", lambda mod, fn: lambda *a: "jit")
    f = _aot.guarded(Module())
    rng = np.random.default_rng(1)
    n = 0
    for entries in _aot.SIGNATURES.values():
        for fn, spec in entries.items():
            toks = spec.split(" -> ")[0].split()
            base = [x for _, x, _ in (_array_variants(t, rng)[0] if len(t) > 2 else _scalar_variants(t)[0]
                                      for t in toks)]
            assert f[fn](*base) == "module", fn
            for i, tok in enumerate(toks):
                for label, x, ok in (_array_variants(tok, rng) if len(tok) > 2 else _scalar_variants(tok)):
                    args = list(base)
                    args[i] = x
                    assert f[fn](*args) == ("module" if ok else "jit"), (fn, i, tok, label)
                    n += 1
    assert n >= 3000  # 3,071: 15 entry points, 151 arguments, ~20 variants each


def test_pickled_arrays_take_the_module_with_the_jits_numbers(built):
    """Arrays that came through pickle (multiprocessing, a saved snapshot) have an equal dtype that
    is not numpy's own object: they take the module, with the JIT function's numbers."""
    from cgpost import _loops

    _aot.FALLBACKS.clear()
    f = _aot.guarded(_aot.load())
    rng = np.random.default_rng(2)
    r = pickle.loads(pickle.dumps(rng.normal(size=(200, 3)) * 5))
    lo, length, periodic = (pickle.loads(pickle.dumps(x)) for x in
                            (np.zeros(3), np.array([2.0, 3.0, 4.0]), np.array([True, True, False])))
    out, ref = np.empty((200, 3)), np.empty((200, 3))
    f["wrap"](r, lo, length, periodic, out)
    _loops.wrap(r, lo, length, periodic, ref)
    assert _aot.FALLBACKS == {}
    np.testing.assert_array_equal(out, ref)


def test_sources_not_shipped_as_files_leave_the_jit_loops(tmp_path):
    """An application that ships cgpost's modules compiled, without their .py files: the module's
    key cannot be had, and load() says so (the JIT loops then), rather than ``import cgpost._aot``
    raising FileNotFoundError at every compiled call."""
    pkg = tmp_path / "pkg"
    shutil.copytree(os.path.join(ROOT, "src", "cgpost"), pkg / "cgpost", ignore=shutil.ignore_patterns("__pycache__"))
    subprocess.run([sys.executable, "-m", "compileall", "-q", "-b", str(pkg / "cgpost")], check=True)
    for name in _aot._SOURCES:
        os.unlink(pkg / "cgpost" / name)
    code = "from cgpost import _aot; print(_aot.load() is None, _aot.reason)"
    env = dict(os.environ, PYTHONPATH=str(pkg), CGPOST_CACHE_DIR=str(tmp_path / "cache"))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("True FileNotFoundError"), out.stdout


_NEOVERSE_N1 = """processor\t: 0
BogoMIPS\t: 243.75
Features\t: fp asimd evtstrm aes pmull sha1 sha2 crc32 atomics fphp asimdhp cpuid asimdrdm lrcpc dcpop asimddp ssbs
CPU implementer\t: 0x41
CPU architecture: 8
CPU variant\t: 0x3
CPU part\t: 0xd0c
CPU revision\t: 1

processor\t: 1
BogoMIPS\t: 243.75
"""
_NEOVERSE_V1 = _NEOVERSE_N1.replace("ssbs", "ssbs sve svei8mm svebf16 i8mm bf16 dgh rng").replace(
    "0xd0c", "0xd40").replace("0x3", "0x1")


def test_the_key_tells_arm_cpus_apart():
    """/proc/cpuinfo on ARM has no vendor_id, model name or flags: the key named no CPU there,
    and a Graviton3's module (SVE) shared through a home folder would have been imported on a
    Graviton2 (an illegal instruction).  Two ARM CPUs, two keys; the clock's lines change none;
    a layout of unknown fields still gives its lines (not the empty string)."""
    n1, v1 = _aot._cpu_of(_NEOVERSE_N1, "aarch64"), _aot._cpu_of(_NEOVERSE_V1, "aarch64")
    assert n1 != v1 and "0xd0c" in n1 and "sve" in v1
    assert _aot._cpu_of(_NEOVERSE_N1.replace("243.75", "200.00"), "aarch64") == n1
    odd = _aot._cpu_of("processor : 0\ncpu MHz : 3000\nchip : X-1000 vector\n", "weird")
    assert "X-1000" in odd and "MHz" not in odd
    assert _aot._cpu_of(_NEOVERSE_N1, "aarch64") != _aot._cpu_of(_NEOVERSE_N1, "arm64")


def test_a_stopped_build_does_not_hang_the_next_process(tmp_path):
    """A first run stopped (Ctrl-Z) or hung in the middle of its build holds the lock: the next
    process must not wait for it for ever, but take the JIT loops after _LOCK_WAIT (here 1 s),
    and say why."""
    import fcntl

    name = _aot.key()
    lock = os.open(str(tmp_path / (name + ".lock")), os.O_CREAT | os.O_RDWR, 0o644)
    fcntl.flock(lock, fcntl.LOCK_EX)  # the stopped builder
    try:
        code = "from cgpost import _aot; _aot._LOCK_WAIT = 1.0; print(_aot.load() is None, _aot.reason)"
        env = dict(os.environ, CGPOST_CACHE_DIR=str(tmp_path), PYTHONPATH=os.path.join(ROOT, "src"))
        try:
            out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=30)
        except subprocess.TimeoutExpired:
            pytest.fail("load() waited for the lock for ever")
    finally:
        os.close(lock)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith("True TimeoutError: another process has held"), out.stdout
