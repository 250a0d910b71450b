#!/usr/bin/env bash
# The learned planners next to the non-learned ones (issue 4's benchmark report), from campaigns run separately on
# the same maps and start states:
#   Table 1 (2/4/8 agents, 120 deg, 10 m): all 200 marvel_val maps (baselines: deploy/results/table1/summary.json)
#   Tables 2-3 (4 agents, FoV 90/180 deg, range 12/15 m): the first 30 maps for every planner
# Inputs (folders written by `marvel bench`): runs/policy_suite_marvel (deploy/campaigns/policy_suite.sh with the
# marvel planner), runs/lg_t1, runs/lg_t2, runs/lg_t3 (learnt-greedy), runs/base_t2, runs/base_t3 (baselines;
# the oracle at range 12/15 m partly in runs/oracle_t3a and runs/oracle_t3b, rerun with two workers).
set -euo pipefail
out=${1:-deploy/results/policy}
sub=runs/subset30
rm -rf "$sub" && mkdir -p "$sub/episodes"
for d in runs/base_t2 runs/base_t3 runs/oracle_t3a runs/oracle_t3b runs/lg_t2 runs/lg_t3; do cp "$d"/episodes/*.json "$sub/episodes/"; done
for k in $(seq 3801 3830); do
  for s in 4a_fov90_r10 4a_fov180_r10 4a_fov120_r12 4a_fov120_r15; do
    cp "runs/policy_suite_marvel/episodes/marvel_${s}_${k}_s0.json" "$sub/episodes/"
  done
done
marvel report "$sub"
cp "$sub/report.md" "$out/tables23_30maps_report.md" && cp "$sub/summary.json" "$out/tables23_30maps_summary.json"
cp runs/policy_suite_marvel/report.md "$out/marvel_200maps_report.md"
cp runs/policy_suite_marvel/summary.json "$out/marvel_200maps_summary.json"
cp runs/lg_t1/report.md "$out/learnt-greedy_table1_report.md" && cp runs/lg_t1/summary.json "$out/learnt-greedy_table1_summary.json"
python -m shared.eval.compare deploy/results/table1/summary.json "$out/marvel_200maps_summary.json" \
  "$out/learnt-greedy_table1_summary.json" --fov 120 --range 10 --title "Table 1 on the 200 marvel_val maps: longest path (m)" \
  --out "$out/table1_200maps.md" > /dev/null
python -m shared.eval.compare "$out/tables23_30maps_summary.json" \
  --title "Tables 2-3 on the first 30 marvel_val maps (4 agents): longest path (m)" --out "$out/tables23_30maps.md"
