"""In situ at the cost of a few samples: what cgpost-lammps keeps between
samples and what it sums together.

* Stacks (``snapshot.stack_snapshots``, ``lammps_cli._Average``): samples are
  coarse-grained several at a time; every linear sum of a stack is the sum of
  its samples' (the terms are per particle and per contact), so the time
  average is the one of the samples summed one by one, to rounding — checked
  on generated samples, with the places where a stack must break (another
  box, non-positive ids, other contact columns) and where a sample fails.
* What LammpsRun keeps (a group's mask bit, the Box, the atom arrays' data
  types): right after atoms are re-sorted every step, lost, added, after a
  dynamic group changes and after groups are deleted and redefined — checked
  against LAMMPS's own gmask() and extract_box at every sample.
"""

import numpy as np
import pytest

import cgpost as cg
from cgpost import average, lammps_cli
from cgpost.lammps_run import LammpsRun, force_balance
from cgpost.snapshot import WALL, stack_snapshots, stackable
from cgpost.weights import SingularStressError
from systems import random_system

MODEL = "pair_style granular\npair_coeff * * hooke 2e5 50 tangential linear_history 57142.857 1.0 0.5 damping " \
        "mass_velocity\ncomm_modify vel yes\ntimestep 1e-4\n"


def with_walls(snap, rng, side=False):
    """``snap`` plus a wall contact under (or, ``side``, beside) some flow
    particles: id2 = 0, the contact point given, the particle pairs' points
    rows of NaN (the sphere point) — the contacts of an in-situ sample."""
    flow = np.flatnonzero(~snap.boundary)
    pick = rng.choice(flow, size=max(1, flow.size // 4), replace=False)
    up = 1 if snap.box.dimension == 2 else 2  # the resolved direction of the depth profile
    point = snap.positions[pick].copy()
    if side:
        point[:, 0] -= 0.4  # beside: the lever has no component along the profile (σʷ′ infinite, §2.5)
    else:
        point[:, up] -= 0.4
    c = snap.contacts
    nan = np.full((len(c), 3), np.nan) if c.point is None else c.point
    force = rng.normal(size=(pick.size, 3))
    if snap.box.dimension == 2:
        force[:, 2] = 0
    snap.contacts = cg.Contacts(np.r_[c.id1, snap.ids[pick]], np.r_[c.id2, np.full(pick.size, WALL)],
                                np.r_[c.force, force], point=np.r_[nan, point])
    return snap


def samples(seed, k, dimension=3, timestep0=1000):
    """``k`` generated samples of one box: different particles, contacts and
    counts each, walls in some."""
    rng = np.random.default_rng(seed)
    out = []
    for j in range(k):
        snap, g = random_system(seed=1000 * seed + j, n_flow=int(rng.integers(3, 50)), n_base=int(rng.integers(0, 20)),
                                dimension=dimension, lengths=(6.0, 5.0, 8.0) if dimension == 3 else (6.0, 8.0, 1.0),
                                periodic=(True, True, False) if dimension == 3 else (True, False, False))
        if rng.random() < 0.6:
            snap = with_walls(snap, rng)
        else:  # a sample without walls has the wall columns too (as in situ: rows of NaN)
            c = snap.contacts
            snap.contacts = cg.Contacts(c.id1, c.id2, c.force, point=np.full((len(c), 3), np.nan))
        snap.timestep = timestep0 + 25 * j
        out.append(snap)
    return out, g


def coarse_for(dimension, g, profile=True, compiled=None, fields=None):
    axis = "z" if dimension == 3 else "y"
    if profile:
        grid = cg.Grid.linspace(**{axis: (-1.0, 9.0, 81)})
    else:
        grid = cg.Grid.linspace(x=(0.0, 6.0, 13), **{axis: (-1.0, 9.0, 21)})
    return cg.CoarseGrainer(grid, cg.Gaussian(0.5), gravity=g, compiled=compiled, fields=fields)


def scale_of(a):
    return np.abs(a).max() or 1.0


def assert_same_fields(a, b):
    """Every field of ``a`` equals ``b``'s to 1e-12 of its largest value; the
    friction coefficient τ/p where p is not rounding noise (above the flow,
    where the stress is a sum of cancelling terms, τ/p is the ratio of two
    noises, whatever the order of the additions; it is 0 where that p < 0)."""
    assert set(a) == set(b)
    for name in b:
        x, y = a[name], b[name]
        if name == "friction_coefficient":
            p = b["pressure"]
            live = p > 1e-9 * np.abs(p).max()
            x, y = x[live], y[live]
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-12 * scale_of(y), err_msg=name)


@pytest.mark.parametrize("seed", range(8))
def test_a_stack_sums_to_the_sum_of_its_samples(seed):
    """The linear sums of a stack equal the sums of its samples added, to
    1e-12 of each sum's largest value (the additions come in another order: a
    few ulps a point), in 2D and 3D, on a depth profile (compiled loops and
    reference path) and on a 2D grid (the general path), walls in some
    samples.  The stack's ids are unique, every contact keeps its partners."""
    rng = np.random.default_rng(seed)
    dimension = 2 if seed % 3 == 0 else 3
    snaps, g = samples(seed, int(rng.integers(2, 7)), dimension)
    stack = stack_snapshots(snaps)
    assert stack.n_particles == sum(s.n_particles for s in snaps)
    assert len(stack.contacts) == sum(len(s.contacts) for s in snaps)
    assert np.unique(stack.ids).size == stack.ids.size
    # every contact of the stack names the same particles (positions) as in its own sample
    index = cg.classify.IdIndex(stack.ids)
    rows = index.rows(stack.contacts.id1)
    np.testing.assert_array_equal(stack.positions[rows],
                                  np.concatenate([s.positions[cg.classify.IdIndex(s.ids).rows(s.contacts.id1)]
                                                  for s in snaps]))
    for profile, compiled in ((True, True), (True, False), (False, None)):
        coarse = coarse_for(dimension, g, profile, compiled)
        got = coarse.linear_sums(stack)
        parts = [coarse.linear_sums(s) for s in snaps]
        for name, value in got.items():
            want = sum(p[name] for p in parts)
            assert np.abs(want).max() > 0 or name == "stress_boundary_extended", name
            np.testing.assert_allclose(value, want, rtol=0, atol=1e-12 * scale_of(want), err_msg=name)


def negative_ids(s):
    c = s.contacts
    return cg.Snapshot(s.box, ids=-s.ids, positions=s.positions, masses=s.masses, velocities=s.velocities,
                       radii=s.radii, types=s.types, forces=s.forces, boundary=s.boundary, timestep=s.timestep,
                       contacts=cg.Contacts(-c.id1, np.where(c.id2 == WALL, WALL, -c.id2), c.force, point=c.point))


def test_what_may_not_be_stacked():
    snaps, _ = samples(3, 3)
    a, b, c = snaps
    assert stackable(a, b) and stackable(b, c)
    other = cg.Box([0, 0, 0], [6.0, 5.0, 8.5], (True, True, False))
    assert not stackable(a, cg.Snapshot(other, ids=b.ids, positions=b.positions, masses=b.masses))
    negative = negative_ids(b)
    assert not stackable(a, negative) and not stackable(negative, a)
    no_points = cg.Snapshot(b.box, ids=b.ids, positions=b.positions, masses=b.masses, radii=b.radii, types=b.types,
                            forces=b.forces, contacts=cg.Contacts(b.contacts.id1, b.contacts.id2, b.contacts.force))
    assert not stackable(a, no_points)
    no_forces = cg.Snapshot(b.box, ids=b.ids, positions=b.positions, masses=b.masses, radii=b.radii, types=b.types,
                            contacts=b.contacts)
    assert not stackable(a, no_forces)


def averages(snaps, coarse_of, monkeypatch, explicit=False):
    """The in-situ time average of ``snaps`` stacked (the default) and one by
    one (no stack), each with its own CoarseGrainer; (stacked, single, the
    number of linear_sums calls of the stacked one)."""
    calls = []
    out = []
    stacked = lammps_cli.STACK_ITEMS
    for items in (stacked, 0):
        monkeypatch.setattr(lammps_cli, "STACK_ITEMS", items)
        coarse = coarse_of()
        real = coarse.linear_sums
        coarse.linear_sums = lambda s, real=real: (calls.append(items), real(s))[1]
        avg = lammps_cli._Average(coarse, explicit=explicit)
        for s in snaps:
            avg.add(s)
        out.append(avg)
    return out[0], out[1], calls.count(stacked)


@pytest.mark.parametrize("seed", range(4))
def test_the_in_situ_average_is_the_same_stacked(seed, monkeypatch):
    """A run of generated samples whose box changes twice and with a sample of
    non-positive ids among them: the stacked average equals the one-by-one
    average to 1e-12 of each field's and each linear sum's largest value
    (:func:`assert_same_fields`), with the same samples in
    the same order — and it did stack (fewer coarse-grainings than samples)
    without mixing boxes (a mixed stack would take one box's area for both)."""
    rng = np.random.default_rng(seed)
    snaps, g = samples(seed, 5)
    wide, _ = samples(seed + 50, 4)
    for j, s in enumerate(wide):  # the same particles in a box 1.3 times wider in x
        box = cg.Box([0, 0, 0], [7.8, 5.0, 8.0], (True, True, False))
        s.box = box
        s.timestep = 2000 + 25 * j
    tail, _ = samples(seed + 90, 3, timestep0=3000)
    odd = negative_ids(samples(seed + 70, 1, timestep0=2500)[0][0])  # summed alone
    run = snaps + wide[:2] + [odd] + wide[2:] + tail
    order = rng.permutation(len(run)) if seed % 2 else np.arange(len(run))
    run = [run[k] for k in order]
    stacked, single, calls = averages(run, lambda: coarse_for(3, g), monkeypatch)
    assert calls < len(run)
    a, b = stacked.result(), single.result()
    assert a.meta["timesteps"] == b.meta["timesteps"] == [s.timestep for s in run]
    assert a.meta["n_snapshots"] == len(run)
    assert_same_fields(a, b)
    sa, sb = stacked.mean_sums(), single.mean_sums()
    for name in sb:  # the linear sums themselves
        np.testing.assert_allclose(sa[name], sb[name], rtol=0, atol=1e-12 * scale_of(sb[name]), err_msg=name)


def test_a_stack_whose_extended_stress_is_infinite_warns_as_its_sample(monkeypatch, capsys):
    """A side-wall contact (its lever has no component along the profile:
    σʷ′ infinite, §2.5) in the 4th of 7 samples: stacked, the run leaves the
    extended stress out with the one warning, naming that sample's step and
    particle, as one by one, and every other field is the same to 1e-12;
    with the extended stress asked for, the same one error."""
    snaps, g = samples(11, 7)
    rng = np.random.default_rng(5)
    snaps[3] = with_walls(snaps[3], rng, side=True)
    stacked, single, _ = averages(snaps, lambda: coarse_for(3, g), monkeypatch)
    a, b = stacked.result(), single.result()
    said = [line for line in capsys.readouterr().err.splitlines() if line]
    assert len(said) == 2 and said[0] == said[1], said
    assert said[0].startswith(f"cgpost-lammps: warning: step {snaps[3].timestep}: ") and "left out" in said[0]
    assert "stress_extended" not in a
    assert_same_fields(a, b)
    errors = errors_stacked_and_alone(snaps, g, True, SingularStressError, monkeypatch)
    assert errors[0] == errors[1] and "flow particle " in errors[0]
    assert errors[0].startswith(f"step {snaps[3].timestep}: "), errors[0]  # the sample, as the warning names it


def errors_stacked_and_alone(snaps, g, explicit, kind, monkeypatch):
    """The error (of type ``kind``) of an in-situ average over ``snaps``: summed in stacks, then
    one by one (STACK_ITEMS = 0)."""
    errors = []
    for items in (lammps_cli.STACK_ITEMS, 0):
        monkeypatch.setattr(lammps_cli, "STACK_ITEMS", items)
        avg = lammps_cli._Average(coarse_for(3, g), explicit=explicit)
        with pytest.raises(kind) as err:
            for s in snaps:
                avg.add(s)
            avg.result()
        errors.append(str(err.value))
    return errors


def test_a_bad_sample_in_a_stack_is_named_as_alone(monkeypatch):
    """A contact naming an atom the sample does not have: the error is the one
    of that sample alone (its id, not a stacked one)."""
    snaps, g = samples(21, 5)
    bad = snaps[2]
    bad.contacts.id1 = bad.contacts.id1.copy()
    bad.contacts.id1[0] = 999_999
    errors = errors_stacked_and_alone(snaps, g, False, ValueError, monkeypatch)
    assert errors[0] == errors[1] and "999999" in errors[0]


# --- what LammpsRun keeps between samples -----------------------------------------------------------

KEEPING = """units lj
atom_style sphere
boundary p p fs
region b block 0 {L} 0 {L} 0 10
create_box 2 b
region top block 0 {L} 0 {L} 1 9
region drop block 0 {L} 0 {L} 1 2
create_atoms 1 random {n} {seed} top overlap 1.0 maxtry 200
set type 1 diameter 1.0
set type 1 density 1.909859317102744
set group all type/fraction 2 0.4 {seed}
set type 2 diameter 0.8
group odd id 1:{n}:2
group twos type 2
region low block INF INF INF INF INF 4
group below dynamic all region low every 1
""" + MODEL + """neighbor 0.3 bin
neigh_modify delay 0 every 1 check yes
atom_modify sort 1 0.6
velocity all create 2.0 {seed} loop geom
fix move all nve/sphere
fix down all gravity 30.0 vector 0 0 -1
thermo_modify lost ignore
run 0
"""


def gmask(run, name):
    """LAMMPS's own gmask(name) of the owned atoms (what the cached bit must equal)."""
    from lammps import LMP_VAR_ATOM

    run.lmp.command(f"variable reference atom gmask({name})")
    return np.asarray(run.lmp.numpy.extract_variable("reference", "all", LMP_VAR_ATOM)[:run.nlocal]) != 0


def check_kept(run, names, seen):
    snap = run.snapshot(with_contacts=False)
    for name in names:
        np.testing.assert_array_equal(run.group_mask(name), gmask(run, name), err_msg=name)
    lo, hi, _, _, _, periodic, _ = run.lmp.extract_box()
    box = run.box()
    assert snap.box is box and list(box.lo) == list(lo) and list(box.hi) == list(hi)
    assert list(box.periodic) == [bool(p) for p in periodic]
    np.testing.assert_array_equal(snap.ids, np.asarray(run.lmp.numpy.extract_atom("id")[:run.nlocal]))
    np.testing.assert_array_equal(snap.radii, np.asarray(run.lmp.numpy.extract_atom("radius")[:run.nlocal]))
    seen.append((snap.ids.copy(), gmask(run, "below").sum(), box.hi[2]))


@pytest.mark.parametrize("seed", [3, 8, 13])
def test_group_masks_box_and_arrays_follow_sorting_losses_and_new_groups(tmp_path, seed):
    """Atoms falling through a non-periodic floor (lost), re-sorted every step
    (atom_modify sort 1), the box's top following the highest atom
    (shrink-wrapped), a dynamic group (below z = 4) filling up, then
    groups deleted, redefined and added between two sampling passes (a freed
    slot taken by another group): at every sample the group masks equal
    LAMMPS's gmask(), the Box its extract_box, the ids and radii its arrays.
    The test sees each of those things happen (else it could not fail)."""
    n = 60
    L = 6 if seed % 2 else 5
    deck = tmp_path / "keep.in"
    deck.write_text(KEEPING.format(L=L, n=n, seed=seed))
    run = LammpsRun(deck, workdir=tmp_path).run_deck()
    try:
        run.attach(400, applied=False)
        seen = []
        for _ in run.samples(4000, 400):
            check_kept(run, ["all", "odd", "twos", "below"], seen)
        run.command("group odd delete")
        run.command("group early id 1:20")  # takes odd's slot (its bit)
        run.command("group twos delete")
        run.command("group twos type 1")  # the same name, other atoms
        run.command("fix more all deposit 5 1 50 " + str(seed) + " region drop near 1.0")
        for _ in run.samples(2000, 400):
            check_kept(run, ["all", "early", "twos", "below"], seen)
    finally:
        run.close()
    counts = [ids.size for ids, _, _ in seen]
    assert min(counts) < n and max(counts[-3:]) > min(counts), counts  # atoms lost, then atoms added
    resorted = [a.size == b.size and np.array_equal(np.sort(a), np.sort(b)) and not np.array_equal(a, b)
                for (a, _, _), (b, _, _) in zip(seen, seen[1:])]
    assert sum(resorted) >= 2, resorted  # the same atoms, in another order
    below = [k for _, k, _ in seen]
    assert len(set(below)) > 2, below  # the dynamic group changed
    assert len({h for _, _, h in seen}) > 5  # the box changed (its top shrink-wrapped: boundary p p fs)


FLOOR = """units lj
atom_style sphere
boundary p p fm
region b block 0 5 0 5 0 14
create_box 2 b
region bed block 0 5 0 5 0 0.6
region top block 0 5 0 5 1.2 9
create_atoms 2 random 30 {seed} bed overlap 0.9 maxtry 200
create_atoms 1 random 70 {seed2} top overlap 1.0 maxtry 200
set type 1 diameter 1.0
set type 2 diameter 0.9
set type * density 1.909859317102744
group base type 2
group grains type 1
""" + MODEL + """neighbor 0.3 bin
neigh_modify delay 0 every 1 check yes exclude type 2 2
atom_modify sort {sort} 0.3
fix still base freeze
fix move grains nve/sphere
fix down grains gravity 1.0 vector 0 0 -1
fix floor all wall/gran granular hooke 2e5 50 tangential linear_history 57142.857 1.0 0.5 damping mass_velocity zplane 0 NULL contacts
run 12000
velocity grains create 2.0 {seed} loop geom
"""


@pytest.mark.parametrize("seed", [5, 6])
def test_in_situ_with_atoms_resorted_every_step(tmp_path, monkeypatch, seed):
    """A pour onto frozen grains and a wall floor, stirred (new random
    velocities), atoms re-sorted at every neighbour-list build:
    every sample's LAMMPS force on every flow atom is its contact forces
    (pairs and wall) plus m g to 1e-10 of the largest contact force (the
    contacts, read inside the step, land on the right atoms after each
    re-sort), and ``cgpost-lammps run`` (stacked samples) gives the fields of
    the same samples coarse-grained one by one through the run API (the same
    deck, run again: LAMMPS is deterministic) to 1e-12 of each field's
    largest value."""
    deck = tmp_path / "floor.in"
    deck.write_text(FLOOR.format(seed=seed, seed2=seed + 100, sort=1))
    monkeypatch.chdir(tmp_path)
    common = ["--width", "0.3", "--grid", "z=-1:10:111"]
    assert lammps_cli.main(["run", "floor.in", "--run", "2000", "--every", "50", "-o", "in.h5", "--quiet",
                            *common]) == 0
    import h5py

    with h5py.File("in.h5") as h5:
        got = {k: h5[k][()] for k in ("density", "stress", "stress_boundary", "ifd", "stress_extended")}
        timesteps = list(h5.attrs["timesteps"])
    run = LammpsRun(deck, workdir=tmp_path).run_deck()
    try:
        g, _ = run.gravity()
        coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1.0, 10.0, 111)), cg.Gaussian(0.3), gravity=g)
        rule = lambda r, ids, types: r.group_mask("base", n=ids.size)  # noqa: E731
        order, worst = [], []
        avg = cg.TimeAverage(coarse)
        run.attach(50)
        for snap in run.samples(2000, 50, boundary=rule):
            r, _, scale = force_balance(snap, g)
            worst.append(r / scale)
            order.append(snap.ids.copy())
            avg.add(snap)
    finally:
        run.close()
    assert max(worst) < 1e-10, max(worst)
    assert sum(not np.array_equal(a, b) for a, b in zip(order, order[1:]) if a.size == b.size) >= 3  # re-sorted
    want = avg.result()
    assert want.meta["timesteps"] == timesteps
    for name, value in got.items():
        assert np.abs(want[name]).max() > 0, name
        np.testing.assert_allclose(value, want[name], rtol=0, atol=1e-12 * scale_of(want[name]), err_msg=name)


