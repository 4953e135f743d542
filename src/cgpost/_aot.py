"""The compiled loops ahead of time: one extension module, built once, imported in a millisecond.

numba's just-in-time loops cost every fresh process ~0.8 s before the first sum, even when
numba's on-disk cache holds them: importing numba (0.25 s, scipy.linalg among it), its target's
registries (0.35 s) and loading each cached function (0.2 s).  A ``cgpost`` command is a fresh
process, and so is every MPI rank and Dask worker.  Here numba's ahead-of-time compiler
(``numba.pycc``) builds the same functions, with the same options (each entry below calls the
``@jit`` function itself, so its fastmath and error model hold; the results are bit for bit the
JIT's), into one extension module; later processes import it without importing numba.

The module is built at the first use in a cache folder and named by a key: the sources of the
loops (as this process imported them), this installation's folder, the versions of numba,
llvmlite, numpy and Python, numba's code-generation settings ($NUMBA_OPT, $NUMBA_CPU_NAME, ...)
and this CPU (the code is compiled for the host CPU and its features, as numba's JIT does, so a
cluster node with other CPU features builds its own).  A changed source is a new key, so a stale
module is never imported; a build removes its own installation's modules of older sources, never
another's (nodes or installations sharing one folder keep theirs).  A module file cut short (a
crash before its data reached the disk) is rebuilt, never mapped.  Building takes ~10 s and needs a
C compiler (pycc links a small C file); where it cannot build, :func:`load` returns None and the
JIT loops are used, as before.  Concurrent first uses (MPI ranks, Dask workers) build once: the
others wait on a lock file.

The extension's functions check nothing: an array of another dtype, layout or number of
dimensions would be read as the declared one.  :func:`guarded` therefore wraps each in a check of
its arguments against :data:`SIGNATURES`; a call that does not match goes to the JIT function,
which compiles for what it is given (:data:`FALLBACKS` counts them: tests require none).

Folder: ``$CGPOST_CACHE_DIR`` if set, else the package's ``__pycache__`` if writable (where
numba keeps its cache), else ``~/.cache/cgpost``.  ``CGPOST_AOT=0`` turns the module off (the JIT
loops then, for comparisons).
"""
from __future__ import annotations

import contextlib
import hashlib
import importlib.machinery
import importlib.util
import os
import sys
import sysconfig
import tempfile

import numpy as np

#: the entry points and their one signature each, as the callers in cgpost.compiled and
#: cgpost.read pass them: f8/i8/u1/b1 scalars' and arrays' types (a trailing digit: a C-contiguous
#: array of that many dimensions; r: read only), "-" no result, (…) a tuple.  A test compares these
#: with the JIT functions' own signatures after :func:`cgpost.compiled.warm_up`.
SIGNATURES = {
    "_loops": {
        "paths": "i8 f81 f82r f82 i81 f81 i81 f82 f82 f82 i81 f81 f81 f82 f82 b1 f8 f82 f82 -> -",
        "plane_paths": "f81 f81r f8 f82 i81 f81 b11 f81 i81 f82 f82 f82 i81 f81 f81 f82 f82 b1 f8 f8 f82 f82 f82 i82 i81 i81 -> i8",
        "gradients": "i8 f81 f82 i81 f81 i81 f82 i8 f8 f82 f83 -> -",
        "profile": "i8 f81 f82r f81 f81 f8 f82 f82 f82 f82 f82 b1 f83r f81r -> -",
        "outer_rows": "f82 f82 f82 -> -",
        "gather_contacts": "i81 i81 i8 i81 i81 f82 f82 i8 f8 f82 -> i8",
        "plane_pieces": "f82 f82 i8 i8 b1 f8 f8 f82 f82 f82 i81 f81 f82 f82 -> i8",
        "classify_pairs": "i81 i81 i81 i8 b11 f82 f82 f81 b11 i81 i81 f82 f82 i81 i82 i82 i81 -> i8",
        "flow_boundary_rows": "i82 i8 f82 f82 f82 f82 f81 f81 b11 f82 f82 f82 f82 -> i8",
        "particle_columns": "i81 f81 f82 f82 -> -",
        "contact_columns": "i81 f82 f82 f82 -> -",
        "wrap": "f82 f81 f81 b11 f82 -> -",
    },
    "_parse": {
        "parse_rows": "u11 i8 i8 i8 f82 i8 -> (i8,i8,i8)",
        "skip_lines": "u11 i8 i8 -> (i8,i8)",
        "check_values": "f82 i81 -> (i8,i8,i8)",
    },
}

