#!/usr/bin/env bash
# The sticky-frontier rule (docs/protocol.md §14.3): nearest, 4 agents, 200 validation maps, for several
# thresholds (scans through an unchanged frontier cell before it retires; 0 = rule off).
# Usage: deploy/campaigns/sticky_sweep.sh [MAP_DIR] [OUT_DIR]
set -euo pipefail
maps=${1:-../shared/maps/marvel_val}
out=${2:-runs/sticky_sweep}
for k in 0 1 2 4 8 12; do
  marvel bench --planner nearest --maps "$maps" --agents 4 --workers "$(nproc)" --sticky-passes "$k" \
    --out "$out/k$k" --quiet | grep -E "trajectory length|success" | sed "s/^/passes=$k /"
done
