"""The plane loop's long paths (cgpost._loops.plane_paths: a path cut into pieces taken whole, in runs
of _loops.whole_run pieces) against the reference, on generated inputs.

Each case draws a box (periodic in x and y, z periodic or not), a Gaussian of width 0.05-0.5, a plane
(x–z, x–y or y–z) whose axes hold 1, 2, 5, 20 or 60 points, evenly or unevenly spaced, and 20-120
segments or rays starting anywhere in and around the box, in every orientation (axis-parallel, nearly
so to 1e-13, mostly along the averaged axis, diagonal, random), from just above weights._SPLIT = 4
cutoffs to 400 cutoffs long (a tenth shorter than 4), so that most are cut into pieces by the
reference and wrap a periodic axis many times.  Each sum is held to 1e-12 of its largest value of
the reference's (cgpost.weights.path_weights), as in test_compiled_plane.py.  The audit that
introduced these tests ran 425 such cases (28,600 paths, 22,500 of them cut into pieces) against
04c219f's whole-path loop: none missed (worst 1.6e-13); and again with the runs: none (worst 1.6e-13).
A ray 33,000 box lengths long is held against its weights in extended precision instead: there the
reference's own error (3.5e-12) exceeds the tests' 1e-12.
"""
import numpy as np
import pytest
from systems import random_system

import cgpost as cg
from cgpost import _loops, compiled
from cgpost.weights import _path_pieces, path_weights


def reference(grid, kernel, box, cols, starts, vectors, kind):
    g, i, w = path_weights(grid, kernel, box, starts, vectors, kind)
    out = np.zeros((grid.size, cols.shape[1]))
    np.add.at(out, g, w[:, None] * cols[i])
    return out


def directions(rng, n, axes):
    """Unit vectors: along each plane axis, nearly so (1e-13 .. 1e-6 off), nearly in the plane with
    a component along the averaged axis, mostly along the averaged axis, diagonal, random."""
    a0, a1 = axes
    avg = ({0, 1, 2} - set(axes)).pop()
    v = rng.normal(size=(n, 3))
    for i, k in enumerate(rng.integers(0, 8, n)):
        e = np.zeros(3)
        s = rng.choice([-1.0, 1.0])
        if k == 1:
            e[a0] = s
        elif k == 2:
            e[a1] = s
        elif k == 3:
            e[a0], e[a1] = s, rng.choice([1e-13, -1e-13, 1e-9, 1e-6])
        elif k == 4:
            e[a1], e[a0] = s, rng.choice([1e-13, -1e-13, 1e-9, 1e-6])
        elif k == 5:
            e[a0], e[a1], e[avg] = s, rng.uniform(-0.05, 0.05), rng.normal()
        elif k == 6:
            e[avg], e[a0], e[a1] = s, rng.uniform(-1, 1), rng.uniform(-1, 1)
        elif k == 7:
            e[a0], e[a1] = s, s * rng.uniform(0.9, 1.1)
        else:
            e = v[i]
        v[i] = e / np.linalg.norm(e)
    return v


def case(seed):
    rng = np.random.default_rng(seed)
    axes = [(0, 2), (0, 1), (1, 2)][rng.integers(0, 3)]
    L = rng.uniform(0.5, 4.0, 3)
    periodic = [True, True, False] if rng.random() < 0.8 else [True, True, True]
    box = cg.Box([0, 0, 0], list(L), periodic)
    kernel = cg.Gaussian(width=float(rng.choice([0.05, 0.1, 0.25, 0.5])))
    c = kernel.cutoff
    coords = []
    for a in axes:
        n = int(rng.choice([1, 2, 5, 20, 60]))
        if n == 1:
            g = np.array([rng.uniform(0, L[a])])
        elif rng.random() < 0.5:
            g = np.linspace(0.0 - (0 if periodic[a] else 0.3), L[a] - (L[a] / n if periodic[a] else -0.3), n)
        else:
            g = np.unique(rng.uniform(0, L[a], n))
            if g.size < 2:
                g = np.array([0.0, 0.5 * L[a]])
        coords.append(g)
    grid = cg.Grid(axes, tuple(coords))
    kind = str(rng.choice(["segment", "segment", "ray"]))
    fixed = [a for a in axes if not periodic[a]]
    if kind == "ray" and not fixed:
        kind = "segment"
    n = int(rng.integers(20, 120))
    starts = rng.uniform(-0.5 * L, 1.5 * L, (n, 3))
    u = rng.random(n)
    length = np.where(u < 0.3, c * rng.uniform(4.0001, 6, n), np.where(
        u < 0.6, c * rng.uniform(6, 40, n), np.where(u < 0.9, c * rng.uniform(40, 400, n), c * rng.uniform(0.1, 4, n))))
    vectors = directions(rng, n, axes) * length[:, None]
    if kind == "ray":  # a ray must cross the non-periodic axis (§2.5)
        small = np.abs(vectors[:, fixed[0]]) < 1e-3 * c
        vectors[small, fixed[0]] = 0.01 * c * rng.choice([-1, 1], small.sum())
    cols = rng.normal(size=(n, 3))
    return grid, kernel, box, cols, starts, vectors, kind


