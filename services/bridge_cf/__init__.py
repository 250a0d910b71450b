"""bridge-crazyflie: real Crazyflies over cflib behind the same message contract as bridge-sim (fleet file, radio
plan, Crazyswarm2 files, placement, link statistics, the cflib adapter and the service)."""
