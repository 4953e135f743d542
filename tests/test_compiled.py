"""The compiled loops (cgpost.compiled, numba) against the reference path.

The reference path builds sparse weights (cgpost.weights) and multiplies
them in; the compiled loops add each weight as it is computed, with Cephes'
erf from a table of Taylor expansions (erf to 3e-16 absolute, erfc to 5e-15
relative) and libm's exp and sqrt.  So every field must agree to rounding,
amplified at most by the cancellations both paths share (a line integral
as a difference of two erf, above 1e-4 c): 1e-12 of each field's largest
value, on generated snapshots with boundary particles, walls, periodic
images, rays cut into pieces, segments short enough for the quadrature,
on every kind of grid and every shipped kernel.
"""
import os

import numpy as np
import pytest
from scipy.special import erf, erfc
from systems import random_system

import cgpost as cg
from cgpost import compiled
from cgpost.coordinates import Cartesian
from cgpost.fields import _compiled_for
from cgpost.snapshot import WALL

#: derived ratios and their denominators: where the denominator is tiny (the edge of the material) a
#: rounding difference of the sums is amplified without bound, so they are compared where it is not
RATIOS = {"friction_coefficient": "pressure", "inertial_number": "pressure", "velocity_gradient": "density",
          "strain_rate": "density", "shear_rate": "density", "temperature": "density", "velocity": "density"}


def with_walls(snap, n_wall=6, seed=3):
    """The snapshot plus wall contacts (id2 = 0) of some flow particles, at given
    points on a floor plane z = 0.8, and contact points for no other contact."""
    rng = np.random.default_rng(seed)
    flow = np.flatnonzero(~snap.boundary)[:n_wall]
    con = snap.contacts
    m = len(con)
    point = np.full((m + n_wall, 3), np.nan)
    point[m:] = np.c_[snap.positions[flow, :2], np.full(n_wall, 0.8)]
    contacts = cg.Contacts(np.r_[con.id1, snap.ids[flow]], np.r_[con.id2, np.full(n_wall, WALL)],
                           np.r_[con.force, rng.normal(size=(n_wall, 3))], point=point)
    return cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions, masses=snap.masses,
                       velocities=snap.velocities, radii=snap.radii, forces=snap.forces, boundary=snap.boundary,
                       contacts=contacts)


def awkward(snap):
    """Some contacts nearly horizontal (rays that run far along x and are cut
    into pieces; segments so short along the resolved axes that they take
    the quadrature), one along y only (no resolved component on an x–z map)."""
    cc = cg.classify_contacts(snap)
    pos = snap.positions
    for (i, j), dz in zip([(cc.fb_i[0], cc.fb_k[0]), (cc.ff_i[0], cc.ff_j[0]), (cc.fb_i[1], cc.fb_k[1])],
                          [2e-3, 1e-6, 0.05]):
        pos[j, 2] = pos[i, 2] - dz
    i, j = cc.ff_i[1], cc.ff_j[1]
    pos[j, [0, 2]] = pos[i, [0, 2]]
    return snap


def system():
    snap, g = random_system(seed=11, n_flow=50, n_base=18, lengths=(4.0, 3.5, 8.0))
    return with_walls(awkward(snap)), g


GRIDS = {
    "none": cg.Grid.none(),
    "z profile": cg.Grid.linspace(z=(-1.0, 9.0, 157)),
    "z uneven": cg.Grid((2,), (np.r_[np.linspace(-1, 3, 40), np.linspace(3.1, 9, 25) ** 1.01],)),
    "x periodic": cg.Grid.linspace(x=(0.0, 3.9, 40)),
    "xz map": cg.Grid.linspace(x=(0.0, 3.9, 27), z=(-1.0, 9.0, 61)),
    "yz map": cg.Grid.linspace(y=(0.2, 3.3, 9), z=(0.0, 8.0, 33)),
    "xyz": cg.Grid.linspace(x=(0.0, 3.9, 14), y=(0.0, 3.4, 12), z=(-1.0, 9.0, 31)),
}

KERNELS = [cg.Gaussian(width=0.25), cg.Gaussian(width=0.1, cutoff=1.3), cg.Lucy(cutoff=0.8),
           cg.Heaviside(cutoff=0.6)]