def test_a_stack_holds_at_most_stack_items_and_a_big_sample_alone(monkeypatch):
    """With STACK_ITEMS = 260 particles + contacts and samples of 40–300
    items: every stack holds at most 260 items (so a stack's memory is
    bounded, and a big snapshot, e.g. 10⁶ particles in situ, is never copied
    into one), every sample of 260 or more is summed alone, and the average
    is the one-by-one average to 1e-12."""
    snaps, g = samples(31, 14)
    items = [s.n_particles + len(s.contacts) for s in snaps]
    assert min(items) < 130 and max(items) >= 260, items
    monkeypatch.setattr(lammps_cli, "STACK_ITEMS", 260)
    stacks = []
    real = average.stack_snapshots  # what TimeAverage.add_stack, which the in-situ average calls, stacks with
    monkeypatch.setattr(average, "stack_snapshots", lambda held: (stacks.append(list(held)), real(held))[1])
    avg = lammps_cli._Average(coarse_for(3, g), explicit=False)
    for s in snaps:
        avg.add(s)
    a = avg.result()
    assert stacks and all(len(h) >= 2 for h in stacks)
    assert max(sum(s.n_particles + len(s.contacts) for s in h) for h in stacks) <= 260
    stacked = {id(s) for h in stacks for s in h}
    assert all(id(s) not in stacked for s, k in zip(snaps, items) if k >= 260)
    monkeypatch.setattr(lammps_cli, "STACK_ITEMS", 0)
    single = lammps_cli._Average(coarse_for(3, g), explicit=False)
    for s in snaps:
        single.add(s)
    assert_same_fields(a, single.result())