@pytest.mark.parametrize("first", range(0, 48, 12))
def test_generated_long_paths_equal_the_reference(first):
    n_cases = n_whole = n_runs = 0
    for seed in range(first, first + 12):
        grid, kernel, box, cols, starts, vectors, kind = case(seed)
        P = _path_pieces(grid, kernel, box, starts, vectors, kind)
        if P.pieces.sum() > 20000:  # the reference's memory, not the loop's (see the long ray below)
            continue
        n_cases += 1
        n_whole += int(np.sum(P.pieces > 1))
        n_runs += int(np.sum(P.pieces > _loops.whole_run))
        fast = compiled.weighted_sums(grid, kernel, box, cols, starts, vectors, kind, np.zeros((grid.size, 3)))
        ref = reference(grid, kernel, box, cols, starts, vectors, kind)
        scale = np.abs(ref).max()
        np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12 * scale, err_msg=f"seed {seed} {kind} {grid.axes}")
    assert n_cases >= 8 and n_whole > 200 and n_runs > 20, (n_cases, n_whole, n_runs)


def _recorded(monkeypatch):
    """The plane loop's calls: (returned, buffer capacity, state after)."""
    functions = compiled._functions()
    plane, calls = functions["plane_paths"], []

    def recorded(*a):
        done = plane(*a)
        calls.append((done, a[-4].shape[1], a[-1].copy()))
        return done

    monkeypatch.setitem(functions, "plane_paths", recorded)
    return calls


def test_a_ray_thousands_of_periods_long_keeps_its_buffers_to_a_run(monkeypatch):
    """A ray nearly parallel to the floor (slope 1e-4) on a periodic x runs 110,000 cutoffs, 55,000
    pieces, before it leaves the grid's reach.  Taken whole at once (04c219f) its candidates filled
    buffers that doubled up to 9.8e6 points, 72 bytes each (476 MB resident; 3.1 GB at slope 1e-5, and
    a ray 10^7 pieces long, within weights._MAX_PIECES, would need hundreds of gigabytes: killed or
    "out of memory" where bef3ad5's piece-by-piece loop needed 600 points); in runs of whole_run
    pieces the buffers hold one run's capsule: 9600 points (the bound below is 2¹⁶), 169 MB."""
    box = cg.Box([0, 0, 0], [1.0, 1.0, 6.0], [True, True, False])
    grid = cg.Grid.linspace(x=(0.0, 0.95, 20), z=(0.0, 6.0, 121))
    kernel = cg.Gaussian(width=0.1)
    starts = np.array([[0.3, 0.5, 3.0]])
    vectors = np.array([[1.0, 0.0, 1e-4]])
    assert _path_pieces(grid, kernel, box, starts, vectors, "ray").pieces[0] == 55000
    calls = _recorded(monkeypatch)
    out = compiled.weighted_sums(grid, kernel, box, np.ones((1, 1)), starts, vectors, "ray", np.zeros((grid.size, 1)))
    assert max(cap for _, cap, _ in calls) <= 1 << 16, [cap for _, cap, _ in calls]
    assert np.isfinite(out).all() and out.max() > 0


