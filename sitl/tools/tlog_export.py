"""A ground station's tlog of a SITL flight, from the SITL's own MCAP log.

    python -m sitl.tools.tlog_export SITL_MCAP OUT.tlog [--repeat N]

What a ground station listening to an ArduPilot-like vehicle at 100 Hz would record:
each tlog record is [8-byte big-endian Unix time, us][MAVLink 2 frame], the frames
built and packed by pymavlink. Per step of the SITL log (its /measurement, what the
vehicle sent the companion, and /applied, what drove the motors over the period that
ended there), in the vehicle's wire order:
- SERVO_OUTPUT_RAW, port 0, the four motor outputs in us (1000 + 1000 x the normalised
  command, rounded to 1 us; the paper's motors on channels 1-4), servos 5-8 at 0 (none
  for a step whose applied command is not known: not finite);
- LOCAL_POSITION_NED, then every 10th step BATTERY_STATUS and SYS_STATUS (the pack
  voltage in mV), every 100th SYSTEM_TIME and the vehicle's HEARTBEAT (1/1) and the
  ground station's own HEARTBEAT (255/190, as a GCS's tlog holds it), the payload
  announcements (NAMED_VALUE_FLOAT payload_kg) sent with the step, then ATTITUDE.
--repeat N appends the flight N times end to end (time_boot_ms and the tlog clock run
on), a long 100 Hz log for timing replay without a long simulation.

Reads /measurement and /applied only (never /truth). This is a fixture maker for tests
and `lpvftc bench`, not part of the flight path.
"""
from __future__ import annotations

import argparse
import math
import struct
import sys
from pathlib import Path

from companion.core.config import ConfigError
from companion.link.frames import ned_from_paper_state
from companion.link.battery import UINT16_MAX, wire_battery
from companion.logs.mcaplog import read_messages

T0_UNIX_S = 1_700_000_000.0       # the tlog clock at the first step
GCS_ID = (255, 190)


def _mavlink(src: tuple[int, int]):
    from pymavlink.dialects.v20 import common as mavlink2
    mav = mavlink2.MAVLink(None, srcSystem=src[0], srcComponent=src[1])
    mav.robust_parsing = True
    return mavlink2, mav


def read_steps(sitl_mcap: Path) -> list[dict]:
    """The steps of a SITL log: t_s, x (12, paper frame, NaN where not measured),
    voltage_v, payloads (kg announced with the step), controls (4, normalised, of the
    /applied record logged at this step, None when none was)."""
    steps: list[dict] = []
    pending_controls = None
    for topic, _, msg in read_messages(sitl_mcap):
        if topic == "/applied":
            pending_controls = [float(v) for v in msg["controls"][:4]]
        elif topic == "/measurement":
            x = [math.nan if v is None else float(v) for v in msg["x_paper_noisy"]]
            v = msg.get("voltage_v")
            steps.append({"t_s": float(msg["t_s"]), "x": x,
                          "voltage_v": math.nan if v is None else float(v),
                          "payloads": [float(p) for p in (msg.get("payload_kg") or ())
                                       if p is not None],
                          "controls": pending_controls})
            pending_controls = None
    return steps


def export_tlog(sitl_mcap: Path, out: Path, repeat: int = 1) -> dict:
    """Write the tlog; returns {"steps", "messages", "duration_s"}."""
    steps = read_steps(sitl_mcap)
    if not steps:
        raise ConfigError(f"{sitl_mcap}: no /measurement records (not a SITL log?)")
    m, mav = _mavlink((1, 1))
    _, gcs = _mavlink(GCS_ID)
    span = steps[-1]["t_s"] - steps[0]["t_s"] + (steps[1]["t_s"] - steps[0]["t_s"]
                                                 if len(steps) > 1 else 0.01)
    n_msgs = 0
    with out.open("wb") as fh:
        def put(t_s: float, msg, link=mav) -> None:
            nonlocal n_msgs
            fh.write(int(round((T0_UNIX_S + t_s) * 1e6)).to_bytes(8, "big"))
            fh.write(msg.pack(link))
            n_msgs += 1

        for r in range(repeat):
            for k, st in enumerate(steps):
                t = st["t_s"] + r * span
                # time_boot_ms and SERVO_OUTPUT_RAW's time_usec are uint32: they wrap
                # (after 49.7 days and 71.6 minutes), as an autopilot's do
                t_ms = int(round(t * 1000.0))
                ms = t_ms % 2**32
                if st["controls"] is not None and all(map(math.isfinite, st["controls"])):
                    us = [int(round(1000.0 + 1000.0 * min(max(c, 0.0), 1.0)))
                          for c in st["controls"]]
                    put(t, m.MAVLink_servo_output_raw_message(
                        t_ms * 1000 % 2**32, 0, *us, 0, 0, 0, 0))
                pos, vel, att, rates = (a.tolist() for a in ned_from_paper_state(st["x"]))
                put(t, m.MAVLink_local_position_ned_message(ms, *pos, *vel))
                if k % 10 == 0:
                    if math.isfinite(st["voltage_v"]):
                        mv, cells = wire_battery(st["voltage_v"])
                    else:
                        mv, cells = UINT16_MAX, [UINT16_MAX] * 10       # no reading
                    put(t, m.MAVLink_battery_status_message(0, 0, 0, 32767, cells, -1, -1,
                                                            -1, -1))
                    put(t, m.MAVLink_sys_status_message(0, 0, 0, 0, mv, -1, -1, 0, 0, 0, 0,
                                                        0, 0))
                if k % 100 == 0:
                    put(t, m.MAVLink_system_time_message(int((T0_UNIX_S + t) * 1e6), ms))
                    put(t, m.MAVLink_heartbeat_message(
                        m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                        m.MAV_MODE_FLAG_SAFETY_ARMED | m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                        0, m.MAV_STATE_ACTIVE, 3))
                    put(t, m.MAVLink_heartbeat_message(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID,
                                                       0, 0, 0, 3), link=gcs)
                for p in st["payloads"]:
                    put(t, m.MAVLink_named_value_float_message(ms, b"payload_kg", p))
                put(t, m.MAVLink_attitude_message(ms, *att, *rates))
    return {"steps": len(steps) * repeat, "messages": n_msgs, "duration_s": span * repeat}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sitl.tools.tlog_export",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("sitl_mcap", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--repeat", type=int, default=1)
    a = ap.parse_args(argv)
    if a.repeat < 1:
        print("tlog_export: --repeat must be at least 1", file=sys.stderr)
        return 2
    try:
        info = export_tlog(a.sitl_mcap, a.out, a.repeat)
    except (ConfigError, OSError, KeyError, ValueError, TypeError, struct.error) as exc:
        print(f"tlog_export: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {a.out}: {info['steps']} steps, {info['messages']} messages, "
          f"{info['duration_s']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
