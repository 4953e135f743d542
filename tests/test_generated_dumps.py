"""Dump frames to snapshots (2454f7a: Snapshot.trusted after the reader's own duplicate-id check,
boundary types by comparisons, dumps.isin_ids, Frame.columns_of, pipeline._same_bounds) against the
code it replaced, on generated dump files.

The pre-change functions are kept below, verbatim but for their names (bef3ad5's
dumps.atoms_snapshot and dumps.lammps_wall_contacts, pipeline.snapshot_from's np.allclose box test).
Generated frames: ids 1..N, 0..N−1, negative, huge (2⁴⁰, 2⁵²: no table), sparse (beyond a table),
mixed; duplicated ids; positions as x, xu or xs (scaled, some 1e308 so that they overflow), radius,
diameter (some 1e120: the mass from a density overflows) or neither, masses, velocities and forces
present or not; frames of zero atoms; 1-12 boundary types (repeated, absent, negative, beyond int64);
boundary id selections of every kind of id; wall dumps (dump custom id f_w[*]) with ids not in the
atoms frame.  Each new function must raise what the old one raised (type and message) or return the
same arrays, bit for bit, with the same dtypes and shapes.  The audit that introduced these tests
also ran 600 generated command lines (tests/… writers, hostile edits) with bef3ad5+04c219f and with
this code: the same exit codes and stderr, the fields bit for bit, once a type beyond int64 raised
again as it did (the fix below).
"""
import numpy as np
import pytest
from dumpfiles import write_atoms, write_contacts
from systems import random_system

import cgpost as cg
from cgpost import dumps, pipeline
from cgpost.cli import main
from cgpost.dumps import (
    _POSITIONS,
    DumpError,
    concat_contacts,
    wall_array_contacts,
    wall_groups,
)
from cgpost.read import read_frames
from cgpost.snapshot import Snapshot, first_duplicate_id

# -- the pre-change code (bef3ad5), the reference -----------------------------------------------------------

def old_atoms_snapshot(frame, *, dimension=3, boundary_types=(), boundary_ids=None, density=None):
    where = f"{frame.row_line(0) - 1}"
    for need in ("id", "type"):
        if need not in frame.columns:
            raise DumpError(frame.path, where, f"timestep {frame.timestep}: no '{need}' column "
                                               f"(columns: {' '.join(frame.columns)})")
    cols = next((c for c in _POSITIONS if frame.has(*c)), None)
    if cols is None:
        raise DumpError(frame.path, where, f"timestep {frame.timestep}: no positions (need x y z, xu yu zu "
                                           f"or xs ys zs; columns: {' '.join(frame.columns)})")
    pos = np.stack([frame.column(c) for c in cols], axis=1)
    if cols[0].startswith("xs"):
        pos = frame.lo + pos * (frame.hi - frame.lo)
    ids = frame.column("id").astype(np.int64)
    dup = first_duplicate_id(ids)
    if dup is not None:
        row = int(np.flatnonzero(ids == dup)[1])
        raise DumpError(frame.path, frame.row_line(row), f"timestep {frame.timestep}: atom id {dup} appears twice")
    types = frame.column("type").astype(np.int64)
    vel = np.stack([frame.column(c) for c in ("vx", "vy", "vz")], 1) if frame.has("vx", "vy", "vz") else None
    force = np.stack([frame.column(c) for c in ("fx", "fy", "fz")], 1) if frame.has("fx", "fy", "fz") else None
    radius = None
    if frame.has("radius"):
        radius = frame.column("radius")
    elif frame.has("diameter"):
        radius = frame.column("diameter") / 2.0
    if frame.has("mass"):
        mass = frame.column("mass")
    elif density is not None and radius is not None:
        mass = density * 4.0 / 3.0 * np.pi * radius**3
    else:
        raise DumpError(frame.path, where, f"timestep {frame.timestep}: no 'mass' column; add mass to the dump "
                                           f"or give a particle density with radius/diameter")
    boundary = np.isin(types, np.asarray(list(boundary_types), np.int64)) if len(boundary_types) else \
        np.zeros(ids.size, bool)
    if boundary_ids is not None:
        boundary |= np.isin(ids, boundary_ids)
    try:
        box = frame.box(dimension)
    except ValueError as err:
        raise DumpError(frame.path, where, f"timestep {frame.timestep}: {err}") from None
    return Snapshot(box, ids=ids, positions=pos, masses=mass, velocities=vel, radii=radius, types=types,
                    forces=force, boundary=boundary, timestep=frame.timestep)