def _ray_in_extended_precision(grid, kernel, box, start, vector):
    """The weights of one ray on an x–z map (y averaged, periodic x, non-periodic z) with the
    distances and along-line coordinates of every periodic image in np.longdouble: the coordinates
    run to ~10^4 box lengths, where float64 keeps 1e-12 of them (the reference's pieces start there,
    each rounded apart: gaps and overlaps of that size at every joint)."""
    from scipy.special import erf

    from cgpost.weights import _ray_length

    L = np.longdouble
    w, c = kernel.width, kernel.cutoff
    x2, v2 = start[None, [0, 2]], vector[None, [0, 2]]
    S = float(_ray_length(grid, c, x2, v2, [box.lengths[0], None])[0])
    x0, z0 = L(start[0]), L(start[2])
    vx, vz = L(vector[0]), L(vector[2])
    vn = np.sqrt(vx * vx + vz * vz)
    gx, gz = grid.coords
    P = box.lengths[0]
    ends = sorted([start[0], start[0] - S * vector[0]])
    ms = np.arange(np.floor((ends[0] - c - gx[-1]) / P) - 1, np.ceil((ends[1] + c - gx[0]) / P) + 2)
    X = (gx[None, :].astype(L) + ms[:, None].astype(L) * L(P)).ravel()
    column = np.tile(np.arange(gx.size), ms.size)
    s = np.sqrt(2.0) * w
    out = np.zeros((gx.size, gz.size))
    for j, z in enumerate(gz):
        yx, yz = X - x0, L(z) - z0
        cross = yx * vz - yz * vx
        d2 = cross * cross / (vn * vn)
        t0 = -(yx * vx + yz * vz) / vn
        h = np.sqrt(np.maximum(L(c * c) - d2, 0))
        lo, hi = np.maximum(-h, -t0), np.minimum(h, L(S) * vn - t0)
        ok = (d2 < L(c * c)) & (hi > lo)
        value = np.exp(-(d2[ok] / L(2 * w * w)).astype(float)) * (s * np.sqrt(np.pi) / 2) * (
            erf((hi[ok] / L(s)).astype(float)) - erf((lo[ok] / L(s)).astype(float)))
        np.add.at(out[:, j], column[ok], value * kernel._norm(2) / float(vn) / box.lengths[1])
    return out.ravel()


# the oracle's geometry needs more than float64 (that is what it checks); x86-64 Linux, this project's CI,
# has 80-bit long doubles, as aarch64 has 128-bit ones; where np.longdouble is float64 (Windows, macOS
# on arm64) there is no oracle, and the 1e-12 tests against the reference above still run
@pytest.mark.skipif(np.finfo(np.longdouble).eps > 1e-18,
                    reason="no extended-precision oracle: np.longdouble is float64 on this platform")
def test_a_ray_thousands_of_periods_long_is_exact_far_along():
    """The ray above (33,000 box lengths of x), weighed in runs, against its weights in extended
    precision: 7.8e-15 of the largest.  The runs share the whole line's start and vector, and part
    it along the line at edges that are one number for the two runs they part.  Runs each from its
    own first piece's start (x − k·ps, rounded apart) missed it by 5.9e-14, and the reference's
    pieces (and bef3ad5's piece-by-piece loop) miss it by 3.5e-12: beyond the 1e-12 the tests hold
    the compiled loops to against the reference, which is why this one is held against the truth."""
    box = cg.Box([0, 0, 0], [1.0, 1.0, 6.0], [True, True, False])
    grid = cg.Grid.linspace(x=(0.0, 0.95, 20), z=(0.0, 6.0, 121))
    kernel = cg.Gaussian(width=0.1)
    start, vector = np.array([0.3, 0.5, 3.0]), np.array([1.0, 0.0, 1e-4])
    truth = _ray_in_extended_precision(grid, kernel, box, start, vector)
    fast = compiled.weighted_sums(grid, kernel, box, np.ones((1, 1)), start[None], vector[None], "ray",
                                  np.zeros((grid.size, 1)))[:, 0]
    scale = np.abs(truth).max()
    assert scale > 0 and np.abs(fast - truth).max() <= 2e-14 * scale, np.abs(fast - truth).max() / scale


