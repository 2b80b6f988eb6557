"""The applications around the core: `lpvftc companion` (companion.py, flies a vehicle
over MAVLink) and `lpvftc replay` (replay.py and its replay_* parts, runs the estimator
over a logged flight). Both call companion.core.control and companion.core.reinit, so a
replayed flight gives the live estimates sample for sample."""
