"""Hostile input: every input, option and interruption ends in a correct result, a one-line
``cgpost: error:`` with exit 2, or a correct result with one-line ``cgpost: warning:`` lines —
never a traceback, a partial or temporary file, a silent NaN or a plausible wrong number.

Most of it runs ``cgpost.cli.main`` in-process; the signal tests run real subprocesses."""
import gzip
import os
import signal
import subprocess
import sys
import time
import types
import zlib

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.cli import main
from dumpfiles import write_atoms, write_contacts, write_pair
from test_cli import snapshots

W = 0.3


def run(args, capsys):
    """Run the CLI in-process: (exit code, stderr lines).  A Python or numpy warning that would
    reach stderr fails the test."""
    import warnings
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        code = main([str(a) for a in args])
    assert not caught, [str(w.message) for w in caught]
    err = capsys.readouterr().err
    return code, [ln for ln in err.splitlines() if ln.strip()]


def assert_clean(code, lines, folder, inputs, out, allowed=(0, 2)):
    """The principle: exit 0 or 2; stderr lines are one-line cgpost errors (at most one, last) or
    warnings; no traceback; nothing left in ``folder`` but the inputs and, on success, the output,
    which is then finite."""
    assert code in allowed, (code, lines)
    text = "\n".join(lines)
    assert "Traceback" not in text and "internal error" not in text, text
    for ln in lines:
        assert ln.startswith("cgpost: error: ") or ln.startswith("cgpost: warning: "), text
    errors = [ln for ln in lines if ln.startswith("cgpost: error: ")]
    assert len(errors) == (1 if code else 0), text
    if code:
        assert lines[-1] == errors[0], text
    left = set(os.listdir(folder)) - {os.path.basename(p) for p in inputs}
    if code == 0:
        assert left == {os.path.basename(out)}, (left, text)
        with h5py.File(out) as h5:
            for name, ds in h5.items():
                if ds.dtype.kind == "f":
                    assert np.all(np.isfinite(ds[()])), name
    else:
        assert not left, (left, text)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("base")
    snaps = snapshots(3, seed=70)
    write_pair(d, snaps)
    return d, snaps


def _copy(src, dst, data=None):
    with open(dst, "wb") as f:
        f.write(open(src, "rb").read() if data is None else data)


# -- 1. grids past the box ---------------------------------------------------------------------------------

def _face_system():
    """Flow particles touching both non-periodic faces (z = 0 and z = 8) and boundary particles in the middle."""
    box = cg.Box([0, 0, 0], [4.0, 3.5, 8.0], [True, True, False])
    rng = np.random.default_rng(5)
    n = 12
    pos = np.c_[rng.uniform(0, 4, n), rng.uniform(0, 3.5, n), np.r_[np.full(4, 0.5), np.full(4, 7.5),
                                                                        rng.uniform(3, 5, 4)]]
    snap = cg.Snapshot(box, ids=np.arange(1, n + 1), positions=pos, masses=rng.uniform(0.5, 2, n),
                       velocities=rng.normal(size=(n, 3)), radii=np.full(n, 0.5),
                       types=np.r_[np.ones(8, int), np.full(4, 2)], forces=np.zeros((n, 3)), timestep=100)
    snap.contacts = cg.Contacts(np.array([1, 5]), np.array([9, 10]), np.array([[0.1, 0.2, 0.3], [0.3, -0.2, 0.1]]))
    return snap


def test_default_grid_keeps_the_mass_of_particles_touching_a_face(tmp_path, capsys):
    """∫ρ dV = Σm (flow) to rounding with the default grid, which runs the cutoff past each
    non-periodic face; the old box-limited grid loses the kernel mass that spills past the faces.
    The cutoff is 8W so the truncated Gaussian is smooth to rounding and the trapezoid sum on a
    grid of spacing ≤ W/5 is exact to rounding (see test_balance.py)."""
    snap = _face_system()
    write_atoms(tmp_path / "a.dump", [snap])
    write_contacts(tmp_path / "c.dump", [snap])
    flow_mass = snap.masses[snap.types == 1].sum()
    area = 4.0 * 3.5
    out = tmp_path / "o.h5"

    def mass(*extra):
        code, lines = run([tmp_path / "a.dump", tmp_path / "c.dump", "-o", out, "--width", W, "--cutoff", 8 * W,
                           "--boundary-types", "2", "--quiet", "--fields", "density", *extra], capsys)
        assert code == 0, lines
        with h5py.File(out) as h5:
            z, rho = h5["z"][()], h5["density"][()]
        assert np.diff(z).max() <= W / 5 * (1 + 1e-12)
        return rho.sum() * (z[1] - z[0]) * area, z

    m, z = mass()
    assert z[0] == pytest.approx(-8 * W) and z[-1] == pytest.approx(8 + 8 * W)
    assert m == pytest.approx(flow_mass, rel=1e-12)
    n = int(np.ceil(8 / (W / 5))) + 1
    m_box, _ = mass("--grid", f"z=0:8:{n}")  # the old default: the box only
    assert abs(m_box - flow_mass) > 1e-3 * flow_mass


def test_explicit_grid_may_pass_a_non_periodic_face_not_a_periodic_one(base, tmp_path, capsys):
    d, _ = base
    out = tmp_path / "o.h5"
    code, lines = run([d / "a.dump", d / "c.dump", "-o", out, "--width", W, "--quiet", "--boundary-types", "2",
                       "--grid", "z=-2:10:121"], capsys)
    assert code == 0, lines
    code, lines = run([d / "a.dump", d / "c.dump", "-o", out, "--width", W, "--quiet", "--grid", "x=-1:4:11",
                       "--grid", "z=0:8:11"], capsys)
    assert code == 2 and "periodic" in lines[-1] and "--grid" in lines[-1]


# -- 2. outputs ---------------------------------------------------------------------------------------------