def test_a_ray_against_the_reference_across_its_runs(monkeypatch):
    """A ray of thousands of pieces (tens of runs) climbing slowly (3e-3) from a sparse part of z into
    a dense band, and segments of 65-300 pieces, against the reference: the buffers, large enough for
    the ray's first runs, run short at a later run, so the loop stops there (a run index past 0 in
    its state) and resumes at that run: no run is added twice, none left out."""
    box = cg.Box([0, 0, 0], [1.0, 1.0, 6.0], [True, True, False])
    z = np.r_[np.linspace(0.0, 1.5, 16), np.linspace(1.5, 1.6, 101)[1:], np.linspace(1.7, 6.0, 44)]
    grid = cg.Grid((0, 2), (np.r_[0.0, 0.1, np.linspace(0.3, 0.5, 30), 0.8], z))
    kernel = cg.Gaussian(width=0.1)
    rng = np.random.default_rng(21)
    n = 12
    starts = rng.uniform([0, 0, 1.0], [1.0, 1.0, 5.0], (n, 3))
    vectors = np.c_[rng.choice([-1, 1], n) * rng.uniform(40, 180, n), rng.normal(0, 1, n), rng.uniform(-0.3, 0.3, n)]
    starts[0], vectors[0] = [0.3, 0.5, 1.1], [1.0, 0.0, -3e-3]  # it runs along −v: up 3e-3 a unit of x
    cols = rng.normal(size=(n, 2))
    ray = slice(0, 1)
    assert _path_pieces(grid, kernel, box, starts[ray], vectors[ray], "ray").pieces[0] > 640
    calls = _recorded(monkeypatch)
    fast = compiled.weighted_sums(grid, kernel, box, cols[ray], starts[ray], vectors[ray], "ray",
                                  np.zeros((grid.size, 2)))
    assert any(done == -1 and state[0] == 0 and state[1] > 0 for done, _, state in calls), \
        [(d, s.tolist()) for d, _, s in calls]
    ref = reference(grid, kernel, box, cols[ray], starts[ray], vectors[ray], "ray")
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12 * np.abs(ref).max())
    seg = vectors[1:]
    assert np.all(_path_pieces(grid, kernel, box, starts[1:], seg, "segment").pieces > _loops.whole_run)
    fast = compiled.weighted_sums(grid, kernel, box, cols[1:], starts[1:], seg, "segment", np.zeros((grid.size, 2)))
    ref = reference(grid, kernel, box, cols[1:], starts[1:], seg, "segment")
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12 * np.abs(ref).max())


def _long_contacts(seed, lengths):
    """A generated bed whose contacts include flow–boundary ones nearly horizontal (their extended
    lines run many periods along x before leaving the grid) and long flow–flow branch vectors."""
    snap, g = random_system(seed=seed, n_flow=40, n_base=15, lengths=lengths)
    cc = cg.classify_contacts(snap)
    pos = snap.positions
    rng = np.random.default_rng(seed)
    for i, k in zip(cc.fb_i[:4], cc.fb_k[:4]):
        pos[k, 2] = pos[i, 2] - rng.choice([1e-3, 5e-3, 0.02])  # the line down along −r_ik: nearly flat
    return snap, g


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("lines", ["branch", "down"])
def test_compiled_extended_stress_on_generated_beds(seed, lines):
    """σʷ′ and the other stresses end to end: CoarseGrainer(compiled=True) against compiled=False on
    x–z and y–z maps (even and uneven), with nearly flat extended lines (rays of hundreds to thousands
    of pieces) along −r_ik (branch, Eq. 24) or down into the base (ray_direction (0, 0, −1))."""
    # the box over twice the largest radii sum (1.5) along x and y: narrower, a contact could be with
    # either of two images of its partner, which the classification refuses (test_periodic_images.py)
    snap, g = _long_contacts(seed, (3.4, 3.2, 8.0))
    kernel = cg.Gaussian(width=0.2)
    grids = [cg.Grid.linspace(x=(0.0, 3.3, 34), z=(-1.0, 9.0, 51)),
             cg.Grid.linspace(y=(0.0, 3.0, 16), z=(-1.0, 9.0, 41)),
             cg.Grid((0, 2), (np.r_[0.0, 0.2, np.linspace(0.5, 1.5, 25), 3.2], np.r_[-1.0, np.linspace(0, 8, 60), 9]))]
    names = ["stress_boundary_extended", "stress_boundary", "stress_contact", "density"]
    kw = {"fields": names, "gravity": g, "ray_direction": None if lines == "branch" else (0, 0, -1)}
    flattest = 0.0
    for grid in grids:
        cc = cg.classify_contacts(snap)
        r_ik = snap.positions[cc.fb_i] - snap.positions[cc.fb_k]
        fast = cg.CoarseGrainer(grid, kernel, compiled=True, **kw).compute(snap)
        ref = cg.CoarseGrainer(grid, kernel, compiled=False, **kw).compute(snap)
        for name in names:
            scale = np.abs(ref[name]).max()
            np.testing.assert_allclose(fast[name], ref[name], rtol=0, atol=1e-12 * scale, err_msg=f"{grid.axes} {name}")
        flattest = max(flattest, float(np.max(np.abs(r_ik[:, grid.axes[0]]) / np.maximum(np.abs(r_ik[:, 2]), 1e-300))))
    assert flattest > 20  # a line runs 20 times farther along the map's first axis than down: many pieces
