"""Frames summed in stacks (pipeline._fill, TimeAverage.add_stack): the same time average as one by
one, to rounding, whatever the stacks hold; an error inside a stack names its own frame."""
import numpy as np
import pytest
from compare import assert_fields_close
from dumpfiles import write_atoms, write_contacts
from test_cli import GRAVITY, W, reference, snapshots

import cgpost as cg
from cgpost import average, pipeline
from cgpost.cli import main

GRID = cg.Grid.linspace(z=(0, 8, 61))


def frames(n, seed):
    """``n`` frames of 25 flow + 10 boundary particles (ids kept, one lost after the first), a few
    of them (chosen by ``seed``) in a box 1e-9 longer in x, which may not be stacked with the rest."""
    snaps = snapshots(n, seed=seed)
    rng = np.random.default_rng(seed)
    for k in rng.choice(n, size=n // 4, replace=False):
        s = snaps[k]
        snaps[k] = cg.Snapshot(cg.Box(s.box.lo, s.box.hi + [1e-9, 0, 0], s.box.periodic), ids=s.ids,
                               positions=s.positions, masses=s.masses, velocities=s.velocities, radii=s.radii,
                               types=s.types, forces=s.forces, boundary=s.boundary, contacts=s.contacts,
                               timestep=s.timestep)
    return snaps


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("stack_items", [1, 60, 150, 10**6])
def test_stacked_average_equals_one_by_one(tmp_path, monkeypatch, seed, stack_items):
    """Stacks of one (every snapshot alone), of a snapshot or two, of several, of all: the command's
    average equals the library's one by one to 1e-12 (the order of additions only), and counts every
    frame once."""
    snaps = frames(9, 40 + 10 * seed)
    write_atoms(tmp_path / "a.dump", snaps)
    write_contacts(tmp_path / "c.dump", snaps)
    monkeypatch.setattr(pipeline, "STACK_ITEMS", stack_items)
    calls = []
    original = average.TimeAverage.add_stack
    monkeypatch.setattr(average.TimeAverage, "add_stack",
                        lambda self, s: calls.append(len(s)) or original(self, s))
    out = tmp_path / "o.h5"
    assert main([str(tmp_path / "a.dump"), str(tmp_path / "c.dump"), "-o", str(out), "--width", str(W),
                 "--boundary-types", "2", "--gravity", ",".join(map(str, GRAVITY)), "--grid", "z=0:8:61",
                 "--quiet"]) == 0
    if stack_items >= 10**6:
        assert calls and max(calls) > 1  # some frames were summed as stacks
    import h5py

    ref = reference(snaps, GRID)
    with h5py.File(out) as h5:
        assert list(h5.attrs["timesteps"]) == [s.timestep for s in snaps] and h5.attrs["n_snapshots"] == len(snaps)
        assert_fields_close(h5, ref, rtol=1e-12, atol=1e-13, names=cg.FIELDS)


@pytest.mark.parametrize("bad", range(6))
def test_an_error_inside_a_stack_names_its_frame(tmp_path, capsys, bad):
    """A contact naming a particle id that its frame lacks, in any frame of one stack: the error names
    that frame's timestep, as without stacks, and no output is written."""
    snaps = snapshots(6, seed=70)
    c = snaps[bad].contacts
    snaps[bad].contacts = cg.Contacts(np.r_[c.id1, [99999]], np.r_[c.id2, c.id1[:1]], np.r_[c.force, c.force[:1]])
    write_atoms(tmp_path / "a.dump", snaps)
    write_contacts(tmp_path / "c.dump", snaps)
    out = tmp_path / "o.h5"
    code = main([str(tmp_path / "a.dump"), str(tmp_path / "c.dump"), "-o", str(out), "--width", str(W),
                 "--boundary-types", "2", "--grid", "z=0:8:61", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("cgpost: error: "), err
    assert f"timestep {snaps[bad].timestep}" in err[0] and "99999" in err[0], err
    assert not out.exists()


def test_add_stack_declines_what_it_cannot_stack():
    """add_stack adds nothing and says so for snapshots it may not stack (another box, ids that would
    overflow int64 once shifted) or an average that needs each snapshot (recorders) or whose
    coarse-grainer is not the plain one (a mixture's labels particles by id); the caller adds those
    alone."""
    from cgpost.series import Recording

    snaps = snapshots(3, seed=90)
    coarse = cg.CoarseGrainer(GRID, cg.Gaussian(W))
    avg = cg.TimeAverage(coarse)
    assert avg.add_stack(snaps) and avg.count == 3 and avg.timesteps == [s.timestep for s in snaps]
    moved = frames(4, 5)
    moved[1] = cg.Snapshot(cg.Box(moved[1].box.lo, moved[1].box.hi * 1.5, moved[1].box.periodic), ids=moved[1].ids,
                           positions=moved[1].positions, masses=moved[1].masses, boundary=moved[1].boundary)
    huge = [cg.Snapshot(s.box, ids=s.ids + 2**61, positions=s.positions, masses=s.masses, boundary=s.boundary)
            for s in snaps]

    class Special(cg.CoarseGrainer):
        pass

    class Counting(cg.TimeAverage):  # a subclass that does more with each snapshot
        def add(self, snap):
            super().add(snap)

    for avg, batch in ((cg.TimeAverage(coarse), moved), (cg.TimeAverage(coarse), huge),
                       (Recording(coarse, [object()]), snaps), (Recording(coarse, []), snaps), (Counting(coarse), snaps),
                       (cg.TimeAverage(Special(GRID, cg.Gaussian(W))), snaps)):
        assert not avg.add_stack(batch) and avg.count == 0 and avg._sum is None
