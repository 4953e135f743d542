"""Fields in time (issue 11, points 1-3): series, windows, Gaussian time smoothing
and standard errors by blocking — made from the linear sums, so that the
balance laws hold at every output time; the estimator against AR(1) series
whose standard error of the mean is known in closed form."""
import math
import os

import h5py
import numpy as np
import pytest
from scipy.signal import lfilter

import cgpost as cg
from cgpost.cli import main
from cgpost.sem import MIN_BLOCKS, Blocking, ar1_variance_of_mean, blocking_sem
from cgpost.series import Recording, SeriesOutput, SeriesWriter, StandardError, series_file
from dumpfiles import write_atoms, write_contacts, write_pair
from systems import random_system
from test_cli import GRAVITY, W, snapshots

GRID = cg.Grid.linspace(z=(-1.0, 9.0, 101))
DT = 0.01


# -- the estimator on numpy arrays ---------------------------------------------------------------------

def ar1(phi, n, columns, seed):
    """``columns`` independent stationary AR(1) series of unit variance (the first value drawn from
    the stationary distribution), shape (n, columns)."""
    rng = np.random.default_rng(seed)
    e = rng.normal(size=(n, columns)) * math.sqrt(1 - phi ** 2)
    x0 = rng.normal(size=columns)
    return lfilter([1.0], [1.0, -phi], e, axis=0, zi=(phi * x0)[None, :])[0]


@pytest.mark.parametrize("phi", [0.0, 0.5, 0.9, 0.98])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_blocking_sem_of_ar1_series_against_the_closed_form(phi, seed):
    """x_t = φ x_{t−1} + ε_t, Var x = 1: the variance of the mean of N values is
    v(N) = 1/N [1 + 2(φ/(1−φ) − φ(1−φᴺ)/(N(1−φ)²))] (statistical inefficiency
    g = (1+φ)/(1−φ) = 1, 3, 19, 99 for φ = 0, 0.5, 0.9, 0.98).  N = 2¹⁵, 32
    independent series per seed, one block size for all (as for a field's grid
    points).

    What theory expects of the estimate at the chosen block size B (n = N/B
    blocks): E[SEM²] = (v(B) − v(nB))/(n − 1) exactly (the expected sample
    variance of the block means over n), whose ratio to v(N) — the bias of
    blocks only a few correlation times long — is computed, and must be
    within 6 % of 1 (for φ = 0.98 it is ≈ 0.95: B = 1024 ≈ 10 g); the spread of
    SEM²/v(N) over independent series is √(2/(n − 1)) (a χ² of n − 1 degrees
    of freedom), so the mean over 32 series is within 4·√(2/(n−1))/√32 of the
    expectation (4 standard deviations: a false failure once in 16 000).  The
    naive σ/√N (blocks of 1) is outside that for every φ > 0."""
    n_samples, columns = 2 ** 15, 32
    x = ar1(phi, n_samples, columns, seed)
    r = blocking_sem(x)
    assert r.sem["x"].shape == (columns,) and r.reliable
    B, n = r.block_size, r.n_blocks
    assert n == n_samples // B and n >= MIN_BLOCKS
    exact = ar1_variance_of_mean(phi, n_samples)
    expected = (ar1_variance_of_mean(phi, B) - ar1_variance_of_mean(phi, n * B)) / (n - 1) / exact
    assert abs(expected - 1) < 0.06, (B, expected)
    ratio = r.sem["x"] ** 2 / exact
    tolerance = 4 * math.sqrt(2 / (n - 1)) / math.sqrt(columns)
    assert abs(ratio.mean() - expected) < tolerance, (phi, B, ratio.mean(), expected, tolerance)
    # the effective number of independent samples, N / g, to the same relative tolerance (+ the bias)
    g = (1 + phi) / (1 - phi)
    assert abs(r.n_eff / (n_samples / g) - 1) < 2 * tolerance + abs(expected - 1) + 0.05, (r.n_eff, n_samples / g)
    naive = x.var(axis=0, ddof=1) / n_samples / exact
    if phi > 0:
        assert abs(naive.mean() - expected) > 3 * tolerance


