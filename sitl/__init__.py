"""The SITL: the paper's quadrotor as a simulation (sim/), as a MAVLink vehicle (vehicle/), and the tools around them (tools/)."""