#: the sources compiled into the module: the loops, the modules whose constants they freeze
#: (cgpost.compiled's erf coefficients, cgpost.weights' quadrature) and this file (the signatures)
_SOURCES = ("_loops.py", "_parse.py", "_prefetch.py", "_simd.py", "_codes.py", "compiled.py", "weights.py", "_aot.py")

#: calls that did not match their signature and went to the JIT function, by name
FALLBACKS: dict[str, int] = {}

#: why the module is not in use, or None while it is (or before the first :func:`load`)
reason: str | None = None

_DTYPES = {"f8": np.dtype(np.float64), "i8": np.dtype(np.int64), "u1": np.dtype(np.uint8), "b1": np.dtype(np.bool_)}


def _versions() -> str:
    """Python's, numpy's, and numba's and llvmlite's versions (their _version.py files, found, not
    imported: importlib.metadata alone would cost 12 ms)."""
    out = [sys.version, sysconfig.get_config_var("EXT_SUFFIX") or "", np.__version__]
    for package in ("numba", "llvmlite"):
        spec = importlib.util.find_spec(package)
        try:
            with open(os.path.join(os.path.dirname(spec.origin), "_version.py")) as f:
                out.append(package + f.read())
        except (AttributeError, TypeError, OSError):
            out.append(package + " -")
    return "\n".join(out)


#: the lines of /proc/cpuinfo that name the CPU and its features: x86's (vendor_id … flags),
#: ARM's (Features, CPU implementer … revision), POWER's (cpu), RISC-V's (isa, uarch, mmu), s390x's
_CPU_FIELDS = ("vendor_id", "cpu family", "model", "model name", "flags", "Features", "features", "CPU implementer",
               "CPU architecture", "CPU variant", "CPU part", "CPU revision", "cpu", "isa", "uarch", "mmu")
#: the lines that change while the CPU does not (left out where no line above is found)
_CPU_VOLATILE = ("processor", "cpu MHz", "BogoMIPS", "bogomips", "core id", "apicid", "initial apicid",
                 "physical id", "siblings", "cpu cores")


def _cpu() -> str:
    """The CPU's model and features (the module is compiled for the host CPU)."""
    try:
        with open("/proc/cpuinfo") as f:
            info = f.read(1 << 16)
    except OSError:
        import platform

        return platform.machine() + " " + platform.processor()
    return _cpu_of(info, os.uname().machine)


def _cpu_of(info: str, machine: str) -> str:
    """What of /proc/cpuinfo's first processor goes in the key: the lines of _CPU_FIELDS, or, in a
    layout that has none of them, every line but the volatile ones."""
    first = [line for line in info.split("\n\n", 1)[0].splitlines() if ":" in line]
    keep = [line for line in first if line.split(":")[0].strip() in _CPU_FIELDS]
    if not keep:
        keep = [line for line in first if line.split(":")[0].strip() not in _CPU_VOLATILE]
    return "\n".join([machine, *keep])


#: numba's settings (environment variables, read when it compiles) that change the code it makes:
#: the optimisation level, vectorisers, CPU model and features, bounds checks, SVML, debug info
_NUMBA_CODEGEN = ("NUMBA_OPT", "NUMBA_LOOP_VECTORIZE", "NUMBA_SLP_VECTORIZE", "NUMBA_ENABLE_AVX", "NUMBA_CPU_NAME",
                  "NUMBA_CPU_FEATURES", "NUMBA_BOUNDSCHECK", "NUMBA_DISABLE_INTEL_SVML", "NUMBA_DEBUGINFO",
                  "NUMBA_EXTEND_VARIABLE_LIFETIMES", "NUMBA_LLVM_REFPRUNE_PASS", "NUMBA_LLVM_REFPRUNE_FLAGS")

_HERE = os.path.dirname(os.path.abspath(__file__))


