"""The paper's examples run in LAMMPS (PyPI build) through its Python interface.

Static packings must satisfy the lithostatic balance to the accuracy set by
their measured residual forces; the steady chute (from the shipped restart)
to 2% of the basal weight; in-situ and dump-based coarse-graining must agree.
"""
import json
from pathlib import Path

import h5py
import numpy as np
import pytest

import cgpost as cg
from cgpost.cli import main as cgpost_main
from cgpost.lammps_run import LammpsRun
from compare import assert_fields_close
from balance_checks import check_static

BASE = lambda run, ids, types: types == 2  # the decks' fixed particles

ROOT = Path(__file__).resolve().parents[1]
RESTART = ROOT / "lammps_inputs" / "restarts" / "chute_t2000.restart"
FULL_RUN = ROOT / "docs" / "chute_profile.h5"


def test_lammps_facts_forces_and_contacts_agree():
    """LAMMPS's per-atom force equals the sum of the pair/local contact forces
    plus gravity (checks the column meanings in LAMMPS-NOTES.md)."""
    run = LammpsRun("packing2d.in", {"dump": "no"}).run_deck()
    run.attach(1, applied=False)  # pair/local re-evaluated after the step, as a dump has it
    run.command("run 0 post no")
    snap = run.snapshot(boundary=BASE)
    run.close()
    cc = cg.classify_contacts(snap)
    total = np.zeros((snap.n_particles, 3))
    np.add.at(total, cc.ff_i, cc.ff_force)
    np.add.at(total, cc.ff_j, -cc.ff_force)
    np.add.at(total, cc.fb_i, cc.fb_force)
    flow = ~snap.boundary
    total[flow] += snap.masses[flow, None] * np.array([0, -1.0, 0])
    # pair/local re-evaluates each pair (single()) with the tangential history already advanced
    # by the step, the force loop used it before: they differ by ~kt·dt·|v_t|, measured 4e-9 here,
    # 1e-8 of the contact forces (~0.5). Tolerance 2e-8 of the largest contact force.
    scale = np.abs(snap.contacts.force).max()
    np.testing.assert_allclose(total[flow], snap.forces[flow], rtol=0, atol=2e-8 * scale)
    assert len(cc.fb_i) == 8 and len(cc.ff_i) == 2  # 4 hollows x 2 base contacts, top particle on 2


def test_packing2d_lithostatic_balance():
    """§3.2: five flowing particles on five fixed ones, relaxed (kinetic energy
    per particle below 1e-16, checked by the deck), profile along y."""
    run = LammpsRun("packing2d.in", {"dump": "no"}).run_deck()
    assert run.kinetic_energy_per_flow_particle(BASE) < 1e-16
    snap = run.snapshot_now(BASE)
    run.close()
    coarse = cg.CoarseGrainer(cg.Grid.linspace(y=(-2.0, 5.0, 281)), cg.Gaussian(1 / 8), gravity=(0, -1, 0),
                              ray_direction=(0, -1, 0))
    f, rel, _ = check_static(snap, coarse, axis=1)
    assert rel < 1e-4


def test_heap3d_lithostatic_balance():
    """A 3D heap of 300 particles at rest on the rough bed at θ = 0 (chute deck,
    relaxed in the runner until the kinetic energy per particle < 1e-10).  The
    random bed, as ``cgpost-lammps heap``: on the authors' bed, with its floor,
    2e6 steps left 8.9e-7 per particle."""
    run = LammpsRun("chute.in", {"t_avg": 20, "t_end": 20, "theta": 0, "n_flow": 300, "dump": "no",
                                 "out": "/tmp/cgpost-heap", "bed": "random"}).run_deck()
    run.relax(1e-10, boundary=BASE)
    snap = run.snapshot_now(BASE)
    run.close()
    assert (~snap.boundary).sum() == 300  # none fell through the bed
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(-1.0, 12.0, 261)), cg.Gaussian(0.25), gravity=(0, 0, -1),
                              ray_direction=(0, 0, -1))
    f, rel, _ = check_static(snap, coarse, axis=2)
    assert rel < 1e-3


def test_packing2d_command_writes_fig1(tmp_path):
    from cgpost.lammps_cli import main

    out, png = tmp_path / "p.h5", tmp_path / "fig1.png"
    assert main(["packing2d", "-o", str(out), "--plot", str(png), "--quiet"]) == 0
    with h5py.File(out) as h5:
        assert h5["ifd"].shape == (226, 127, 3) and h5["stress"].shape == (226, 127, 3, 3)
        assert h5.attrs["width"] == 0.125 and h5.attrs["relaxed_ke_per_particle"] < 1e-16
    assert png.read_bytes()[:4] == b"\x89PNG"


# -- the chute, from the shipped steady-state restart -----------------------------------------------

T0 = json.loads((RESTART.parent / "chute_t2000.json").read_text())["t"]


def chute_window(duration, every=25, dumps=None, extended="down", applied=True):
    """Average from the restart's time T0 over ``duration`` time units."""
    variables = {"restart": RESTART, "t_avg": T0, "t_end": T0, "sample": every * 1e-4,
                 "dump": "no", "out": "/tmp/cgpost-chute"}
    run = LammpsRun("chute.in", variables).run_deck()
    box = run.box()
    g, _ = run.gravity()  # the deck's, as LAMMPS parsed it
    coarse = cg.CoarseGrainer(cg.Grid.linspace(z=(box.lo[2], 16.0, 341)), cg.Gaussian(0.25), gravity=g,
                              ray_direction=(0, 0, -1) if extended == "down" else None)
    run.attach(every, applied=applied)
    if dumps:
        run.write_dumps(dumps)
    avg = run.sample(cg.TimeAverage(coarse), int(round(duration / 1e-4)), every, boundary=BASE)
    run.close(complete=True)
    return coarse, avg.result(), box