# -- the sums in a thread of their own (--sum-thread) ---------------------------------------------------------

def thread_and_serial(snaps, g, monkeypatch, explicit=False, items=260):
    """The in-situ average of ``snaps`` in stacks of at most ``items`` with the sums in a thread and
    without; (threaded, serial, stacks the thread summed)."""
    monkeypatch.setattr(lammps_cli, "STACK_ITEMS", items)
    submitted = []
    real = average.StackSums.submit
    monkeypatch.setattr(average.StackSums, "submit", lambda self, job: (submitted.append(job), real(self, job))[1])
    out = []
    for threaded in (True, False):
        avg = lammps_cli._Average(coarse_for(3, g), explicit=explicit, threaded=threaded)
        for s in snaps:
            avg.add(s)
        out.append(avg)
    return out[0], out[1], len(submitted)


def assert_bit_for_bit(a, b):
    assert sorted(a) == sorted(b) and a.meta["timesteps"] == b.meta["timesteps"]
    for name in b:
        assert np.array_equal(a[name], b[name], equal_nan=True), name


@pytest.mark.parametrize("seed", range(3))
def test_the_sum_thread_gives_the_serial_average_bit_for_bit(seed, monkeypatch):
    """Generated samples (boxes that change, a sample of non-positive ids summed alone, walls in some):
    the stacks summed in the thread while samples keep coming give every field and every linear sum
    equal bit for bit to the serial average's (the same stacks, added in the same order), and the
    thread did sum several stacks."""
    snaps, g = samples(40 + seed, 9)
    wide, _ = samples(seed + 60, 4, timestep0=5000)
    for s in wide:
        s.box = cg.Box([0, 0, 0], [7.8, 5.0, 8.0], (True, True, False))
    run = snaps[:4] + [negative_ids(samples(seed + 80, 1, timestep0=4000)[0][0])] + snaps[4:] + wide
    threaded, serial, stacks = thread_and_serial(run, g, monkeypatch)
    assert stacks >= 3
    assert_bit_for_bit(threaded.result(), serial.result())
    a, b = threaded.mean_sums(), serial.mean_sums()
    assert sorted(a) == sorted(b) and all(np.array_equal(a[k], b[k]) for k in b)
    assert threaded._sums is None  # result() ended the thread


