#!/usr/bin/env bash
# The paper's Tables 1-3 for every non-learned planner on the 200 reference validation maps.
# Usage: deploy/campaigns/paper_suite.sh [MAP_DIR] [OUT_DIR] [SUITE]   (SUITE: paper = Tables 1-3, table1)
set -euo pipefail
maps=${1:-../shared/maps/marvel_val}
out=${2:-runs/paper_suite}
suite=${3:-paper}
exec marvel bench --planner nearest,mmpf,nbvp,explorer,oracle --maps "$maps" --suite "$suite" --seeds 1 \
  --workers "$(nproc)" --out "$out"
