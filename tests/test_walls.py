"""Wall contacts: LAMMPS ``fix wall/gran(/region) ... contacts`` arrays, checked on
LAMMPS's own numbers, and read from dump files by ``cgpost --wall-contacts``.

The wall fixes' 8-column per-atom array (docs/LAMMPS-NOTES.md, "Wall fixes"):
flag, force on the particle (2-4), contact point (5-7), radius (8).  The checks
below pin each column on data (the PyPI build, run in CI).
"""
import os

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.cli import main
from cgpost.dumps import liggghts_columns
from cgpost.lammps_run import DECKS, load_lammps
from compare import assert_fields_close

MODEL = "granular hooke 2e5 50 tangential linear_history 57142.857 1.0 0.5 damping mass_velocity"
KN, GAMMA = 2e5, 50.0  # the model's normal stiffness and mass-scaled normal damping
G = np.array((0.3, 0.1, -1.0))  # a tilted gravity so side walls carry load too
RCYL = 2.0  # radius of the cylindrical region walls
W = 0.25


def lammps_state(atoms, walls, fixes, velocities=True, steps=(), dumps=None, frozen=(), box="-3 3 -3 3 -1 8",
                 gravity=G):
    """Place ``atoms`` (d = 1, m = 1; type 2 for ids in ``frozen``, held by fix
    freeze), add the wall commands, ``run 0``; then one more ``run`` for each
    entry of ``steps``.  Returns one state (ids sorted) per run: ids, types, x,
    v, f, m, R, the wall arrays of ``fixes``, the pair/local contacts.
    ``dumps``: extra commands (dump definitions) issued before the first run."""
    from lammps import LMP_STYLE_ATOM, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY

    lmp = load_lammps()
    gravity = np.asarray(gravity, np.float64)
    cmds = ["units lj", "atom_style sphere", "boundary f f f", f"region box block {box}",
            "create_box 2 box"]
    cmds += [f"create_atoms {2 if k + 1 in frozen else 1} single {a!r} {b!r} {c!r}" for k, (a, b, c) in enumerate(atoms)]
    cmds += ["set group all diameter 1.0", "set group all density 1.909859"]
    if velocities:
        cmds += ["velocity all create 0.02 4321 loop geom"]
    cmds += [f"include {DECKS}/contact_model.in", f"include {DECKS}/contacts_output.in"] + walls
    cmds += ["group flow type 1", "group base type 2", "velocity base set 0 0 0", "fix freeze base freeze",
             f"fix g flow gravity {float(np.linalg.norm(gravity))!r} vector {float(gravity[0])!r} {float(gravity[1])!r} "
             f"{float(gravity[2])!r}", "fix nve all nve/sphere"]
    cmds += list(dumps or ())
    states = []
    try:
        for c in cmds:
            lmp.command(c)
        for n in (0, *steps):
            lmp.command(f"run {n}")
            ex = lmp.numpy.extract_atom
            ids = np.array(ex("id"), np.int64)
            o = np.argsort(ids)
            s = dict(ids=ids[o], types=np.array(ex("type"), np.int64)[o], x=np.array(ex("x"))[o],
                     v=np.array(ex("v"))[o], f=np.array(ex("f"))[o], m=np.array(ex("rmass"))[o],
                     R=np.array(ex("radius"))[o], timestep=int(lmp.get_thermo("step")), g=gravity,
                     box=(np.array(lmp.extract_box()[0]), np.array(lmp.extract_box()[1])))
            s["arrays"] = {k: np.array(lmp.numpy.extract_fix(k, LMP_STYLE_ATOM, LMP_TYPE_ARRAY), np.float64)[o]
                           for k in fixes}
            pid = lmp.numpy.extract_compute("cg_ids", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
            pf = lmp.numpy.extract_compute("cg_f", LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
            if pid is None or len(pid) == 0:
                s["pairs"] = cg.Contacts.empty()
            else:
                pid = np.array(pid, np.int64).reshape(-1, 2)
                pf = np.array(pf, np.float64).reshape(-1, 9)
                s["pairs"] = cg.Contacts(pid[:, 0], pid[:, 1], pf[:, 0:3] + pf[:, 3:6], branch=pf[:, 6:9])
            states.append(s)
    finally:
        lmp.close()
    return states


def pair_sum(s):
    """Σ of the pair/local contact forces on each atom (force on id1, minus it on id2)."""
    row = {int(i): k for k, i in enumerate(s["ids"])}
    tot = np.zeros_like(s["f"])
    p = s["pairs"]
    np.add.at(tot, [row[int(i)] for i in p.id1], p.force)
    np.add.at(tot, [row[int(i)] for i in p.id2], -p.force)
    return tot


def gravity_force(s):
    """m g on flow atoms (fix gravity acts on group flow; frozen atoms have f = 0)."""
    return np.where((s["types"] == 1)[:, None], s["m"][:, None] * s["g"], 0.0)


# atoms (overlaps ~5e-3): 1 on the floor, 2 on the side (inside the cylinder, r = 1.505), 3 on side and
# floor, 5 touches 1 and 4; 6 away from every wall; 7 frozen on the floor
ATOMS = [(0.0, 0.0, 0.497), (1.505, 0.0, 2.0), (-0.987549, 1.135681, 0.496), (0.298128, -0.397883, 2.410906),
         (0.199509, -0.299264, 1.424719), (0.0, 0.0, 4.0), (-0.3, -1.2, 0.498)]
TWO_FIXES = ["region side cylinder z 0 0 2 0 7.5 side in open 1 open 2",
             f"fix wf all wall/gran {MODEL} zplane 0 NULL contacts",
             f"fix wr all wall/gran/region {MODEL} region side contacts"]


@pytest.fixture(scope="module")
def two_fixes():
    return lammps_state(ATOMS, TWO_FIXES, ["wf", "wr"], frozen=(7,))[0]


def test_wall_array_columns_balance_the_per_atom_force(two_fixes):
    """For every flow atom, LAMMPS's f = Σ pair/local (normal + tangential, on
    patom1) + columns 2-4 of each wall fix + m g: columns 2-4 are the force ON
    THE PARTICLE from the wall (after ``run 0``, so pair/local sees the state the
    force loop used).  Terms are ~10³ (overlaps ~5e-3 × kn); their sum in
    float64 is exact to ~1e-13 of them: tolerance 1e-12 of the largest force."""
    s = two_fixes
    wall = s["arrays"]["wf"][:, 1:4] + s["arrays"]["wr"][:, 1:4]
    flow = s["types"] == 1
    scale = np.abs(s["f"]).max()
    assert scale > 100  # real contacts, not zeros
    np.testing.assert_allclose(s["f"][flow], (pair_sum(s) + wall + gravity_force(s))[flow], rtol=0,
                               atol=1e-12 * scale)
    # and without the wall columns the balance fails by the wall force: the check can fail
    assert np.abs(s["f"][flow] - (pair_sum(s) + gravity_force(s))[flow]).max() > 0.1 * scale
    touching = {k: set(s["ids"][a[:, 0] != 0].tolist()) for k, a in s["arrays"].items()}
    assert touching == {"wf": {1, 3, 7}, "wr": {2, 3}}


def test_wall_array_contact_point_radius_sign_and_empty_rows(two_fixes):
    """Columns 5-7 are the contact point: on the wall surface, the foot of the
    perpendicular from the centre (distance R − δ from it, not R); column 8 is
    the particle radius; the normal part of columns 2-4 is kn δ − γn m vₙ
    along the normal pointing from the wall into the flow (repulsive: the force
    on the particle); rows without contact are eight zeros.  Tolerance 1e-12
    relative: each is one or two float64 operations in LAMMPS."""
    s = two_fixes
    for k, a in s["arrays"].items():
        on = a[:, 0] != 0
        assert np.all(a[on, 0] == 1.0) and np.all(a[~on] == 0.0)
        np.testing.assert_array_equal(a[on, 7], s["R"][on])
        x, c, F, v = s["x"][on], a[on, 4:7], a[on, 1:4], s["v"][on]
        if k == "wf":  # floor z = 0, normal +z
            n = np.tile([0.0, 0.0, 1.0], (on.sum(), 1))
            np.testing.assert_allclose(c, np.c_[x[:, :2], np.zeros(on.sum())], rtol=0, atol=1e-15)
            gap = x[:, 2]
        else:  # inside of the cylinder r = 2, normal towards the axis
            rho = np.hypot(x[:, 0], x[:, 1])
            n = -np.c_[x[:, :2] / rho[:, None], np.zeros(on.sum())]
            np.testing.assert_allclose(c, np.c_[x[:, :2] * (RCYL / rho)[:, None], x[:, 2]], rtol=1e-12, atol=1e-15)
            gap = RCYL - rho
        np.testing.assert_allclose(np.linalg.norm(x - c, axis=1), gap, rtol=1e-12)
        delta = s["R"][on] - gap
        assert np.all(delta > 0)
        # frozen atom 7: velocity 0, m_eff of a wall contact is the atom's mass
        fn = np.sum(F * n, axis=1)
        np.testing.assert_allclose(fn, KN * delta - GAMMA * s["m"][on] * np.sum(v * n, axis=1), rtol=1e-9)
        assert np.all(fn > 0)


def test_one_fix_with_two_planes_acts_with_the_nearer_only():
    """``fix wall/gran ... zplane 0 0.98``: an atom overlapping both planes feels
    only one (the nearer; on a tie the upper), and the array holds that contact:
    f = array force + m g for every atom (tolerance: one float64 addition)."""
    s = lammps_state([(0.0, 0.0, 0.49), (1.5, 0.0, 0.45), (-1.5, 0.0, 0.6)],
                     [f"fix w all wall/gran {MODEL} zplane 0 0.98 contacts"], ["w"], velocities=False)[0]
    a = s["arrays"]["w"]
    np.testing.assert_allclose(s["f"], a[:, 1:4] + gravity_force(s), rtol=0, atol=1e-12 * np.abs(s["f"]).max())
    np.testing.assert_array_equal(a[:, 6], [0.98, 0.0, 0.98])  # contact points: upper (tie), lower, upper
    # the lower plane's +2000 is absent; 1e-9 relative: δ = 0.01 comes from 0.49 and 0.98, inexact in binary
    assert s["f"][0, 2] == pytest.approx(-KN * 0.01 + G[2], rel=1e-9)


def test_one_fix_keeps_one_contact_per_atom():
    """``fix wall/gran/region`` on a closed cylinder: atom 1 touches the side and
    the bottom cap; both forces act (f), the array keeps only the floor one."""
    s = lammps_state([(1.51, 0.0, 0.49), (0.0, 0.0, 0.49)],
                     ["region cyl cylinder z 0 0 2 0 5 side in", f"fix w all wall/gran/region {MODEL} region cyl contacts"],
                     ["w"], velocities=False)[0]
    a = s["arrays"]["w"]
    missing = s["f"] - a[:, 1:4] - gravity_force(s)
    # tolerance: 1e-9 relative (δ = 0.01 printed and subtracted in float64), 1e-12 kn absolute for rounding
    np.testing.assert_allclose(missing[0], [-KN * 0.01, 0, 0], rtol=1e-9, atol=1e-12 * KN)  # the side contact, lost
    np.testing.assert_allclose(missing[1], 0, atol=1e-12 * KN)
    np.testing.assert_array_equal(a[0, 4:7], [1.51, 0.0, 0.0])  # the floor contact is the one kept


def test_closed_cylinder_and_zplane_count_the_floor_twice():
    """A closed ``region cylinder`` has its bottom cap as a floor: a ``zplane``
    wall at the same height adds a second floor force (so the workaround uses
    an open cylinder).  1e-9 relative: δ = 0.01 as printed."""
    s = lammps_state([(0.0, 0.0, 0.49)], ["region cyl cylinder z 0 0 2 0 5 side in",
                                          f"fix w all wall/gran/region {MODEL} region cyl contacts",
                                          f"fix f all wall/gran {MODEL} zplane 0 NULL contacts"],
                     ["w", "f"], velocities=False)[0]
    assert s["f"][0, 2] == pytest.approx(2 * KN * 0.01 + G[2], rel=1e-9)
    assert s["arrays"]["w"][0, 3] == pytest.approx(KN * 0.01, rel=1e-9) == s["arrays"]["f"][0, 3]


# -- one contact per atom: what it costs in a settled drum, and the workaround ---------------------

def drum_atoms(n=60):
    """n particles on a loose lattice inside a cylinder of radius 3 (no overlaps)."""
    pts, z = [], 0.6
    while len(pts) < n:
        for a in np.arange(-2.2, 2.21, 1.1):
            for b in np.arange(-2.2, 2.21, 1.1):
                if a * a + b * b < 2.4 ** 2 and len(pts) < n:
                    pts.append((round(float(a + 0.05 * (z % 2)), 6), round(float(b), 6), round(float(z), 6)))
        z += 1.1
    return pts


DRUM_STEPS = 300_000  # 30 time units: the 60 particles settle to a kinetic energy ~1e-7 per particle (~4 s)
DRUM = {"one fix (closed cylinder)": (["region cyl cylinder z 0 0 3 0 10 side in",
                                       f"fix wr all wall/gran/region {MODEL} region cyl contacts"], ["wr"]),
        "side + floor fixes": (["region cyl cylinder z 0 0 3 0 10 side in open 1 open 2",
                                f"fix wr all wall/gran/region {MODEL} region cyl contacts",
                                f"fix wf all wall/gran {MODEL} zplane 0 NULL contacts"], ["wr", "wf"])}


@pytest.fixture(scope="module")
def drums():
    out = {}
    for name, (walls, fixes) in DRUM.items():
        # settle, then run 0: pair/local then sees the state the force loop used
        s = lammps_state(drum_atoms(), walls, fixes, velocities=False, steps=(DRUM_STEPS, 0),
                         box="-4 4 -4 4 -1 12", gravity=(0, 0, -1.0))[-1]
        s["wall_force"] = s["f"] - pair_sum(s) - gravity_force(s)  # what the walls did, from f
        s["wall_array"] = sum(s["arrays"][k][:, 1:4] for k in fixes)
        out[name] = s
    return out


def drum_fields(s, grid):
    box = cg.Box(*s["box"], [False] * 3)
    wid, wf, wp = wall_rows(s, list(s["arrays"]))
    snap = cg.Snapshot(box, ids=s["ids"], positions=s["x"], masses=s["m"], radii=s["R"],
                       contacts=cg.Contacts(wid, np.zeros(wid.size, np.int64), wf, point=wp))
    return cg.CoarseGrainer(grid, cg.Gaussian(W), fields=["stress_boundary", "ifd"]).compute(snap)


def test_one_contact_per_atom_costs_the_drum_its_side_forces(drums):
    """A settled drum (60 particles, d = 1, radius 3, closed cylinder = side +
    bottom cap in one fix): particles touching side and floor keep one contact
    in the array, so Σ|wall force| in the array falls short of what f says
    (measured 14 %, README).  One fix per surface (open side + zplane floor)
    keeps every contact: f balances to rounding (1e-12 of the largest force).
    The two set-ups are the same walls: the runs agree to rounding."""
    one, two = drums["one fix (closed cylinder)"], drums["side + floor fixes"]
    kinetic = 0.5 * np.sum(one["m"][:, None] * one["v"] ** 2) / one["m"].size
    assert kinetic < 1e-5  # settled
    # the same physics: cap and plane compute the same overlap by different arithmetic, so the runs may
    # differ by rounding amplified over 3e5 steps (seen: identical); 1e-9 in positions of order 1
    np.testing.assert_allclose(one["x"], two["x"], rtol=0, atol=1e-9)
    for name, s in drums.items():
        # f − pairs − m g: the whole wall force.  At rest f ≈ 0, so rounding is set by the contact
        # forces summed into f: tolerance 1e-12 of the largest contact force
        s["scale"] = scale = max(np.abs(s["pairs"].force).max(), np.abs(s["wall_force"]).max())
        missing = s["wall_force"] - s["wall_array"]
        lost = np.linalg.norm(missing, axis=1).sum() / np.linalg.norm(s["wall_force"], axis=1).sum()
        both = int(np.sum(np.linalg.norm(missing, axis=1) > 1e-12 * scale))
        print(f"{name}: {both} particles lose a contact; the array misses {100 * lost:.3g} % of sum |wall force|, "
              f"{100 * abs(missing[:, 2].sum()) / abs(s['wall_force'][:, 2].sum()):.3g} % of the vertical load")
        s["lost"] = lost
    # measured 8.6 % (README): the bounds say the loss is real and of that size; the workaround loses
    # nothing beyond rounding (1e-12)
    assert 0.05 < one["lost"] < 0.3 and two["lost"] < 1e-12
    np.testing.assert_allclose(two["wall_force"], two["wall_array"], rtol=0, atol=1e-12 * two["scale"])
    # which fields: σʷ and t. Lost side contacts have horizontal levers, so σʷ_zz is untouched and σʷ_xx is not
    grid = cg.Grid.linspace(z=(-1, 8, 181))
    f1, f2 = drum_fields(one, grid), drum_fields(two, grid)
    sb1, sb2 = f1["stress_boundary"], f2["stress_boundary"]
    np.testing.assert_allclose(sb1[:, 2, 2], sb2[:, 2, 2], rtol=0, atol=1e-12 * np.abs(sb2[:, 2, 2]).max())
    rel = lambda a, b: np.abs(a - b).max() / np.abs(b).max()
    print(f"depth profile: sigma_w xx off by {100 * rel(sb1[:, 0, 0], sb2[:, 0, 0]):.3g} %, "
          f"t off by {100 * rel(f1['ifd'], f2['ifd']):.3g} % (of their largest values)")
    # measured 22 % and 1.6 % (README); the bounds say both fields are affected
    assert rel(sb1[:, 0, 0], sb2[:, 0, 0]) > 0.1 and rel(f1["ifd"], f2["ifd"]) > 0.01


# -- dump files through cgpost -----------------------------------------------------------------------

ATOM_COLS = "id type x y z vx vy vz fx fy fz mass radius"


@pytest.fixture(scope="module")
def lammps_dumps(tmp_path_factory):
    """The two-fix system run 0, 10, 20 steps, dumped by LAMMPS itself at full
    precision: atoms, pair contacts, the walls one fix per file, and both fixes
    in one file in a shuffled column order among other columns."""
    d = tmp_path_factory.mktemp("lammps_walls")
    shuffled = "x f_wr[5] f_wr[6] f_wr[7] f_wr[8] f_wr[1] f_wr[2] f_wr[3] f_wr[4] type id f_wf[*] vz"
    dumps = [f"dump a all custom 10 {d}/atoms.dump {ATOM_COLS}",
             f"dump c all local 10 {d}/contacts.dump c_cg_ids[1] c_cg_ids[2] c_cg_f[1] c_cg_f[2] c_cg_f[3] "
             "c_cg_f[4] c_cg_f[5] c_cg_f[6] c_cg_f[7] c_cg_f[8] c_cg_f[9]",
             "dump_modify c colname 1 id1 colname 2 id2 colname 3 fnx colname 4 fny colname 5 fnz colname 6 ftx "
             "colname 7 fty colname 8 ftz colname 9 dx colname 10 dy colname 11 dz",
             f"dump wf all custom 10 {d}/wf.dump id f_wf[*]",
             f"dump wr all custom 10 {d}/wr.dump id f_wr[*]",
             f"dump both all custom 10 {d}/both.dump {shuffled}",
             f"dump stars all custom 10 {d}/stars.dump id f_wr[*] f_wf[*]"]  # the README's form
    dumps += [f"dump_modify {k} format float %.17g" for k in ("a", "c", "wf", "wr", "both", "stars")]
    states = lammps_state(ATOMS, TWO_FIXES, ["wf", "wr"], frozen=(7,), steps=(10, 10), dumps=dumps)
    return d, states


def wall_rows(s, walls):
    """(ids, force, point) of the touching rows, straight from the arrays by the verified column
    meanings (independent of cgpost's readers, which the tests compare with this)."""
    rows = [(s["ids"][a[:, 0] != 0], a[a[:, 0] != 0, 1:4], a[a[:, 0] != 0, 4:7]) for a in (s["arrays"][k] for k in walls)]
    return [np.concatenate([r[j] for r in rows]) for j in range(3)]


def snapshot_of(s, walls=("wf", "wr")):
    lo, hi = s["box"]
    box = cg.Box(lo, hi, [False, False, False])
    p = s["pairs"]
    wid, wf, wp = wall_rows(s, walls)
    contacts = cg.Contacts(np.concatenate([p.id1, wid]), np.concatenate([p.id2, np.zeros(wid.size, np.int64)]),
                           np.concatenate([p.force, wf]), point=np.concatenate([np.full((len(p), 3), np.nan), wp]))
    return cg.Snapshot(box, ids=s["ids"], positions=s["x"], velocities=s["v"], masses=s["m"], radii=s["R"],
                       types=s["types"], forces=s["f"], boundary=s["types"] == 2, contacts=contacts,
                       timestep=s["timestep"])


def test_reader_takes_the_touching_rows_by_name(lammps_dumps):
    """dumps.lammps_wall_contacts on the shuffled two-fix file: exactly the
    flagged rows of each fix, force and point by column name, as float64 equal
    to LAMMPS's memory (%.17g round-trips)."""
    from cgpost.dumps import lammps_wall_contacts
    from cgpost.read import read_frames

    d, states = lammps_dumps
    for frame, s in zip(read_frames(d / "both.dump"), states):
        assert frame.item == "ATOMS"
        c = lammps_wall_contacts(frame, s["ids"])
        assert np.all(c.id2 == cg.WALL) and c.force.dtype == np.float64
        got = sorted(zip(c.id1.tolist(), c.force.tolist(), c.point.tolist()))
        want = sorted(zip(*(x.tolist() for x in wall_rows(s, ("wr", "wf")))))
        assert got == want and len(got) >= 5


GRID = "z=-1:8:181"
#: side-wall contacts have horizontal lines (r_i − c_ik): Eq. (24)'s semi-infinite lines never cross a
#: depth profile's z, so the extended stress is infinite there (cgpost refuses it): every other field
FIELDS = [f for f in cg.FIELDS if "extended" not in f]


def engine(states, walls=("wf", "wr")):
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1, 8, 181)), cg.Gaussian(W), gravity=tuple(G), fields=FIELDS)
    avg = cg.TimeAverage(coarse)
    for s in states:
        avg.add(snapshot_of(s, walls))
    return avg.result()