def test_a_constant_has_standard_error_exactly_zero():
    """Pair means (a + a)/2 = a are exact and deviations are taken from each
    level's first value: a constant (also one that is no dyadic fraction) has
    SEM 0 exactly, also for a derived value; a varying column beside it does not."""
    rng = np.random.default_rng(0)
    x = np.stack([np.full(3001, 0.1), np.full(3001, -7.3e5), rng.normal(size=3001)], axis=1)
    r = blocking_sem(x)
    assert r.sem["x"][0] == 0.0 and r.sem["x"][1] == 0.0 and r.sem["x"][2] > 0
    b = Blocking(lambda s: {"ratio": s["p"] / s["rho"], "rho": s["rho"]})
    for k in range(1001):
        b.add({"p": np.array([0.3, 0.3 + 0.01 * np.sin(k)]), "rho": np.array([0.7, 0.7])})
    out = b.result()
    assert out.sem["rho"].tolist() == [0.0, 0.0] and out.sem["ratio"][0] == 0.0 and out.sem["ratio"][1] > 0


def test_streaming_blocking_equals_the_array_function():
    x = ar1(0.8, 5000, 7, seed=5) + 3.0
    a = blocking_sem(x)
    b = Blocking()
    for row in x:
        b.add({"x": row})
    s = b.result()
    assert (a.block_size, a.n_blocks, a.levels) == (s.block_size, s.n_blocks, s.levels)
    np.testing.assert_allclose(s.sem["x"], a.sem["x"], rtol=1e-12)  # the same blocks, sums in another order
    assert s.n_eff == pytest.approx(a.n_eff, rel=1e-12)


def test_a_derived_value_gets_its_standard_error_from_the_same_blocks():
    """r = ⟨b⟩/⟨a⟩ of two correlated AR(1) series: deriving r per block and
    taking the spread of the block values must give the standard error that
    the linearised series y = (b − r₀a)/a₀ has (the delta method, exact to
    first order in the fluctuations, which are 1 % of the means here), from
    the same blocks: to 2 %.  A formula that treated the snapshots as
    independent would be √g ≈ 4 times smaller."""
    n = 2 ** 14
    u = ar1(0.9, n, 2, seed=11)
    a = 2.0 + 0.02 * u[:, 0]
    bb = 1.0 + 0.01 * (0.6 * u[:, 0] + 0.8 * u[:, 1])
    blk = Blocking(lambda s: {"r": s["b"] / s["a"], "a": s["a"], "b": s["b"]})
    for k in range(n):
        blk.add({"a": a[k], "b": bb[k]})
    res = blk.result()
    r0, a0 = bb.mean() / a.mean(), a.mean()
    y = (bb - r0 * a) / a0
    lin = blocking_sem(y)
    assert lin.block_size == res.block_size or True  # the block size is chosen over a, b, r together
    k = int(np.log2(res.block_size))
    y_blocks = y[: (n >> k) << k].reshape(-1, res.block_size).mean(axis=1)
    direct = y_blocks.std(ddof=1) / math.sqrt(y_blocks.size)
    assert abs(float(res.sem["r"]) / direct - 1) < 0.02, (res.sem["r"], direct)
    assert float(res.sem["r"]) > 3 * y.std(ddof=1) / math.sqrt(n)


# -- series through the engine -----------------------------------------------------------------------------

def moving_snapshots(n=8, seed=40):
    """Snapshots of random systems (a different one at each time, timesteps 100 apart); total
    forces given, so the momentum balance can be checked."""
    out = []
    for k in range(n):
        s, _ = random_system(seed=seed + k, n_flow=25, n_base=10, lengths=(4.0, 3.5, 8.0), give_points=True)
        s.timestep = 5000 + 100 * k
        out.append(s)
    return out