@pytest.fixture(scope="module")
def steady():
    return chute_window(4.0)


def test_restart_provenance_is_shipped():
    prov = json.loads((RESTART.parent / "chute_t2000.json").read_text())
    assert prov["deck"] == "lammps_inputs/chute.in" and 0 < prov["t"] <= 2000  # 2000 = the paper's; less: see README
    assert prov["timestep"] == round(prov["t"] / 1e-4)
    assert RESTART.stat().st_size > 10_000


def test_steady_chute_lithostatic_balance(steady):
    """Time average over t ∈ [T0, T0 + 4] (T0 the restart's time, 1601 snapshots at tc/2): the
    extended normal stress equals the weight of the flow above,
    σ′zz(z) = ∫_z^∞ b_z dz, to within 2% of the basal weight at every height
    (the issue's criterion; the residual is the unsteadiness of a 4-time-unit
    window)."""
    coarse, f, box = steady
    z = coarse.grid.coords[0]
    w = cg.analysis.weight_above(z, f.body_force_density[:, 2])
    basal = np.abs(w).max()
    err = np.abs(f.stress_extended[:, 2, 2] - w).max()
    assert basal > 4.0  # 1000 particles over 200 area, g cos 26°: 4.49
    assert err < 0.02 * basal, (err, basal)
    # σzz = ∫ (t_z + b_z): the IFD carries the weight into the base
    t_above = cg.analysis.weight_above(z, f.ifd[:, 2])
    assert np.abs(f.stress[:, 2, 2] - (w + t_above)).max() < 0.02 * basal


def test_steady_chute_bed_and_surface_match_full_run(steady):
    coarse, f, box = steady
    bed, surface = cg.analysis.bed_and_surface(coarse.grid.coords[0], f.stress_extended[:, 2, 2])
    with h5py.File(FULL_RUN) as h5:
        full_bed, full_surface = h5.attrs["bed"], h5.attrs["surface"]
    # a 4-time-unit window of the same steady flow: within a quarter particle diameter
    assert abs(bed - full_bed) < 0.25 and abs(surface - full_surface) < 0.25, (bed, surface, full_bed, full_surface)
    # the bed (2 % criterion) lies inside the authors' bed (centres in [1, 4.6]: no flow particle gets
    # through it to the floor, tests/test_bed.py), the surface a flow height above it
    assert 1.0 < full_bed < 4.6 < full_surface < 12.0


def test_in_situ_equals_dump_based(tmp_path):
    """The same 11 snapshots coarse-grained in situ and by cgpost from the dumps
    the deck writes (%.17g: exact) agree to rounding."""
    prefix = str(tmp_path / "w")
    coarse, f, box = chute_window(0.25, every=25, dumps=prefix)
    out = tmp_path / "d.h5"
    g = coarse.gravity
    code = cgpost_main([prefix + ".atoms.gz", prefix + ".contacts.gz", "-o", str(out), "--width", "0.25",
                        "--boundary-types", "2", "--gravity", ",".join(repr(float(x)) for x in g), "--quiet",
                        "--grid", f"z={float(box.lo[2])!r}:16:341", "--extended-lines", "down",
                        "--wall-contacts", prefix + ".wall-flowfloor.gz"])  # the flat wall under the bed
    assert code == 0
    with h5py.File(out) as h5:
        assert list(h5.attrs["timesteps"]) == f.meta["timesteps"]
        assert_fields_close(h5, f, rtol=1e-12, atol=1e-12, names=cg.FIELDS)


def test_packing2d_dumps_through_cgpost_match_in_situ(tmp_path):
    """The 2D deck's own dumps (dimension detected from z = 0) through the
    cgpost command give the in-situ fields to rounding."""
    prefix = str(tmp_path / "p")
    run = LammpsRun("packing2d.in", {"dump": "yes", "out": prefix}).run_deck()
    run.attach(1, applied=False)  # the deck's dump was written after its last step: re-evaluated forces
    run.command("run 0 post no")
    snap = run.snapshot(boundary=BASE)
    run.close()
    grid = cg.Grid.linspace(x=(-0.8, 4.8, 57), y=(-0.7, 2.4, 32))
    ref = cg.CoarseGrainer(grid, cg.Gaussian(1 / 8), gravity=(0, -1, 0)).compute(snap)
    out = tmp_path / "p.h5"
    assert cgpost_main([prefix + ".atoms", prefix + ".contacts", "-o", str(out), "--width", "0.125",
                        "--boundary-types", "2", "--gravity", "0,-1,0", "--grid", "x=-0.8:4.8:57",
                        "--grid", "y=-0.7:2.4:32", "--quiet"]) == 0
    with h5py.File(out) as h5:
        assert h5.attrs["dimension"] == 2 and h5.attrs["averaged_axes"] == ""
        assert_fields_close(h5, ref, rtol=1e-12, atol=1e-12, names=cg.FIELDS)
