"""LPV fault-tolerant control of a quadrotor: the companion-computer runtime.

This package is what a companion board needs: configuration types, the design model,
the fault estimator, the scheduler, the allocation and the control step, and the
MAVLink shell around them. It imports neither `sitl` nor `gains`, and never imports
cvxpy or matplotlib: it only reads gain files.
"""
__version__ = "0.1.0"
