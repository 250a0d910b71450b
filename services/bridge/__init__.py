"""The bridge server that both drone bridges run (Crazyswarm2's split: one server, back-ends by name).

`server.py` holds what lies between the bus, the fleet core (`services.fleet.core`) and the drones: the `Backend`
protocol a bridge's drones implement, the e-stop path on the Zenoh callback thread, the handling of each inbox item,
the loop with its catch-up after an e-stop, and the landing before the links close. The back-ends are
`services.bridge_sim.backend` (kinematic vehicles in simulated time) and `services.bridge_cf.backend` (Crazyflies
over cflib); each service (`bridge_sim/service.py`, `bridge_cf/service.py`) builds its back-end and runs a
`BridgeServer` over it."""