def test_outputs_that_are_inputs_devices_folders_or_each_other_are_refused(base, tmp_path, capsys):
    d, _ = base
    _copy(d / "a.dump", tmp_path / "a.dump")
    _copy(d / "c.dump", tmp_path / "c.dump")
    before = open(tmp_path / "a.dump", "rb").read()
    common = [tmp_path / "a.dump", tmp_path / "c.dump", "--width", W, "--boundary-types", "2", "--quiet"]
    os.symlink(tmp_path / "c.dump", tmp_path / "link.h5")
    os.mkfifo(tmp_path / "fifo")
    if os.path.exists("/dev/null") and not os.path.isfile("/dev/null"):  # a device (if nobody replaced it)
        cases_dev = [(["-o", "/dev/null"], "not a regular file")]
    else:
        cases_dev = []
    cases = [
        (["-o", tmp_path / "a.dump"], "input"),
        (["-o", tmp_path / "link.h5"], "input"),  # a link to an input is the input
        (["-o", tmp_path / "p.png", "--plot", tmp_path / "p.png"], "same file"),
        (["-o", tmp_path, ], "folder"),
        (["-o", tmp_path / "fifo"], "not a regular file"),
        (["-o", tmp_path / "o.h5", "--plot", tmp_path / "a.dump"], "format"),
        (["-o", tmp_path / "o.h5", "--plot", tmp_path / "fig.xyz"], "format"),
        (["-o", tmp_path / "o.h5", "--plot", tmp_path / "nofolder" / "p.png"], "does not exist"),
    ] + cases_dev
    for extra, expect in cases:
        code, lines = run(common + extra, capsys)
        assert code == 2 and len(lines) == 1 and lines[0].startswith("cgpost: error: ") and expect in lines[0], \
            (extra, lines)
    assert open(tmp_path / "a.dump", "rb").read() == before
    assert sorted(os.listdir(tmp_path)) == ["a.dump", "c.dump", "fifo", "link.h5"]


@pytest.mark.parametrize("ext,magic", [("pdf", b"%PDF"), ("svg", b"<?xml"), ("png", b"\x89PNG")])
def test_plot_writes_the_format_of_its_extension(base, tmp_path, capsys, ext, magic):
    d, _ = base
    code, lines = run([d / "a.dump", d / "c.dump", "-o", tmp_path / "o.h5", "--width", W, "--quiet",
                       "--boundary-types", "2", "--gravity", "0,0,-1", "--plot", tmp_path / f"p.{ext}"], capsys)
    assert code == 0 and not lines, lines
    assert open(tmp_path / f"p.{ext}", "rb").read(len(magic)) == magic
    assert sorted(os.listdir(tmp_path)) == ["o.h5", f"p.{ext}"]


# -- 3. truncated, growing and corrupt dumps ------------------------------------------------------------------

def _frame_starts(data: bytes):
    """Byte offsets of each 'ITEM: TIMESTEP' and the file end."""
    out, k = [], data.find(b"ITEM: TIMESTEP")
    while k >= 0:
        out.append(k)
        k = data.find(b"ITEM: TIMESTEP", k + 1)
    return out + [len(data)]


def _reference(snaps, out_grid):
    coarse = cg.CoarseGrainer(out_grid, cg.Gaussian(W))
    avg = cg.TimeAverage(coarse)
    for s in snaps:
        avg.add(s)
    return avg.result()


@pytest.mark.parametrize("which", ["atoms", "contacts"])
@pytest.mark.parametrize("compress", [False, True], ids=["plain", "gzip"])
def test_a_cut_dump_is_read_to_its_last_complete_frame(base, tmp_path, capsys, which, compress):
    """Cut at many byte positions: exit 0 with one warning naming the file and the last complete
    frame's timestep, fields equal to the engine's on the complete frames of both files; or, with
    no complete frame, exit 2 naming the file."""
    d, snaps = base
    name = "a.dump" if which == "atoms" else "c.dump"
    data = open(d / name, "rb").read()
    starts = _frame_starts(data)
    rng = np.random.default_rng(11 if compress else 12)
    cuts = sorted(set(rng.integers(1, len(data) - 1, 10).tolist() + [starts[1] + 3, starts[2] - 1, starts[2] + 1]))
    grid = cg.Grid.linspace(z=(0, 8, 41))
    for cut in cuts:
        for p in os.listdir(tmp_path):
            os.unlink(tmp_path / p)
        part = data[:cut]
        target = tmp_path / (name + (".gz" if compress else ""))
        if compress:  # a gzip stream that stops early, as a running simulation leaves it
            z = zlib.compressobj(6, zlib.DEFLATED, 31)
            part = z.compress(data) + z.flush(zlib.Z_SYNC_FLUSH)
            part = part[:max(10, int(len(part) * cut / len(data)))]
        _copy(None, target, part)
        other = "c.dump" if which == "atoms" else "a.dump"
        _copy(d / other, tmp_path / other)
        files = [target, tmp_path / other] if which == "atoms" else [tmp_path / other, target]
        out = tmp_path / "o.h5"
        code, lines = run(files + ["-o", out, "--width", W, "--boundary-types", "2", "--quiet", "--grid",
                                   "z=0:8:41", "--fields", "density,stress_contact"], capsys)
        assert_clean(code, lines, tmp_path, files, out)
        # what the reader can see: the cut text, or all that the cut gzip stream decodes to
        text = part if not compress else zlib.decompressobj(31).decompress(part)
        assert data.startswith(text)
        complete = sum(1 for k in range(3) if len(text) >= starts[k + 1])
        if complete == 0:
            assert code == 2 and name in lines[-1], lines
            continue
        assert code == 0, lines
        if complete < 3:
            assert len(lines) == 1 and "warning" in lines[0] and name in lines[0], lines
            assert f"timestep {snaps[complete - 1].timestep}" in lines[0], lines
        ref = _reference(snaps[:complete], grid)
        with h5py.File(out) as h5:
            assert h5.attrs["n_snapshots"] == complete
            np.testing.assert_allclose(h5["density"][()], ref["density"], rtol=1e-12, atol=1e-14)


def test_gzip_reading_with_isal_sees_what_zlib_sees(base, tmp_path, monkeypatch):
    """The reader decompresses with ISA-L's igzip and falls back to the standard library at a cut
    (igzip holds back the end of the last block there). Whatever the cut, with or without a start
    offset (the frame index of --scheduler), it returns the same frames, bit for bit, and the same
    truncation as a reader on the standard library alone."""
    import cgpost.read as R

    d, _ = base
    data = open(d / "c.dump", "rb").read()
    z = zlib.compressobj(6, zlib.DEFLATED, 31)
    stream = z.compress(data) + z.flush(zlib.Z_SYNC_FLUSH)
    starts = _frame_starts(data)
    rng = np.random.default_rng(4)

    def frames(path, start):
        cuts = []
        got = [(f.timestep, f.data) for f in R.read_frames(path, start=start, on_truncated=cuts.append)]
        return got, [c.message() for c in cuts]

    for cut in sorted(set(rng.integers(10, len(stream), 12).tolist() + [len(stream)])):
        path = tmp_path / "c.dump.gz"
        path.write_bytes(stream[:cut])
        for start in (None, (starts[1], data[:starts[1]].count(b"\n") + 1)):
            monkeypatch.setattr(R, "_GZIP", None)
            fast = frames(path, start)
            monkeypatch.setattr(R, "_GZIP", R._STDLIB_GZIP)
            ref = frames(path, start)
            assert [t for t, _ in fast[0]] == [t for t, _ in ref[0]] and fast[1] == ref[1], (cut, start)
            for (_, a), (_, b) in zip(fast[0], ref[0]):
                assert np.array_equal(a, b)


