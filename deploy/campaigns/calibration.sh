#!/usr/bin/env bash
# Calibration of the world: `nearest` on the 200 reference validation maps, 4 agents, 120 deg, 10 m.
# Compare with the paper's Nearest (417.9 +- 89.8 m) and the reference world (448.4 +- 64.1 m on 3801-3820).
# Usage: deploy/campaigns/calibration.sh [MAP_DIR] [OUT_DIR]
set -euo pipefail
maps=${1:-../shared/maps/marvel_val}
out=${2:-runs/calibration}
exec marvel bench --planner nearest --maps "$maps" --agents 4 --fov 120 --range 10 --seeds 1 \
  --workers "$(nproc)" --out "$out"