def old_lammps_wall_contacts(frame, atom_ids=None):
    where = frame.line - 1
    head = f"timestep {frame.timestep}"
    if "id" not in frame.columns:
        raise DumpError(frame.path, where, f"{head}: no 'id' column in the wall dump (columns: {' '.join(frame.columns)})")
    groups, problems = wall_groups(frame.columns)
    if problems:
        raise DumpError(frame.path, where, f"{head}: {problems[0]}")
    if not groups:
        raise DumpError(frame.path, where, f"{head}: no wall-fix columns f_ID[1] ... f_ID[8] (dump custom ... id "
                                           f"f_ID[*] of a fix wall/gran ... contacts; columns: {' '.join(frame.columns)})")
    ids = frame.column("id").astype(np.int64)
    if atom_ids is not None:
        bad = np.flatnonzero(~np.isin(ids, atom_ids))
        if bad.size:
            raise DumpError(frame.path, frame.row_line(int(bad[0])),
                            f"{head}: atom id {int(ids[bad[0]])} is not in the atoms frame")
    return concat_contacts([wall_array_contacts(ids, frame.data[:, cols]) for cols in groups.values()])


def old_same_bounds(a, b):
    return bool(np.allclose(a, b, rtol=1e-12, atol=0))


# -- generated dumps ----------------------------------------------------------------------------------------

def _relabel(snaps, rng, how):
    for s in snaps:
        n = s.n_particles
        if how == "zero":
            new = np.arange(n)
        elif how == "negative":
            new = -np.arange(1, n + 1) * int(rng.integers(1, 5))
        elif how == "huge":
            new = np.arange(1, n + 1) + int(rng.choice([10**6, 2**40, 2**52]))
        elif how == "sparse":
            new = np.sort(rng.choice(10**7, n, replace=False)) + 1
        elif how == "mixed":
            new = np.r_[-5, 0, np.arange(1, n - 1)]
        else:
            new = 1 + np.arange(n)
        rng.shuffle(new)
        m = dict(zip(s.ids.tolist(), new.tolist()))
        f = np.vectorize(m.get, otypes=[np.int64])
        c = s.contacts
        s.ids = f(s.ids)
        s.contacts = cg.Contacts(f(c.id1) if len(c) else c.id1, f(c.id2) if len(c) else c.id2, c.force)


def _edit_rows(path, fn):
    """fn(frame index, columns, rows as token lists) -> rows, on every frame of a dump custom file."""
    with open(path) as f:
        lines = f.read().splitlines()
    out, k, fi = [], 0, 0
    while k < len(lines):
        n = int(lines[k + 3])
        head = lines[k:k + 9]
        rows = fn(fi, head[8].split()[2:], [ln.split() for ln in lines[k + 9:k + 9 + n]])
        head[3] = str(len(rows))
        out += head + [" ".join(r) for r in rows]
        k += 9 + n
        fi += 1
    with open(path, "w") as f:
        f.write("\n".join(out) + "\n")


