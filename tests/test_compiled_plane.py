"""The Gaussian's plane loop (cgpost._loops.plane_paths: two resolved axes) against the reference.

The plane loop finds each path's grid points from its capsule's geometry, column by column, and
evaluates the weights without branches: erf as a polynomial (compiled._erf_polynomial, 4.5e-16
absolute), exp by range reduction (2.3e-16 relative), the geometry (capsule test, d², chord,
clipping) in the reference's operations.  A weight is then within 2.3e-14·w/c of the kernel's peak
of the reference's (the erf difference divided by the resolved length, at least plane_min_alpha
cutoffs; shorter paths go to the generic loop), and every sum below is held to 1e-12 of its largest
value, as the compiled fields are in test_compiled.py.  The inputs are generated to hit what the geometry must get right:
every orientation (axis-parallel, nearly so, zero resolved length), end points on the cutoff circle of
grid points, windows wrapping periodic axes several times, rays cut into pieces, uneven grids and
buffers that must grow.
"""
import numpy as np
import pytest
from scipy.special import erf

import cgpost as cg
from cgpost import _loops, compiled
from cgpost.weights import path_weights

KERNEL = cg.Gaussian(width=0.25)  # cutoff 3w: the plane loop's erf polynomial applies


def reference(grid, kernel, box, cols, starts, vectors, kind):
    """Σ weight · cols by the sparse weights of cgpost.weights."""
    g, i, w = path_weights(grid, kernel, box, starts, vectors, kind)
    out = np.zeros((grid.size, cols.shape[1]))
    np.add.at(out, g, w[:, None] * cols[i])
    return out


def plane_calls(monkeypatch):
    """Counts of the plane loop's calls and of the items handed to the generic loop."""
    counts = {"plane": 0, "generic_items": 0}
    functions = compiled._functions()
    plane, generic = functions["plane_paths"], functions["paths"]

    def counted_plane(*a):
        counts["plane"] += 1
        return plane(*a)

    def counted_generic(*a):
        counts["generic_items"] += a[7].shape[0]
        return generic(*a)

    monkeypatch.setitem(functions, "plane_paths", counted_plane)
    monkeypatch.setitem(functions, "paths", counted_generic)
    return counts


def assert_close(fast, ref, what):
    scale = np.abs(ref).max()
    assert scale > 0, what
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-12 * scale, err_msg=what)


