"""The one drone back-end core that both bridges share (Crazyswarm2's sim/real back-end split): the pure fleet
decision core (`core.py`: goals into the geofence, at-goal, e-stop, land-all, mission-complete hover, link loss,
battery), each drone's flight state machine and its high-level commands (`fsm.py`), the geofence and battery watch
(`safety.py`), the map <-> arena transform (`transform.py`), the fleet's typed settings (`settings.py`) and the
kinematic Crazyflie that the simulated bridge and the virtual Crazyflies fly (`vehicle.py`). A back-end only moves
its drones: `bridge_cf` sends the core's commands over cflib, `bridge_sim` plays them on `Vehicle`s."""