def _write_wall(path, snaps, rng):
    with open(path, "w") as f:
        for s in snaps:
            f.write(f"ITEM: TIMESTEP\n{s.timestep}\nITEM: NUMBER OF ATOMS\n{s.n_particles}\nITEM: BOX BOUNDS pp pp ff\n")
            f.write("".join(f"{s.box.lo[a]:.17g} {s.box.hi[a]:.17g}\n" for a in range(3)))
            f.write("ITEM: ATOMS id " + " ".join(f"f_w[{j}]" for j in range(1, 9)) + "\n")
            for r in range(s.n_particles):
                touch = rng.random() < 0.4
                vals = [float(touch), *(rng.normal(size=3) * touch), *s.positions[r, :2], 0.0, s.radii[r]]
                f.write(f"{int(s.ids[r])} " + " ".join(f"{v:.17g}" for v in vals) + "\n")


def generated(folder, seed):
    """An atoms dump, a wall dump and what to ask of them: (atoms path, wall path, boundary types,
    boundary ids, density, description)."""
    rng = np.random.default_rng(seed)
    ntypes = int(rng.integers(1, 13))
    snaps = []
    for k in range(int(rng.integers(1, 4))):
        s, _ = random_system(seed=int(rng.integers(1 << 30)), n_flow=int(rng.integers(5, 30)),
                             n_base=int(rng.integers(0, 10)), lengths=(4.0, 3.5, 8.0))
        s.timestep = 1000 + 100 * k
        s.types = rng.integers(1, ntypes + 1, s.n_particles)
        snaps.append(s)
    label = str(rng.choice(["plain", "zero", "negative", "huge", "sparse", "mixed"]))
    _relabel(snaps, rng, label)
    pos = str(rng.choice(["x", "xs", "xu"]))
    size = str(rng.choice(["radius", "diameter", "none"]))
    cols = ["id", "type"] + [pos, pos.replace("x", "y"), pos.replace("x", "z")]
    cols += (["vx", "vy", "vz"] if rng.random() < 0.6 else []) + (["fx", "fy", "fz"] if rng.random() < 0.6 else [])
    if size == "none" or rng.random() < 0.7:
        cols.append("mass")
    if size != "none":
        cols.append(size)
    rng.shuffle(cols)
    atoms, wall = folder / f"a{seed}.dump", folder / f"w{seed}.dump"
    write_atoms(atoms, snaps, columns=tuple(cols))
    _write_wall(wall, snaps, rng)
    edit = str(rng.choice(["none", "dup", "zero-atoms", "overflow", "wall-id"]))
    fi = int(rng.integers(len(snaps)))
    if edit == "dup":
        def dup(i, c, rows):
            if i == fi and len(rows) >= 2:
                j, k = rng.choice(len(rows), 2, replace=False)
                rows[k][c.index("id")] = rows[j][c.index("id")]
            return rows
        _edit_rows(atoms, dup)
    elif edit == "zero-atoms":
        _edit_rows(atoms, lambda i, c, rows: [] if i == fi else rows)
        _edit_rows(wall, lambda i, c, rows: [] if i == fi else rows)
    elif edit == "overflow":  # finite in the file, not once scaled or cubed
        big = [c for c in cols if c in ("xs", "ys", "zs", "radius", "diameter")]
        if big:
            col, val = str(rng.choice(big)), str(rng.choice(["1e308", "-1e308", "1e120", "1.7e308"]))

            def overflow(i, c, rows):
                if i == fi and rows:
                    rows[int(rng.integers(len(rows)))][c.index(col)] = val
                return rows
            _edit_rows(atoms, overflow)
    elif edit == "wall-id":
        def stranger(i, c, rows):
            if rows:
                rows[int(rng.integers(len(rows)))][0] = str(int(rng.choice([0, -1, 10**9, 123456, 2**45])))
            return rows
        _edit_rows(wall, stranger)
    types = rng.integers(-1, 14, int(rng.integers(0, 13))).tolist()
    if types and rng.random() < 0.2:
        types[int(rng.integers(len(types)))] = int(rng.choice([2**63, 2**63 - 1, -2**63, -2**63 - 1, 10**20]))
    ids = None
    if rng.random() < 0.5:
        every = np.concatenate([s.ids for s in snaps])
        ids = np.unique(np.r_[rng.choice(every, min(5, every.size)) if every.size else [], rng.integers(-3, 40, 3),
                              rng.choice([0, 2**40, 10**7], 1)]).astype(np.int64)
    density = 2.5 if size != "none" and rng.random() < 0.7 else None
    return atoms, wall, tuple(types), ids, density, (label, pos, size, edit)


