"""The pure core: the paper's method as functions of their inputs (no socket, clock, file
or global state). Where to look:

- config.py        TOML files -> frozen dataclasses (airframe, controller tuning, design)
- model.py         the design model (4)-(11), its mixer and the augmented plant (40)
- voltage.py       battery voltage -> control effectiveness (the voltage map) and
                   ArduPilot-style voltage compensation: a new voltage map goes here
- scheduling.py    polytope vertices and scheduling weights (8), (9), (51), (54)
- estimator.py     the fault observer (16)-(17) and finite-time adaptive law (25)-(29):
                   update_plain (numpy, as the paper writes it) beside update_fast
- state_estimator.py  the Kalman filter of the design model (step_plain beside the fast step)
- allocation.py    wrench -> motor commands, box-constrained where it saturates
- plausibility.py  what the step believes: plausibility bounds, the Kalman step behind
                   the innovation gate, payload announcements checked
- margins.py       delay, gain and phase margins of the sampled loop (motor lag, delay)
- rotor.py         rotor-state feedback of gains designed with the motor lag (own-command model)
- clock.py         the vehicle's clock against the arrival clock (rate disagreement)
- controllers.py   one ControllerSpec per controller kind: a new controller is a row here
- control.py       control_step / estimate_step, the one step every path calls
- control_plain.py the same step as the equations read (held equal in tests/test_plain_vs_fast.py)
- reinit.py        the re-initialisation and applied-command rule of a live or replayed companion
- mission.py (waypoints, feasibility, rejoin), angles.py, gainfile.py (gain files), certificate.py (their re-check)
"""
