"""The compiled depth profile's own shortcuts, each against what it replaces.

* Φ of the Gaussian from a table of Taylor coefficients at a window's grid
  points (compiled._phi_window_table), against scipy's erf;
* the shipped quantities' columns computed inside the loops (particle
  columns, flow–flow columns gathered onto end points, symmetric tensors as
  6 entries), against the generic columns of the same declarations;
* the flow–flow half of classify_contacts in one compiled pass, against the
  numpy path, array for array.
"""
import dataclasses

import numpy as np
import pytest
from scipy.special import erf
from systems import random_system
from test_compiled import system, with_walls

import cgpost as cg
from cgpost import compiled
from cgpost.classify import IdIndex, classify_contacts
from cgpost.fields import REGISTRY, Term, _compiled_codes, _outer_rows


@pytest.mark.parametrize("spacing_in_w", [0.02, 0.3, 1.0, 4.0])
def test_phi_table_equals_the_cumulative_kernel(spacing_in_w):
    """Every Φ the loop takes from the table, at points anywhere between grid
    points and with windows cut by either end of the grid, equals
    (erf(u/√2w) + erf(c/√2w)) / 2 erf(c/√2w) at u = g − z.  Tolerance 4e-15
    (seen: up to 7.8e-16): the Taylor remainder is below 1e-19 (|δ| ≤ 2e-3 in
    erf's units, 7 terms) and the sum rounds by a few ulp of Φ ≤ 1; and the
    table takes the window's points as g[k0] + r h, which differ from g[k] by
    rounding, up to ulp(max |g|) = 8.9e-16 here, times the 1D kernel's peak
    1/(√(2π) w) = 1.6."""
    w = 0.25
    kernel = cg.Gaussian(width=w)
    h = spacing_in_w * w
    n_grid = max(3, int(round(4.0 / h)) + 1)
    g = -1.0 + h * np.arange(n_grid)
    grid = cg.Grid((2,), (g,))
    rng = np.random.default_rng(int(spacing_in_w * 100))
    c = kernel.cutoff
    z = np.r_[rng.uniform(g[0] - c, g[-1] + c, 200), g[[0, 1, -1]], g[[0, -1]] - c, g[[0, -1]] + c]
    n = z.size
    phi_cols = np.eye(n)  # one column per point: its own Φ at every grid point
    res = np.zeros((n_grid, n))
    hist = np.zeros((n_grid + 1, n))
    table, _ = compiled._phi_window_table(float(c), float(np.sqrt(2) * w), float(erf(c / (np.sqrt(2) * w))), float(h))
    assert table.shape[0] > 1 or spacing_in_w < 0.1  # the table is used, with several positions
    compiled.profile_sums(grid, kernel, 1.0, z, None, phi_cols, None, res, hist)
    got = res + np.cumsum(hist[:n_grid], axis=0)
    u = np.clip(g[:, None] - z[None, :], -c, c)
    want = kernel.cumulative(u)
    assert np.abs(got - want).max() <= 4e-15


def test_phi_table_only_on_evenly_spaced_grids():
    """A grid off even spacing by more than the table's tolerance takes erf per point: still Φ."""
    kernel = cg.Gaussian(width=0.25)
    g = np.linspace(0.0, 4.0, 41)
    g[17] += 1e-9
    z = np.array([1.7, 2.0, 3.1])
    res, hist = np.zeros((41, 3)), np.zeros((42, 3))
    compiled.profile_sums(cg.Grid((2,), (g,)), kernel, 1.0, z, None, np.eye(3), None, res, hist)
    want = kernel.cumulative(np.clip(g[:, None] - z[None, :], -0.75, 0.75))
    assert np.abs(res + np.cumsum(hist[:41], axis=0) - want).max() <= 1e-15


def test_expansion_restores_the_symmetric_entries():
    codes = [compiled.MASS, compiled.MOMENTUM_FLUX, compiled.STRESS, compiled.FABRIC]
    idx = compiled.expansion(codes)
    assert idx.size == sum(compiled.WIDTH[c] for c in codes)
    sym = np.array([0, 1, 2, 1, 3, 4, 2, 4, 5])  # [α, β] and [β, α] -> the same stored entry
    assert np.array_equal(sym.reshape(3, 3), sym.reshape(3, 3).T)
    assert np.array_equal(idx, np.r_[0, 1 + sym, 7 + np.arange(9), 16 + sym])


def _redeclared(monkeypatch):
    """The shipped fields declared anew, with the same quantities as new functions: the
    compiled loops no longer recognise them and take the generic columns."""
    new = {
        "density": lambda p: p.m[:, None],
        "momentum": lambda p: p.m[:, None] * p.v,
        "momentum_flux": lambda p: p.m[:, None] * _outer_rows(p.v, p.v),
        "stress_contact": lambda c: _outer_rows(-c.force, c.vector),
    }
    for name, q in new.items():
        f = REGISTRY[name]
        monkeypatch.setitem(REGISTRY, name, dataclasses.replace(f, terms=(Term(f.terms[0].path, q),)))
    f = REGISTRY["fabric"]
    monkeypatch.setitem(REGISTRY, "fabric", dataclasses.replace(
        f, terms=tuple(Term(t.path, lambda c: _outer_rows(c.normal, c.normal)) for t in f.terms)))


