"""A self-contained demonstration of the engine on a synthetic snapshot.

Builds a random packing of flow particles on a layer of boundary particles
with random contact forces, coarse-grains it into a depth profile and prints
how well the spatial integrals reproduce the virial sums of Eq. (22).
Run: ``python -m cgpost.demo``.
"""
from __future__ import annotations

import numpy as np

from . import Box, CoarseGrainer, Contacts, Gaussian, Grid, Snapshot, classify_contacts


def synthetic_snapshot(seed: int = 0, n_flow: int = 200, n_base: int = 40) -> Snapshot:
    rng = np.random.default_rng(seed)
    L = np.array([8.0, 6.0, 12.0])
    box = Box([0, 0, 0], L, [True, True, False])
    pos = np.vstack([rng.uniform([0, 0, 1], [L[0], L[1], 2], (n_base, 3)),
                     rng.uniform([0, 0, 2], [L[0], L[1], 9], (n_flow, 3))])
    radii = np.r_[np.full(n_base, 1.0), np.full(n_flow, 0.5)]
    d = box.minimum_image(pos[:, None] - pos[None])
    i, j = np.nonzero(np.triu(np.linalg.norm(d, axis=-1) < radii[:, None] + radii[None] + 0.2, 1))
    n = len(pos)
    return Snapshot(box, ids=np.arange(1, n + 1), positions=pos, masses=np.ones(n), radii=radii,
                    velocities=rng.normal(size=(n, 3)), boundary=np.arange(n) < n_base,
                    contacts=Contacts(i + 1, j + 1, rng.normal(size=(i.size, 3))))


def main() -> int:
    snap = synthetic_snapshot()
    grid = Grid.linspace(z=(-3.0, 12.0, 1501))
    cg = CoarseGrainer(grid, Gaussian(width=0.25, cutoff=2.0), gravity=(0, 0, -1))
    f = cg.compute(snap)
    dz = grid.coords[0][1] - grid.coords[0][0]
    area = snap.box.lengths[0] * snap.box.lengths[1]
    cc = classify_contacts(snap)
    print(f"synthetic snapshot: {(~snap.boundary).sum()} flow, {snap.boundary.sum()} boundary particles, "
          f"{len(cc.ff_i)} flow-flow and {len(cc.fb_i)} flow-boundary contacts")
    rows = [
        ("mass  ∫ρ dV vs Σm", f.density.sum() * dz * area, snap.masses[~snap.boundary].sum()),
        ("Eq.22 ∫σᵇzz dV vs −Σ f⊗r", f.stress_contact[:, 2, 2].sum() * dz * area,
         -(cc.ff_force[:, 2] * cc.ff_branch[:, 2]).sum()),
        ("Eq.22 ∫σʷzz dV vs −Σ f⊗a", f.stress_boundary[:, 2, 2].sum() * dz * area,
         -(cc.fb_force[:, 2] * cc.fb_lever[:, 2]).sum()),
        ("Eq.22 ∫t_z dV vs Σ f", f.ifd[:, 2].sum() * dz * area, cc.fb_force[:, 2].sum()),
    ]
    for name, got, want in rows:
        print(f"  {name:28s} {got:+.12e} {want:+.12e}  rel. diff {abs(got - want) / abs(want):.1e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