def frames(path):
    """The frames the reader gives before it refuses one (e.g. a radius −1e308: negative)."""
    out = []
    try:
        out.extend(read_frames(path))
    except DumpError:
        pass
    return out


def outcome(fn, *a, **kw):
    """What fn returns, or the (type, message) of what it raises.  The overflows the generated values
    cause (a radius cubed, a scaled position) are the point, not warnings (the command runs with
    numpy's warnings off: options.quiet_numerics)."""
    try:
        with np.errstate(over="ignore"):
            return fn(*a, **kw)
    except (ValueError, OverflowError) as err:  # DumpError is a ValueError
        return (type(err).__name__, str(err))


def assert_same_snapshot(new, old, what):
    if isinstance(old, tuple) or isinstance(new, tuple):
        assert new == old, what
        return
    for name in ("ids", "positions", "masses", "velocities", "radii", "types", "forces", "boundary"):
        a, b = getattr(new, name), getattr(old, name)
        assert (a is None) == (b is None), (what, name)
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (what, name)
    assert new.timestep == old.timestep and new.box.periodic.tolist() == old.box.periodic.tolist(), what
    assert new.box.lo.tobytes() == old.box.lo.tobytes() and new.box.hi.tobytes() == old.box.hi.tobytes(), what
    assert len(new.contacts) == len(old.contacts) == 0 and new.species is None and new.owned is None, what


def assert_same_contacts(new, old, what):
    if isinstance(old, tuple) or isinstance(new, tuple):
        assert new == old, what
        return
    for name in ("id1", "id2", "force", "branch", "point"):
        a, b = getattr(new, name), getattr(old, name)
        assert (a is None) == (b is None), (what, name)
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), (what, name)


@pytest.mark.parametrize("first", range(0, 160, 40))
def test_generated_frames_give_the_snapshots_and_errors_of_before(tmp_path, first):
    kinds = set()
    n_frames = 0
    for seed in range(first, first + 40):
        atoms, wall, types, ids, density, desc = generated(tmp_path, seed)
        for frame, wframe in zip(frames(atoms), frames(wall)):
            n_frames += 1
            what = (seed, frame.timestep, desc, types)
            new = outcome(dumps.atoms_snapshot, frame, boundary_types=types, boundary_ids=ids, density=density)
            old = outcome(old_atoms_snapshot, frame, boundary_types=types, boundary_ids=ids, density=density)
            assert_same_snapshot(new, old, what)
            kinds.add(old[0] if isinstance(old, tuple) else "snapshot")
            if not isinstance(old, tuple) and old.boundary.any():
                kinds.add("boundary")
            atom_ids = frame.column("id").astype(np.int64)
            assert_same_contacts(outcome(dumps.lammps_wall_contacts, wframe, atom_ids),
                                 outcome(old_lammps_wall_contacts, wframe, atom_ids), what)
    # what the generated frames reached: snapshots with boundary particles, the reader's errors (duplicate
    # ids), the snapshot's (a mass or position that overflowed), a type beyond int64
    assert kinds >= {"snapshot", "boundary", "DumpError", "ValueError", "OverflowError"}, kinds
    assert n_frames > 60


