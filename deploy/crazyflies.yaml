# The fleet of the radio bridge (marvel up --bridge crazyflie --crazyflies deploy/crazyflies.yaml; issue 6).
# Arena frame: right-handed, z up, metres, as your positioning system reports it.
fileversion: 1
arena: {x_min: -2.0, x_max: 2.0, y_min: -2.0, y_max: 2.0, z_max: 1.5, margin_m: 0.2}
# map frame -> arena: mirror y, rotate, scale (100 m maps in a 4 m arena: 0.04), put the map origin here
transform: {scale: 0.04, origin_m: [0.0, 0.0], yaw_offset_deg: 0.0}
flight: {height_m: 0.5, speed_m_s: 0.3, yaw_rate_deg_s: 35.0, takeoff_s: 2.5, land_s: 2.5, min_goto_s: 0.5}
# on_loss: hover (firmware default: a running go_to completes, the drone hovers) or emergency_stop_watchdog
link: {telemetry_timeout_s: 1.0, on_loss: hover}
battery: {warn_v: 3.5, land_v: 3.3}
log_period_ms: 50
crazyflies:
  cf1: {uri: "radio://0/80/2M/E7E7E7E701", initial_position: [-0.5, 0.5, 0.0], initial_yaw_deg: 0.0}
  cf2: {uri: "radio://0/80/2M/E7E7E7E702", initial_position: [0.5, 0.5, 0.0], initial_yaw_deg: 0.0}
  cf3: {uri: "radio://0/80/2M/E7E7E7E703", initial_position: [-0.5, -0.5, 0.0], initial_yaw_deg: 0.0}
  cf4: {uri: "radio://0/80/2M/E7E7E7E704", initial_position: [0.5, -0.5, 0.0], initial_yaw_deg: 0.0}