def cli(d, out, walls):
    args = [d / "atoms.dump", d / "contacts.dump", "-o", out, "--width", W, "--boundary-types", "2",
            "--gravity", ",".join(repr(float(g)) for g in G), "--grid", GRID, "--fields", ",".join(FIELDS), "--quiet"]
    for w in walls:
        args += ["--wall-contacts", w]
    return main([str(a) for a in args])


def assert_fields_equal(out, ref):
    with h5py.File(out) as h5:
        assert "stress_extended" not in h5 and "ifd" in h5
        # %.17g round-trips float64 exactly: the only difference is summation order (1e-12 relative
        # to the field's largest value; 1e-13 of it absolute where the field crosses zero)
        assert_fields_close(h5, ref, rtol=1e-12, atol=1e-13, names=FIELDS)


@pytest.mark.parametrize("files", [["both.dump"], ["stars.dump"], ["wf.dump", "wr.dump"]],
                         ids=["one-file-shuffled", "one-file", "repeated"])
def test_lammps_wall_dump_through_cgpost_equals_the_engine(lammps_dumps, tmp_path, files):
    """A LAMMPS-written wall dump (``id f_ID[*]``; or two groups among other
    columns, shuffled; or one file per fix, ``--wall-contacts`` repeated) gives
    the fields of the engine on snapshots built from LAMMPS's memory."""
    d, states = lammps_dumps
    header = (d / "wf.dump").read_text().splitlines()[8]
    assert header == "ITEM: ATOMS id " + " ".join(f"f_wf[{j}]" for j in range(1, 9))  # f_wf[*] expands so
    assert [s["timestep"] for s in states] == [0, 10, 20]
    ref = engine(states)
    # the walls matter here: t and σʷ are not zero, and differ without one fix
    assert np.abs(ref["ifd"]).max() > 1 and np.abs(ref["stress_boundary"]).max() > 1
    out = tmp_path / "out.h5"
    assert cli(d, out, [d / f for f in files]) == 0
    assert_fields_equal(out, ref)
    with h5py.File(out) as h5:
        assert list(h5.attrs["timesteps"]) == [0, 10, 20]
        assert [os.path.basename(p) for p in h5.attrs["input_wall_contacts"]] == files
        without_wr = engine(states, walls=("wf",))
        assert np.abs(h5["ifd"][()] - without_wr["ifd"]).max() > 0.1 * np.abs(ref["ifd"]).max()


