"""The cgpost command on dump files: results, output format, bad input."""
import copy
import gzip
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.cli import main
from compare import assert_fields_close
from dumpfiles import write_atoms, write_contacts
from systems import random_system

W = 0.3
GRAVITY = (0.3, 0.0, -1.0)


def snapshots(n=4, seed=30):
    """Frames with changing atom counts (a particle lost after frame 1) and ids unsorted."""
    out = []
    for k in range(n):
        s, _ = random_system(seed=seed + k, n_flow=25, n_base=10, lengths=(4.0, 3.5, 8.0))
        # the same particle keeps its id (and role) from frame to frame
        new = dict(zip(s.ids, 101 + np.arange(s.n_particles)))
        remap = np.vectorize(new.get)
        s.ids = remap(s.ids)
        s.contacts = cg.Contacts(remap(s.contacts.id1), remap(s.contacts.id2), s.contacts.force)
        s.timestep = 1000 + 100 * k
        if k >= 1:  # drop a flow particle that has no contact
            c = s.contacts
            used = set(c.id1) | set(c.id2)
            lone = [i for i in range(s.n_particles) if s.ids[i] not in used and not s.boundary[i]]
            if lone:
                keep = np.ones(s.n_particles, bool)
                keep[lone[0]] = False
                s = cg.Snapshot(s.box, ids=s.ids[keep], positions=s.positions[keep], masses=s.masses[keep],
                                velocities=s.velocities[keep], radii=s.radii[keep], types=s.types[keep],
                                forces=s.forces[keep], boundary=s.boundary[keep], contacts=c, timestep=s.timestep)
        # forces as the dump will sum them: fn + ft with fn = 0.7 f
        c = s.contacts
        s.contacts = cg.Contacts(c.id1, c.id2, c.force * 0.7 + (c.force - c.force * 0.7))
        out.append(s)
    return out


@pytest.fixture(scope="module")
def dumps(tmp_path_factory):
    d = tmp_path_factory.mktemp("dumps")
    snaps = snapshots()
    rng = np.random.default_rng(0)
    write_atoms(d / "atoms.dump.gz", snaps, columns=("mass", "z", "id", "vz", "x", "type", "radius", "y", "vx",
                                                     "vy", "fx", "fy", "fz"), order=lambda n: rng.permutation(n))
    write_contacts(d / "contacts.dump", snaps)
    return d, snaps


def reference(snaps, grid, fields=None, **kw):
    coarse = cg.CoarseGrainer(grid, cg.Gaussian(W), gravity=GRAVITY, fields=fields, **kw)
    avg = cg.TimeAverage(coarse)
    for s in snaps:
        avg.add(s)
    return avg.result()


def run_cli(args, capsys=None):
    code = main([str(a) for a in args])
    return code


def test_fields_equal_the_engine_on_the_same_snapshots(dumps, tmp_path):
    d, snaps = dumps
    out = tmp_path / "out.h5"
    assert run_cli([d / "atoms.dump.gz", d / "contacts.dump", "-o", out, "--width", W, "--boundary-types", "2",
                    "--gravity", "0.3,0,-1", "--grid", "z=0:8:101", "--quiet"]) == 0
    ref = reference(snaps, cg.Grid.linspace(z=(0, 8, 101)))
    with h5py.File(out) as h5:
        # %.17g round-trips float64 exactly: the only difference is summation order (the command
        # sums small frames in stacks), ~1e-16 of each sum
        assert_fields_close(h5, ref, rtol=1e-12, atol=1e-13, names=cg.FIELDS)
        assert h5["stress"].shape == (101, 3, 3) and h5["velocity"].shape == (101, 3)
        np.testing.assert_array_equal(h5["z"][()], np.linspace(0, 8, 101))
        a = h5.attrs
        assert a["kernel"] == "gaussian" and a["width"] == W and a["cutoff"] == pytest.approx(3 * W)
        assert list(a["timesteps"]) == [1000, 1100, 1200, 1300] and a["n_snapshots"] == 4
        assert a["averaged_axes"] == "x,y" and list(a["box_lengths"]) == [4.0, 3.5, 8.0]
        assert "compression negative" in a["sign_convention"]
        assert a["input_atoms"].endswith("atoms.dump.gz") and a["cgpost_version"] == cg.__version__
        assert list(a["gravity"]) == [0.3, 0.0, -1.0]


