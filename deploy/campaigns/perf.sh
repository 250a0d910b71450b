#!/usr/bin/env bash
# Speed and memory figures of the exploration core on the first 10 validation maps (one process, one thread).
# Usage: deploy/campaigns/perf.sh [MAP_DIR] [OUT_FILE]
set -euo pipefail
maps=${1:-../shared/maps/marvel_val}
out=${2:-runs/perf.json}
exec taskset -c 0 marvel perf --maps "$maps" --limit 10 --out "$out"