def fields_for(kernel, grid):
    names = [f for f in cg.fields.output_fields()]
    if 2 not in grid.axes:  # σʷ′ is infinite without the non-periodic z resolved (§2.5)
        names = [f for f in names if f not in ("stress_boundary_extended", "stress_extended")]
    if not kernel.has_gradient:
        names = [f for f in names if f not in ("velocity_gradient", "strain_rate", "shear_rate", "inertial_number")]
    return names


def assert_same(fast, ref, what):
    """Each field to 1e-12 of its largest value; ratios to 1e-9 of themselves
    where their denominator exceeds 1e-3 of its largest value."""
    for name in ref:
        scale = np.abs(ref[name]).max()
        if name in RATIOS and RATIOS[name] in ref:
            den = ref[RATIOS[name]]
            ok = np.abs(den) > 1e-3 * np.abs(den).max()
            np.testing.assert_allclose(fast[name][ok], ref[name][ok], rtol=1e-9, atol=1e-12 * scale,
                                       err_msg=f"{what}: {name}")
            continue
        np.testing.assert_allclose(fast[name], ref[name], rtol=0, atol=1e-12 * scale, err_msg=f"{what}: {name}")


@pytest.mark.parametrize("kernel", KERNELS, ids=repr)
@pytest.mark.parametrize("grid", list(GRIDS), ids=str)
def test_compiled_equals_reference(grid, kernel):
    snap, g = system()
    grid = GRIDS[grid]
    names = fields_for(kernel, grid)
    for method in ("auto", "general") if grid.dim == 1 else ("auto",):
        fast = cg.CoarseGrainer(grid, kernel, fields=names, gravity=g, method=method, compiled=True)
        ref = cg.CoarseGrainer(grid, kernel, fields=names, gravity=g, method=method, compiled=False)
        assert _compiled_for(fast.coordinates, kernel) is compiled
        assert fast._choose_fast(snap) is (compiled if grid.dim else None)  # no resolved axis: no weights
        assert_same(fast.linear_sums(snap), ref.linear_sums(snap), f"{method} linear sums")
        assert_same(fast.compute(snap), ref.compute(snap), f"{method} fields")


def test_compiled_with_ray_direction_and_images_wider_than_the_box():
    """Lines along the base (ray_direction) and a cutoff wider than the periodic
    box, so that one grid point is reached through several images of an item.
    (The box is just over twice the largest radii sum, 1.5: narrower, a
    contact could be with either of two images, which the classification refuses,
    tests/test_periodic_images.py.)"""
    snap, g = random_system(seed=4, n_flow=60, n_base=24, lengths=(3.2, 3.1, 8.0), reach=0.4)
    snap = with_walls(snap, n_wall=3)
    kernel = cg.Gaussian(width=0.8)  # cutoff 2.4: the window 4.8 spans the box 3.1 along y
    for grid in (cg.Grid.linspace(y=(0.0, 3.0, 16), z=(-1.0, 9.0, 41)), cg.Grid.linspace(z=(-1.0, 9.0, 81))):
        kw = dict(fields=fields_for(kernel, grid), gravity=g, ray_direction=(0, 0, -1))
        assert_same(cg.CoarseGrainer(grid, kernel, compiled=True, **kw).compute(snap),
                    cg.CoarseGrainer(grid, kernel, compiled=False, **kw).compute(snap), grid.names)


def test_compiled_raises_as_the_reference():
    """A ray with no component along the resolved non-periodic axis is infinite
    (§2.5) on both paths, named alike."""
    snap, _ = system()
    cc = cg.classify_contacts(snap)
    snap.positions[cc.fb_k[2], 2] = snap.positions[cc.fb_i[2], 2]
    grid = GRIDS["xz map"]
    msgs = []
    for compiled_flag in (True, False):
        with pytest.raises(cg.SingularStressError) as err:
            cg.CoarseGrainer(grid, cg.Gaussian(0.25), compiled=compiled_flag).compute(snap)
        msgs.append(str(err.value))
    assert msgs[0] == msgs[1]


