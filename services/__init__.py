"""The marvel-swarm processes, one sub-package per service (map server, planner, arbiter, bridges, sensor
simulator, monitor). They talk over Zenoh and import everything else from `shared`."""
