"""Print what docs/chute_profile.h5 shows (the numbers quoted in the README).

Run: python docs/check_full_run.py
"""
import os

import h5py
import numpy as np

from cgpost.analysis import weight_above

path = os.path.join(os.path.dirname(__file__), "chute_profile.h5")
with h5py.File(path) as f:
    z = f["z"][()]
    w = weight_above(z, f["body_force_density"][:, 2])
    t = weight_above(z, f["ifd"][:, 2])
    basal = np.abs(w).max()
    ext = np.abs(f["stress_extended"][:, 2, 2] - w).max() / basal
    plain = np.abs(f["stress"][:, 2, 2] - (w + t)).max() / basal
    rho, p, v = f["density"][()], f["momentum"][()], f["velocity"][()]
    print(f"snapshots {f.attrs['n_snapshots']}, t in [{f.attrs['t_avg']}, {f.attrs['t_end']}], width {f.attrs['width']}")
    print(f"basal weight per area {basal:.4f}")
    print(f"max |sigma'_zz - int_z^inf b_z dz| = {ext:.2e} of the basal weight")
    print(f"max |sigma_zz - int_z^inf (t_z + b_z) dz| = {plain:.2e} of the basal weight")
    print(f"bed {f.attrs['bed']:.3f}, surface {f.attrs['surface']:.3f} (2% criterion)")
    print(f"mean velocity {p[:, 0].sum() / rho.sum():.3f}, largest V_x {v[:, 0].max():.3f} (units sqrt(g d))")