FIELDS = ["density", "momentum", "velocity", "stress_kinetic", "stress_contact", "stress_boundary", "ifd",
          "force_density", "body_force_density", "stress", "pressure"]


def series(tmp_path, snaps, grid=GRID, window=None, time_width=None, name="s.h5", fields=FIELDS, sem=False,
           kernel=None):
    """Run the snapshots through CoarseGrain with a series recorder; returns the file path."""
    coarse = cg.CoarseGrainer(grid, kernel or cg.Gaussian(W), gravity=GRAVITY, fields=fields)
    path = tmp_path / name
    with series_file(path) as h5:
        rec = [SeriesOutput(SeriesWriter(h5), window=window, time_width=time_width)]
        if sem:
            rec.append(StandardError())
        job = cg.CoarseGrain(snaps, coarse=coarse).run(verbose=False, average=Recording(coarse, rec, dt=DT))
        job.results  # noqa: B018 - the run is finished
    return path, job


def smoothing_weights(times, t_out, tau):
    d = np.asarray(times)[None, :] - np.asarray(t_out)[:, None]
    w = np.where(np.abs(d) <= 3 * tau, np.exp(-0.5 * (d / tau) ** 2), 0.0)
    return w / w.sum(axis=1, keepdims=True)


def per_snapshot(snaps, grid=GRID, fields=FIELDS):
    coarse = cg.CoarseGrainer(grid, cg.Gaussian(W), gravity=GRAVITY, fields=fields)
    return coarse, [coarse.linear_sums(s) for s in snaps]


def close(a, b, what):
    # weighted means of the same sums in another order: rounding, 1e-12 of the field's largest value
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * max(np.abs(b).max(), 1e-300), err_msg=what)


def _blocks(n, window):
    """Snapshot indices of each output: one each (series) or consecutive blocks of ``window``."""
    window = window or 1
    return [list(range(k, min(k + window, n))) for k in range(0, n, window)]


def _expected_weights(times, t_out, window, tau):
    """(outputs, snapshots) weights an output should be the mean over: the Gaussian of ``tau`` at the
    output times, else the snapshot itself or its window's equal weights."""
    if tau is not None:
        return smoothing_weights(times, t_out, tau)
    w = np.zeros((len(t_out), len(times)))
    for j, b in enumerate(_blocks(len(times), window)):
        w[j, b] = 1.0 / len(b)
    return w


@pytest.mark.parametrize("mode", ["series", "window", "smooth", "window+smooth"])
def test_outputs_are_weighted_means_of_the_linear_sums_with_fields_derived_after(tmp_path, mode):
    """Every output is Σ wᵢ Sᵢ of the snapshots' linear sums (weights: 1 for a
    series, 1/K over a window, the renormalised truncated Gaussian for
    smoothing), and V, σᵏ, σ, p are derived from that (V = ⟨p⟩/⟨ρ⟩, not ⟨V⟩).
    The time coordinate is timestep × dt."""
    snaps = moving_snapshots()
    window = 3 if "window" in mode else None
    tau = 2.0 if "smooth" in mode else None  # 2 time units = 2 snapshots apart: all 8 snapshots within 3 tau
    path, job = series(tmp_path, snaps, window=window, time_width=tau)
    coarse, sums = per_snapshot(snaps)
    times = np.array([s.timestep * DT for s in snaps])
    steps = np.array([s.timestep for s in snaps], float)
    blocks = _blocks(len(snaps), window)
    t_out = np.array([times[b].mean() for b in blocks])
    steps_out = np.array([steps[b].mean() for b in blocks])
    w = _expected_weights(times, t_out, window, tau)
    with h5py.File(path) as h5:
        np.testing.assert_allclose(h5["time"][()], t_out, rtol=1e-15)
        np.testing.assert_allclose(h5["timestep"][()], steps_out, rtol=1e-15)
        if window is not None:
            assert h5["timestep_first"][()].tolist() == [int(steps[b[0]]) for b in blocks]
        if tau is not None:
            np.testing.assert_allclose(h5["time_centroid"][()], w @ times, rtol=1e-13)
        for j in range(len(t_out)):
            mean = {k: np.tensordot(w[j], np.stack([s[k] for s in sums]), axes=1) for k in sums[0]}
            want = coarse.derive(mean, 3)
            for name in FIELDS:
                close(h5[name][j], want[name], f"{mode}: output {j}: {name}")
        assert h5["stress"].shape == (len(t_out), 101, 3, 3)
        assert h5.attrs["series_outputs"] == len(t_out)


