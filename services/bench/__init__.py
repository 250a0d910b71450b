"""Harnesses that run whole missions as processes and time them: service mode against lockstep, radio missions
over virtual Crazyflies. Run as `python -m services.bench.NAME`; results go to `deploy/results/`."""
