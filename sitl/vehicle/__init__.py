"""`lpvftc sitl`: the plant flown as a MAVLink 2 vehicle (see sitl.vehicle.app for the map).

pymavlink picks the wire protocol from MAVLINK20 when a dialect is loaded, so it is set
here, before any module of this package imports pymavlink.mavutil (link.open_link loads
the dialect again in case mavutil was imported earlier by someone else).
"""
import os

os.environ["MAVLINK20"] = "1"