def test_boundary_wall_contacts_are_ignored(lammps_dumps):
    """Frozen atom 7 touches the floor: a boundary–wall contact, classified like
    boundary–boundary (ignored, counted), never as a flow–boundary one."""
    _, states = lammps_dumps
    snap = snapshot_of(states[0])
    cc = cg.classify_contacts(snap)
    row7 = int(np.flatnonzero(snap.ids == 7)[0])
    assert states[0]["arrays"]["wf"][row7, 0] == 1
    assert np.all(states[0]["f"][row7] == 0)  # fix freeze zeroes f; the wall row keeps the force
    assert states[0]["arrays"]["wf"][row7, 3] > 0
    assert row7 not in cc.fb_i and row7 not in cc.fb_k
    walls_on_flow = sum(int(((a[:, 0] != 0) & (snap.types == 1)).sum()) for a in states[0]["arrays"].values())
    assert np.sum(cc.fb_k < 0) == walls_on_flow
    assert cc.n_boundary_boundary == 1  # the frozen atom's floor contact, counted as ignored


def liggghts_wall_dump(path, states, walls=("wf", "wr")):
    """The same wall contacts as a LIGGGHTS compute wall/gran/local dump (pos id force)."""
    names = liggghts_columns("pos id force", wall=True)
    with open(path, "w") as f:
        for s in states:
            wid, wf, wp = wall_rows(s, walls)
            lo, hi = s["box"]
            f.write(f"ITEM: TIMESTEP\n{s['timestep']}\nITEM: NUMBER OF ENTRIES\n{wid.size}\nITEM: BOX BOUNDS ff ff ff\n")
            f.write("".join(f"{float(a)!r} {float(b)!r}\n" for a, b in zip(lo, hi)))
            f.write("ITEM: ENTRIES " + " ".join(names) + "\n")
            for r in range(wid.size):
                x = s["x"][s["ids"] == wid[r]][0]
                vals = [*wp[r], *x, 1, r, wid[r], *wf[r]]
                f.write(" ".join(repr(float(v)) if k < 6 or k > 8 else str(int(v)) for k, v in enumerate(vals)) + "\n")


