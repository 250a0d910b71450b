#!/usr/bin/env bash
# The learned planners (shipped marvel and learnt-greedy weights, greedy) on the paper's Tables 1-3, on the same
# maps and start states as deploy/campaigns/paper_suite.sh, so `marvel report` can merge both campaigns' episodes.
# Usage: deploy/campaigns/policy_suite.sh [MAP_DIR] [OUT_DIR] [SUITE] [LIMIT]
#   SUITE: paper (Tables 1-3: 2/4/8 agents at 120 deg / 10 m; FoV 90/180; range 12/15 m) or table1
#   LIMIT: first N maps only (default all 200)
set -euo pipefail
maps=${1:-../shared/maps/marvel_val}
out=${2:-runs/policy_suite}
suite=${3:-paper}
limit=${4:-}
exec marvel bench --planner marvel,learnt-greedy --maps "$maps" --suite "$suite" --seeds 1 \
  --workers "$(nproc)" --out "$out" ${limit:+--limit "$limit"}