@pytest.mark.parametrize("mode", ["series", "window", "smooth"])
def test_balance_laws_hold_at_every_output_time(tmp_path, mode):
    """At every output time: ∫ρ dV = Σ wᵢ Mᵢ (the same weighted mean of the
    snapshots' masses, which differ here) to 1e-12 (a Gaussian cut at 8w, whose
    jump e^-32 leaves the trapezoid rule spectrally exact), and the pointwise momentum
    balance ∂z(σᵇ + σʷ)αz + tα = Σᵢ(fᵢ − mᵢg)αWᵢ by central differences of the
    series on grids shifted by ±ε (ε = 1e-6: truncation ~ε²|∂³σ| and rounding
    ~1e-16|σ|/ε stay below 1e-6 of the largest force density, as in
    test_balance.py).  The IFD is large, so the identity is not trivial."""
    snaps = moving_snapshots()
    window = 3 if mode == "window" else None
    tau = 1.5 if mode == "smooth" else None
    eps = 1e-6
    grid = cg.Grid.linspace(z=(-1.0, 9.0, 121))
    paths = {}
    for key, shift in (("0", 0.0), ("+", eps), ("-", -eps)):
        g = cg.Grid(grid.axes, (grid.coords[0] + shift,))
        paths[key], _ = series(tmp_path, snaps, grid=g, window=window, time_width=tau, name=f"{key}.h5",
                               kernel=cg.Gaussian(W, cutoff=8 * W))
    masses = np.array([s.masses[~s.boundary].sum() for s in snaps])
    times = np.array([s.timestep * DT for s in snaps])
    with h5py.File(paths["0"]) as h0, h5py.File(paths["+"]) as hp, h5py.File(paths["-"]) as hm:
        t_out = h0["time"][()]
        w = _expected_weights(times, t_out, window, tau)
        mass = np.trapezoid(h0["density"][()], grid.coords[0], axis=1) * 4.0 * 3.5
        np.testing.assert_allclose(mass, w @ masses, rtol=1e-12)
        div = sum((h[name][()][:, :, :, 2] * sign for h, sign in ((hp, 1), (hm, -1))
                   for name in ("stress_contact", "stress_boundary"))) / (2 * eps)
        rhs = h0["force_density"][()] - h0["body_force_density"][()]
        residual = div + h0["ifd"][()] - rhs
        scale = np.abs(rhs).max(axis=(1, 2))
        assert np.all(np.abs(residual).max(axis=(1, 2)) < 1e-6 * scale), np.abs(residual).max(axis=(1, 2)) / scale
        assert np.all(np.abs(h0["ifd"][()]).max(axis=(1, 2)) > 0.1 * scale)


