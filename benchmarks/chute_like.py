"""A chute-like synthetic snapshot for the benchmarks (no LAMMPS needed).

Flow particles (d = 1) at packing fraction ~0.55 above a bed of boundary
particles (d = 2), periodic in x and y, contacts between all pairs closer
than the sum of the radii plus a small reach (coordination ~6, as in a dense
flow), random contact forces.
"""
import numpy as np
from scipy.spatial import cKDTree

import cgpost as cg


def chute_like(n_flow=1000, seed=0, aspect=(2.0, 1.0), reach=0.12):
    rng = np.random.default_rng(seed)
    area = n_flow * (np.pi / 6) / 0.55 / 10.0  # flow depth 10
    Lx = np.sqrt(area * aspect[0] / aspect[1])
    Ly = area / Lx
    n_base = max(1, int(round(Lx * Ly / 2.0)))
    Lz = 16.0
    box = cg.Box([0, 0, 0], [Lx, Ly, Lz], [True, True, False])
    base = np.c_[rng.uniform(0, Lx, n_base), rng.uniform(0, Ly, n_base), rng.uniform(0.5, 1.5, n_base)]
    flow = np.c_[rng.uniform(0, Lx, n_flow), rng.uniform(0, Ly, n_flow), rng.uniform(1.8, 11.8, n_flow)]
    pos = np.vstack([base, flow])
    radii = np.r_[np.full(n_base, 1.0), np.full(n_flow, 0.5)]
    n = pos.size // 3
    tree = cKDTree(np.c_[pos[:, :2], pos[:, 2]], boxsize=[Lx, Ly, 10 * Lz])
    pairs = tree.query_pairs(2.0 + reach, output_type="ndarray")
    d = box.minimum_image(pos[pairs[:, 0]] - pos[pairs[:, 1]])
    touching = np.linalg.norm(d, axis=1) < radii[pairs[:, 0]] + radii[pairs[:, 1]] + reach
    # flow pairs are sparser at random placement than in a real packing: keep
    # a reach that yields ~3 contacts per flow particle, as in a dense flow
    pairs = pairs[touching]
    ids = np.arange(1, n + 1)
    return cg.Snapshot(box, ids=ids, positions=pos, masses=np.r_[np.full(n_base, 8.0), np.ones(n_flow)],
                       velocities=rng.normal(size=(n, 3)), radii=radii, boundary=np.arange(n) < n_base,
                       contacts=cg.Contacts(ids[pairs[:, 0]], ids[pairs[:, 1]], rng.normal(size=(len(pairs), 3))))