def test_xarray_opens_with_named_dimensions(dumps, tmp_path):
    import xarray as xr  # a test dependency (pip install -e ".[test]")
    d, _ = dumps
    out = tmp_path / "out.h5"
    assert run_cli([d / "atoms.dump.gz", d / "contacts.dump", "-o", out, "--width", W, "--boundary-types", "2",
                    "--grid", "x=0:3.9:14", "--grid", "z=0:8:21", "--quiet"]) == 0
    with xr.open_dataset(out, engine="h5netcdf") as ds:
        assert ds["stress"].dims == ("x", "z", "alpha", "beta")
        assert ds["density"].dims == ("x", "z")
        assert ds["ifd"].dims == ("x", "z", "alpha")
        np.testing.assert_array_equal(ds["x"].values, np.linspace(0, 3.9, 14))


def test_default_grid_and_zero_gravity_recorded(dumps, tmp_path):
    d, snaps = dumps
    out = tmp_path / "out.h5"
    assert run_cli([d / "atoms.dump.gz", d / "contacts.dump", "-o", out, "--width", W, "--boundary-types", "2",
                    "--quiet"]) == 0
    with h5py.File(out) as h5:
        z = h5["z"][()]
        # z is not periodic: the grid runs a cutoff (3W) past each face
        assert z[0] == 0 - 3 * W and z[-1] == 8 + 3 * W
        assert np.all(np.diff(z) <= W / 5 + 1e-12) and np.all(np.diff(z) > 0.99 * W / 5)
        assert "zero" in h5.attrs["gravity_note"]
        assert np.all(h5["body_force_density"][()] == 0)


def test_steps_every_and_jobs(dumps, tmp_path):
    d, snaps = dumps
    base = [d / "atoms.dump.gz", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--quiet",
            "--grid", "z=0:8:51", "--gravity", "0.3,0,-1"]
    assert run_cli(base + ["-o", tmp_path / "a.h5", "--steps", "1100:", "--every", "2"]) == 0
    with h5py.File(tmp_path / "a.h5") as h5:
        assert list(h5.attrs["timesteps"]) == [1100, 1300]
        ref = reference([snaps[1], snaps[3]], cg.Grid.linspace(z=(0, 8, 51)))
        np.testing.assert_allclose(h5["stress"][()], ref["stress"], rtol=1e-12, atol=1e-13)
    assert run_cli(base + ["-o", tmp_path / "serial.h5"]) == 0
    assert run_cli(base + ["-o", tmp_path / "par.h5", "--jobs", "2"]) == 0
    with h5py.File(tmp_path / "serial.h5") as a, h5py.File(tmp_path / "par.h5") as b:
        assert list(a.attrs["timesteps"]) == list(b.attrs["timesteps"])
        assert_fields_close(b, a, rtol=1e-13, atol=1e-14, names=cg.FIELDS)  # two blocks summed in another order: rounding only


def test_mdanalysis_selection_equals_boundary_types(dumps, tmp_path):
    d, _ = dumps
    common = [d / "atoms.dump.gz", d / "contacts.dump", "--width", W, "--quiet", "--grid", "z=0:8:51"]
    assert run_cli(common + ["-o", tmp_path / "t.h5", "--boundary-types", "2"]) == 0
    assert run_cli(common + ["-o", tmp_path / "s.h5", "--boundary", "type 2"]) == 0
    with h5py.File(tmp_path / "t.h5") as a, h5py.File(tmp_path / "s.h5") as b:
        np.testing.assert_array_equal(a["stress"][()], b["stress"][()])