def test_isin_ids_is_numpys_isin():
    """dumps.isin_ids against np.isin for ids and selections of every kind: tables (1..N, 0..N, with
    gaps), selections beyond a table (negative, huge, sparse), empty ones, ids outside the table's
    range on either side."""
    rng = np.random.default_rng(4)
    checked = 0
    for _ in range(400):
        n = int(rng.integers(0, 60))
        kind = rng.integers(0, 5)
        if kind == 0:
            ids = rng.permutation(n) + 1
        elif kind == 1:
            ids = rng.integers(-10, 4 * n + 1100, n)
        elif kind == 2:
            ids = rng.integers(-2**62, 2**62, n)
        elif kind == 3:
            ids = rng.permutation(n)
        else:
            ids = np.r_[rng.integers(0, 30, n), np.iinfo(np.int64).max, np.iinfo(np.int64).min]
        ids = np.asarray(ids, np.int64)
        m = int(rng.integers(0, 40))
        pick = int(rng.integers(0, 4))
        if pick == 0:
            among = rng.choice(ids, min(m, ids.size)) if ids.size else np.zeros(0, np.int64)
        elif pick == 1:
            among = rng.integers(0, 4 * m + 1025, m)
        elif pick == 2:
            among = rng.integers(-5, 50, m)
        else:
            among = np.r_[rng.integers(0, 50, m), 10**12]
        among = np.asarray(among, np.int64)
        got = dumps.isin_ids(ids, among)
        assert got.dtype == bool and np.array_equal(got, np.isin(ids, among)), (ids, among)
        checked += 1
    assert checked == 400


def test_box_bounds_compare_as_np_allclose():
    """pipeline._same_bounds against np.allclose(rtol=1e-12, atol=0) for finite bounds (the reader
    refuses others) off by 0, ±1e-13 .. ±1e-11 relative, at 0, −0, negative, tiny and huge values."""
    rng = np.random.default_rng(2)
    base = [0.0, -0.0, 4.0, -3.5, 1e-300, 5e-324, 1e300, -1e300, 8.0, 123.456]
    rel = [0.0, 1e-13, -1e-13, 5e-13, 9.99e-13, 1e-12, 1.01e-12, 2e-12, 1e-11, -1e-11, 1e-16]
    cases = 0
    for _ in range(3000):
        b = rng.choice(base, 3)
        a = b * (1 + rng.choice(rel, 3)) + np.where(b == 0, rng.choice([0.0, 1e-300, 5e-324], 3), 0.0)
        assert pipeline._same_bounds(a, b) == old_same_bounds(a, b), (a.tolist(), b.tolist())
        cases += 1
    assert cases == 3000


def _run(args, capsys):
    code = main([str(a) for a in args])
    return code, [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


def test_a_boundary_type_beyond_int64_ends_as_it_did(tmp_path, capsys):
    """--boundary-types with a type beyond int64 (2⁶³, −2⁶³−1, 10²⁰): before 2454f7a np.isin's int64
    array raised OverflowError, one line and exit 2; 2454f7a's comparisons took the Python int, equal
    to no type, and ran on (exit 0, no boundary from it).  The fix converts the types as before."""
    snap, _ = random_system(seed=3, n_flow=20, n_base=8, lengths=(4.0, 3.5, 8.0))
    snap.timestep = 100
    write_atoms(tmp_path / "a.dump", [snap])
    write_contacts(tmp_path / "c.dump", [snap])
    for types in ("2,9223372036854775808", "-9223372036854775809", "1,2,3,4,5,6,7,8,9,100000000000000000000"):
        code, lines = _run([tmp_path / "a.dump", tmp_path / "c.dump", "-o", tmp_path / "o.h5", "--width", "0.3",
                            "--quiet", "--boundary-types", types, "--fields", "density"], capsys)
        expected = ("cgpost: error: numbers out of the range of float64 (Python int too large to convert to "
                    "C long)")
        assert code == 2 and lines == [expected], (types, code, lines)
        assert not (tmp_path / "o.h5").exists()
    code, lines = _run([tmp_path / "a.dump", tmp_path / "c.dump", "-o", tmp_path / "o.h5", "--width", "0.3",
                        "--quiet", "--boundary-types", "2,9223372036854775807", "--fields", "density"], capsys)
    assert code == 0 and not lines, lines
