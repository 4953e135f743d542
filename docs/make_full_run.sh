#!/usr/bin/env bash
# The paper's full chute run (§3.3, Fig. 3), exactly as made for docs/.
#
# Stage 1 (LAMMPS alone, 2 MPI ranks, ~70 min here): build the bed and the flow, run to t = 2000,
# write lammps_inputs/restarts/chute_t2000.restart (+ provenance JSON).
# Stage 2 (cgpost-lammps, in situ, ~10 min): average t in [2000, 2100] every tc/2 = 25 steps
# (40 001 snapshots), write docs/chute_profile.h5 and docs/fig3_chute.png.
#
# Usage: bash docs/make_full_run.sh            (SKIP_STAGE1=1 reuses an existing stage-1 folder)
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD
WORK=${WORK:-/tmp/fullrun}
PREFIX=$(python -c 'import sys; print(sys.prefix)')
if [ "${SKIP_STAGE1:-0}" != 1 ]; then
  rm -rf "$WORK" && mkdir -p "$WORK" && cp lammps_inputs/*.in "$WORK"/
  (cd "$WORK" && LD_LIBRARY_PATH="$PREFIX/lib" mpirun -np 2 lmp -in chute.in \
      -var t_avg 2000 -var t_end 2000 -var dump no -var out chute > run.log 2>&1)
fi
mkdir -p lammps_inputs/restarts
cp "$WORK/chute_t2000.restart" lammps_inputs/restarts/chute_t2000.restart
python - "$WORK" <<'PY'
import json, subprocess, sys, re, datetime, os
work = sys.argv[1]
log = open(os.path.join(work, "run.log")).read()
thermo = re.findall(r"^\s+(\d+)\s+([\d.e+-]+)\s+(\d+)\s+([\d.e+-]+)\s*$", log, re.M)
step, t, atoms, ke = thermo[-1]
version = re.search(r"LAMMPS \((.*?)\)", log)
prov = {
    "deck": "lammps_inputs/chute.in",
    "command": "mpirun -np 2 lmp -in chute.in -var t_avg 2000 -var t_end 2000 -var dump no -var out chute",
    "t": 2000, "timestep": int(step), "atoms": int(atoms),
    "flow_ke_per_atom_at_end (thermo, normalised by all atoms)": float(ke),
    "lammps": version.group(1) if version else "unknown",
    "cgpost_commit": subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip(),
    "made": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    "note": "made by docs/make_full_run.sh stage 1; the restart stores atoms, velocities, bed, groups and "
            "the pair style with its tangential history",
    "stage1_deck": os.environ.get("STAGE1_DECK", "the deck of cgpost_commit"),
}
json.dump(prov, open("lammps_inputs/restarts/chute_t2000.json", "w"), indent=1)
print(json.dumps(prov, indent=1))
PY
cgpost-lammps chute --restart lammps_inputs/restarts/chute_t2000.restart --t-avg 2000 --t-end 2100 \
    -o docs/chute_profile.h5 --plot docs/fig3_chute.png
python -c "
import h5py; a = h5py.File('docs/chute_profile.h5').attrs
print('bed', a['bed'], 'surface', a['surface'], 'snapshots', a['n_snapshots'])"