def test_the_sum_thread_warns_and_fails_as_the_serial_average(monkeypatch, capsys):
    """A side-wall contact (σʷ′ infinite, §2.5) in the 5th of 9 samples: with the default fields the
    thread leaves the extended stress out with the serial run's one warning (its sample's step) and
    gives the serial fields bit for bit; with the extended stress asked for, the main thread raises
    the serial run's error (at a later add or at the result), and no sample after it is summed."""
    snaps, g = samples(13, 9)
    snaps[4] = with_walls(snaps[4], np.random.default_rng(2), side=True)
    threaded, serial, stacks = thread_and_serial(snaps, g, monkeypatch)
    a, b = threaded.result(), serial.result()
    said = [line for line in capsys.readouterr().err.splitlines() if line]
    assert len(said) == 2 and said[0] == said[1] and f"step {snaps[4].timestep}: " in said[0], said
    assert stacks >= 2 and "stress_extended" not in a
    assert_bit_for_bit(a, b)
    errors = []
    for threaded in (True, False):
        avg = lammps_cli._Average(coarse_for(3, g), explicit=True, threaded=threaded)
        with pytest.raises(SingularStressError) as err:
            for s in snaps:
                avg.add(s)
            avg.result()
        errors.append(str(err.value))
    assert errors[0] == errors[1] and "flow particle " in errors[0]


