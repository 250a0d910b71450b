"""The marvel-swarm processes, one sub-package per service (map server, planner, arbiter, bridges, sensor
simulator, monitor, dashboard, live Foxglove view). They talk over Zenoh and import everything else from `shared`."""

SERVICES: dict[str, str] = {
    "map-server": "services.map_server.service",
    "planner": "services.planner.service",
    "arbiter": "services.arbiter.service",
    "bridge-sim": "services.bridge_sim.service",
    "bridge-crazyflie": "services.bridge_cf.service",
    "sensor-sim": "services.sensor_sim.service",
    "monitor": "services.monitor.service",
    "dashboard": "services.dashboard.server",
    "foxglove": "services.monitor.foxglove_live",
}
"""Service name -> module with `main(settings, bus_settings, stop)`, `add_arguments(parser)`, `settings_from(args)`."""