@pytest.mark.parametrize("even", [True, False])
def test_shipped_columns_equal_the_generic_ones(monkeypatch, even):
    """The compiled depth profile computes the shipped quantities' columns itself (and a symmetric
    tensor as 6 entries); the same declarations through the generic columns (the fields declared
    anew with their own functions) give the same fields, and so does the reference path — to 1e-12
    of each field's largest value, as every compiled field (tests/test_compiled.py)."""
    snap, g = system()
    z = np.linspace(-1.0, 9.0, 157) if even else np.unique(np.r_[-1.0, np.random.default_rng(2).uniform(-1, 9, 90), 9])
    grid = cg.Grid((2,), (z,))
    kernel = cg.Gaussian(0.3)
    names = list(cg.FIELDS) + ["volume_fraction"]
    shipped = cg.CoarseGrainer(grid, kernel, fields=names, gravity=g, compiled=True)
    groups = shipped._groups
    p_path, ff_path = ("particles", "point", "centre"), ("flow-flow", "segment", "branch")
    assert _compiled_codes(ff_path, groups[ff_path]) == [compiled.STRESS, compiled.FABRIC]
    assert _compiled_codes(p_path, groups[p_path]) is None  # volume_fraction is not compiled: all generic
    only_shipped = cg.CoarseGrainer(grid, kernel, gravity=g, compiled=True)
    assert _compiled_codes(p_path, only_shipped._groups[p_path]) == [compiled.MASS, compiled.MOMENTUM,
                                                                       compiled.MOMENTUM_FLUX]
    fast = {"all": shipped.linear_sums(snap), "default": only_shipped.linear_sums(snap)}
    _redeclared(monkeypatch)
    assert _compiled_codes(ff_path, groups[ff_path]) is None
    assert _compiled_codes(p_path, only_shipped._groups[p_path]) is None
    for label, names_ in (("all", names), ("default", None)):
        generic = cg.CoarseGrainer(grid, kernel, fields=names_, gravity=g, compiled=True).linear_sums(snap)
        ref = cg.CoarseGrainer(grid, kernel, fields=names_, gravity=g, compiled=False).linear_sums(snap)
        assert set(generic) == set(fast[label])
        for name in ref:
            scale = np.abs(ref[name]).max()
            assert np.abs(fast[label][name] - generic[name]).max() <= 1e-12 * scale, (label, name)
            assert np.abs(fast[label][name] - ref[name]).max() <= 1e-12 * scale, (label, name)


def _classified_equal(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype.kind == y.dtype.kind and np.array_equal(x, y, equal_nan=True), f.name
        else:
            assert x == y, f.name


@pytest.mark.parametrize("seed", range(4))
def test_compiled_classification_equals_numpy(seed):
    """Flow–flow, flow–boundary either way round, boundary–boundary and wall contacts, branches across
    periodic borders, with and without given branch vectors: the compiled pass gives the very arrays
    of the numpy path (equal, not close: the same operations)."""
    snap, _ = system() if seed == 0 else random_system(seed=seed, n_flow=60, n_base=25, give_branch=seed == 2,
                                                       give_points=seed == 3)
    r = snap.box.wrap(snap.positions)
    index = IdIndex(snap.ids)
    assert index.table is not None
    a = classify_contacts(snap, positions=r, index=index, fast=compiled)
    b = classify_contacts(snap, positions=r, index=index)
    assert a.ff_i.size > 0 and a.fb_i.size > 0
    _classified_equal(a, b)


@pytest.mark.parametrize("subset", ["none", "walls only", "no walls", "one"])
def test_compiled_classification_of_contact_subsets(subset):
    """No contacts, only wall contacts, none, a single one: the compiled pass's arrays are the numpy
    path's (empty ones of the same kinds included)."""
    snap, _ = system()
    c = snap.contacts
    keep = {"none": np.zeros(len(c), bool), "walls only": c.id2 == 0, "no walls": c.id2 != 0,
            "one": np.arange(len(c)) < 1}[subset]
    assert subset == "none" or keep.any()
    sub = cg.Contacts(c.id1[keep], c.id2[keep], c.force[keep], point=None if c.point is None else c.point[keep],
                      branch=None if c.branch is None else c.branch[keep])
    snap = cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions, masses=snap.masses,
                       velocities=snap.velocities, radii=snap.radii, boundary=snap.boundary, contacts=sub)
    _classified_equal(classify_contacts(snap, fast=compiled), classify_contacts(snap))