def test_stack_sums_run_in_order_and_stop_at_an_error():
    """StackSums: jobs run one at a time in the order given, never more than two outstanding; an
    error is raised by the next submit or wait (once), the jobs after it are not run; stop ends the
    thread."""
    import threading
    import time

    sums = average.StackSums()
    done, running = [], []

    def job(k, fail=False):
        def run():
            running.append(k)
            assert len(running) == 1
            time.sleep(0.002)
            running.pop()
            if fail:
                raise ValueError(f"job {k}")
            done.append(k)
        return run

    for k in range(20):
        sums.submit(job(k))
        assert k + 1 - len(done) <= 2  # submitted, not yet run: the one running and one waiting
    sums.wait()
    assert done == list(range(20))
    sums.submit(job(20, fail=True))
    with pytest.raises(ValueError, match="job 20"):
        sums.submit(job(21))  # raises here if job 20 has failed already, else wait() does
        sums.wait()
    sums.wait()  # raised once
    assert 21 not in done
    sums.stop()
    sums._thread.join(timeout=5)
    assert not sums._thread.is_alive() and threading.active_count() >= 1


def test_sum_thread_auto_takes_a_spare_core(monkeypatch):
    """--sum-thread auto: the thread when this process has a core beyond LAMMPS's (one rank: two cores
    or more, OMP_NUM_THREADS + 1 with OpenMP), not on one."""
    monkeypatch.setattr(lammps_cli.os, "sched_getaffinity", lambda pid: {0, 1})
    assert lammps_cli._sum_thread("auto", None) is True
    monkeypatch.setattr(lammps_cli.os, "sched_getaffinity", lambda pid: {0})
    assert lammps_cli._sum_thread("auto", None) is False
    monkeypatch.setattr(lammps_cli.os, "sched_getaffinity", lambda pid: {0, 1, 2})
    for omp, want in (("2", True), ("3", False), ("4,2", False), ("junk", True)):
        monkeypatch.setenv("OMP_NUM_THREADS", omp)  # LAMMPS's OpenMP threads take cores too
        assert lammps_cli._sum_thread("auto", None) is want, omp
    assert lammps_cli._sum_thread("yes", None) is True and lammps_cli._sum_thread("no", None) is False


