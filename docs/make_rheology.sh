#!/usr/bin/env bash
# The chute's rheology profiles (issue 9): docs/chute_rheology.h5 and docs/fig_chute_rheology.png.
#
# cgpost-lammps runs the paper's chute from the shipped restart (t = 2000) and averages
# t in [2000, 2100] every tc/2 (40 001 snapshots) in situ, depth profile with w = 0.25 (d/4),
# the rheology fields plus the extended stress (for the bed and surface); 10-20 min here.
# Then docs/plot_rheology.py draws the seven profiles and prints the bulk numbers the README quotes.
#
# Usage: bash docs/make_rheology.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cgpost-lammps chute --t-end 2100 --fields rheology,stress_extended -o docs/chute_rheology.h5
python docs/plot_rheology.py docs/chute_rheology.h5 docs/fig_chute_rheology.png
