#!/usr/bin/env bash
# Asynchronous service mode vs the lockstep benchmark: explorer, 4 drones, the first 20 marvel_val maps, same
# start states; every mission runs every service as its own process on loopback Zenoh, drones at 10x real time.
# Writes runs/service_bench/service_bench.{json,md}.
set -euo pipefail
MAPS=${1:-../shared/maps/marvel_val}
python -m services.bench.service_bench --maps "$MAPS" --limit 20 --agents 4 --planner explorer --speed 10 \
  --out runs/service_bench