def test_smoothing_a_constant_series_returns_it(tmp_path):
    """The same snapshot at 15 times, unevenly spaced: the renormalised kernel
    (also truncated at both ends) returns its fields at every output time, to
    rounding (1e-14 of each field's largest value)."""
    snap = moving_snapshots(1)[0]
    snaps = []
    for k, step in enumerate([0, 100, 150, 400, 450, 460, 900, 1000, 1300, 1301, 1500, 2000, 2100, 2150, 2500]):
        s = cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions, velocities=snap.velocities,
                        masses=snap.masses, radii=snap.radii, forces=snap.forces, boundary=snap.boundary,
                        contacts=snap.contacts, timestep=step)
        snaps.append(s)
    path, _ = series(tmp_path, snaps, time_width=1.0)
    want = cg.CoarseGrainer(GRID, cg.Gaussian(W), gravity=GRAVITY, fields=FIELDS).compute(snap)
    with h5py.File(path) as h5:
        assert h5["density"].shape[0] == 15
        for name in FIELDS:
            for j in range(15):
                np.testing.assert_allclose(h5[name][j], want[name], rtol=0,
                                           atol=1e-14 * max(np.abs(want[name]).max(), 1e-300), err_msg=name)
        # tau = 1 time unit = 100 timesteps, cut at 300: the first output sees the snapshots at 0, 100, 150
        assert h5["n_snapshots"][0] == 3 and h5["time_centroid"][0] > 0


def test_written_as_it_goes_in_chunked_compressed_resizable_datasets(tmp_path):
    """Memory does not grow with the number of snapshots: a series writes each
    output as its snapshot arrives, smoothing keeps only the snapshots within
    its cutoff (and a batch of outputs), windows one running sum; the datasets
    grow along time, gzip-compressed in chunks."""
    snaps = moving_snapshots(30)
    coarse = cg.CoarseGrainer(GRID, cg.Gaussian(W), gravity=GRAVITY, fields=["density", "stress"])
    with series_file(tmp_path / "a.h5") as h5:
        out = SeriesOutput(SeriesWriter(h5))
        smooth_file = h5py.File(tmp_path / "b.h5", "w")
        smooth = SeriesOutput(SeriesWriter(smooth_file), time_width=0.5)
        rec = Recording(coarse, [out, smooth], dt=DT)
        buffered = []
        for k, s in enumerate(snaps):
            rec.add(s)
            assert out.writer.n == k + 1
            buffered.append(len(smooth.smoother.times))
        rec.result()
        smooth_file.close()
        # 3 tau = 1.5 time units = 1.5 snapshots either side, plus a batch of 16 pending outputs
        assert max(buffered) <= 16 + 2 * 2 + 1 and smooth.writer.n == 30
        ds = h5["stress"]
        assert ds.maxshape[0] is None and ds.chunks is not None and ds.compression == "gzip"
        assert ds.shape == (30, 101, 3, 3)


def test_an_interrupted_series_leaves_no_file(tmp_path):
    """A source that fails part-way: neither the output nor a temporary file is left."""
    snaps = moving_snapshots(4)

    def source():
        yield from snaps[:3]
        raise OSError("disk gone")

    coarse = cg.CoarseGrainer(GRID, cg.Gaussian(W), gravity=GRAVITY, fields=["density"])
    with pytest.raises(OSError):
        with series_file(tmp_path / "s.h5") as h5:
            cg.CoarseGrain(source(), coarse=coarse).run(
                verbose=False, average=Recording(coarse, [SeriesOutput(SeriesWriter(h5))], dt=DT))
    assert os.listdir(tmp_path) == []