def test_scaled_and_unwrapped_positions_and_column_map(tmp_path):
    snaps = snapshots(2, seed=50)
    grid = cg.Grid.linspace(z=(0, 8, 51))
    ref = reference(snaps, grid)
    # unwrapped positions moved by whole box lengths give the same fields
    moved = copy.deepcopy(snaps)
    for s in moved:
        s.positions[:, 0] += 4.0 * (np.arange(s.n_particles) % 3)
    write_atoms(tmp_path / "u.dump", moved, columns=("id", "type", "xu", "yu", "zu", "vx", "vy", "vz", "mass",
                                                     "diameter"))
    write_atoms(tmp_path / "s.dump", snaps, columns=("id", "type", "xs", "ys", "zs", "vx", "vy", "vz", "mass",
                                                     "radius"))
    raw = ("c_pp[1]", "c_pp[2]", "c_pl[1]", "c_pl[2]", "c_pl[3]", "c_pl[4]", "c_pl[5]", "c_pl[6]")
    write_contacts(tmp_path / "c.dump", snaps, names=raw)
    cmap = "id1=c_pp[1],id2=c_pp[2],fnx=c_pl[1],fny=c_pl[2],fnz=c_pl[3],ftx=c_pl[4],fty=c_pl[5],ftz=c_pl[6]"
    for atoms, tol in (("u.dump", 1e-11), ("s.dump", 1e-9)):  # xs·L + lo rounds at ~1e-15 of L
        out = tmp_path / (atoms + ".h5")
        assert run_cli([tmp_path / atoms, tmp_path / "c.dump", "-o", out, "--width", W, "--boundary-types", "2",
                        "--gravity", "0.3,0,-1", "--grid", "z=0:8:51", "--quiet", "--contact-columns", cmap]) == 0
        with h5py.File(out) as h5:
            for name in ("density", "stress_contact", "stress_boundary", "ifd", "stress_kinetic"):
                np.testing.assert_allclose(h5[name][()], ref[name], rtol=tol, atol=tol * np.abs(ref[name]).max(),
                                           err_msg=f"{atoms} {name}")


