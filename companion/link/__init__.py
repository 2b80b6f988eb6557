"""The MAVLink link: the only place that knows message names, wire units and frames.

- framing.py    MAVLink over UDP one datagram at a time; frame_length, the one frame parser
- frames.py     NED/FRD <-> the paper frame (x north, y west, z up)
- battery.py    BATTERY_STATUS / SYS_STATUS voltage fields, encoded and decoded
- telemetry.py  TelemetryAssembler (messages -> control.Measurement), command encoding
- signing.py    MAVLink 2 signing: the key file and the guard around pymavlink's check
"""
