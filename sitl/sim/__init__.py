"""The simulation: the paper's nonlinear plant (plant.py), the vehicle of one run
(flight.py: its mismatch from mismatch.py, its pack from battery_pack.py, the delay of
actuation.py and the failure judge of failure.py), the sensing step (sensing.py),
scenario files (scenario_config.py, sitl/scenarios/*.toml), the in-process loop and its
metrics (runner.py), `lpvftc scenario` (scenario_cmd.py; over UDP through udp_run.py) and
the figures (plots.py)."""