def test_only_cartesian_and_the_shipped_kernels_are_compiled():
    class Wider(cg.Gaussian):  # a subclass may change the kernel: the reference path it is
        pass

    grid = GRIDS["xz map"]
    assert _compiled_for(Cartesian(grid), Wider(0.25)) is None
    assert _compiled_for(Cartesian(grid), cg.Lucy(cutoff=1.0)) is compiled

    class Other(Cartesian):
        pass

    assert _compiled_for(Other(grid), cg.Gaussian(0.25)) is None
    snap, g = system()
    a = cg.CoarseGrainer(grid, Wider(0.25), gravity=g).compute(snap)
    b = cg.CoarseGrainer(grid, cg.Gaussian(0.25), gravity=g).compute(snap)
    assert_same(a, b, "subclass")


@pytest.mark.parametrize("x_max", [2.1213203435596424, 7.9])
def test_erf_table(x_max):
    """The table's erf to 4e-16 absolute and erfc to 1e-14 relative over
    |x| ≤ x_max: the Taylor expansion about the nearest node, evaluated here
    in numpy exactly as the compiled loop does."""
    tab = compiled._erf_table(x_max)
    x = np.r_[np.linspace(0, x_max, 20001), x_max]
    j = (x * compiled._NODES + 0.5).astype(int)
    d = x - j * (1.0 / compiled._NODES)
    p = tab[j, 1 + compiled._TAYLOR]
    for n in range(compiled._TAYLOR - 1, 0, -1):
        p = p * d + tab[j, 1 + n]
    inc = p * d
    assert np.abs(tab[j, 0] + inc - erf(x)).max() < 4e-16
    assert (np.abs(tab[j, 1] - inc - erfc(x)) / erfc(x)).max() < 1e-14


def test_automatic_choice_keeps_small_jobs_off_numba(monkeypatch):
    """compiled=None (the default) takes the compiled loops from COMPILED_ABOVE
    items (flow particles + contacts) per snapshot on, and for any snapshot once
    they cost next to nothing (compiled.cheap(): loaded, the ahead-of-time module
    built, or numba imported); otherwise the reference path, so that a process
    that only coarse-grains small snapshots never builds the module nor imports
    numba.  With the module built (the session's warm-up), a fresh process takes
    the compiled loops for a small job, and still without numba."""
    import subprocess
    import sys

    from cgpost import _aot, fields

    snap, g = system()
    auto = cg.CoarseGrainer(GRIDS["xz map"], cg.Gaussian(0.25), gravity=g)
    assert 50 + len(snap.contacts) < fields.COMPILED_ABOVE
    assert compiled.cheap()  # the test session's warm-up built (or imported) them
    assert auto._choose_fast(snap) is compiled
    numba = sys.modules.pop("numba", None)
    monkeypatch.setattr(compiled, "_JIT", None)
    monkeypatch.setattr(_aot, "_MODULE", None)
    monkeypatch.setenv("CGPOST_CACHE_DIR", "/nonexistent/cgpost-cache")  # not built there
    try:
        assert not compiled.cheap()
        assert auto._choose_fast(snap) is None
        monkeypatch.setattr(fields, "COMPILED_ABOVE", 0.0)
        assert auto._choose_fast(snap) is compiled
    finally:
        if numba is not None:
            sys.modules["numba"] = numba
    assert cg.CoarseGrainer(GRIDS["xz map"], cg.Gaussian(0.25), compiled=False)._choose_fast(snap) is None
    with pytest.raises(ValueError, match="compiled must be"):
        cg.CoarseGrainer(GRIDS["xz map"], cg.Gaussian(0.25), compiled="yes")
    monkeypatch.undo()
    code = ("import sys; sys.path.insert(0, 'tests'); import cgpost as cg; from cgpost import compiled; "
            "from systems import random_system; "
            "s, g = random_system(seed=2); cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 101)), cg.Gaussian(0.25))"
            ".compute(s); print('numba' in sys.modules, compiled.loaded() is not None)")
    for env, expected in (({}, "False True"), ({"CGPOST_AOT": "0"}, "False False")):
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                             cwd=__file__.rsplit("/tests/", 1)[0], env=dict(os.environ, **env))
        assert out.stdout.strip() == expected, env