def test_liggghts_pair_gran_local_layout(tmp_path):
    snaps = snapshots(2, seed=60)
    # compute pair/gran/local id force: columns id1 id2 periodic fx fy fz, named c_1[1..6]
    path = tmp_path / "lig.dump"
    with open(path, "w") as f:
        for s in snaps:
            c = s.contacts
            f.write(f"ITEM: TIMESTEP\n{s.timestep}\nITEM: NUMBER OF ENTRIES\n{len(c)}\nITEM: BOX BOUNDS pp pp ff\n")
            for a in range(3):
                f.write(f"{s.box.lo[a]:.17g} {s.box.hi[a]:.17g}\n")
            f.write("ITEM: ENTRIES " + " ".join(f"c_1[{k}]" for k in range(1, 7)) + "\n")
            for r in range(len(c)):
                f.write(f"{c.id1[r]} {c.id2[r]} 0 " + " ".join(f"{v:.17g}" for v in c.force[r]) + "\n")
    write_atoms(tmp_path / "a.dump", snaps)
    out = tmp_path / "o.h5"
    assert run_cli([tmp_path / "a.dump", path, "-o", out, "--width", W, "--boundary-types", "2", "--grid",
                    "z=0:8:51", "--liggghts", "id force", "--quiet"]) == 0
    ref = reference(snaps, cg.Grid.linspace(z=(0, 8, 51)), fields=["stress_contact", "ifd"])
    with h5py.File(out) as h5:
        np.testing.assert_allclose(h5["stress_contact"][()], ref["stress_contact"], rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(h5["ifd"][()], ref["ifd"], rtol=1e-12, atol=1e-13)
    assert cg.dumps.liggghts_columns(None) [:6] == ["x1", "y1", "z1", "x2", "y2", "z2"]
    assert len(cg.dumps.liggghts_columns(None, history=3)) == 6 + 6 + 3 + 3 + 3 + 3 + 1


def test_plot_depth_profile_and_map(dumps, tmp_path):
    d, _ = dumps
    for grid, name in ((["z=0:8:101"], "p.png"), (["x=0:3.9:20", "z=0:8:30"], "m.png")):
        args = [d / "atoms.dump.gz", d / "contacts.dump", "-o", tmp_path / (name + ".h5"), "--width", W,
                "--boundary-types", "2", "--gravity", "0.3,0,-1", "--quiet", "--plot", tmp_path / name]
        for g in grid:
            args += ["--grid", g]
        assert run_cli(args) == 0
        with open(tmp_path / name, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


# -- bad input: one line naming file and place, exit code 2, no output ------------------------------

def _bad(tmp_path, args, *expect):
    out = tmp_path / "bad.h5"
    proc = subprocess.run([sys.executable, "-m", "cgpost.cli"] + [str(a) for a in args] + ["-o", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 2, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("cgpost: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for e in expect:
        assert e in lines[0], lines[0]
    assert not out.exists()
    assert not [p for p in os.listdir(tmp_path) if p.startswith("bad.h5")]
    return lines[0]


@pytest.fixture()
def good(tmp_path):
    snaps = snapshots(3, seed=70)
    write_atoms(tmp_path / "a.dump", snaps)
    write_contacts(tmp_path / "c.dump", snaps)
    return tmp_path, snaps


def test_error_missing_column(good):
    d, snaps = good
    write_atoms(d / "nomass.dump", snaps, columns=("id", "type", "x", "y", "z"))
    _bad(d, [d / "nomass.dump", d / "c.dump", "--width", W], "nomass.dump:9:", "timestep 1000", "mass")
    write_contacts(d / "noft.dump", snaps, columns=("id1", "id2", "fnx", "fny", "fnz"))
    _bad(d, [d / "a.dump", d / "noft.dump", "--width", W], "noft.dump:9:", "ftx fty ftz")


def test_truncated_last_frame_is_read_up_to_the_last_complete_one(good, tmp_path):
    # a crashed or running simulation: the last frame is cut; the run uses the frames before it and warns
    d, snaps = good
    write_atoms(d / "trunc.dump.gz", snaps, truncate=True)
    out = tmp_path / "t.h5"
    proc = subprocess.run([sys.executable, "-m", "cgpost.cli", str(d / "trunc.dump.gz"), str(d / "c.dump"),
                           "--width", str(W), "--boundary-types", "2", "--quiet", "-o", str(out)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("cgpost: warning: ") and "trunc.dump.gz:" in lines[0]
    assert "timestep 1100" in lines[0]
    with h5py.File(out) as h5:
        np.testing.assert_array_equal(h5["timesteps"][()] if "timesteps" in h5 else h5.attrs["timesteps"],
                                      [1000, 1100])


def test_error_unknown_contact_id(good):
    d, snaps = good
    bad = copy.deepcopy(snaps)
    bad[1].contacts.id2[3] = 99999
    write_contacts(d / "c2.dump", bad)
    _bad(d, [d / "a.dump", d / "c2.dump", "--width", W], "timestep 1100", "99999")


def test_error_duplicate_atom_id(good):
    d, _ = good
    text = open(d / "a.dump").read().splitlines()
    first = text[9].split()
    text[11] = " ".join([first[0]] + text[11].split()[1:])  # line 12 repeats the id on line 10
    open(d / "dup.dump", "w").write("\n".join(text) + "\n")
    _bad(d, [d / "dup.dump", d / "c.dump", "--width", W], "dup.dump:12:", "timestep 1000",
         f"atom id {first[0]} appears twice")


def test_error_non_finite_number(good):
    d, _ = good
    text = open(d / "a.dump").read().splitlines()
    text[12] = " ".join(["nan" if k == 3 else w for k, w in enumerate(text[12].split())])
    open(d / "nan.dump", "w").write("\n".join(text) + "\n")
    _bad(d, [d / "nan.dump", d / "c.dump", "--width", W], "nan.dump:13:", "non-finite", "'y'")


def test_error_box_differs(good):
    d, snaps = good
    other = copy.deepcopy(snaps)
    other[2].box = cg.Box([0, 0, 0], [4.5, 3.5, 8.0], [True, True, False])
    write_contacts(d / "cbox.dump", other)
    _bad(d, [d / "a.dump", d / "cbox.dump", "--width", W], "cbox.dump:", "timestep 1200", "box differs")


def test_error_timestep_mismatch(good):
    d, snaps = good
    write_contacts(d / "c_short.dump", [snaps[0], snaps[2]])
    _bad(d, [d / "a.dump", d / "c_short.dump", "--width", W], "c_short.dump", "timestep 1100", "missing")


def test_error_bad_options(good):
    d, _ = good
    _bad(d, [d / "a.dump", d / "c.dump", "--width", 0], "--width")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", -1], "--width")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--grid", "x=-5:9:11"], "--grid", "outside the box",
         "periodic")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--grid", "z=0:8:11", "--grid", "Z=0:8:11"], "--grid",
         "twice")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", "nan"], "--width")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", "inf"], "--width")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--fields", ","], "--fields", "empty")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--fields", "density,no_such_field"], "--fields", "no_such_field")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--gravity", "-1,0"], "--gravity")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--no-such-option"], "--no-such-option")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--grid", "q=0:1:11"], "--grid", "unknown axis")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--grid", "z=0:1"], "--grid", "AXIS=MIN:MAX:N")
    _bad(d, [d / "missing.dump", d / "c.dump", "--width", W], "missing.dump", "no such file")
    for bad in ("prop zz < 2", "type 2 and and", "resid 1:", "byres (", "   "):  # MDAnalysis cannot evaluate them
        _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--boundary", bad], "selection")
    _bad(d, [d / "a.dump", d / "c.dump", "--width", W, "--boundary", ""], "--boundary", "empty")


