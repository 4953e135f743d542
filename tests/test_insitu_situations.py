"""The real situations of tests/decks/ coarse-grained in situ (issue 8, points 3 and 7).

Each deck runs as a user's deck would (``LammpsRun`` executes it, cgpost finds
its wall fixes, gravity and frozen groups by itself), then is sampled every
25 steps with the contact forces read inside the step.  On every sample, for
every flow atom, LAMMPS's force equals the contact forces (pairs and every
wall fix) plus m g to 1e-10 of the largest contact force — the proof that
cgpost sees every force of the deck (a missed wall contact or a drag shows up
at 1e-5 to 1 of it): flat walls, region walls, two planes in one fix, a
`gran/*` pair style, polydisperse radii, 2D, atoms inserted by fix pour.
Measured: 3e-13 while pouring, 0.6–1.3e-11 in the settled packs, where every
contact carries a loaded tangential spring that pair/local evaluates again
from its stored history (the chute test holds 1e-11).  The
time average conserves mass: ∫ρ dV = mean Σm to 1e-12 (Gaussian cut at 8 w,
spectral trapezoid rule, as in test_situations.py).
"""
from pathlib import Path

import numpy as np
import pytest

import cgpost as cg
from cgpost.lammps_run import LammpsRun, force_balance

DECKS = Path(__file__).resolve().parent / "decks"
W = 0.25

CASES = {
    # deck: (walls expected, variables)
    "floor3d.in": (["wall_floor (wall/gran)"], {}),
    "drum.in": (["wall_drum (wall/gran/region)"], {}),
    "pour2d.in": (["wall_side (wall/gran)", "wall_floor (wall/gran)"], {}),
    "poly3d.in": (["wall_x (wall/gran)", "wall_y (wall/gran)", "wall_floor (wall/gran)"], {}),
    "insert3d.in": (["wall_floor (wall/gran)"], {"drag": 0.0, "n_run": 4000}),
}


@pytest.mark.parametrize("deck", sorted(CASES))
def test_situation_in_situ_sees_every_force(deck, tmp_path):
    walls, variables = CASES[deck]
    run = LammpsRun(DECKS / deck, {"dump": "no", "out": str(tmp_path / "x"), **variables}, workdir=DECKS).run_deck()
    if run.lmp.has_id("fix", "drag"):
        run.command("unfix drag")  # the settling drag is a force no contact explains
    g, _ = run.gravity()
    box = run.box()
    D = box.dimension
    a = 2 if D == 3 else 1
    kernel = cg.Gaussian(W, cutoff=8 * W)
    lo, hi = box.lo[a] - kernel.cutoff, box.hi[a] + kernel.cutoff
    grid = cg.Grid.linspace(**{"xyz"[a]: (lo, hi, int(np.ceil((hi - lo) / 0.1)) + 1)})
    coarse = cg.CoarseGrainer(grid, kernel, gravity=g, fields=["density", "stress", "ifd"])
    every, n_steps = (1000, 8000) if deck == "insert3d.in" else (25, 100)
    run.attach(every)
    assert [f"{f.id} ({f.style})" for f in run.walls] == walls
    seen, masses, counts = [], [], []

    def check(snap):
        seen.append(force_balance(snap, g))
        masses.append(snap.masses[~snap.boundary].sum())
        counts.append(snap.n_particles)

    avg = run.sample(cg.TimeAverage(coarse), n_steps, every, check=check)
    run.close()
    rel = [r / s for r, _, s in seen]
    assert max(rel) < 1e-10, rel
    f = avg.result()
    area = np.prod([box.lengths[k] for k in grid.averaged_axes(box)])
    mass = np.trapezoid(f.density, grid.coords[0]) * area
    assert abs(mass - np.mean(masses)) < 1e-12 * np.mean(masses)
    if deck == "insert3d.in":
        assert len(set(counts)) > 1, counts  # fix pour inserted atoms between samples
    else:
        assert np.abs(f.ifd).max() > 0  # the walls carry the weight