def test_liggghts_wall_layout_still_works_and_mixes(lammps_dumps, tmp_path):
    """A LIGGGHTS wall/gran/local dump (ITEM: ENTRIES, --wall-keywords layout)
    gives the same fields; so does one LIGGGHTS file plus one LAMMPS file."""
    d, states = lammps_dumps
    liggghts_wall_dump(tmp_path / "lig.dump", states)
    liggghts_wall_dump(tmp_path / "lig_wf.dump", states, walls=("wf",))
    ref = engine(states)
    out = tmp_path / "lig.h5"
    assert cli(d, out, [tmp_path / "lig.dump"]) == 0
    assert_fields_equal(out, ref)
    out2 = tmp_path / "mixed.h5"
    assert cli(d, out2, [tmp_path / "lig_wf.dump", d / "wr.dump"]) == 0
    assert_fields_equal(out2, ref)


# -- bad wall files: one line, exit 2, no output ----------------------------------------------------

def _bad(tmp_path, d, wall, *expect):
    """The command on a bad wall file: test_cli's check (one line, exit 2, no output)."""
    from test_cli import _bad as bad_command

    args = [d / "atoms.dump", d / "contacts.dump", "--width", W, "--grid", GRID, "--fields", ",".join(FIELDS),
            "--wall-contacts", wall]
    return bad_command(tmp_path, args, *expect)