def _digest(sources: tuple) -> str:
    h = hashlib.sha256()
    for name in sources:
        with open(os.path.join(_HERE, name), "rb") as f:
            h.update(name.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


#: the sources' hash as this process has them: taken when this module is imported (its SIGNATURES
#: are the ones in memory), not when the module is first loaded: files changed on disk since (an
#: upgrade under a running session) must not make this process import a module built for other
#: signatures (:func:`build` refuses to publish one whose sources changed while it built)
_DIGESTS = {}
with contextlib.suppress(OSError):  # sources not shipped as files (a frozen application): key() raises, in load()
    _DIGESTS[_SOURCES] = _digest(_SOURCES)


def _environment() -> str:
    """What the module was built with besides cgpost's sources: this installation (the package's
    folder), the versions, the CPU and numba's code-generation settings."""
    numba_env = "\n".join(f"{v}={os.environ.get(v, '')}" for v in _NUMBA_CODEGEN)
    return "\0".join((_HERE, _versions(), _cpu(), numba_env))


def key() -> str:
    """The module's name: ``_cgpost_loops_<environment>_<sources>``, hashes of what it was built
    from (see the module's docstring); a build prunes only its own environment's other modules."""
    if _SOURCES not in _DIGESTS:
        _DIGESTS[_SOURCES] = _digest(_SOURCES)
    env = hashlib.sha256(_environment().encode()).hexdigest()[:12]
    return f"_cgpost_loops_{env}_{_DIGESTS[_SOURCES][:16]}"


def folder() -> str:
    """Where the module is kept (see the module's docstring)."""
    env = os.environ.get("CGPOST_CACHE_DIR")
    if env:
        return env
    here = os.path.join(os.path.dirname(os.path.abspath(__file__)), "__pycache__")
    with contextlib.suppress(OSError):
        os.makedirs(here, exist_ok=True)
    if os.access(here, os.W_OK):
        return here
    return os.path.join(os.path.expanduser("~"), ".cache", "cgpost")


def _path(name: str, where: str) -> str:
    return os.path.join(where, name + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))


