"""bridge-crazyflie: real Crazyflies over cflib behind the same message contract as bridge-sim (issue 6, in
progress: fleet file, frame transform, safety rules, the per-drone state machine and the cflib adapter)."""