def test_cgpost_lammps_with_and_without_the_sum_thread(tmp_path, monkeypatch):
    """``cgpost-lammps run`` on the pour onto a floor (walls, frozen grains): --sum-thread yes writes
    the datasets of --sum-thread no bit for bit (LAMMPS is deterministic), and summed in the thread."""
    import h5py

    (tmp_path / "floor.in").write_text(FLOOR.format(seed=7, seed2=107, sort=1))
    monkeypatch.chdir(tmp_path)
    submitted = []
    real = average.StackSums.submit
    monkeypatch.setattr(average.StackSums, "submit", lambda self, job: (submitted.append(1), real(self, job))[1])
    monkeypatch.setattr(lammps_cli, "STACK_ITEMS", 1 << 11)  # several stacks in this short run
    for mode in ("yes", "no"):
        assert lammps_cli.main(["run", "floor.in", "--run", "1000", "--every", "50", "-o", f"{mode}.h5", "--quiet",
                                "--width", "0.3", "--grid", "z=-1:10:111", "--sum-thread", mode]) == 0
    assert len(submitted) >= 2
    with h5py.File("yes.h5") as a, h5py.File("no.h5") as b:
        assert sorted(a) == sorted(b)
        for k in b:
            assert np.array_equal(a[k][()], b[k][()], equal_nan=b[k].dtype.kind == "f"), k