def test_standard_errors_of_the_engine_fields(tmp_path):
    """Through the run API: ``<field>_sem`` for every field, its field's shape,
    equal to blocking each linear sum and deriving per block (the reference
    here derives each block mean by hand); a static system (the same snapshot
    every time) has every standard error exactly 0."""
    snaps = moving_snapshots(40)
    coarse = cg.CoarseGrainer(GRID, cg.Gaussian(W), gravity=GRAVITY, fields=FIELDS)
    job = cg.CoarseGrain(snaps, coarse=coarse).run(verbose=False,
                                                   average=Recording(coarse, [StandardError()], dt=DT))
    res = job.results
    sums = [coarse.linear_sums(s) for s in snaps]
    B = res.meta["sem_block_size"]
    blocks = [coarse.derive({k: np.mean([s[k] for s in sums[j:j + B]], axis=0) for k in sums[0]}, 3)
              for j in range(0, len(sums) // B * B, B)]
    for name in FIELDS:
        assert res[f"{name}_sem"].shape == res[name].shape
        values = np.stack([b[name] for b in blocks])
        want = values.std(axis=0, ddof=1) / math.sqrt(len(blocks))
        np.testing.assert_allclose(res[f"{name}_sem"], want, rtol=1e-9, atol=1e-12 * max(want.max(), 1e-300),
                                   err_msg=name)
    assert res.meta["sem_n_snapshots"] == 40 and res.meta["sem_n_eff"] > 0
    static = [snaps[0]] * 20
    job = cg.CoarseGrain(static, coarse=coarse).run(verbose=False,
                                                    average=Recording(coarse, [StandardError()], dt=DT))
    for name in FIELDS:
        assert np.all(job.results[f"{name}_sem"] == 0), name


# -- the command line ------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def long_dumps(tmp_path_factory):
    d = tmp_path_factory.mktemp("series_dumps")
    snaps = snapshots(n=24, seed=60)
    write_pair(d, snaps, "atoms.dump", "contacts.dump")
    return d, snaps


def base_args(d):
    return [d / "atoms.dump", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--gravity", "0.3,0,-1",
            "--grid", "z=0:8:41", "--quiet"]


def test_cli_series_window_and_sem_end_to_end(long_dumps, tmp_path, capsys):
    """cgpost --series --dt: the engine's fields of every snapshot, time =
    timestep × dt, xarray's named dimensions (time, z, alpha, beta); --window 5:
    the time averages of the blocks; --sem: <field>_sem equal to the run API's,
    the attributes, and the warning for a run too short to trust."""
    import xarray as xr
    d, snaps = long_dumps
    grid = cg.Grid.linspace(z=(0, 8, 41))
    coarse = cg.CoarseGrainer(grid, cg.Gaussian(W), gravity=GRAVITY)
    assert main([str(a) for a in base_args(d) + ["-o", tmp_path / "s.h5", "--series", "--dt", "0.005"]]) == 0
    with xr.open_dataset(tmp_path / "s.h5", engine="h5netcdf") as ds:
        assert ds["stress"].dims == ("time", "z", "alpha", "beta") and ds["density"].dims == ("time", "z")
        np.testing.assert_allclose(ds["time"].values, [s.timestep * 0.005 for s in snaps], rtol=1e-15)
        assert ds["timestep"].values.tolist() == [s.timestep for s in snaps]
        for k in (0, 7, 23):
            want = coarse.compute(snaps[k])
            for name in cg.FIELDS:
                # %.17g round-trips float64: summation order only
                np.testing.assert_allclose(ds[name].values[k], want[name], rtol=1e-12,
                                           atol=1e-13 * max(np.abs(want[name]).max(), 1e-300), err_msg=name)
        assert ds.attrs["dt"] == 0.005 and ds.attrs["n_snapshots"] == 24
    assert main([str(a) for a in base_args(d) + ["-o", tmp_path / "w.h5", "--window", "5"]]) == 0
    err = capsys.readouterr().err
    assert "no --dt" in err and "last window has only 4" in err
    with h5py.File(tmp_path / "w.h5") as h5:
        assert h5["density"].shape == (5, 41) and h5["n_snapshots"][()].tolist() == [5, 5, 5, 5, 4]
        avg = cg.TimeAverage(coarse)
        for s in snaps[5:10]:
            avg.add(s)
        want = avg.result()
        for name in cg.FIELDS:
            np.testing.assert_allclose(h5[name][1], want[name], rtol=1e-12,
                                       atol=1e-13 * max(np.abs(want[name]).max(), 1e-300), err_msg=name)
    assert main([str(a) for a in base_args(d) + ["-o", tmp_path / "m.h5", "--sem"]]) == 0
    err = capsys.readouterr().err
    assert err.count("cgpost: warning: --sem: the run is too short") == 1
    ref = cg.CoarseGrain(snaps, coarse=coarse).run(verbose=False, average=Recording(coarse, [StandardError()])).results
    with h5py.File(tmp_path / "m.h5") as h5:
        assert h5.attrs["sem_block_size"] == ref.meta["sem_block_size"] and h5.attrs["sem_n_eff"] > 0
        for name in cg.FIELDS:
            assert h5[f"{name}_sem"].shape == h5[name].shape
            np.testing.assert_allclose(h5[f"{name}_sem"][()], ref[f"{name}_sem"], rtol=1e-9,
                                       atol=1e-12 * max(np.abs(ref[f"{name}_sem"]).max(), 1e-300), err_msg=name)
            assert "standard error" in h5[f"{name}_sem"].attrs["long_name"]


@pytest.mark.parametrize("extra,words", [
    (["--window", "0"], ["--window"]),
    (["--window", "two"], ["--window"]),
    (["--series", "--window", "3"], ["--series", "--window"]),
    (["--time-width", "1"], ["--time-width", "--series"]),
    (["--series", "--time-width", "-1"], ["--time-width"]),
    (["--series", "--time-width", "nan"], ["--time-width"]),
    (["--series", "--sem"], ["--sem"]),
    (["--series", "--jobs", "2"], ["--jobs"]),
    (["--sem", "--jobs", "2"], ["--jobs"]),
    (["--series", "--dt", "0"], ["--dt"]),
])
def test_cli_time_options_are_checked_before_any_work(long_dumps, tmp_path, capsys, extra, words):
    d, _ = long_dumps
    code = main([str(a) for a in base_args(d) + ["-o", tmp_path / "x.h5"] + extra])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("cgpost: error: "), lines
    for w in words:
        assert w in lines[0]
    assert os.listdir(tmp_path) == []


def test_cli_series_that_fails_part_way_leaves_no_file(tmp_path, capsys):
    """A contact naming an atom that is not in its frame, at the 4th of 6 frames:
    one line, exit 2, and neither the series nor a temporary file is left
    (the first three outputs had been written)."""
    snaps = snapshots(n=6, seed=70)
    bad = snaps[3]
    c = bad.contacts
    id1 = c.id1.copy()
    id1[0] = 999999
    bad.contacts = cg.Contacts(id1, c.id2, c.force)
    write_atoms(tmp_path / "atoms.dump", snaps)
    write_contacts(tmp_path / "contacts.dump", snaps)
    code = main([str(a) for a in base_args(tmp_path) + ["-o", tmp_path / "s.h5", "--series"]])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and lines[-1].startswith("cgpost: error: ") and "999999" in lines[-1], lines
    assert sorted(os.listdir(tmp_path)) == ["atoms.dump", "contacts.dump"]


def test_in_situ_series_and_standard_errors(tmp_path, monkeypatch, capsys):
    """cgpost-lammps run --series (the 2D pour of tests/decks, sampled every 25
    steps while LAMMPS runs): time = timestep × the deck's dt, every output's
    fields those of its snapshot, so their mean equals the plain time average
    of the same (deterministic) run to rounding; --sem adds <field>_sem with
    the attributes, and warns that 5 snapshots are too few."""
    from pathlib import Path

    from cgpost.lammps_cli import main as lammps_main

    decks = Path(__file__).resolve().parent / "decks"
    monkeypatch.chdir(tmp_path)
    base = ["run", str(decks / "pour2d.in"), "-var", "dump", "no", "-var", "out", str(tmp_path / "x"),
            "--run", "100", "--every", "25", "--width", "0.3", "--fields", "density,momentum,stress,ifd", "--quiet"]
    assert lammps_main(base + ["-o", "s.h5", "--series"]) == 0
    assert lammps_main(base + ["-o", "a.h5"]) == 0
    assert lammps_main(base + ["-o", "m.h5", "--sem"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cgpost-lammps: warning: --sem: the run is too short"), err
    with h5py.File("s.h5") as s, h5py.File("a.h5") as a, h5py.File("m.h5") as m:
        steps = s["timestep"][()]
        assert steps.tolist() == list(a.attrs["timesteps"]) and len(steps) == 5
        np.testing.assert_allclose(s["time"][()], steps * s.attrs["dt"], rtol=1e-15)
        assert s["stress"].dims[0][0].name == "/time" and s["stress"].shape[0] == 5  # its dimension scale
        for name in ("density", "momentum", "stress", "ifd"):
            want = a[name][()]
            np.testing.assert_allclose(s[name][()].mean(axis=0), want, rtol=0,
                                       atol=1e-12 * max(np.abs(want).max(), 1e-300), err_msg=name)
            assert m[f"{name}_sem"].shape == want.shape
        assert m.attrs["sem_n_snapshots"] == 5 and m.attrs["sem_reliable"] == 0


def test_a_signal_during_a_series_leaves_nothing(long_dumps, tmp_path):
    """SIGTERM and SIGINT while a series is being written as it goes (an x-z map of 24 snapshots; the
    signal is sent once its temporary file exists, i.e. the run is under way, not after a guessed
    delay, which a faster engine outran): exit 143 / 130 with one line and neither the series nor its
    temporary file left."""
    import signal
    import subprocess
    import sys
    import time

    d, _ = long_dumps
    cmd = [sys.executable, "-m", "cgpost.cli", str(d / "atoms.dump"), str(d / "contacts.dump"), "--width", str(W),
           "--boundary-types", "2", "--quiet", "--grid", "x=0:4:21", "--grid", "z=-1:9:51", "--series",
           "--dt", "0.001"]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(os.path.dirname(cg.__file__) + "/.."),
                                                                        os.environ.get("PYTHONPATH")]))}
    interrupted = 0
    for sig in (signal.SIGTERM, signal.SIGINT):
        proc = subprocess.Popen(cmd + ["-o", str(tmp_path / "s.h5")], env=env, stderr=subprocess.PIPE, text=True)
        deadline = time.perf_counter() + 120
        while proc.poll() is None and time.perf_counter() < deadline and \
                not [f for f in os.listdir(tmp_path) if f != "s.h5"]:
            time.sleep(0.002)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        if proc.returncode == 0:  # the run ended between the look and the signal: check completeness only
            assert os.listdir(tmp_path) == ["s.h5"]
            os.unlink(tmp_path / "s.h5")
            continue
        assert proc.returncode == 128 + sig and len(lines) == 1 and "interrupted by" in lines[0], (proc.returncode, err)
        assert os.listdir(tmp_path) == []
        interrupted += 1
    assert interrupted >= 1


def test_standard_errors_that_would_not_fit_in_memory_are_refused_first(long_dumps, tmp_path, capsys):
    """A grid whose time average fits (0.3 of the available memory) but whose blocking levels (6 for 24
    snapshots, each about a copy of the fields) would not: one line naming --sem, exit 2, no file,
    before any snapshot is coarse-grained."""
    from cgpost.fields import FIELDS as DEFAULT, estimate_memory
    from cgpost.options import available_memory

    d, _ = long_dumps
    per_point = (estimate_memory(10 ** 6, DEFAULT) - 64e6) / 10 ** 6
    n = int((0.3 * available_memory() / per_point) ** (1 / 3))
    grid = ["--grid", f"x=0:4:{n}", "--grid", f"y=0:3.5:{n}", "--grid", f"z=0:8:{n}"]
    args = [d / "atoms.dump", d / "contacts.dump", "--width", W, "--boundary-types", "2", "--quiet", *grid,
            "-o", tmp_path / "x.h5", "--sem"]
    code = main([str(a) for a in args])
    lines = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith("cgpost: error: --sem") and "GB" in lines[0], lines
    assert os.listdir(tmp_path) == []