def test_a_coarse_grainer_that_used_the_compiled_loops_pickles():
    """Worker processes send their CoarseGrainer back with the partial sums."""
    import pickle

    snap, g = system()
    coarse = cg.CoarseGrainer(GRIDS["xz map"], cg.Gaussian(0.25), gravity=g, compiled=True)
    a = coarse.linear_sums(snap)
    b = pickle.loads(pickle.dumps(coarse)).linear_sums(snap)
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])


@pytest.mark.parametrize("spacing_in_w", [1.0, 0.02])
def test_gaussian_recurrence_on_even_profiles(spacing_in_w):
    """On an evenly spaced depth profile the compiled loop takes a Gaussian's weights at consecutive
    points by recurrence (two products a point, W evaluated afresh every 32 points): with a spacing
    of 0.02 w a cutoff holds 300 points, ten restarts; with spacing w = c/3 and centres on grid
    points ± c, some weights sit exactly on the cutoff sphere, where the kernel is 0. Same 1e-12 as
    every compiled field (the recurrence rounds ~1 ulp a step, restarted before 32 steps)."""
    w = 0.25
    kernel = cg.Gaussian(width=w)
    h = spacing_in_w * w
    n = int(round(8.0 / h))
    grid = cg.Grid.linspace(z=(0.0, n * h, n + 1))
    snap, g = system()
    pos = snap.positions.copy()
    flow = np.flatnonzero(~snap.boundary)
    pos[flow[:5], 2] = grid.coords[0][[8, 9, 12, 15, 20]] + kernel.cutoff  # exactly c above grid points
    pos[flow[5:10], 2] = grid.coords[0][[8, 9, 12, 15, 20]] - kernel.cutoff
    snap = cg.Snapshot(snap.box, ids=snap.ids, positions=pos, masses=snap.masses, velocities=snap.velocities,
                       radii=snap.radii, forces=snap.forces, boundary=snap.boundary, contacts=snap.contacts)
    names = fields_for(kernel, grid)
    fast = cg.CoarseGrainer(grid, kernel, fields=names, gravity=g, compiled=True)
    ref = cg.CoarseGrainer(grid, kernel, fields=names, gravity=g, compiled=False)
    assert_same(fast.linear_sums(snap), ref.linear_sums(snap), "linear sums")


def test_outer_rows_compiled_is_bitwise_numpys():
    """fields._outer_rows takes the compiled one-pass loop once the loops are loaded: the same
    nine products, so the same bits, on contiguous and strided inputs of any sign and size."""

    from cgpost.fields import _outer_rows

    compiled.warm_up()
    assert compiled.loaded() is not None
    rng = np.random.default_rng(5)
    for n in (0, 1, 255, 256, 5000):
        a = rng.normal(size=(n, 6)) * 10.0 ** rng.integers(-300, 300, size=(n, 6))
        b = rng.normal(size=(n, 3))
        for x, y in ((a[:, :3], b), (a[:, ::2], -b), (np.ascontiguousarray(a[:, 3:]), b)):
            expected = np.einsum("ni,nj->nij", x, y).reshape(n, 9)
            np.testing.assert_array_equal(_outer_rows(x, y), expected)


def test_compiled_wrap_is_bitwise_box_wrap():
    """compiled.wrap (what the compiled path wraps positions with) gives Box.wrap's bits: generated
    boxes of any origin, size and periodicity, positions far outside, on exact multiples of the
    period, on the faces, at -0.0 and read-only or strided inputs."""
    rng = np.random.default_rng(11)
    for _ in range(300):
        scale = rng.choice([1e-3, 1.0, 1e3])
        lo = rng.normal(size=3) * scale
        box = cg.Box(lo, lo + np.abs(rng.normal(size=3)) * scale + 1e-9, rng.random(3) < 0.7)
        L = box.lengths
        r = box.lo + L * rng.normal(size=(40, 3)) * rng.choice([0.5, 3.0, 1e6])
        r[:5] = box.lo + L * rng.integers(-3, 4, size=(5, 3))
        r[5:7] = box.hi
        r[7] = -0.0
        expected = box.wrap(r)
        frozen = r.copy()
        frozen.flags.writeable = False
        for given in (r, frozen, np.asfortranarray(r)):
            got = compiled.wrap(box, given)
            np.testing.assert_array_equal(got.view(np.int64), expected.view(np.int64))
        np.testing.assert_array_equal(r, frozen)  # the input is not wrapped in place