def test_a_stack_that_failed_in_the_thread_is_the_error_even_if_lammps_fails_next(tmp_path, monkeypatch, capsys):
    """The 2D pour of tests/decks (side walls: σʷ′ infinite, §2.5) with the extended stress asked for,
    and a LAMMPS error (fix halt ... error hard) a few steps after the first stack was handed to the
    thread, before the next one: without the thread the stack's error ends the run first; with it,
    the main thread meets LAMMPS's error while the thread's is pending, and the message must still be
    the stack's (the same one line, exit 2, no output) — it was LAMMPS's."""
    from pathlib import Path

    deck = (Path(__file__).parent / "decks" / "pour2d.in").read_text()
    (tmp_path / "halt.in").write_text(deck + "variable s equal step\nfix h all halt 1 v_s >= ${stop} error hard\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(lammps_cli, "STACK_ITEMS", 300)  # a stack every two samples
    said = {}
    for mode in ("no", "yes"):
        code = lammps_cli.main(["run", "halt.in", "-var", "dump", "no", "-var", "stop", "96015", "--run", "100",
                                "--every", "10", "--width", "0.3", "--fields", "stress,stress_extended", "--quiet",
                                "-o", f"{mode}.h5", "--sum-thread", mode])
        said[mode] = (code, capsys.readouterr().err)
        assert not (tmp_path / f"{mode}.h5").exists()
    assert said["no"][0] == 2 and "extended boundary stress" in said["no"][1], said["no"]
    assert said["yes"] == said["no"]


def test_no_balance_warning_after_a_stack_that_failed_in_the_thread(tmp_path, monkeypatch, capsys):
    """The 2D pour (side walls, the extended stress asked for: the first stack fails) with a force
    cgpost does not see from the second sample on (fix addforce), the balance checked on every sample
    and a stack a sample: without the thread the first stack's error ends the run before the second
    sample's check; with it, the check ran while the thread's error was pending and printed a warning
    the serial run never reaches. Both must say the same: the one error line."""
    from pathlib import Path

    deck = (Path(__file__).parent / "decks" / "pour2d.in").read_text()
    (tmp_path / "push.in").write_text(deck + "variable fx equal (step>=96001)*0.5\nfix push all addforce v_fx 0 0\n")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(lammps_cli, "STACK_ITEMS", 1)  # every sample a stack of its own
    monkeypatch.setattr(lammps_cli._BalanceCheck.__init__, "__defaults__", (1, 1e-9, False, None))  # every sample
    said = {}
    for mode in ("no", "yes"):
        code = lammps_cli.main(["run", "push.in", "-var", "dump", "no", "--run", "20", "--every", "1", "--width",
                                "0.3", "--fields", "stress,stress_extended", "--quiet", "-o", f"{mode}.h5",
                                "--sum-thread", mode])
        said[mode] = (code, capsys.readouterr().err)
    assert said["no"][0] == 2 and said["no"][1].count("\n") == 1 and "extended boundary stress" in said["no"][1]
    assert said["yes"] == said["no"]