def test_error_unwritable_output(good):
    d, _ = good
    proc = subprocess.run([sys.executable, "-m", "cgpost.cli", str(d / "a.dump"), str(d / "c.dump"), "--width",
                           str(W), "-o", str(d / "nodir" / "out.h5")], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "cannot write" in proc.stderr


def test_reader_keeps_float64_as_printed(tmp_path):
    # 17 significant digits survive the round trip bit for bit, in the dump's own coordinates
    from cgpost.read import read_frames
    x = np.array([1e-300, 0.1, 2.0 / 3.0, -123456.78901234567, np.nextafter(1.0, 2.0)])
    box = cg.Box([-5e5, -5e5, -5e5], [5e5, 5e5, 5e5], [True, True, True])
    s = cg.Snapshot(box, ids=np.arange(1, 6), positions=np.c_[x, x[::-1], -x], masses=np.ones(5), radii=np.ones(5),
                    types=np.ones(5))
    write_atoms(tmp_path / "x.dump.gz", [type("S", (), dict(vars(s), n_particles=5, timestep=7))()],
                columns=("id", "type", "x", "y", "z"))
    frame = next(read_frames(tmp_path / "x.dump.gz"))
    np.testing.assert_array_equal(frame.column("x"), x)
    np.testing.assert_array_equal(frame.column("z"), -x)
    assert frame.data.dtype == np.float64
    with gzip.open(tmp_path / "x.dump.gz", "rt") as f:
        assert "0.10000000000000001" in f.read()


def test_long_timestep_lists_go_to_a_dataset(tmp_path):
    # 40 001 timesteps (the paper's average) exceed HDF5's 64 kB attribute limit
    from cgpost.write import write_fields
    grid = cg.Grid.linspace(z=(0, 1, 5))
    f = cg.Fields(grid, {"density": np.arange(5.0)})
    steps = np.arange(40001, dtype=np.int64) * 25
    write_fields(tmp_path / "t.h5", f, {"timesteps": steps, "n_snapshots": 40001})
    with h5py.File(tmp_path / "t.h5") as h5:
        np.testing.assert_array_equal(h5["timesteps"][()], steps)
        assert "dataset /timesteps" in h5.attrs["timesteps"] and h5.attrs["n_snapshots"] == 40001