def _import(name: str, path: str):
    loader = importlib.machinery.ExtensionFileLoader(name, path)
    spec = importlib.util.spec_from_file_location(name, path, loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


_MODULE = None


def load(build: bool = True):
    """The extension module, imported (built first when it is missing and ``build``), or None
    where it is turned off or cannot be built (:data:`reason` says why)."""
    global _MODULE, reason
    if _MODULE is not None:
        return _MODULE
    if os.environ.get("CGPOST_AOT", "1") == "0":
        reason = "turned off (CGPOST_AOT=0)"
        return None
    try:
        name, where = key(), folder()
        path = _path(name, where)
        if not _complete(path):  # missing, or cut short (a crash before its data reached the disk)
            failed = _failure(name, where)
            if failed is not None:  # tried here lately: not every process pays a failing build
                reason = f"could not be built here ({failed}); python -m cgpost.compiled tries again"
                return None
            if not build:
                reason = "not built yet" if not os.path.exists(path) else "its file is incomplete"
                return None
            _build_once(name, where, path)
        _MODULE = _import(name, path)
    except Exception as e:  # no compiler, no pycc, a read-only disk, ...: the JIT loops serve
        reason = f"{type(e).__name__}: {e}".splitlines()[0][:300]
        return None
    reason = None
    return _MODULE


#: seconds to wait for another process's build (one takes 10-50 s): a builder that is stopped
#: (Ctrl-Z) or hung must not hang every later process; they take the JIT loops instead
_LOCK_WAIT = 300.0


def _build_once(name: str, where: str, path: str) -> None:
    """Build under a lock: one process builds, the others wait (:data:`_LOCK_WAIT` at most) and
    import its module."""
    import time

    os.makedirs(where, exist_ok=True)
    lock = os.open(os.path.join(where, name + ".lock"), os.O_CREAT | os.O_RDWR, 0o644)
    try:
        try:
            import fcntl
        except ImportError:  # pragma: no cover - not POSIX: builds may race, the rename below is atomic
            fcntl = None
        give_up = time.monotonic() + _LOCK_WAIT
        while fcntl is not None:
            try:
                fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:  # another process builds
                if _complete(path):
                    return
                if time.monotonic() > give_up:
                    raise TimeoutError(f"another process has held {name}.lock for {_LOCK_WAIT:g} s "
                                       f"(stopped or hung?)") from None
                time.sleep(0.1)
            except OSError:  # a file system without flock (Lustre without -o flock): builds may race, as above
                break
        if not _complete(path):
            try:
                build(name, where)
                with contextlib.suppress(OSError):
                    os.unlink(os.path.join(where, name + ".failed"))
            except Exception as e:  # remembered (load() says why), so that the next processes do not try again
                with contextlib.suppress(OSError):
                    with open(os.path.join(where, name + ".failed"), "w") as f:
                        f.write(f"{type(e).__name__}: {e}".splitlines()[0][:300])
                raise
    finally:
        os.close(lock)


#: seconds for which a failed build is not tried again (a compiler installed meanwhile: python -m
#: cgpost.compiled tries at once): a build fails late, after numba's compilation (tens of seconds)
_RETRY_AFTER = 86400.0


def _failure(name: str, where: str):
    """Why this module's build failed here within :data:`_RETRY_AFTER`, or None."""
    import time

    marker = os.path.join(where, name + ".failed")
    try:
        if os.path.getmtime(marker) < time.time() - _RETRY_AFTER:
            return None
        with open(marker) as f:
            return f.read(300).strip() or "unknown"
    except OSError:
        return None


def forget_failure() -> None:
    """Let the next :func:`load` try to build again although a build failed here lately."""
    with contextlib.suppress(Exception):
        os.unlink(os.path.join(folder(), key() + ".failed"))


def _complete(path: str) -> bool:
    """Whether the file is there and holds all that its ELF headers point to.  A shared object
    cut short (a crash after its rename but before its data reached the disk, a copy interrupted)
    is not refused by the dynamic loader: it maps it, and the process dies of SIGBUS when it reads
    past the end.  Not ELF (macOS, Windows): only whether it is there."""
    import struct

    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            head = f.read(64)
            if head[:4] != b"\x7fELF":
                return size > 0 and not sys.platform.startswith(("linux", "freebsd"))
            if len(head) < 52 or head[4] not in (1, 2) or head[5] not in (1, 2):
                return False
            end = "<" if head[5] == 1 else ">"
            if head[4] == 2:  # 64-bit
                if len(head) < 64:
                    return False
                phoff, shoff = struct.unpack_from(end + "QQ", head, 0x20)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(end + "HHHH", head, 0x36)
                segment, at = end + "IIQQQQ", (0, 2, 5)  # p_type, p_flags, p_offset, p_vaddr, p_paddr, p_filesz
            else:
                phoff, shoff = struct.unpack_from(end + "II", head, 0x1C)
                phentsize, phnum, shentsize, shnum = struct.unpack_from(end + "HHHH", head, 0x2A)
                segment, at = end + "IIIII", (0, 1, 4)  # p_type, p_offset, p_vaddr, p_paddr, p_filesz
            need = max(shoff + shentsize * shnum, phoff + phentsize * phnum)
            if need > size or phentsize < struct.calcsize(segment):
                return False
            f.seek(phoff)
            table = f.read(phentsize * phnum)
            for i in range(phnum):
                fields = struct.unpack_from(segment, table, i * phentsize)
                if fields[at[0]] == 1 and fields[at[1]] + fields[at[2]] > size:  # PT_LOAD past the end
                    return False
            return True
    except (OSError, struct.error):
        return False


class _ReleasingGil:
    """pycc's wrappers hold the GIL by default; the reader's thread parses while the sums run, so
    the module's wrappers release it, as ``nogil=True`` does for the JIT functions."""

    def __enter__(self):
        import numba.pycc.compiler as pc
        from numba.core.compiler import Flags

        class Flags_(Flags):
            def __init__(self, *a, **k):
                super().__init__(*a, **k)
                self.release_gil = True

        self._pc, self._flags = pc, pc.Flags
        pc.Flags = Flags_
        return self

    def __exit__(self, *exc):
        self._pc.Flags = self._flags


def blas_without_scipy_linalg() -> None:
    """Make scipy's BLAS importable for the module's BLAS calls (the depth profile's grouped
    products: np.dot) without importing scipy.linalg.

    numba's compiled np.dot finds dgemm in ``scipy.linalg.cython_blas`` at its first call, and
    importing that the usual way runs scipy.linalg's ``__init__``: 0.17 s, a quarter of a fresh
    depth-profile run, for a module that only hands out function pointers.  Loaded from its file
    under its own name instead, it costs 13 ms.  Done only while neither is imported, and any
    failure leaves the usual import to numba.  ``scipy.linalg.cython_blas`` is then in
    sys.modules, and a scipy.linalg imported later gets it as its attribute, as the usual import
    gives it (:class:`_LinalgAttribute`)."""
    if "scipy.linalg" in sys.modules or "scipy.linalg.cython_blas" in sys.modules:
        return
    name = "scipy.linalg.cython_blas"
    try:
        spec = importlib.util.find_spec("scipy")
        path = os.path.join(os.path.dirname(spec.origin), "linalg",
                            "cython_blas" + (sysconfig.get_config_var("EXT_SUFFIX") or ".so"))
        if not os.path.exists(path):
            return
        loader = importlib.machinery.ExtensionFileLoader(name, path)
        module = importlib.util.module_from_spec(importlib.util.spec_from_file_location(name, path, loader=loader))
        sys.modules[name] = module
        loader.exec_module(module)
        module.__pyx_capi__["dgemm"]  # what numba takes from it
        sys.meta_path.insert(0, _LinalgAttribute)
    except Exception:  # scipy laid out otherwise: numba imports it the usual way
        sys.modules.pop(name, None)


class _LinalgAttribute:
    """An import hook, once: the scipy.linalg imported after :func:`blas_without_scipy_linalg` gets
    its ``cython_blas`` attribute (a submodule already in sys.modules is not set on a parent
    imported later: ``import scipy.linalg.cython_blas; scipy.linalg.cython_blas`` would raise
    AttributeError, where it works in a process without cgpost)."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        if name != "scipy.linalg":
            return None
        spec = importlib.machinery.PathFinder.find_spec(name, path, target)
        if spec is None or spec.loader is None or not hasattr(spec.loader, "exec_module"):
            return spec
        exec_module = spec.loader.exec_module

        def exec_and_set(module):
            exec_module(module)
            with contextlib.suppress(ValueError):  # done (a find_spec alone, importlib.util's, leaves it)
                sys.meta_path.remove(_LinalgAttribute)
            blas = sys.modules.get("scipy.linalg.cython_blas")
            if blas is not None and not hasattr(module, "cython_blas"):
                module.cython_blas = blas

        spec.loader.exec_module = exec_and_set
        return spec


def _numba_type(tok: str):
    from numba.core import types

    scalar = {"f8": types.float64, "i8": types.int64, "u1": types.uint8, "b1": types.boolean}
    if tok == "-":
        return types.none
    if tok.startswith("("):
        return types.Tuple([_numba_type(t) for t in tok[1:-1].split(",")])
    if len(tok) == 2:
        return scalar[tok]
    return types.Array(scalar[tok[:2]], int(tok[2]), "C", readonly=tok.endswith("r"))


def build(name: str, where: str) -> str:
    """Compile every entry of :data:`SIGNATURES` into the extension ``name`` in ``where``
    (written to a temporary name, then renamed: never a half-written module); returns its path."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # pycc's pending deprecation
        from numba.core import types
        from numba.pycc import CC

    from . import _loops, _parse

    modules = {"_loops": _loops, "_parse": _parse}
    tmp = tempfile.mkdtemp(prefix=name + ".", dir=where)
    try:
        cc = CC(name)
        cc.output_dir = tmp
        cc.target_cpu = "host"
        cc.verbose = False
        for mod, entries in SIGNATURES.items():
            for fn, spec in entries.items():
                args, ret = spec.split(" -> ")
                argtypes = [_numba_type(t) for t in args.split()]
                # a wrapper that calls the @jit function: compiled with that function's own options
                params = ", ".join(f"a{i}" for i in range(len(argtypes)))
                ns = {mod: modules[mod]}
                exec(f"def {fn}({params}):\n    return {mod}.{fn}({params})\n", ns)
                cc.export(fn, types.none(*argtypes) if ret == "-" else _numba_type(ret)(*argtypes))(ns[fn])
        with _ReleasingGil(), _HostFeatures():
            cc.compile()
        if _digest(_SOURCES) != _DIGESTS[_SOURCES]:  # changed on disk while this process ran: not the code it has
            raise RuntimeError("cgpost's sources changed on disk since this process imported them")
        built = _path(name, tmp)
        final = _path(name, where)
        with open(built, "rb") as f:  # on the disk before its name: a crash never leaves a name on a short file
            os.fsync(f.fileno())
        os.replace(built, final)
        with contextlib.suppress(OSError):
            fd = os.open(where, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        _prune(name, where, keep=os.path.basename(tmp))
        return final
    finally:
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)


def _prune(name: str, where: str, keep: str = "") -> None:
    """Remove what nothing will import again: this environment's modules (and lock files) of older
    sources, and build folders that killed builds left (untouched for an hour: a build takes a
    minute at most; not ``keep``, the caller's own).  Another environment's
    modules (another installation, CPU or numba sharing the folder: a cluster's nodes on one home
    folder) are theirs: pruning them would make each side rebuild after the other, and delete a
    module that a process of theirs is about to import."""
    import shutil
    import time

    env = name.rsplit("_", 1)[0] + "_"
    for other in os.listdir(where):
        full = os.path.join(where, other)
        if other == keep or not other.startswith(env):
            continue
        if os.path.isdir(full):
            with contextlib.suppress(OSError):
                if os.path.getmtime(full) < time.time() - 3600:
                    shutil.rmtree(full, ignore_errors=True)
        elif not other.startswith(name):
            with contextlib.suppress(OSError):
                os.unlink(full)


class _HostFeatures:
    """pycc's code generator takes the CPU model's features (its ``_customize_tm_features`` gives
    ''), numba's JIT the host's (or $NUMBA_CPU_FEATURES): a virtual machine that masks some of its
    model's features (AVX-512, say) would run the module into an illegal instruction.  The build
    takes the JIT's features, as it takes its CPU name ($NUMBA_CPU_NAME or the host's)."""

    def __enter__(self):
        from numba.core.codegen import AOTCPUCodegen

        self._cls = AOTCPUCodegen
        self._saved = AOTCPUCodegen.__dict__["_customize_tm_features"]
        AOTCPUCodegen._customize_tm_features = lambda self: self._get_host_cpu_features()
        return self

    def __exit__(self, *exc):
        self._cls._customize_tm_features = self._saved


def _check(tok: str) -> str:
    """A Python expression true when argument ``{a}`` may be passed for type ``tok``."""
    if len(tok) == 2:
        return {"f8": "({a}.__class__ is float or (isinstance({a}, _real) and not isinstance({a}, _inexact)))",
                "i8": "({a}.__class__ is int or (isinstance({a}, _integer) and not isinstance({a}, _inexact)))",
                "b1": "({a}.__class__ is bool or {a}.__class__ is _bool)",
                "u1": "False"}[tok]
    writable = "" if tok.endswith("r") else " and {a}.flags.writeable"
    dt = "_dt_" + tok[:2]
    return (f"({{a}}.__class__ is _nd and ({{a}}.dtype is {dt} or {{a}}.dtype == {dt}) and {{a}}.ndim == {tok[2]} "
            f"and {{a}}.flags.c_contiguous and {{a}}.flags.aligned{writable})")


def guarded(module) -> dict:
    """name -> the module's function behind a check of its arguments (see the module's docstring)."""
    out = {}
    for mod, entries in SIGNATURES.items():
        for fn, spec in entries.items():
            toks = spec.split(" -> ")[0].split()
            params = [f"a{i}" for i in range(len(toks))]
            test = " and ".join(_check(t).format(a=p) for t, p in zip(toks, params))
            src = (f"def {fn}({', '.join(params)}):\n"
                   f"    if {test}:\n"
                   f"        return _aot({', '.join(params)})\n"
                   f"    return _jit({mod!r}, {fn!r})({', '.join(params)})\n")
            ns = {"_aot": getattr(module, fn), "_jit": _jit, "_nd": np.ndarray, "_real": (np.floating, np.integer),
                  "_integer": np.integer, "_bool": np.bool_,
                  "_inexact": (np.longdouble, np.timedelta64), **{f"_dt_{k}": v for k, v in _DTYPES.items()}}
            exec(src, ns)
            out[fn] = ns[fn]
    return out


def jit_functions() -> dict:
    """name -> the JIT function of every entry of :data:`SIGNATURES` (imports numba)."""
    return {fn: getattr(importlib.import_module("cgpost." + mod), fn)
            for mod, entries in SIGNATURES.items() for fn in entries}


def _jit(mod: str, fn: str):
    FALLBACKS[fn] = FALLBACKS.get(fn, 0) + 1
    return getattr(importlib.import_module("cgpost." + mod), fn)