def random_vectors(rng, n, length):
    """Directions of every kind: random, axis-parallel, nearly so, along the averaged axis only, zero."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    k = n // 8
    v[:k] = [1.0, 0.0, 0.0]
    v[k:2 * k] = [0.0, 0.0, -1.0]
    v[2 * k:3 * k] = [1.0, 0.0, 1e-13]
    v[3 * k:4 * k] = [1e-13, 0.3, 1.0]
    v[4 * k:4 * k + 3] = [0.0, 1.0, 0.0]  # no resolved component: the generic loop
    v[4 * k + 3:4 * k + 5] = 0.0
    v[4 * k + 5:4 * k + 8] = [0.01, 1.0, 0.0]  # resolved length below plane_min_alpha cutoffs
    return v * rng.uniform(0.0, length, n)[:, None]


BOX = cg.Box([0, 0, 0], [3.0, 2.0, 5.0], [True, True, False])
GRIDS = {
    "xz": cg.Grid.linspace(x=(0.0, 2.9, 30), z=(-0.5, 5.5, 49)),
    "xy (both periodic)": cg.Grid.linspace(x=(0.0, 2.8, 15), y=(0.1, 1.9, 10)),
    "yz": cg.Grid.linspace(y=(0.0, 1.9, 20), z=(0.0, 5.0, 21)),
    "xz, one x": cg.Grid((0, 2), (np.array([1.3]), np.linspace(-0.5, 5.5, 49))),
    "xz uneven": cg.Grid((0, 2), (np.r_[0.0, 0.05, 0.1, np.linspace(0.3, 2.9, 12)],
                                  np.r_[np.linspace(-0.5, 2.0, 6), np.linspace(2.02, 2.6, 30), 3.5, 5.0])),
}


# a ray needs the non-periodic z resolved (§2.5): not on the x–y grid
@pytest.mark.parametrize("grid, kind", [(g, k) for g in GRIDS for k in ("point", "segment", "ray")
                                        if k != "ray" or 2 in GRIDS[g].axes], ids=str)
def test_plane_equals_reference(grid, kind, monkeypatch):
    grid = GRIDS[grid]
    rng = np.random.default_rng(7)
    n = 400
    starts = rng.uniform([-0.5, -0.5, 0.0], [3.5, 2.5, 5.0], (n, 3))  # beyond the box: the periodic images
    vectors = None if kind == "point" else random_vectors(rng, n, 1.5)
    if kind == "ray":  # every ray must cross z (else its integral is infinite)
        vectors[:, 2] = np.where(np.abs(vectors[:, 2]) < 1e-3, 0.2, vectors[:, 2])
    cols = rng.normal(size=(n, 5))
    counts = plane_calls(monkeypatch)
    fast = compiled.weighted_sums(grid, KERNEL, BOX, cols, starts, vectors, kind, np.zeros((grid.size, 5)))
    assert counts["plane"] >= 1
    if kind == "segment":  # the generic loop has the paths too short along the resolved axes, no more
        resolved = np.linalg.norm(vectors[:, list(grid.axes)], axis=1)
        assert counts["generic_items"] == np.sum(resolved < _loops.plane_min_alpha * KERNEL.cutoff) > 0
    assert_close(fast, reference(grid, KERNEL, BOX, cols, starts, vectors, kind), f"{kind}")


def test_end_points_on_the_cutoff_circles_of_grid_points(monkeypatch):
    """Paths starting or ending exactly c from a grid point, along, nearly along (1e-13) and across the
    axes, and touching the cutoff circle sideways: there the chord is 0 or nearly (a weight ~1e-8 of
    the peak where the distance is c to 1e-16), and the grid point must count as the reference counts
    it (the capsule test is the reference's; the capsule's extent per column is widened to cover its
    own rounding, large for a path nearly along an axis)."""
    grid = GRIDS["xz"]
    gx, gz = grid.coords
    c = KERNEL.cutoff
    starts, vectors = [], []
    for i, j in [(5, 10), (12, 20), (20, 30)]:
        p = np.array([gx[i], 1.0, gz[j]])
        for d in ([c, 0, 0], [0, 0, c], [-c, 0, 0], [c / np.sqrt(2), 0, c / np.sqrt(2)]):
            d = np.array(d)
            for v in (d * 0.5, -d, [0.0, 0.0, 0.7], [0.7, 0.0, 0.0], [0.4, 0.0, -0.3], [1e-13, 0.0, 0.7],
                      [0.7, 0.0, -1e-13], [-1e-13, 0.0, -0.7]):
                starts.append(p + d)
                vectors.append(v)
        # tangent: the segment passes at distance c of the grid point
        starts.append(p + [-0.5, 0.0, c])
        vectors.append([-1.0, 0.0, 0.0])
        starts.append(p + [c, 0.0, -0.5])
        vectors.append([0.0, 0.0, -1.0])
    starts, vectors = np.array(starts), np.array(vectors, float)
    cols = np.random.default_rng(1).normal(size=(len(starts), 3))
    counts = plane_calls(monkeypatch)
    for kind in ("segment", "point"):
        fast = compiled.weighted_sums(grid, KERNEL, BOX, cols, starts, vectors, kind, np.zeros((grid.size, 3)))
        assert_close(fast, reference(grid, KERNEL, BOX, cols, starts, vectors, kind), kind)
    assert counts["plane"] == 2 and counts["generic_items"] == 0


def test_windows_wider_than_the_period_and_rays_cut_into_pieces(monkeypatch):
    """A cutoff wider than the periodic box (a grid point seen through several images of a path)
    and rays nearly parallel to the x faces, which run many periods and are cut into pieces."""
    box = cg.Box([0, 0, 0], [1.0, 1.0, 6.0], [True, True, False])
    grid = cg.Grid.linspace(x=(0.0, 0.9, 10), z=(0.0, 6.0, 25))
    kernel = cg.Gaussian(width=0.4)  # cutoff 1.2 > the period 1
    rng = np.random.default_rng(3)
    n = 60
    starts = rng.uniform([0, 0, 1.0], [1.0, 1.0, 5.0], (n, 3))
    vectors = random_vectors(rng, n, 1.0)
    vectors[:, 2] = np.where(np.abs(vectors[:, 2]) < 1e-3, 0.3, vectors[:, 2])
    vectors[:10] = np.c_[rng.uniform(-1, 1, 10), np.zeros(10), rng.uniform(1e-3, 2e-2, 10)]  # long, cut
    cols = rng.normal(size=(n, 4))
    counts = plane_calls(monkeypatch)
    for kind in ("point", "segment", "ray"):
        fast = compiled.weighted_sums(grid, kernel, box, cols, starts, vectors, kind, np.zeros((grid.size, 4)))
        assert_close(fast, reference(grid, kernel, box, cols, starts, vectors, kind), kind)
    assert counts["plane"] >= 3


def test_buffers_grow_and_the_loop_resumes(monkeypatch):
    """A grid dense in one place only: the buffers sized from its mean spacing are short there, the
    loop stops, and resumes with larger ones where it stopped (pieces already added are not added
    again)."""
    box = cg.Box([0, 0, 0], [4.0, 1.0, 6.0], [True, True, False])
    x = np.r_[np.linspace(0.0, 1.0, 3), np.linspace(1.5, 2.0, 200), np.linspace(2.5, 3.9, 3)]
    grid = cg.Grid((0, 2), (x, np.r_[np.linspace(0.0, 2.0, 3), np.linspace(2.5, 3.0, 150), 4.0, 6.0]))
    rng = np.random.default_rng(5)
    n = 30
    starts = rng.uniform([1.2, 0, 2.2], [2.3, 1.0, 3.3], (n, 3))
    vectors = random_vectors(rng, n, 1.0)
    cols = rng.normal(size=(n, 2))
    counts = plane_calls(monkeypatch)
    fast = compiled.weighted_sums(grid, KERNEL, box, cols, starts, vectors, "segment", np.zeros((grid.size, 2)))
    assert counts["plane"] >= 2  # it ran short at least once
    assert_close(fast, reference(grid, KERNEL, box, cols, starts, vectors, "segment"), "segment")


@pytest.mark.parametrize("cutoff_in_widths", [1.0, 2.0, 3.0, 3.6])
def test_erf_polynomial(cutoff_in_widths):
    """The polynomial's erf to 4.5e-16 of scipy's on [−X, X], X = c/√2w (odd: erf(−x) = −erf(x)),
    evaluated here in numpy as the loop does (less the FMA, which only rounds less)."""
    X = cutoff_in_widths / np.sqrt(2.0)
    coef, iz0 = compiled._erf_polynomial(X)
    x = np.r_[np.linspace(-X, X, 40001), np.random.default_rng(0).uniform(-X, X, 10000)]
    w = x * x * iz0 - 1.0
    p = np.zeros_like(x)
    for a in coef:
        p = p * w + a
    assert np.abs(x * p - erf(x)).max() <= 4.5e-16
    loop = np.array([_loops.erf_poly(coef, iz0, v) for v in x[::97]])
    assert np.abs(loop - erf(x[::97])).max() <= 4.5e-16


def test_wide_cutoffs_take_the_generic_loop(monkeypatch):
    """Beyond ~3.8 widths 20 terms do not reach 4.5e-16: no polynomial, the generic loop (table erf)."""
    assert compiled._erf_polynomial(8.0 / np.sqrt(2.0)) is None
    kernel = cg.Gaussian(width=0.25, cutoff=2.0)
    grid = GRIDS["xz"]
    rng = np.random.default_rng(2)
    starts = rng.uniform([0, 0, 1], [3, 2, 4], (20, 3))
    vectors = rng.normal(size=(20, 3))
    cols = rng.normal(size=(20, 2))
    counts = plane_calls(monkeypatch)
    fast = compiled.weighted_sums(grid, kernel, BOX, cols, starts, vectors, "segment", np.zeros((grid.size, 2)))
    assert counts["plane"] == 0 and counts["generic_items"] == 20
    assert_close(fast, reference(grid, kernel, BOX, cols, starts, vectors, "segment"), "segment")


def test_exp_vector():
    """The loop's exp to 2.3e-16 relative (1 ulp) of numpy's over the range the weights use, and
    clamped (not wrapped) far below it."""
    x = np.r_[-np.linspace(0.0, 80.0, 20001), np.random.default_rng(0).uniform(-700, 700, 2000)]
    got = np.array([_loops.exp_vector(v) for v in x])
    assert np.abs(got / np.exp(x) - 1.0).max() <= 2.3e-16
    assert 0.0 <= _loops.exp_vector(-1e6) < 1e-300


@pytest.mark.parametrize("grid", ["xz", "yz"])
@pytest.mark.parametrize("kind", ["point", "segment"])
def test_plane_pieces_are_the_path_pieces(grid, kind):
    """The compiled pieces of points and segments on a plane are weights._path_pieces' own, bit for
    bit: segments of every length (those past _SPLIT cutoffs cut into pieces), zero and axis-parallel."""
    from cgpost.weights import _path_pieces

    rng = np.random.default_rng(3)
    grid = GRIDS[grid]
    n = 2000
    starts = rng.uniform(-1.0, 6.0, (n, 3))
    vectors = rng.normal(size=(n, 3)) * rng.choice([0.01, 1.0, 10.0], (n, 1))
    vectors[:50] = 0.0
    vectors[50:100, grid.axes[0]] = 0.0
    ref = _path_pieces(grid, KERNEL, BOX, starts, None if kind == "point" else vectors, kind)
    fast = compiled._plane_pieces(grid, KERNEL, BOX, starts, vectors, kind)
    if kind == "segment":
        assert ref.split.sum() > 100
    for name in ref._fields:
        a, b = getattr(ref, name), getattr(fast, name)
        if isinstance(a, np.ndarray):
            assert a.dtype == b.dtype and np.array_equal(a, b), name
        else:
            assert a == b, name


def test_a_box_running_short_mid_way_resumes_there(monkeypatch):
    """On an even grid a segment's candidates are its whole box; a late segment whose window is wider
    than the periodic x (more grid points, as copies, than the buffers hold) stops the loop there, and
    it resumes with larger buffers at that item: the earlier items are added once."""
    box = cg.Box([0, 0, 0], [1.0, 1.0, 6.0], [True, True, False])
    grid = cg.Grid.linspace(x=(0.0, 0.9, 10), z=(0.0, 6.0, 61))
    kernel = cg.Gaussian(width=0.1)  # cutoff 0.3: a short segment's window fits in the period
    rng = np.random.default_rng(11)
    n = 40
    starts = rng.uniform([0, 0, 1.0], [1.0, 1.0, 5.0], (n, 3))
    vectors = rng.normal(size=(n, 3)) * 0.05
    vectors[30] = [0.9, 0.0, 0.2]  # its window, 0.6 + 0.9 long in x, wraps the period 1
    cols = rng.normal(size=(n, 3))
    functions = compiled._functions()
    plane, returned = functions["plane_paths"], []

    def recorded(*a):
        done = plane(*a)
        returned.append((done, int(a[-1][0])))
        return done

    monkeypatch.setitem(functions, "plane_paths", recorded)
    fast = compiled.weighted_sums(grid, kernel, box, cols, starts, vectors, "segment", np.zeros((grid.size, 3)))
    assert (-1, 30) in returned and returned[-1][0] == 0, returned
    assert_close(fast, reference(grid, kernel, box, cols, starts, vectors, "segment"), "segment")


@pytest.mark.parametrize("kind", ["segment", "ray"])
def test_long_paths_taken_whole_stay_exact_far_along(kind, monkeypatch):
    """A finite path cut into pieces by the reference (reaching more than weights._SPLIT cutoffs) is
    taken whole by the plane loop, its candidates the capsule's columns. Far along a path 50-200
    cutoffs long (nearly parallel to x, through the period 20-80 times) the squared distance
    |y|² − t0² would lose |y|²·ε ≈ 4e-12 of c² — 1e-11 of a weight near the cutoff, and more where the
    chord is short; the plane loop's cross-product form keeps the sums within 1e-13 of their largest
    value of the reference's, whose pieces are each 2 cutoffs long. Every path here is whole (a
    piece count above 1)."""
    box = cg.Box([0, 0, 0], [2.0, 1.0, 8.0], [True, True, False])
    grid = cg.Grid.linspace(x=(0.0, 1.9, 20), z=(0.0, 8.0, 65))
    kernel = cg.Gaussian(width=0.1)  # cutoff 0.3: a 60-150 long path is 200-500 cutoffs
    rng = np.random.default_rng(8)
    n = 40
    starts = rng.uniform([0, 0, 2.0], [2.0, 1.0, 6.0], (n, 3))
    length = rng.uniform(15.0, 60.0, n)
    slope = rng.uniform(-0.04, 0.04, n)  # rise over run: it stays in z ∈ [0, 8] for most of its length
    vectors = np.c_[np.ones(n), rng.normal(0, 0.1, n), slope] * length[:, None] * rng.choice([-1, 1], n)[:, None]
    if kind == "ray":  # a ray must cross z's grid ends: ~1-4 grid lengths of x before it leaves
        vectors[:, 2] = np.where(np.abs(vectors[:, 2]) < 0.05, 0.05, vectors[:, 2])
    cols = rng.normal(size=(n, 3))
    if kind == "segment":
        assert np.all(compiled._plane_pieces(grid, kernel, box, starts, vectors, kind).pieces > 1)
    fast = compiled.weighted_sums(grid, kernel, box, cols, starts, vectors, kind, np.zeros((grid.size, 3)))
    ref = reference(grid, kernel, box, cols, starts, vectors, kind)
    np.testing.assert_allclose(fast, ref, rtol=0, atol=1e-13 * np.abs(ref).max())