def test_gzip_read_ahead_sees_what_reading_alone_sees(base, tmp_path, monkeypatch):
    """A thread decompresses a gzip dump ahead of the parser (read._ReadAhead): whatever the cut or
    the corrupted byte, with or without a start offset, the frames (bit for bit), the truncation
    and the error are those of reading without it; a reader left after its first frame, or at its
    error, leaves no decompressing thread behind."""
    import threading

    import cgpost.read as R

    d, _ = base
    data = open(d / "c.dump", "rb").read()
    z = zlib.compressobj(6, zlib.DEFLATED, 31)
    stream = z.compress(data) + z.flush()
    starts = _frame_starts(data)
    rng = np.random.default_rng(9)
    monkeypatch.setattr(R._ReadAhead, "CHUNK", 1 << 12)  # many chunks, so the queue fills and drains

    def frames(path, start):
        cuts, got = [], []
        try:
            for f in R.read_frames(path, start=start, on_truncated=cuts.append):
                got.append((f.timestep, f.data))
        except R.DumpError as err:
            return got, [c.message() for c in cuts], str(err)
        return got, [c.message() for c in cuts], None

    cases = [("cut", int(c)) for c in rng.integers(10, len(stream), 10)] + [("cut", len(stream))]
    cases += [("flip", int(c)) for c in rng.integers(20, len(stream) - 10, 10)]
    for kind, at in cases:
        path = tmp_path / "c.dump.gz"
        path.write_bytes(stream[:at] if kind == "cut" else
                         stream[:at] + bytes([stream[at] ^ 0x5A]) + stream[at + 1:])
        for start in (None, (starts[1], data[:starts[1]].count(b"\n") + 1)):
            monkeypatch.setattr(R, "_SINGLE_CORE", False)
            ahead = frames(path, start)
            monkeypatch.setattr(R, "_SINGLE_CORE", True)
            alone = frames(path, start)
            assert [t for t, _ in ahead[0]] == [t for t, _ in alone[0]] and ahead[1:] == alone[1:], (kind, at, start)
            for (_, a), (_, b) in zip(ahead[0], alone[0]):
                assert np.array_equal(a, b)
    monkeypatch.setattr(R, "_SINGLE_CORE", False)
    monkeypatch.setattr(R._ReadAhead, "CHUNK", 1 << 20)  # a chunk's decompression outlasts a close without join
    (tmp_path / "c.dump.gz").write_bytes(stream * 20)
    frames_read = R.read_frames(tmp_path / "c.dump.gz")
    next(frames_read)
    frames_read.close()
    assert not [t for t in threading.enumerate() if t.name == "cgpost-gunzip"]


def test_a_growing_dump_is_read_as_far_as_it_was_written(base, tmp_path, capsys):
    """A frame written after the scan (the simulation still runs) is not read: the run uses what
    the scan saw, and a half-written frame appended later is no error."""
    from cgpost import pipeline
    d, snaps = base
    _copy(d / "a.dump", tmp_path / "a.dump")
    _copy(d / "c.dump", tmp_path / "c.dump")
    scan = pipeline.scan

    def scan_then_grow(src, selection):
        cuts = scan(src, selection)
        with open(tmp_path / "a.dump", "ab") as f:
            f.write(b"ITEM: TIMESTEP\n1300\nITEM: NUMBER OF ATOMS\n35\nITEM: BOX BOUNDS pp pp ff\n0 4\n")
        return cuts

    pipeline_scan = pytest.MonkeyPatch()
    import cgpost.coarse_grain as coarse_grain  # where the command's run scans the files
    pipeline_scan.setattr(coarse_grain, "scan", scan_then_grow)
    try:
        code, lines = run([tmp_path / "a.dump", tmp_path / "c.dump", "-o", tmp_path / "o.h5", "--width", W,
                           "--boundary-types", "2", "--quiet"], capsys)
    finally:
        pipeline_scan.undo()
    assert code == 0 and not lines, lines
    with h5py.File(tmp_path / "o.h5") as h5:
        assert h5.attrs["n_snapshots"] == 3