@pytest.mark.parametrize("fast", [compiled, None], ids=["compiled", "numpy"])
def test_flow_boundary_contacts_that_cannot_be_placed(fast):
    """Without contact points, a flow–boundary contact's point comes from the radii: no radii, or a
    flow and a boundary particle at one position, is the same ValueError on either path (never a
    NaN point).  The coincident pair is put at a random flow–boundary contact."""
    rng = np.random.default_rng(5)
    snap, _ = random_system(seed=4, n_flow=60, n_base=25)
    assert snap.contacts.point is None
    no_radii = cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions, masses=snap.masses,
                           velocities=snap.velocities, radii=None, boundary=snap.boundary, contacts=snap.contacts)
    with pytest.raises(ValueError, match="contact points are not given and particle radii are missing"):
        classify_contacts(no_radii, fast=fast)
    cc = classify_contacts(snap)
    t = int(rng.integers(cc.fb_i.size))
    pos = snap.positions.copy()
    pos[cc.fb_k[t]] = pos[cc.fb_i[t]]
    same = cg.Snapshot(snap.box, ids=snap.ids, positions=pos, masses=snap.masses, velocities=snap.velocities,
                       radii=snap.radii, boundary=snap.boundary, contacts=snap.contacts)
    with pytest.raises(ValueError, match="joins two particles at the same position"):
        classify_contacts(same, fast=fast)


@pytest.mark.parametrize("seed", range(4, 12))
def test_compiled_boundary_classification_equals_numpy(seed):
    """The flow–boundary half on more generated systems (flow–boundary contacts listed either way
    round across the periodic borders, walls with points, sphere contact points where none is given):
    the very arrays of the numpy path."""
    snap, _ = random_system(seed=seed, n_flow=40 + 5 * seed, n_base=20, give_points=seed % 3 == 0)
    if seed % 2:
        snap = with_walls(snap, n_wall=4, seed=seed) if snap.contacts.point is None else snap
    r = snap.box.wrap(snap.positions)
    a = classify_contacts(snap, positions=r, fast=compiled)
    b = classify_contacts(snap, positions=r)
    assert a.fb_i.size > 0 and np.any(a.fb_k >= 0)
    _classified_equal(a, b)


def test_compiled_classification_names_an_unknown_id():
    snap, _ = system()
    con = snap.contacts
    bad = cg.Contacts(np.r_[con.id1, 999], np.r_[con.id2, snap.ids[0]], np.r_[con.force, np.ones((1, 3))],
                      point=np.r_[con.point, np.full((1, 3), np.nan)])
    snap = cg.Snapshot(snap.box, ids=snap.ids, positions=snap.positions, masses=snap.masses,
                       velocities=snap.velocities, radii=snap.radii, boundary=snap.boundary, contacts=bad)
    for fast in (compiled, None):
        with pytest.raises(ValueError, match="particle id 999, which is not in the atom data"):
            classify_contacts(snap, fast=fast)


def test_the_compiled_profile_takes_the_shortcuts(monkeypatch):
    """The shortcuts above are what a compiled depth profile runs, not a path only the tests see."""
    snap, g = system()
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 9, 157)), cg.Gaussian(0.3), gravity=g, compiled=True)
    calls = []
    for name in ("particle_columns", "gather_flow_flow", "classify_pairs", "_phi_window_table"):
        def spy(*a, _f=getattr(compiled, name), _n=name, **k):
            calls.append(_n)
            return _f(*a, **k)

        monkeypatch.setattr(compiled, name, spy)
    coarse.linear_sums(snap)
    assert set(calls) == {"particle_columns", "gather_flow_flow", "classify_pairs", "_phi_window_table"}


def test_grouped_products_equal_the_reference():
    """Points whose windows start at one grid point are summed by one matrix product once there are
    at least _loops.group_from of them: 2000 flow particles on a 25-point profile (~100 a group),
    and the same with every flow particle in one grid interval (one group of 2000, cut into
    products of at most 2^17 multiply-adds), with every other shortcut.  The fields as the
    reference path's, to 1e-12 of each field's largest value (test_compiled's tolerance; the
    products add in another order, seen ~1e-14)."""
    from cgpost import _loops

    snap, g = random_system(seed=5, n_flow=2000, n_base=200, lengths=(12.0, 12.0, 9.0), reach=0.1)
    grid = cg.Grid.linspace(z=(-1.0, 9.0, 25))
    h = grid.coords[0][1] - grid.coords[0][0]
    flow = ~snap.boundary
    layer = snap.positions.copy()
    layer[flow, 2] = grid.coords[0][12] + 0.2 * h + 0.5 * h * np.random.default_rng(1).random(int(flow.sum()))
    layered = cg.Snapshot(snap.box, ids=snap.ids, positions=layer, masses=snap.masses, velocities=snap.velocities,
                          radii=snap.radii, boundary=snap.boundary, contacts=snap.contacts)
    names = list(cg.FIELDS) + ["velocity_gradient"]
    for s, biggest in ((snap, 4 * _loops.group_from), (layered, 2000)):
        k0 = np.searchsorted(grid.coords[0], s.positions[flow, 2] - 0.9)
        assert np.bincount(k0).max() >= biggest
        fast = cg.CoarseGrainer(grid, cg.Gaussian(0.3), fields=names, gravity=g, compiled=True).linear_sums(s)
        ref = cg.CoarseGrainer(grid, cg.Gaussian(0.3), fields=names, gravity=g, compiled=False).linear_sums(s)
        for name in ref:
            scale = np.abs(ref[name]).max()
            assert np.abs(fast[name] - ref[name]).max() <= 1e-12 * scale, name
