"""In situ, what cgpost takes out of LAMMPS equals what lammps.py's own calls give.

``LammpsRun`` reads LAMMPS's arrays through C-library calls of its own
(``_Library``: plain addresses, its own fix-external callback) and joins each
sample's contacts as it copies them; lammps.py's numpy wrappers
(``lmp.numpy.extract_atom``, ``extract_compute``, ``extract_fix``,
``extract_variable``) are the independent path.  The deck re-sorts its atoms
every step (``atom_modify sort 1``) and reneighbours as they fall, so the
rows of every per-atom array change order between samples: any pointer, row
order or id lookup kept from one sample to the next would show here.  Every
comparison is exact (copies of the same memory).
"""
import itertools
from pathlib import Path

import numpy as np
import pytest

from cgpost.box import Box
from cgpost.dumps import concat_contacts, wall_array_contacts
from cgpost.lammps_run import _IDS, _PAIRS, LammpsRun
from cgpost.snapshot import Contacts, Snapshot

DECKS = Path(__file__).resolve().parent / "decks"


def _reference_contacts(lmp, walls):
    """The sample's contacts as lammps.py's wrappers give them, joined as
    cgpost joined them before it read LAMMPS itself (pairs, then each wall)."""
    from lammps import LMP_STYLE_ATOM, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY

    nl = lmp.extract_global("nlocal")
    ids = np.asarray(lmp.numpy.extract_atom("id")[:nl], np.int64)
    pid = lmp.numpy.extract_compute(_IDS, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
    pf = lmp.numpy.extract_compute(_PAIRS, LMP_STYLE_LOCAL, LMP_TYPE_ARRAY)
    parts = [Contacts.empty() if pid is None else
             Contacts(pid[:, 0].astype(np.int64), pid[:, 1].astype(np.int64), pf[:, 0:3] + pf[:, 3:6])]
    for fid in walls:
        arr = lmp.numpy.extract_fix(fid, LMP_STYLE_ATOM, LMP_TYPE_ARRAY)
        parts.append(wall_array_contacts(ids, np.asarray(arr)[:nl]))
    return concat_contacts(parts)


def _reference_atoms(lmp, group):
    nl = lmp.extract_global("nlocal")
    from lammps import LMP_VAR_ATOM

    lmp.command(f"variable test_in atom gmask({group})")
    out = {name: np.array(lmp.numpy.extract_atom(name)[:nl]) for name in ("id", "type", "x", "v", "f", "rmass",
                                                                           "radius")}
    out["boundary"] = np.asarray(lmp.numpy.extract_variable("test_in", "all", LMP_VAR_ATOM)[:nl]) != 0
    return out


@pytest.mark.parametrize("applied", [True, False])
def test_extraction_equals_lammps_py_while_atoms_are_resorted(tmp_path, applied):
    run = LammpsRun(DECKS / "floor3d.in", {"dump": "no", "n": 60, "n_fall": 20000, "ke_stop": 1e30,
                                            "out": str(tmp_path / "x")}, workdir=DECKS).run_deck()
    if run.lmp.has_id("fix", "drag"):
        run.command("unfix drag")  # the settling drag (the deck's ke_stop ends the settling at once)
    run.command("atom_modify sort 1 0.5")  # re-sort the atoms in space at every reneighbouring
    run.command("velocity all create 30.0 4711 loop geom")  # fast enough to reneighbour every ~50 steps
    run.command("group low id <= 20")

    def rule(r, ids, types):
        return r.group_mask("low", n=ids.size)

    run.attach(25, applied=applied)
    walls = [f.id for f in run.walls]
    assert walls == ["wall_floor"]
    inside = {}
    read = run._read_contacts

    def spy(ids):  # inside the step (applied) or after it: the same moment as cgpost's own reading
        got = read(ids)
        inside[run.timestep] = (_reference_contacts(run.lmp, walls), ids.copy())
        return got

    run._read_contacts = spy
    orders, n_wall, n_pair = [], 0, 0
    for snap in run.samples(1000, 25, boundary=rule):
        ref = _reference_atoms(run.lmp, "low")
        assert snap.timestep == run.lmp.extract_global("ntimestep")
        lo, hi, *_, periodic, _ = run.lmp.extract_box()
        assert list(snap.box.lo) == lo and list(snap.box.hi) == hi and list(snap.box.periodic) == [bool(p) for p in periodic]
        np.testing.assert_array_equal(snap.ids, ref["id"])
        np.testing.assert_array_equal(snap.types, ref["type"])
        for mine, theirs in (("positions", "x"), ("velocities", "v"), ("forces", "f"), ("masses", "rmass"),
                             ("radii", "radius"), ("boundary", "boundary")):
            np.testing.assert_array_equal(getattr(snap, mine), ref[theirs], err_msg=mine)
            assert getattr(snap, mine).dtype == (bool if mine == "boundary" else np.float64)
        assert snap.ids.dtype == snap.types.dtype == np.int64
        want, ids_then = inside[snap.timestep]
        if applied:  # the callback's ids (LAMMPS's pointer) are the atoms' ids of that step
            np.testing.assert_array_equal(ids_then, snap.ids)
        c = snap.contacts
        for name in ("id1", "id2", "force", "point"):
            np.testing.assert_array_equal(getattr(c, name), getattr(want, name), err_msg=name)
        n_wall += int(np.sum(c.id2 == 0))
        n_pair += int(np.sum(c.id2 != 0))
        orders.append(snap.ids.copy())
    run.close()
    assert len(orders) == 41
    moved = sum(not np.array_equal(a, b) for a, b in itertools.pairwise(orders))
    assert moved >= 5, moved  # the atoms did change rows between samples (9 of 40 intervals here)
    assert n_wall > 0 and n_pair > 0


def test_trusted_snapshot_refuses_non_finite_values():
    n = 4
    good = {"ids": np.arange(1, n + 1), "positions": np.zeros((n, 3)), "masses": np.ones(n),
            "velocities": np.zeros((n, 3)), "radii": np.ones(n), "forces": np.zeros((n, 3))}
    box = Box([0, 0, 0], [1, 1, 1], [True] * 3)
    Snapshot.trusted(box, **good)
    for name in ("positions", "masses", "velocities", "radii", "forces"):
        bad = {k: v.copy() for k, v in good.items()}
        bad[name].reshape(-1)[1] = np.nan
        with pytest.raises(ValueError, match=f"{name} has a non-finite value"):
            Snapshot.trusted(box, **bad)


# A deck of five spheres whose pair style and wall need no atom IDs (no contact history): with
# ``atom_modify id no`` every atom's id is 0, so the contacts LAMMPS lists (patom1, patom2) cannot be
# matched to their particles.  Each line is one way the deck may keep or drop its IDs.
_NO_HISTORY = """units lj
atom_style sphere
{modify}
boundary p p fm
region b block 0 4 0 4 0 6
create_box 2 b
create_atoms 2 single 1 1 0.5
create_atoms 2 single 3 3 0.5
create_atoms 1 single 1 1 1.499
create_atoms 1 single 3 3 1.499
create_atoms 1 single 2 2 3
set type * diameter 1.0
set type * density 1.909859317102744
group base type 2
pair_style gran/hooke 2e5 57142.857 50 50 0.5 1
pair_coeff * *
comm_modify vel yes
timestep 1e-4
neighbor 0.3 bin
fix still base freeze
fix move all nve/sphere
fix down all gravity 1.0 vector 0 0 -1
fix floor all wall/gran hooke 2e5 57142.857 50 50 0.5 1 zplane 0 NULL contacts
run 0
"""


@pytest.mark.parametrize("modify", ["", "atom_modify map array sort 1 0.5", "atom_modify id yes map hash",
                                    "atom_modify id no", "atom_modify id no sort 1 0.5"])
def test_a_deck_without_atom_ids_is_refused(tmp_path, monkeypatch, capsys, modify):
    """The snapshot takes LAMMPS's ids unchecked (LAMMPS keeps them unique and
    positive when it has them); a deck that has none (every id 0) must end
    with the one-line error, exit 2 and no output, not with fields in which
    every contact matched the wrong particle (σʷ was 0 here), and
    a deck with ids, with any map or sort, runs."""
    from cgpost.lammps_cli import main as lammps_main

    (tmp_path / "deck.in").write_text(_NO_HISTORY.format(modify=modify))
    monkeypatch.chdir(tmp_path)
    code = lammps_main(["run", "deck.in", "--run", "100", "--every", "50", "--width", "0.3", "-o", "out.h5",
                        "--quiet"])
    err = capsys.readouterr().err
    if "id no" in modify:
        assert code == 2 and err.startswith("cgpost-lammps: error: ") and err.count("\n") == 1, err
        assert "atom IDs" in err and not (tmp_path / "out.h5").exists()
    else:
        assert code == 0 and err == "", err
        import h5py

        with h5py.File(tmp_path / "out.h5") as h5:
            assert np.abs(h5["stress_boundary"][...]).max() > 0  # two spheres press on the frozen base at step 0