def test_a_corrupt_gzip_stream_is_an_error_naming_the_file(base, tmp_path, capsys):
    d, _ = base
    raw = gzip.compress(open(d / "a.dump", "rb").read())
    for pos in (len(raw) // 3, len(raw) // 2, len(raw) - 6):  # deflate data; the CRC at the end
        bad = bytearray(raw)
        bad[pos] ^= 0xFF
        for p in os.listdir(tmp_path):
            os.unlink(tmp_path / p)
        _copy(None, tmp_path / "a.dump.gz", bytes(bad))
        code, lines = run([tmp_path / "a.dump.gz", d / "c.dump", "-o", tmp_path / "o.h5", "--width", W,
                           "--boundary-types", "2", "--quiet"], capsys)
        assert code == 2 and len(lines) == 1 and "a.dump.gz:" in lines[0], lines
        assert os.listdir(tmp_path) == ["a.dump.gz"]


# -- 5. physically impossible data ------------------------------------------------------------------------

@pytest.mark.parametrize("column,value,expect", [
    ("mass", "0", "mass 0 is not positive"), ("mass", "-1.5", "mass -1.5 is not positive"),
    ("radius", "-0.5", "radius -0.5 is negative"), ("id", "1.5", "id 1.5 is not an integer"),
    ("type", "2.5", "type 2.5 is not an integer"), ("id", "1e300", "not an integer"),
])
def test_impossible_values_are_errors_naming_file_and_line(base, tmp_path, capsys, column, value, expect):
    d, _ = base
    lines = open(d / "a.dump").read().splitlines()
    cols = lines[8].split()[2:]
    row = lines[12].split()
    row[cols.index(column)] = value
    lines[12] = " ".join(row)
    open(tmp_path / "x.dump", "w").write("\n".join(lines) + "\n")
    code, err = run([tmp_path / "x.dump", d / "c.dump", "-o", tmp_path / "o.h5", "--width", W, "--quiet"], capsys)
    assert code == 2 and len(err) == 1 and "x.dump:13: timestep 1000" in err[0] and expect in err[0], err


def test_a_timestep_twice_or_backwards_is_an_error(base, tmp_path, capsys):
    d, _ = base
    text = open(d / "a.dump").read()
    for new, what in (("1000", "appears twice"), ("900", "goes backwards")):
        bad = text.replace("ITEM: TIMESTEP\n1100\n", f"ITEM: TIMESTEP\n{new}\n")
        open(tmp_path / "t.dump", "w").write(bad)
        line = bad[:bad.index(f"TIMESTEP\n{new}\n", 10)].count("\n") + 2
        code, err = run([tmp_path / "t.dump", d / "c.dump", "-o", tmp_path / "o.h5", "--width", W, "--quiet"],
                        capsys)
        assert code == 2 and len(err) == 1 and f"t.dump:{line}:" in err[0] and what in err[0], err


# -- 6. likely mistakes -------------------------------------------------------------------------------------

def test_likely_mistakes_warn(base, tmp_path, capsys):
    d, snaps = base
    # boundary particles that never move, and no boundary selected
    still = [types.SimpleNamespace(**{**vars(s), "positions": s.positions.copy()}) for s in snaps]
    for s in still:
        s.positions[s.boundary] = snaps[0].positions[snaps[0].boundary][:s.boundary.sum()]
        s.n_particles = snaps[0].n_particles if False else s.ids.size
    write_atoms(tmp_path / "still.dump", still)
    common = ["-o", tmp_path / "o.h5", "--width", W, "--quiet"]
    code, lines = run([tmp_path / "still.dump", d / "c.dump"] + common, capsys)
    assert code == 0 and len(lines) == 1 and "never move" in lines[0] and "boundary" in lines[0], lines
    code, lines = run([tmp_path / "still.dump", d / "c.dump", "--boundary-types", "2"] + common, capsys)
    assert code == 0 and not lines, lines
    code, lines = run([d / "a.dump", d / "c.dump", "--boundary-types", "2", "--plot", tmp_path / "p.png"] + common,
                      capsys)
    assert code == 0 and len(lines) == 1 and "weight of the flow above" in lines[0] and "gravity" in lines[0]
    code, lines = run([d / "a.dump", d / "c.dump", "--boundary-types", "2", "--density", "2.5"] + common, capsys)
    assert code == 0 and len(lines) == 1 and "--density" in lines[0] and "mass column" in lines[0], lines
    code, lines = run([d / "a.dump", d / "c.dump", "--boundary-types", "2", "--cutoff", "0.2"] + common, capsys)
    assert code == 0 and len(lines) == 1 and "--cutoff 0.2 is below --width 0.3" in lines[0], lines


# -- 7. runs that cannot fit -------------------------------------------------------------------------------

def test_runs_that_cannot_fit_are_refused_up_front(base, tmp_path, capsys, monkeypatch):
    """Memory from the grid (before it is built: W = 1e-9 asks for 4e10 points); work from grid,
    kernel and data (here against a limit lowered to 1e6 evaluations: a kernel wider than the grid
    touches all 20 000 points for each of 35 particles in 3 frames, W = 0.3 only ~4500)."""
    from cgpost import options
    d, _ = base
    common = [d / "a.dump", d / "c.dump", "-o", tmp_path / "o.h5", "--quiet", "--boundary-types", "2"]
    t = time.perf_counter()
    for extra, expect in ((["--width", "1e-9"], "GB of memory"),
                          (["--width", W, "--grid", "x=0:4:500", "--grid", "y=0:3.5:500", "--grid", "z=0:8:400"],
                           "GB of memory")):
        code, lines = run(common + extra, capsys)
        assert code == 2 and len(lines) == 1 and expect in lines[0], lines
    assert time.perf_counter() - t < 5
    monkeypatch.setattr(options, "MAX_PAIRS", 1e6)
    code, lines = run(common + ["--width", "1e5", "--grid", "z=0:8:20000", "--fields", "density"], capsys)
    assert code == 2 and len(lines) == 1 and "kernel evaluations" in lines[0], lines
    assert not os.listdir(tmp_path)
    code, lines = run(common + ["--width", W, "--grid", "z=0:8:20000", "--fields", "density"], capsys)
    assert code == 0, lines


# -- 8. side walls, and a normal run that says nothing --------------------------------------------------------

def _side_wall_system():
    """A flow particle beside a boundary particle at the same height: its branch vector has no z
    component, so σʷ′ of a depth profile in z is infinite (paper §2.5)."""
    box = cg.Box([0, 0, 0], [4.0, 3.5, 8.0], [True, True, False])
    pos = np.array([[1.0, 1.0, 3.0], [2.0, 1.0, 3.0], [1.0, 1.0, 4.0]])
    out = []
    for k in range(2):
        s = cg.Snapshot(box, ids=np.array([1, 2, 3]), positions=pos + 0.01 * k * np.r_[0, 1, 1][:, None],
                        masses=np.ones(3), velocities=np.zeros((3, 3)), radii=np.array([0.5, 0.5, 0.5]),
                        types=np.array([1, 2, 1]), forces=np.zeros((3, 3)), timestep=10 * k)
        s.contacts = cg.Contacts(np.array([1, 1]), np.array([2, 3]), np.array([[-1.0, 0, 0], [0, 0, -0.5]]))
        out.append(s)
    return out


def test_side_walls_leave_the_extended_stress_out_of_the_default_fields(tmp_path, capsys):
    snaps = _side_wall_system()
    write_atoms(tmp_path / "a.dump", snaps)
    write_contacts(tmp_path / "c.dump", snaps)
    common = [tmp_path / "a.dump", tmp_path / "c.dump", "-o", tmp_path / "o.h5", "--width", W, "--quiet",
              "--boundary-types", "2", "--grid", "z=0:8:81"]
    for jobs in ("1", "2"):
        code, lines = run(common + ["--jobs", jobs], capsys)
        assert code == 0 and len(lines) == 1 and "warning" in lines[0] and "extended stress is left out" in lines[0]
        with h5py.File(tmp_path / "o.h5") as h5:
            assert "stress" in h5 and "stress_extended" not in h5 and "stress_boundary_extended" not in h5
    code, lines = run(common + ["--fields", "stress,stress_extended"], capsys)
    assert code == 2 and len(lines) == 1 and "infinite" in lines[0] and "--fields" in lines[0], lines


def test_an_ordinary_chute_run_prints_nothing(base, tmp_path, capsys):
    d, _ = base
    code, lines = run([d / "a.dump", d / "c.dump", "-o", tmp_path / "o.h5", "--width", W, "--quiet",
                       "--boundary-types", "2", "--gravity", "0.44,0,-0.9"], capsys)
    assert code == 0 and not lines, lines
    with h5py.File(tmp_path / "o.h5") as h5:
        assert "into the base" in h5.attrs["extended_stress_lines"] or "-1.0" in h5.attrs["extended_stress_lines"]


# -- 4. interruptions ------------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def slow_inputs(tmp_path_factory):
    """Dumps that take ~1–2 s to coarse-grain on a 3D grid with a large output to write."""
    d = tmp_path_factory.mktemp("slow")
    snaps = snapshots(4, seed=90)
    write_pair(d, snaps, "a.dump.gz", "c.dump")
    return d


def _handlers_installed(pid):
    """Whether process ``pid`` catches SIGTERM (Linux: the SigCgt mask of /proc/PID/status).  Python
    itself catches SIGINT from its start; SIGTERM is cgpost's own handler, installed with its SIGINT
    one as main() begins, before the heavy imports."""
    try:
        with open(f"/proc/{pid}/status") as f:
            mask = next(int(ln.split()[1], 16) for ln in f if ln.startswith("SigCgt:"))
    except (OSError, StopIteration):
        return False
    return bool(mask >> (signal.SIGTERM - 1) & 1)


def _interrupt(d, out_dir, sig, delay, jobs):
    """Run cgpost on the slow inputs and send ``sig`` ``delay`` seconds after its handlers are
    installed; (exit code, non-empty stderr lines, seconds from the handlers to the end)."""
    out = out_dir / "o.h5"
    cmd = [sys.executable, "-m", "cgpost.cli", str(d / "a.dump.gz"), str(d / "c.dump"), "-o", str(out),
           "--width", str(W), "--boundary-types", "2", "--quiet", "--jobs", str(jobs), "--plot", str(out_dir / "p.png"),
           "--grid", "x=0:4:61", "--grid", "z=-1:9:121"]
    proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    while not _handlers_installed(proc.pid) and proc.poll() is None:
        time.sleep(0.0005)
    t = time.perf_counter()
    try:  # which shared libraries it has loaded by then: numpy's takes ~0.1 s more, the polling 0.5 ms
        with open(f"/proc/{proc.pid}/maps") as f:
            before_numpy = "_multiarray_umath" not in f.read()
    except OSError:
        before_numpy = None
    if sig:
        time.sleep(delay)
        proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    _interrupt.before_numpy = before_numpy
    return proc.returncode, [ln for ln in err.splitlines() if ln.strip()], time.perf_counter() - t


def test_signals_at_any_moment_leave_nothing(slow_inputs, tmp_path):
    """SIGINT and SIGTERM at moments spread over a run (importing, reading, computing, writing the
    HDF5 file and the figure), serial and with --jobs 2: exit 130/143 with one line and nothing left,
    or (signal after the end) exit 0 with both outputs.  The moments count from the installation of
    cgpost's handlers, the first thing its main() does (before it is, a SIGTERM kills the interpreter
    before anything is written and a SIGINT is Python's KeyboardInterrupt: the ~0.05 s of the
    interpreter's own start-up and of importing cgpost.cli, which this test does not cover)."""
    d = slow_inputs
    # a first run only warms up: on a fresh install it also compiles the .pyc files and builds
    # matplotlib's font cache, seconds that later runs do not take (measured on it, the signals
    # came after most runs had ended: CI on a clean clone saw 2 interruptions of 8)
    code, _, _ = _interrupt(d, tmp_path, 0, 0.0, 1)
    assert code == 0
    for p in os.listdir(tmp_path):
        os.unlink(tmp_path / p)
    code, lines, duration = _interrupt(d, tmp_path, 0, 0.0, 1)  # no signal, just the duration
    assert code == 0 and not lines, lines
    assert _interrupt.before_numpy, "the handlers came after the imports: a signal in them is a traceback"
    for p in os.listdir(tmp_path):
        os.unlink(tmp_path / p)
    interrupted = 0
    rng = np.random.default_rng(3)
    # 0.0 and 0.02: in the imports (numpy, h5py, the compiled loops), before any option is read
    for k, frac in enumerate((0.0, 0.02, 0.1, 0.3, 0.5, 0.65, 0.8, 0.9, 0.97, 1.2)):
        sig = (signal.SIGINT, signal.SIGTERM)[k % 2]
        delay = max(0.0, frac * duration + (rng.uniform(-0.03, 0.03) if frac >= 0.1 else 0.0))
        code, lines, _ = _interrupt(d, tmp_path, sig, delay, 1 + k % 3 // 2)
        left = sorted(os.listdir(tmp_path))
        assert code or frac >= 0.1, (frac, lines)  # the imports take longer than the signal's delay
        if code == 0:
            assert left == ["o.h5", "p.png"] and not lines, (left, lines)
        else:
            interrupted += 1
            assert code == 128 + sig, (frac, code, lines)
            assert len(lines) == 1 and lines[0].startswith("cgpost: error: interrupted by"), (frac, lines)
            assert left == [], left
        for p in left:
            os.unlink(tmp_path / p)
    assert interrupted >= 5


def lammps_command():
    """``cgpost-lammps`` as its installed console script runs it: ``python -c`` of the entry point the
    package's metadata names (so that this checks what ``pip install`` wrote, not only the function)."""
    from importlib.metadata import entry_points

    ep, = [e for e in entry_points(group="console_scripts") if e.name == "cgpost-lammps"]
    module, func = ep.value.split(":")
    return [sys.executable, "-c", f"import sys; from {module} import {func}; sys.exit({func}())"]


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_cgpost_lammps_signals_in_its_start_up(tmp_path, sig):
    """cgpost-lammps imports numpy, h5py, the engine and LAMMPS before it runs a step: a signal at
    moments spread over that start (from its handlers' installation, before numpy, to the first
    samples of the 2D packing) ends it with one line and 128 + the signal, and no file."""
    delays = (0.0, 0.01, 0.05, 0.1, 0.2, 0.4, 0.8)
    for delay in delays:
        proc = subprocess.Popen(lammps_command() + ["packing2d", "-o", "p.h5", "--quiet"], cwd=tmp_path,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        while not _handlers_installed(proc.pid) and proc.poll() is None:
            time.sleep(0.0005)
        with open(f"/proc/{proc.pid}/maps") as f:
            before_numpy = "_multiarray_umath" not in f.read()
        time.sleep(delay)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        if proc.returncode == 0 and delay >= 0.2:  # the packing's run can be over by then: complete
            assert not lines and [p.name for p in tmp_path.iterdir()] == ["p.h5"], lines
            (tmp_path / "p.h5").unlink()
            continue
        assert proc.returncode == 128 + sig, (delay, proc.returncode, lines)
        assert lines == [f"cgpost-lammps: error: interrupted by {signal.Signals(sig).name}; no output written"], lines
        assert list(tmp_path.iterdir()) == [], (delay, list(tmp_path.iterdir()))
        if delay == 0.0:
            assert before_numpy, "the handlers came after the imports: a signal in them is a traceback"


# -- 9. generated corruptions ----------------------------------------------------------------------------------

GARBAGE = [b"nan", b"NaN", b"inf", b"-inf", b"1e309", b"-1e308", b"1e308", b"1e300", b"abc", b"", b"0x1F", b"1.5",
           b"-3", b"0", b"-0", b"99999999999999999999999", b"\x00", "\uff11".encode(), b"1e-320", b"--1", b"1,5",
           b"2147483648", b"-9223372036854775809", b"1 2", b"\xff\xfe", b"ITEM:", b"1e", b".", b"+"]


def _corrupt(data: bytes, rng) -> bytes:
    """One random corruption of a dump's bytes."""
    lines = data.split(b"\n")
    kind = rng.integers(0, 12)
    k = int(rng.integers(0, max(1, len(lines))))
    if kind == 0:  # truncate at a random byte
        return data[:int(rng.integers(0, len(data) + 1))]
    if kind == 1:  # delete a line
        return b"\n".join(lines[:k] + lines[k + 1:])
    if kind == 2:  # duplicate a line
        return b"\n".join(lines[:k + 1] + lines[k:])
    if kind == 3:  # swap two lines
        j = int(rng.integers(0, len(lines)))
        lines[k], lines[j] = lines[j], lines[k]
        return b"\n".join(lines)
    if kind in (4, 5, 6):  # replace a token with garbage
        words = lines[k].split(b" ")
        words[int(rng.integers(0, len(words)))] = GARBAGE[int(rng.integers(0, len(GARBAGE)))]
        lines[k] = b" ".join(words)
        return b"\n".join(lines)
    if kind == 7:  # change a count
        idx = [i for i, ln in enumerate(lines) if ln.startswith(b"ITEM: NUMBER OF")]
        i = idx[int(rng.integers(0, len(idx)))] + 1
        lines[i] = str(int(lines[i]) + int(rng.choice([-5, -1, 1, 3, 10 ** 6, -10 ** 6]))).encode()
        return b"\n".join(lines)
    if kind == 8:  # mangle a header line
        idx = [i for i, ln in enumerate(lines) if ln.startswith(b"ITEM:")]
        i = idx[int(rng.integers(0, len(idx)))]
        ln = bytearray(lines[i])
        ln[int(rng.integers(0, len(ln)))] = int(rng.integers(32, 127))
        lines[i] = bytes(ln)
        return b"\n".join(lines)
    if kind == 9:  # binary junk
        junk = rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
        at = int(rng.integers(0, len(data) + 1))
        return data[:at] + junk + data[at + int(rng.integers(0, 50)):]
    if kind == 10:  # empty file, or nothing but whitespace
        return [b"", b"\n\n", b" "][int(rng.integers(0, 3))]
    # box bounds mangled: lo > hi, or a huge box
    idx = [i for i, ln in enumerate(lines) if ln.startswith(b"ITEM: BOX")]
    i = idx[int(rng.integers(0, len(idx)))] + 1 + int(rng.integers(0, 3))
    lines[i] = [b"5 1", b"0 1e300", b"-1e300 1e300", b"0 0", b"1"][int(rng.integers(0, 5))]
    return b"\n".join(lines)


def _gzip_corrupt(data: bytes, rng) -> bytes:
    raw = bytearray(gzip.compress(data))
    kind = rng.integers(0, 3)
    if kind == 0:  # flip a byte
        raw[int(rng.integers(0, len(raw)))] ^= int(rng.integers(1, 256))
        return bytes(raw)
    if kind == 1:  # cut the compressed stream
        return bytes(raw[:int(rng.integers(0, len(raw)))])
    return bytes(raw) + rng.integers(0, 256, 20, dtype=np.uint8).tobytes()  # junk after the stream


def test_generated_corruptions_end_cleanly(base, tmp_path, capsys):
    """500 seeded corruptions of valid atom and contact dumps (plain and gzip): every run exits
    0 or 2 with one-line messages, leaves no partial or temporary file, and a successful run's
    output is finite.  A run that succeeds on a corrupted file must be one of the accepted
    readings of it (a truncated file read up to a frame, a changed value that is still valid)."""
    d, _ = base
    rng = np.random.default_rng(2024)
    clean = {"a": open(d / "a.dump", "rb").read(), "c": open(d / "c.dump", "rb").read()}
    outcomes = {0: 0, 2: 0}
    for case in range(500):
        folder = tmp_path / f"case{case}"
        folder.mkdir()
        files = {}
        hit = [("a", "c")[int(rng.integers(0, 2))]] + ([("a", "c")[int(rng.integers(0, 2))]] if rng.random() < 0.2
                                                       else [])
        for key in ("a", "c"):
            data = clean[key]
            gz = rng.random() < 0.3
            if key in hit:
                data = _gzip_corrupt(data, rng) if gz and rng.random() < 0.5 else _corrupt(data, rng)
                if gz and data[:2] != b"\x1f\x8b":
                    data = gzip.compress(data)
            elif gz:
                data = gzip.compress(data)
            files[key] = folder / (key + ".dump" + (".gz" if gz else ""))
            _copy(None, files[key], data)
        out = folder / "o.h5"
        extra = [["--jobs", "2"], ["--fields", "density,stress,ifd"], ["--grid", "x=0:4:9", "--grid", "z=-1:9:21"],
                 ["--steps", "1050:"], []][case % 5]
        code, lines = run([files["a"], files["c"], "-o", out, "--width", W, "--boundary-types", "2", "--quiet",
                           "--gravity", "0,0,-1"] + extra, capsys)
        assert_clean(code, lines, folder, list(files.values()), out)
        outcomes[code] += 1
    assert outcomes[0] > 20 and outcomes[2] > 100, outcomes


OPTION_VALUES = {
    "--width": ["0.3", "0", "-1", "nan", "inf", "1e300", "1e-300", "abc", "0.05", "3"],
    "--cutoff": ["0.9", "0.1", "0", "-2", "nan", "1e300", "x"],
    "--kernel": ["gaussian", "lucy", "heaviside", "box"],
    "--grid": ["z=0:8:41", "z=-1:9:11", "x=0:4:9", "x=-1:4:9", "y=0:3.5:1", "q=0:1:2", "z=0:1", "z=1:0:5",
               "z=0:8:0", "z=0:nan:5", "z=0:8:1e3", "Z=0:8:3", "x=0:4:99999999"],
    "--gravity": ["0,0,-1", "-1,0,0", "1,2", "a,b,c", "nan,0,0", "1e308,1e308,1e308", ""],
    "--fields": ["density", ",", "density,pressure", "stress_extended", "force_density", "velocity,velocity", ""],
    "--extended-lines": ["down", "branch", "0,0,-1", "0,0,0", "up", "1,nan,0"],
    "--steps": ["1000:1100", ":", "5:", "a:b", "1100", "2000:3000"],
    "--every": ["1", "2", "0", "-1", "x"],
    "--jobs": ["1", "2", "0", "x"],
    "--density": ["2.5", "-1", "nan", "0"],
    "--boundary-types": ["2", "1,2", "x", "", "99"],
    "--boundary": ["type 2", "garbage(((", "prop z < 2", "id 1:5"],
    "--dimension": ["auto", "2", "3", "4"],
    "--plot": ["p.png", "p.pdf", "p.xyz", "o.h5", "a.dump"],
}


def test_generated_option_combinations_end_cleanly(base, tmp_path, capsys):
    """150 seeded combinations of valid and invalid option values, also given as two words
    (--gravity -1,0,0), run in-process: the same principle as for the inputs."""
    d, _ = base
    rng = np.random.default_rng(7)
    names = sorted(OPTION_VALUES)
    for case in range(150):
        folder = tmp_path / f"opt{case}"
        folder.mkdir()
        _copy(d / "a.dump", folder / "a.dump")
        _copy(d / "c.dump", folder / "c.dump")
        args = [folder / "a.dump", folder / "c.dump", "-o", folder / "o.h5", "--quiet"]
        if rng.random() < 0.9:
            args += ["--width", "0.3"]
        for name in rng.choice(names, int(rng.integers(1, 5)), replace=False):
            value = OPTION_VALUES[name][int(rng.integers(0, len(OPTION_VALUES[name])))]
            if name == "--plot":
                value = str(folder / value)
            args += [f"{name}={value}"] if rng.random() < 0.5 else [name, value]
        code, lines = run(args, capsys)
        plots = [a for a in os.listdir(folder) if a.startswith("p.")]
        assert code in (0, 2), (args, lines)
        if code == 0 and plots:  # the figure is an output too
            for p in plots:
                os.unlink(folder / p)
        assert_clean(code, lines, folder, [folder / "a.dump", folder / "c.dump"], folder / "o.h5")


# -- 7. memory of rays on a 3D map ----------------------------------------------------------------------------

def _near_horizontal_contact(vz):
    box = cg.Box([0, 0, 0], [20, 10, 16], [True, True, False])
    pos = np.array([[5.0, 5.0, 3.0], [6.5, 5.75, 3.0 - 1.5 * vz], [12, 5, 8]])
    return cg.Snapshot(box, ids=np.array([1, 2, 3]), positions=pos, masses=np.ones(3),
                       radii=np.array([0.5, 1.0, 0.5]), boundary=np.array([False, True, False]),
                       contacts=cg.Contacts(np.array([1]), np.array([2]), np.array([[1.0, 0.2, -0.3]])))


@pytest.mark.parametrize("lines", [None, (0, 0, -1)], ids=["branch", "down"])
def test_a_ray_nearly_parallel_to_the_faces_takes_bounded_memory(monkeypatch, lines):
    """One flow-boundary contact whose Eq. (24) ray crosses the 20 x 10 periodic box ~15 times
    before it leaves a 101 x 51 x 81 grid: cut into pieces its weights take tens of MB (the
    whole-path candidate box took 1.7 GB); the pieces give the uncut ray's field to 1e-8 (the
    uncut computation loses ~1e-10 measuring points ~300 lengths from the ray's start)."""
    import tracemalloc
    from cgpost import weights
    snap = _near_horizontal_contact(0.01)
    grid = cg.Grid.linspace(x=(0, 20, 101), y=(0, 10, 51), z=(0, 16, 81))
    coarse = cg.CoarseGrainer(grid, cg.Gaussian(0.25), fields=["stress_boundary_extended"], ray_direction=lines)
    tracemalloc.start()
    try:
        cut = coarse.compute(snap)["stress_boundary_extended"]
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 150e6, peak
    small = cg.Grid.linspace(x=(0, 20, 41), y=(0, 10, 21), z=(0, 8, 33))  # the uncut ray fits here
    coarse_small = cg.CoarseGrainer(small, cg.Gaussian(0.25), fields=["stress_boundary_extended"],
                                    ray_direction=lines)
    a = coarse_small.compute(snap)["stress_boundary_extended"]
    monkeypatch.setattr(weights, "_SPLIT", np.inf)
    b = coarse_small.compute(snap)["stress_boundary_extended"]
    assert np.abs(a).max() > 0
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-8 * np.abs(b).max())
    assert not np.array_equal(a, b)  # the pieces were used
    # the big grid's field, cut into pieces, is that field too: at the points the two grids share
    # (x, y, z whole numbers: every 5th point of the big grid; every 2nd, 2nd and 4th of the small)
    np.testing.assert_allclose(cut[::5, ::5, :41:5], a[::2, ::2, ::4], rtol=0, atol=1e-8 * np.abs(b).max())


WATCHER_RACE = """import ctypes, os, signal, sys, threading, time
from cgpost import interrupt, lammps_run
kill_after, inside_for, cleanup_for = (float(a) for a in sys.argv[1:4])
with interrupt.handling("cgpost-lammps", then_ignore=True) as st:
    open("out.h5", "w").close()
    interrupt.track_output("out.h5")
    stop = lammps_run.StopOnSignal("cgpost-lammps",
                                   cleanup=lambda: (time.sleep(cleanup_for), interrupt.remove_written()))
    threading.Timer(kill_after, os.kill, (os.getpid(), signal.SIGTERM)).start()
    stop.inside.set()
    ctypes.CDLL(None).usleep(int(inside_for * 1e6))  # 'inside LAMMPS': C code, the GIL released
    stop.inside.clear()
    time.sleep(2)  # back in Python: the handler's Interrupted is raised here
    stop.restore()
sys.exit(st.code)
"""


@pytest.mark.parametrize("case", range(12))
def test_a_signal_as_lammps_returns_is_said_once(tmp_path, case):
    """A signal that arrives while the main thread is inside LAMMPS, just before it returns, reaches
    both ends of a run: the watcher's thread (StopOnSignal: clean-up, the line, os._exit) and, once
    LAMMPS has returned, the Python handler (interrupt.handling: the same). Seen in CI: the line
    printed twice, the watcher still removing files while the main thread said it. Whichever ends
    the run, it is one line, 143 and no file. Generated moments: the signal before or after LAMMPS
    returns, the watcher's clean-up short or longer than the rest of LAMMPS's call."""
    rng = np.random.default_rng(case)
    inside_for = float(rng.uniform(0.05, 0.3))
    if case % 3 == 0:  # inside, the watcher's clean-up outlasting LAMMPS's call: both paths act
        kill_after = inside_for * float(rng.uniform(0.3, 0.9))
        cleanup_for = inside_for - kill_after + float(rng.uniform(0.05, 0.3))
    elif case % 3 == 1:  # inside, a quick clean-up: the watcher alone, as a signal in a long LAMMPS run
        kill_after, cleanup_for = inside_for * float(rng.uniform(0.3, 0.9)), 0.0
    else:  # after LAMMPS returned: the Python handler alone
        kill_after, cleanup_for = inside_for * float(rng.uniform(1.1, 1.5)), float(rng.uniform(0.0, 0.3))
    (tmp_path / "race.py").write_text(WATCHER_RACE)
    proc = subprocess.run([sys.executable, "race.py", str(kill_after), str(inside_for), str(cleanup_for)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 143, (proc.returncode, proc.stderr)
    assert proc.stderr.splitlines() == ["cgpost-lammps: error: interrupted by SIGTERM; no output written"], \
        (kill_after, inside_for, cleanup_for, proc.stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["race.py"]


NESTED_LATE = """import ctypes, os, signal, sys, threading, time
from cgpost import interrupt, lammps_run
kind, kill_after, inside_for, delay = sys.argv[1], *(float(a) for a in sys.argv[2:5])
PROG = "cgpost-lammps"
if kind == "late":  # the watcher's thread descheduled between its look at `inside` and its claim
    claim = interrupt.claim_end
    def slow_claim(*a):
        if threading.current_thread() is not threading.main_thread():
            time.sleep(delay)
        return claim(*a)
    interrupt.claim_end = slow_claim
with interrupt.handling(PROG, then_ignore=True) as outer:  # _entry.lammps_main's block
    with interrupt.handling(PROG, then_ignore=True) as st:  # lammps_cli's run's block
        stop = lammps_run.StopOnSignal(PROG, cleanup=interrupt.remove_written, grace=delay if kind == "grace" else None)
        try:
            threading.Timer(kill_after, os.kill, (os.getpid(), signal.SIGTERM)).start()
            if kind == "late":
                stop.inside.set()
                ctypes.CDLL(None).usleep(int(inside_for * 1e6))
                stop.inside.clear()
            time.sleep(2)
        finally:
            if kind == "grace":  # Python work holding the GIL before restore: the watcher's timer starts after it
                end = time.perf_counter() + inside_for
                while time.perf_counter() < end:
                    pass
            stop.restore()
    code = st.code
    time.sleep(max(0.3, 2 * delay))  # the way out (under MPI: the wait for the other ranks)
sys.exit(code)
"""


@pytest.mark.parametrize("case", range(8))
def test_a_late_watcher_or_grace_timer_does_not_say_it_again(tmp_path, case):
    """The command nests two handling() blocks (its entry point's and its run's). A watcher thread
    that claims the end late (descheduled after it saw LAMMPS running), or a grace timer that starts
    after restore() and fires as the process waits to exit, must find the run's end claimed: one line
    and 143 (an audit found both printing a second line when the claim was per block). Generated
    moments and delays."""
    rng = np.random.default_rng(100 + case)
    kind = "late" if case % 2 == 0 else "grace"
    inside_for = float(rng.uniform(0.05, 0.2))
    kill_after = inside_for * float(rng.uniform(0.2, 0.8)) if kind == "late" else 0.01
    delay = float(rng.uniform(0.1, 0.4))
    (tmp_path / "nested.py").write_text(NESTED_LATE)
    proc = subprocess.run([sys.executable, "nested.py", kind, str(kill_after), str(inside_for), str(delay)],
                          cwd=tmp_path, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 143, (proc.returncode, proc.stderr)
    assert proc.stderr.splitlines() == ["cgpost-lammps: error: interrupted by SIGTERM; no output written"], \
        (kind, kill_after, inside_for, delay, proc.stderr)


def test_an_error_that_follows_a_signal_ends_as_the_interruption(capsys):
    """A library that catches the interruption and raises its own error instead
    (matplotlib's "Invalid bounding box", seen once when SIGTERM arrived while
    the figure was drawn) must not turn a signal into exit 2: the run ends as
    interrupted, 128 + signal, one line, whatever the exception was."""
    import signal as signal_module

    from cgpost import interrupt, options

    returned = "not reached"
    with interrupt.handling("cgpost") as state:
        try:
            try:
                os.kill(os.getpid(), signal_module.SIGTERM)
                time.sleep(0.5)
            except BaseException:
                raise ValueError("Invalid bounding box") from None  # what the library did
        except Exception as err:
            returned = options.fail("cgpost", err)
    assert returned == "not reached" and state.code == 128 + signal_module.SIGTERM
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == ["cgpost: error: interrupted by SIGTERM; no output written"], lines
