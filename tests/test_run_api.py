"""The run API (issue 9): CoarseGrain(source, grid, kernel, ...).run(start, stop,
step, backend, n_workers) on a sequence of snapshots, a generator, dump files
and LAMMPS in situ; Results.to_xarray() and .save(); iter_snapshots."""
import h5py
import numpy as np
import pytest

from compare import assert_fields_close
import cgpost as cg
from test_cli import GRAVITY, W, dumps, reference, snapshots  # noqa: F401 - the dumps fixture

GRID = cg.Grid.linspace(z=(-1.0, 9.0, 101))


def close(a, b, name):
    # merging partial sums only reorders the additions: 1e-13 of each field's largest value
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-13 * max(np.abs(b).max(), 1e-300), err_msg=name)


def test_sequence_of_snapshots_serial_and_multiprocessing_equal_the_time_average():
    snaps = snapshots()
    ref = reference(snaps, GRID)
    for backend, n in (("serial", None), ("multiprocessing", 2), ("multiprocessing", 3)):
        run = cg.CoarseGrain(snaps, GRID, cg.Gaussian(W), gravity=GRAVITY).run(backend=backend, n_workers=n,
                                                                               verbose=False)
        assert run.results.meta["n_snapshots"] == len(snaps) and run.results.meta["backend"] == backend
        assert run.results.meta["timesteps"] == [s.timestep for s in snaps]
        for name in ref:
            close(run.results[name], ref[name], f"{backend} {n}: {name}")


def test_start_stop_step_select_frames_like_a_slice():
    snaps = snapshots()
    ref = reference(snaps[1::2], GRID)
    run = cg.CoarseGrain(snaps, GRID, cg.Gaussian(W), gravity=GRAVITY).run(start=1, step=2, verbose=False)
    assert run.results.meta["timesteps"] == [s.timestep for s in snaps[1::2]]
    for name in ref:
        close(run.results[name], ref[name], name)
    gen = cg.CoarseGrain((s for s in snaps), GRID, cg.Gaussian(W), gravity=GRAVITY).run(start=1, step=2,
                                                                                        verbose=False)
    for name in ref:
        close(gen.results[name], ref[name], "generator " + name)
    with pytest.raises(ValueError, match="serially"):
        cg.CoarseGrain((s for s in snaps), GRID, cg.Gaussian(W)).run(backend="multiprocessing", n_workers=2)
    with pytest.raises(ValueError, match="unknown backend"):
        cg.CoarseGrain(snaps, GRID, cg.Gaussian(W)).run(backend="dask!")
    with pytest.raises(ValueError, match="no frame"):
        cg.CoarseGrain(snaps, GRID, cg.Gaussian(W)).run(start=100)


def test_dump_source_equals_the_command_line(dumps, tmp_path):
    """DumpSource through the run API (serial and 2 processes) equals cgpost
    on the same files; iter_snapshots gives the files' snapshots."""
    d, snaps = dumps
    src = cg.DumpSource(str(d / "atoms.dump.gz"), str(d / "contacts.dump"), boundary_types=(2,))
    ref = reference(snaps, GRID)
    for backend in ("serial", "multiprocessing"):
        run = cg.CoarseGrain(src, GRID, cg.Gaussian(W), gravity=GRAVITY).run(backend=backend, n_workers=2,
                                                                             verbose=False)
        assert_fields_close(run.results, ref, rtol=1e-12, atol=1e-12, what=backend)
    got = list(cg.iter_snapshots(src, step=2))
    assert [s.timestep for s in got] == [s.timestep for s in snaps[::2]]
    assert got[0].n_particles == snaps[0].n_particles and len(got[0].contacts) == len(snaps[0].contacts)


def test_results_to_xarray_and_save(tmp_path):
    snaps = snapshots()
    run = cg.CoarseGrain(snaps, cg.Grid.linspace(x=(0, 3.9, 14), z=(-1, 9, 21)), cg.Gaussian(W),
                         gravity=GRAVITY).run(verbose=False)
    ds = run.results.to_xarray()
    assert ds["stress"].dims == ("x", "z", "alpha", "beta") and ds["density"].dims == ("x", "z")
    assert list(ds["alpha"].values) == ["x", "y", "z"] and ds["stress"].attrs["long_name"].startswith("sigma")
    np.testing.assert_array_equal(ds["stress"].values, run.results["stress"])
    run.save(tmp_path / "r.h5")
    with h5py.File(tmp_path / "r.h5") as h5:
        np.testing.assert_array_equal(h5["stress"][()], run.results["stress"])
        assert h5.attrs["n_snapshots"] == len(snaps)
    import xarray as xr

    back = xr.open_dataset(tmp_path / "r.h5", engine="h5netcdf")
    np.testing.assert_array_equal(back["density"].values, run.results["density"])


def test_lammps_source_in_situ():
    """A LAMMPS deck sampled in situ through the same API: the 2D packing,
    three samples 10 steps apart, equal to LammpsRun.sample itself."""
    from cgpost.lammps_run import LammpsRun

    base = lambda r, ids, types: types == 2  # noqa: E731
    grid = cg.Grid.linspace(y=(-1, 3, 81))
    runs = []
    for way in ("api", "direct"):
        lr = LammpsRun("packing2d.in", {"dump": "no"}).run_deck()
        if way == "api":
            res = cg.CoarseGrain(cg.LammpsSource(lr, 20, 10, boundary=base), grid, cg.Gaussian(0.125),
                                 gravity=(0, -1, 0)).run(verbose=False).results
        else:
            avg = cg.TimeAverage(cg.CoarseGrainer(grid, cg.Gaussian(0.125), gravity=(0, -1, 0)))
            lr.attach(10)
            res = lr.sample(avg, 20, 10, boundary=base).result()
        lr.close()
        runs.append(res)
    assert runs[0].meta["n_snapshots"] == 3
    for name in runs[1]:
        np.testing.assert_allclose(runs[0][name], runs[1][name], rtol=1e-13, atol=1e-14, err_msg=name)


def test_the_readme_example_runs_as_written(tmp_path, monkeypatch):
    """The README's first Python block, executed as it stands."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text[text.index("## Using the engine from Python"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    monkeypatch.chdir(tmp_path)
    exec(compile(code, "README.md", "exec"), {})
    with h5py.File(tmp_path / "example.h5") as h5:
        assert h5["stress"].shape == (141, 3, 3)


def test_saved_results_carry_the_attributes_of_the_commands(tmp_path):
    snaps = snapshots()
    run = cg.CoarseGrain(snaps, GRID, cg.Gaussian(W), gravity=GRAVITY).run(verbose=False)
    run.save(tmp_path / "r.h5")
    with h5py.File(tmp_path / "r.h5") as h5:
        a = h5.attrs
        assert a["kernel"] == "gaussian" and a["width"] == W and list(a["gravity"]) == list(GRAVITY)
        assert "compression negative" in a["sign_convention"] and a["averaged_axes"] == "x,y"
        assert a["n_snapshots"] == len(snaps) and list(a["timesteps"]) == [s.timestep for s in snaps]


def test_an_iterable_refuses_what_islice_cannot_do():
    snaps = snapshots()
    for kw in (dict(start=1, stop=-1), dict(start=-2), dict(step=0), dict(step=1.5)):
        with pytest.raises(ValueError, match="iterable source"):
            cg.CoarseGrain((s for s in snaps), GRID, cg.Gaussian(W)).run(verbose=False, **kw)