def _edit(src, dst, header=None, rows=None, timestep=None):
    """Copy a dump custom file, changing its ATOMS header / data rows / timesteps."""
    out, lines = [], src.read_text().splitlines()
    k = 0
    while k < len(lines):
        n = int(lines[k + 3])
        head, body = lines[k:k + 9], lines[k + 9:k + 9 + n]
        if timestep is not None:
            head[1] = str(timestep(int(head[1])))
        if header is not None:
            cols = head[8].split()[2:]
            keep = header(cols)
            head[8] = "ITEM: ATOMS " + " ".join(cols[j] for j in keep)
            body = [" ".join(r.split()[j] for j in keep) for r in body]
        if rows is not None:
            body = [rows(r) for r in body]
        out += head + body
        k += 9 + n
    dst.write_text("\n".join(out) + "\n")
    return dst


def test_error_incomplete_group(lammps_dumps, tmp_path):
    d, _ = lammps_dumps
    bad = _edit(d / "wf.dump", tmp_path / "w5.dump", header=lambda cols: range(6))  # id f_wf[1..5]
    _bad(tmp_path, d, bad, "w5.dump:9: timestep 0:", "f_wf[*] lacks f_wf[6] f_wf[7] f_wf[8]")


def test_error_no_group(lammps_dumps, tmp_path):
    d, _ = lammps_dumps
    bad = _edit(d / "both.dump", tmp_path / "none.dump", header=lambda cols: [cols.index(c) for c in ("id", "x", "vz")])
    _bad(tmp_path, d, bad, "none.dump:9: timestep 0:", "no wall-fix columns f_ID[1] ... f_ID[8]")


def test_error_timestep_mismatch(lammps_dumps, tmp_path):
    d, _ = lammps_dumps
    bad = _edit(d / "wr.dump", tmp_path / "shift.dump", timestep=lambda t: t + 1 if t == 10 else t)
    _bad(tmp_path, d, bad, "timestep 10 of", "is missing here")


def test_error_unknown_id(lammps_dumps, tmp_path):
    d, _ = lammps_dumps
    bad = _edit(d / "wf.dump", tmp_path / "id.dump", rows=lambda r: "999 " + r.split(" ", 1)[1] if r.startswith("6 ") else r)
    line = _bad(tmp_path, d, bad, "id.dump:", "timestep 0: atom id 999 is not in the atoms frame")
    # the line named is the row of id 999
    n = int(line.split("id.dump:")[1].split(":")[0])
    assert bad.read_text().splitlines()[n - 1].startswith("999 ")
