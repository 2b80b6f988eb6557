"""Log sources (companion.logs.source): the two real fixtures against independent passes
(plain pymavlink, pyulog, scipy), the project's own MCAP written here, and messy inputs
made in tmp_path (damage, truncation, non-logs, several vehicles, clock steps)."""
from __future__ import annotations

import json
import math
import os
import struct
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from companion.logs import mavlink_handler, tlog
from companion.logs import records as records_mod
from companion.logs import source as logsource
from companion.logs.mavlink_handler import DECODED
from companion.core.config import ConfigError
from companion.link.battery import battery_voltages_mv
from companion.logs.source import LogError, open_log, read_all
from companion.logs.mcaplog import McapLog

from conftest import SHARED_DATA as DATA
TLOG = DATA / "dronekit-flight.tlog"
ULG = DATA / "px4-sitl-takeoff.ulg"
PWM_RANGE_US = (1000.0, 2000.0)
T0_US = 1_700_000_000_000_000          # a tlog timestamp (Unix us) for made-up logs

needs_tlog = pytest.mark.skipif(not TLOG.exists(), reason="shared fixture missing")
needs_ulog = pytest.mark.skipif(not ULG.exists(), reason="shared fixture missing")


def monotonic(records) -> bool:
    t = [r.t_s for r in records]
    return all(b >= a for a, b in zip(t, t[1:]))


# --------------------------------------------------------------------------- dronekit


def independent_tlog_pass(path: Path) -> dict:
    """Plain pymavlink, as its docs show it; the global dialect is restored after."""
    from pymavlink import mavutil
    saved = mavutil.current_dialect
    try:
        conn = mavutil.mavlink_connection(str(path), robust_parsing=True,
                                          dialect="ardupilotmega")
        msgs = []
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            msgs.append(m)
        leftover = conn.mav.buf_len()
        conn.close()
    finally:
        mavutil.set_dialect(saved)
    good = [m for m in msgs if m.get_type() != "BAD_DATA"]
    return {"msgs": msgs, "good": good, "leftover": leftover,
            "n_bad": sum(1 for m in msgs if m.get_type() == "BAD_DATA")}


@pytest.fixture(scope="module")
def dronekit():
    if not TLOG.exists():
        pytest.skip("shared fixture missing")
    t0 = time.perf_counter()
    records, stats = read_all(TLOG)
    read_s = time.perf_counter() - t0
    print(f"\ndronekit tlog ({TLOG.stat().st_size / 1e6:.1f} MB) read in {read_s:.2f} s, "
          f"{len(records)} records\n{stats.summary()}")
    return records, stats, independent_tlog_pass(TLOG)


@needs_tlog
def test_dronekit_vehicle_is_the_non_gcs_source_with_most_heartbeats(dronekit):
    records, stats, ind = dronekit
    hb = Counter((m.get_srcSystem(), m.get_srcComponent()) for m in ind["good"]
                 if m.get_type() == "HEARTBEAT" and m.type not in (6, 18))
    assert stats.vehicle == hb.most_common(1)[0][0]
    assert {r.src for r in records} == {stats.vehicle}
    assert stats.messages_used["HEARTBEAT"] == hb[stats.vehicle]


@needs_tlog
def test_dronekit_counts_match_an_independent_pass(dronekit):
    records, stats, ind = dronekit
    veh = stats.vehicle
    by_type = Counter(m.get_type() for m in ind["good"]
                      if (m.get_srcSystem(), m.get_srcComponent()) == veh)
    for mtype in ("ATTITUDE", "SYS_STATUS", "LOCAL_POSITION_NED", "STATUSTEXT"):
        assert stats.messages_used[mtype] == by_type[mtype], mtype
        assert sum(r.kind == mtype and mtype != "LOCAL_POSITION_NED" for r in records) in (
            0, by_type[mtype])
    att = [m.time_boot_ms for m in ind["good"] if m.get_type() == "ATTITUDE"
           and (m.get_srcSystem(), m.get_srcComponent()) == veh]
    assert [r.data.time_boot_ms for r in records if r.kind == "ATTITUDE"] == att
    # the fixture ends inside a frame: pymavlink leaves those bytes in its buffer, and
    # the reader counts that cut record as one more bad message
    cut = 1 if ind["leftover"] else 0
    assert stats.messages_bad == ind["n_bad"] + cut
    assert stats.messages_bad > 1000
    assert stats.messages_total == len(ind["msgs"]) + cut
    t = [m._timestamp for m in ind["good"]]
    assert stats.duration_s == pytest.approx(t[-1] - t[0], abs=1e-6)


@needs_tlog
def test_dronekit_other_sources_are_excluded_and_counted(dronekit):
    records, stats, ind = dronekit
    per_src = Counter(f"{m.get_srcSystem()}/{m.get_srcComponent()}" for m in ind["good"])
    veh = f"{stats.vehicle[0]}/{stats.vehicle[1]}"
    assert stats.other_sources == {k: v for k, v in per_src.items() if k != veh}
    assert stats.other_sources["255/0"] > 0           # the GCS
    assert not any(r.src[0] == 255 for r in records)
    gcs_hb = sum(1 for m in ind["good"] if m.get_type() == "HEARTBEAT"
                 and m.get_srcSystem() == 255)
    assert stats.ignored["HEARTBEAT"] == gcs_hb


@needs_tlog
def test_dronekit_restarts_are_the_time_boot_ms_jumps_back(dronekit):
    records, stats, ind = dronekit
    att = [m.time_boot_ms for m in ind["good"] if m.get_type() == "ATTITUDE"
           and (m.get_srcSystem(), m.get_srcComponent()) == stats.vehicle]
    jumps = sum(1 for a, b in zip(att, att[1:]) if b < a)
    restarts = [r for r in records if r.kind == "RESTART"]
    assert stats.restarts >= 1
    assert stats.restarts == jumps == len(restarts)
    # the RESTART record comes right before the first ATTITUDE of the new boot
    kinds_times = [(r.kind, r.data.time_boot_ms if r.kind == "ATTITUDE" else None)
                   for r in records if r.kind in ("ATTITUDE", "RESTART")]
    i = kinds_times.index(("RESTART", None))
    assert kinds_times[i + 1][1] < kinds_times[i - 1][1]


@needs_tlog
def test_dronekit_time_and_motor_outputs(dronekit):
    records, stats, ind = dronekit
    # t = 0 at the first valid message of the file (here a GCS heartbeat)
    t0 = ind["good"][0]._timestamp
    t_att = [m._timestamp - t0 for m in ind["good"] if m.get_type() == "ATTITUDE"
             and (m.get_srcSystem(), m.get_srcComponent()) == stats.vehicle]
    np.testing.assert_allclose([r.t_s for r in records if r.kind == "ATTITUDE"], t_att,
                               atol=1e-9)
    assert monotonic(records)
    assert stats.has_motor_outputs
    servo = np.array([[m.servo1_raw, m.servo2_raw, m.servo3_raw, m.servo4_raw]
                      for m in ind["good"] if m.get_type() == "SERVO_OUTPUT_RAW"
                      and m.port == 0 and m.get_srcSystem() == stats.vehicle[0]], float)
    norm = np.array([r.data.norm for r in records if r.kind == "MOTORS"])
    assert norm.shape == servo.shape
    assert np.all((norm >= 0.0) & (norm <= 1.0))
    lo, hi = PWM_RANGE_US
    np.testing.assert_allclose(norm, np.clip((servo - lo) / (hi - lo), 0, 1), atol=1e-12)
    assert norm.max() > 0.4            # it flew


@needs_tlog
def test_dronekit_position_synthesised_only_without_a_recent_real_one(dronekit):
    records, stats, ind = dronekit
    real = {(m.time_boot_ms, m.x) for m in ind["good"] if m.get_type() == "LOCAL_POSITION_NED"}
    last_real, synth = -math.inf, 0
    for r in records:
        if r.kind != "LOCAL_POSITION_NED":
            continue
        if (r.data.time_boot_ms, r.data.x) in real:
            last_real = r.t_s
        else:
            synth += 1
            assert r.t_s - last_real > mavlink_handler.LPN_FRESH_S
    assert synth == stats.messages_used["GLOBAL_POSITION_INT"] > 0
    assert any("GLOBAL_POSITION_INT" in n for n in stats.notes)


# --------------------------------------------------------------------------- PX4 ULog


@pytest.fixture(scope="module")
def px4():
    if not ULG.exists():
        pytest.skip("shared fixture missing")
    from pyulog import ULog
    t0 = time.perf_counter()
    records, stats = read_all(ULG)
    read_s = time.perf_counter() - t0
    print(f"\npx4 ulog read in {read_s:.2f} s, {len(records)} records\n{stats.summary()}")
    return records, stats, ULog(str(ULG))


def topic(ulog, name):
    return next(d for d in ulog.data_list if d.name == name and d.multi_id == 0)


@needs_ulog
def test_px4_attitude_matches_pyulog_and_scipy(px4):
    from scipy.spatial.transform import Rotation
    records, stats, ulog = px4
    att = topic(ulog, "vehicle_attitude").data
    recs = [r for r in records if r.kind == "ATTITUDE"]
    assert len(recs) == len(att["timestamp"]) == stats.messages_used["vehicle_attitude"]
    q_wxyz = np.stack([att[f"q[{i}]"] for i in range(4)], axis=-1).astype(float)
    # scipy takes (x, y, z, w); intrinsic 'ZYX' gives (yaw, pitch, roll) of Rz Ry Rx
    ypr = Rotation.from_quat(q_wxyz[:, [1, 2, 3, 0]]).as_euler("ZYX")
    got = np.array([[r.data.yaw, r.data.pitch, r.data.roll] for r in recs])
    err = np.abs(np.angle(np.exp(1j * (got - ypr))))
    assert err.max() < 1e-6
    t = (att["timestamp"].astype(np.int64) - ulog.start_timestamp) / 1e6
    np.testing.assert_allclose([r.t_s for r in recs], t, atol=1e-9)
    assert [r.data.time_boot_ms for r in recs] == [int(x) // 1000 for x in att["timestamp"]]


@needs_ulog
def test_px4_rates_are_the_latest_angular_velocity_sample(px4):
    records, stats, ulog = px4
    av = topic(ulog, "vehicle_angular_velocity").data
    ts = av["timestamp"].astype(np.int64)
    for r in [r for r in records if r.kind == "ATTITUDE"][::37]:
        t_us = ulog.start_timestamp + round(r.t_s * 1e6)
        j = np.flatnonzero(ts <= t_us)[-1]
        assert (r.data.rollspeed, r.data.pitchspeed, r.data.yawspeed) == pytest.approx(
            (av["xyz[0]"][j], av["xyz[1]"][j], av["xyz[2]"][j]), abs=1e-7), r.t_s


@needs_ulog
def test_px4_battery_position_motors_and_text(px4):
    records, stats, ulog = px4
    bat = topic(ulog, "battery_status").data
    mv = [r.data.voltages[0] for r in records if r.kind == "BATTERY_STATUS"]
    assert len(mv) == len(bat["timestamp"])
    np.testing.assert_allclose(mv, bat["voltage_v"].astype(float) * 1000.0, atol=1.0)
    assert all(r.data.voltages[1:] == [65535] * 9 for r in records if r.kind == "BATTERY_STATUS")
    assert stats.voltage_out_of_range == int(np.sum((bat["voltage_v"] < 3)
                                                    | (bat["voltage_v"] > 60)))
    lp = topic(ulog, "vehicle_local_position").data
    valid = lp["xy_valid"].astype(bool) & lp["z_valid"].astype(bool)
    pos = [(r.data.x, r.data.y, r.data.z) for r in records if r.kind == "LOCAL_POSITION_NED"]
    np.testing.assert_allclose(pos, np.stack([lp["x"], lp["y"], lp["z"]], -1)[valid],
                               atol=1e-6)
    assert stats.ignored["vehicle_local_position (xy or z not valid)"] == int((~valid).sum())
    ao = topic(ulog, "actuator_outputs").data
    out = np.stack([ao[f"output[{i}]"] for i in range(4)], -1).astype(float)
    norm = np.array([r.data.norm for r in records if r.kind == "MOTORS"])
    lo, hi = PWM_RANGE_US
    np.testing.assert_allclose(norm, np.clip((out - lo) / (hi - lo), 0, 1), atol=1e-12)
    assert stats.has_motor_outputs and norm.max() > 0.3
    texts = [r.data.text for r in records if r.kind == "STATUSTEXT"]
    assert texts == [m.message for m in ulog.logged_messages]
    assert monotonic(records) and records[0].t_s >= 0.0
    assert stats.messages_total == sum(len(d.data["timestamp"]) for d in ulog.data_list) \
        + len(ulog.logged_messages)
    assert stats.messages_bad == 0 and stats.restarts == 0 and {r.src for r in records} == {(1, 1)}


def test_quaternion_conversion_against_rotation_matrices():
    """Given random unit quaternions, when converted, then Rz(yaw) Ry(pitch) Rx(roll)
    equals the quaternion's rotation matrix."""
    from scipy.spatial.transform import Rotation
    rng = np.random.default_rng(7)
    q = rng.normal(size=(200, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    roll, pitch, yaw = logsource.euler_zyx_from_quat(q)
    R_ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    R = Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], -1)).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    assert np.all(np.isnan(logsource.euler_zyx_from_quat([np.nan, 0, 0, 0])))


# --------------------------------------------------------------------------- own MCAP


def test_own_mcap_is_reproduced_in_order(tmp_path):
    path = tmp_path / "companion.mcap"
    log = McapLog(path)
    written = []            # (t_s, kind, fields)
    log.log("/mavlink/HEARTBEAT", 0.0, {"type": 2, "autopilot": 12, "base_mode": 81})
    written.append((0.0, "HEARTBEAT", {"type": 2, "autopilot": 12}))
    for k in range(3):
        t = 1.0 + 0.01 * k
        att = {"time_boot_ms": 1000 + 10 * k, "roll": 0.01 * k, "pitch": -0.02,
               "yaw": 1.5, "rollspeed": 0.1, "pitchspeed": math.nan if k == 1 else 0.2,
               "yawspeed": -0.3}
        lpn = {"time_boot_ms": 1000 + 10 * k, "x": 1.0 + k, "y": -2.0, "z": -3.0,
               "vx": 0.5, "vy": 0.0, "vz": -0.1}
        cmd = {"t_s": t, "time_usec": (1000 + 10 * k) * 1000,
               "u_pwm": np.array([0.02, 0.021, 0.022, 0.023 + k * 1e-3]),
               "controls": [0.4] * 4}
        log.log("/mavlink/LOCAL_POSITION_NED", t, lpn)
        log.log("/mavlink/ATTITUDE", t, att)
        log.log("/estimate", t, {"t_s": t, "x_hat": [0.0] * 12})
        log.log("/command", t, cmd)
        written += [(t, "LOCAL_POSITION_NED", lpn), (t, "ATTITUDE", att),
                    (t, "COMMAND", {"u_pwm": tuple(cmd["u_pwm"].tolist()),
                                    "time_usec": cmd["time_usec"]})]
    log.log("/mavlink/SYS_STATUS", 1.05, {"voltage_battery": 0, "current_battery": -1})
    written.append((1.05, "SYS_STATUS", {"voltage_battery": 0}))
    log.log("/stats", 1.05, {"steps": 3})
    n_written = log.messages
    log.close()

    records, stats = read_all(path)
    assert stats.format == "mcap" and stats.vehicle == (1, 1)
    assert [(r.t_s, r.kind) for r in records] == [(t, k) for t, k, _ in written]
    for r, (_, kind, fields) in zip(records, written):
        assert set(vars(r.data)) == set(logsource.KIND_FIELDS[kind])
        for f, v in fields.items():
            got = getattr(r.data, f)
            if isinstance(v, float) and math.isnan(v):
                assert math.isnan(got)        # JSON null back to NaN
            else:
                assert got == pytest.approx(v), (kind, f)
    assert stats.messages_used == {"HEARTBEAT": 1, "LOCAL_POSITION_NED": 3, "ATTITUDE": 3,
                                   "/command": 3, "SYS_STATUS": 1}
    assert stats.ignored == {"/estimate": 3, "/stats": 1}
    assert stats.messages_total == n_written and stats.messages_bad == 0
    assert stats.voltage_out_of_range == 1    # the 0 V reading, passed on as it is
    assert stats.duration_s == pytest.approx(1.05)


def test_mcap_restart_and_truncation(tmp_path):
    path = tmp_path / "restart.mcap"
    log = McapLog(path, flush_s=0.0)          # a chunk per message
    for k, tb in enumerate([5000, 5010, 5020, 40, 50]):
        log.log("/mavlink/ATTITUDE", 0.01 * k, {"time_boot_ms": tb, "roll": 0.0, "pitch": 0.0,
                                                "yaw": 0.0, "rollspeed": 0.0,
                                                "pitchspeed": 0.0, "yawspeed": 0.0})
        log.log("/mavlink/SYSTEM_TIME", 0.01 * k, {"time_unix_usec": 0, "time_boot_ms": tb})
    log.close()
    records, stats = read_all(path)
    kinds = [r.kind for r in records]
    assert stats.restarts == 1 and kinds.count("RESTART") == 1
    assert kinds.index("RESTART") == 3 and kinds.count("ATTITUDE") == 5
    assert stats.ignored == {"SYSTEM_TIME": 5}

    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    full = [(r.kind, r.t_s) for r in records]
    records, stats = read_all(cut)           # the chunks before the cut are read
    got = [(r.kind, r.t_s) for r in records]
    assert 0 < len(got) < len(full) and got == full[:len(got)]
    assert stats.messages_bad == 1 and any("truncated" in n for n in stats.notes)


# --------------------------------------------------------------------------- made-up tlogs


def mav2():
    from pymavlink.dialects.v20 import ardupilotmega
    return ardupilotmega


def frame(sysid: int, comp: int, build, *, v1: bool = False) -> bytes:
    """One packed frame: build(mav) returns a message."""
    m = mav2().MAVLink(None, srcSystem=sysid, srcComponent=comp)
    return build(m).pack(m, force_mavlink1=v1)


def tlog_bytes(entries) -> bytes:
    """entries: (t_us, frame bytes) -> tlog bytes."""
    return b"".join(struct.pack(">Q", t) + f for t, f in entries)


def heartbeat(mav_type=2, autopilot=3):
    return lambda m: m.heartbeat_encode(mav_type, autopilot, 0, 0, 4, 3)


def attitude(tb_ms, roll=0.0):
    return lambda m: m.attitude_encode(tb_ms, roll, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_two_vehicles_the_one_with_more_heartbeats_is_selected(tmp_path):
    entries, t = [], T0_US
    for k in range(10):
        t += 100_000
        entries.append((t, frame(255, 190, heartbeat(6, 8), v1=True)))    # a GCS, v1
        entries.append((t, frame(2, 1, attitude(1000 + 100 * k, roll=0.2))))
        entries.append((t, frame(1, 1, attitude(1000 + 100 * k, roll=0.1), v1=True)))
        if k < 3:
            entries.append((t, frame(1, 1, heartbeat(), v1=True)))
        if k < 6:
            entries.append((t, frame(2, 1, heartbeat())))                 # MAVLink 2
        entries.append((t, frame(1, 191, heartbeat(18, 8))))              # a companion
    path = tmp_path / "two.tlog"
    path.write_bytes(tlog_bytes(entries))
    from pymavlink import mavutil
    dialect, env = mavutil.current_dialect, os.environ.get("MAVLINK20")

    records, stats = read_all(path)
    # reading leaves pymavlink's global dialect alone (a live link may be using it)
    assert (mavutil.current_dialect, os.environ.get("MAVLINK20")) == (dialect, env)
    assert stats.vehicle == (2, 1)
    assert {r.src for r in records} == {(2, 1)}
    assert [r.data.roll for r in records if r.kind == "ATTITUDE"] == pytest.approx([0.2] * 10)
    assert stats.messages_used == {"ATTITUDE": 10, "HEARTBEAT": 6}
    assert stats.other_sources == {"255/190": 10, "1/1": 13, "1/191": 10}

    records, stats = read_all(path, vehicle=(1, 1))
    assert stats.vehicle == (1, 1) and {r.src for r in records} == {(1, 1)}
    assert [r.data.roll for r in records if r.kind == "ATTITUDE"] == pytest.approx([0.1] * 10)
    assert stats.other_sources == {"255/190": 10, "2/1": 16, "1/191": 10}
    assert stats.messages_bad == 0 and stats.messages_total == len(entries)


def test_tlog_clock_step_back_is_clamped_and_noted(tmp_path):
    times = [T0_US, T0_US + 100_000, T0_US + 200_000, T0_US + 50_000, T0_US + 300_000]
    entries = [(t, frame(1, 1, attitude(1000 + 100 * k))) for k, t in enumerate(times)]
    entries.insert(0, (T0_US, frame(1, 1, heartbeat())))
    path = tmp_path / "step.tlog"
    path.write_bytes(tlog_bytes(entries))
    records, stats = read_all(path)
    assert [r.t_s for r in records if r.kind == "ATTITUDE"] == pytest.approx(
        [0.0, 0.1, 0.2, 0.2, 0.3])
    assert any("clamped" in n for n in stats.notes)
    assert stats.restarts == 0


def test_tlog_values_voltages_and_motor_map(tmp_path):
    def sys_status(mv):
        return lambda m: m.sys_status_encode(0, 0, 0, 500, mv, -1, -1, 0, 0, 0, 0, 0, 0)

    def servo(m):
        return m.servo_output_raw_encode(123, 0, 1100, 1200, 1300, 1400, 1500, 0, 0, 2500)

    entries = [(T0_US, frame(1, 1, heartbeat())),
               (T0_US + 1, frame(1, 1, sys_status(11_800))),
               (T0_US + 2, frame(1, 1, sys_status(0))),          # absurd: passed, counted
               (T0_US + 3, frame(1, 1, sys_status(65535))),      # "not sent": not counted
               (T0_US + 4, frame(1, 1, servo)),
               (T0_US + 5, frame(1, 1, lambda m: m.named_value_float_encode(
                   10, b"payload_kg", 0.25))),
               (T0_US + 6, frame(1, 1, lambda m: m.statustext_encode(4, b"Low Battery!")))]
    path = tmp_path / "values.bin"          # the name does not decide the format
    path.write_bytes(tlog_bytes(entries))
    records, stats = read_all(path, motor_map=(3, 1, 4, 2), pwm_range_us=(1100.0, 1900.0))
    assert [r.data.voltage_battery for r in records if r.kind == "SYS_STATUS"] == \
        [11_800, 0, 65535]
    assert stats.voltage_out_of_range == 1
    (mot,) = [r for r in records if r.kind == "MOTORS"]
    assert mot.data.raw == (1300, 1100, 1400, 1200)
    assert mot.data.norm == pytest.approx((0.25, 0.0, 0.375, 0.125))
    (nvf,) = [r for r in records if r.kind == "NAMED_VALUE_FLOAT"]
    assert nvf.data.name == "payload_kg" and nvf.data.value == pytest.approx(0.25)
    assert [r.data.text for r in records if r.kind == "STATUSTEXT"] == ["Low Battery!"]


def test_tlog_restart_is_announced_once_across_message_types(tmp_path):
    entries, t = [(T0_US, frame(1, 1, heartbeat()))], T0_US
    for tb in [8000, 8100, 8200, 300, 400]:
        t += 100_000
        entries.append((t, frame(1, 1, lambda m, tb=tb: m.system_time_encode(0, tb))))
        entries.append((t, frame(1, 1, attitude(tb))))
    path = tmp_path / "restart.tlog"
    path.write_bytes(tlog_bytes(entries))
    records, stats = read_all(path)
    kinds = [r.kind for r in records]
    assert stats.restarts == 1 and kinds.count("RESTART") == 1
    # found on SYSTEM_TIME, before the ATTITUDE of the new boot; data kept as in the file
    assert kinds[kinds.index("RESTART") + 1] == "ATTITUDE"
    assert [r.data.time_boot_ms for r in records if r.kind == "ATTITUDE"] == \
        [8000, 8100, 8200, 300, 400]


def test_position_from_gps_then_anchored_to_the_real_one(tmp_path):
    """Given GPS fixes moving north 1 m per sample, a real LOCAL_POSITION_NED with another
    origin, then a gap in it: synthesised positions follow the GPS about the first fix,
    stop while the real one is fresh, and continue on the real one's origin."""
    lat0_e7, lon0_e7 = 473_977_000, 85_455_000
    m_per_e7 = math.radians(1e-7) * mavlink_handler.EARTH_RADIUS_M

    def gpi(tb, north_m):
        lat = lat0_e7 + round(north_m / m_per_e7)
        return lambda m: m.global_position_int_encode(tb, lat, lon0_e7, 500_000, 2500,
                                                      0, 0, 0, 0)

    def lpn(tb, x):
        return lambda m: m.local_position_ned_encode(tb, x, 0.0, -2.5, 0.0, 0.0, 0.0)

    entries = [(T0_US, frame(1, 1, heartbeat()))]
    offset_m = 10.0                            # the real origin is 10 m south of the fix
    for k in range(12):
        t_us, tb = T0_US + k * 500_000, 1000 + k * 500
        entries.append((t_us, frame(1, 1, gpi(tb, float(k)))))
        if 3 <= k <= 5:                        # real position only for samples 3..5
            entries.append((t_us + 1000, frame(1, 1, lpn(tb, k + offset_m))))
    path = tmp_path / "gps.tlog"
    path.write_bytes(tlog_bytes(entries))
    records, stats = read_all(path)
    pos = [(round(r.t_s, 3), r.data.x, r.data.z) for r in records
           if r.kind == "LOCAL_POSITION_NED"]
    xs = {t: x for t, x, _ in pos}
    for k in (0, 1, 2, 3):                     # about the first fix (k = 3: before the
        assert xs[k * 0.5] == pytest.approx(k, abs=0.02)       # first real one, 1 ms later)
    for k in (3, 4, 5):                        # the real ones
        assert xs[round(k * 0.5 + 0.001, 3)] == pytest.approx(k + offset_m, abs=1e-5)
    # GPS suppressed while a real one is at most LPN_FRESH_S old (the last at 2.501 s)
    assert not any(t in xs for t in (2.0, 2.5, 3.0, 3.5))
    for k in range(8, 12):                     # the gap: on the real origin
        assert xs[k * 0.5] == pytest.approx(k + offset_m, abs=0.02)
    assert all(z == pytest.approx(-2.5) for _, _, z in pos)
    assert stats.messages_used["GLOBAL_POSITION_INT"] == 4 + 4


# --------------------------------------------------------------------------- messy inputs


@needs_tlog
def test_garbage_in_the_middle_is_skipped_and_counted(tmp_path):
    clean = TLOG.read_bytes()[:300_000]
    garbage = np.random.default_rng(3).integers(0, 256, 5000, dtype=np.uint8).tobytes()
    (tmp_path / "clean.tlog").write_bytes(clean)
    (tmp_path / "damaged.tlog").write_bytes(clean[:150_000] + garbage + clean[150_000:])
    rc, sc = read_all(tmp_path / "clean.tlog")
    rd, sd = read_all(tmp_path / "damaged.tlog")
    att_c = [r.data.time_boot_ms for r in rc if r.kind == "ATTITUDE"]
    att_d = [r.data.time_boot_ms for r in rd if r.kind == "ATTITUDE"]
    assert len(set(att_c) - set(att_d)) <= 2   # the frame hit by the garbage, at most
    assert att_d[-1] == att_c[-1]              # the rest after the damage is read
    assert sd.messages_bad > sc.messages_bad
    assert monotonic(rd) and rd[-1].t_s == pytest.approx(rc[-1].t_s)
    assert any("truncated" in n for n in sc.notes)   # cut at an arbitrary byte


@needs_tlog
def test_truncated_tlog_and_ulog(tmp_path):
    cut = tmp_path / "cut.tlog"
    cut.write_bytes(TLOG.read_bytes()[:123_457])
    records, stats = read_all(cut)
    assert records and monotonic(records)
    assert any("truncated" in n for n in stats.notes)
    if ULG.exists():
        cut = tmp_path / "cut.ulg"
        cut.write_bytes(ULG.read_bytes()[: ULG.stat().st_size // 2])
        records, stats = read_all(cut)
        assert stats.format == "ulog" and stats.messages_bad == 1
        assert 0 < sum(r.kind == "ATTITUDE" for r in records) < 622
        assert any("truncated" in n for n in stats.notes)


@pytest.mark.parametrize("name, content", [
    ("random.tlog", np.random.default_rng(5).integers(0, 256, 20_000,
                                                      dtype=np.uint8).tobytes()),
    ("empty.tlog", b""),
    ("notes.ulg", "flight notes\nline two\n".encode() * 50),
    ("zeros.mcap", bytes(4096)),
])
def test_not_a_log_raises_one_line_naming_the_file(tmp_path, name, content):
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(LogError) as err:
        open_log(path)
    msg = str(err.value)
    assert "\n" not in msg and name in msg
    assert isinstance(err.value, ConfigError)


def test_tlog_framing_without_any_valid_message_raises(tmp_path):
    junk = bytearray(frame(1, 1, heartbeat(), v1=True))
    junk[-1] ^= 0xFF                           # bad CRC
    path = tmp_path / "badcrc.tlog"
    path.write_bytes(tlog_bytes([(T0_US, bytes(junk)), (T0_US + 1, bytes(junk))]))
    with pytest.raises(LogError, match="badcrc.tlog.*no valid MAVLink"):
        open_log(path)


def test_missing_file_and_directory_raise(tmp_path):
    with pytest.raises(LogError, match="nothere.tlog: no such file"):
        open_log(tmp_path / "nothere.tlog")
    (tmp_path / "dir.tlog").mkdir()
    with pytest.raises(LogError, match="dir.tlog: is a directory"):
        open_log(tmp_path / "dir.tlog")
    with pytest.raises(ConfigError, match="motor_map"):
        open_log(tmp_path / "nothere.tlog", motor_map=(1, 1, 2, 3))


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0,
                    reason="root reads any file")
def test_unreadable_file_raises(tmp_path):
    path = tmp_path / "secret.tlog"
    path.write_bytes(b"x" * 100)
    path.chmod(0)
    with pytest.raises(LogError, match="secret.tlog: Permission denied"):
        open_log(path)


@needs_ulog
def test_format_is_detected_by_content(tmp_path):
    renamed = tmp_path / "flight.tlog"
    renamed.write_bytes(ULG.read_bytes())
    assert logsource.detect_format(renamed) == "ulog"


@pytest.mark.parametrize("which", ["tlog", "ulog"])
def test_records_feed_the_telemetry_assembler(which, dronekit, px4):
    """The data fields are the ones link.TelemetryAssembler reads: every ATTITUDE gives a
    Measurement, given a fresh assembler at each RESTART (its time_boot_ms check would
    otherwise reject the whole new boot until it passes the old one)."""
    from companion.link.telemetry import TelemetryAssembler
    records = (dronekit if which == "tlog" else px4)[0]
    asm, meas, rejected = TelemetryAssembler(), [], 0

    def refused(a) -> int:
        # samples refused ("attitude ..." kinds); one that starts a new time line is
        # taken (counted in timeline_resets)
        return sum(v for k, v in a.rejected.items() if k.startswith("attitude"))
    for r in records:
        if r.kind == "RESTART":
            rejected += refused(asm)
            asm = TelemetryAssembler()
        elif r.kind in ("ATTITUDE", "LOCAL_POSITION_NED", "BATTERY_STATUS", "SYS_STATUS",
                        "NAMED_VALUE_FLOAT"):
            m = asm.on_message(r.kind, r.data)
            if m is not None:
                meas.append(m)
    rejected += refused(asm)
    n_att = sum(r.kind == "ATTITUDE" for r in records)
    # a few at most: the samples a time-line change costs (link.TIMELINE_SWITCH per gap
    # longer than link.MAX_SAMPLE_GAP_S, where the assembler has that rule)
    assert len(meas) == n_att - rejected and rejected <= 10
    volts = np.array([m.voltage_v for m in meas])
    assert np.nanmin(volts) > 3.0 and np.nanmax(volts) < 60.0
    with_pos = sum(np.isfinite(m.x[0]) for m in meas)
    assert with_pos > 0


# --------------------------------------------------------------------------- framing
#
# The tlog framer (companion.logs.tlog) held against plain pymavlink (mavutil's own tlog
# reader) where the records frame, and against the clean log where damage broke them.


def tlog_events_of(path: Path, vehicle=(1, 1)) -> list:
    return list(tlog.tlog_events(path.read_bytes(), vehicle))


def same(a, b) -> bool:
    """Equal values of the same types; floats bit for bit (NaN, -0.0 included)."""
    if type(a) is not type(b):
        return False
    if type(a) is float:
        return struct.pack("<d", a) == struct.pack("<d", b)
    if type(a) in (list, tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if type(a) is dict:
        return list(a) == list(b) and all(same(a[k], b[k]) for k in a)
    return a == b


def fields_of(msg) -> tuple:
    """A pymavlink message's values in its fieldnames order."""
    return tuple(getattr(msg, f) for f in msg.get_fieldnames())


class _Bad:
    """A frame pymavlink's decode refuses, as a BAD_DATA."""

    def __init__(self, frame: bytes):
        self.frame = frame

    def get_type(self) -> str:
        return "BAD_DATA"

    def get_msgbuf(self) -> bytes:
        return self.frame


def decoded_entries(entries, size: int | None = None) -> list:
    """The messages of tlog_bytes(entries) (cut to `size` bytes) by pymavlink's public
    decode, frame by frame (the reference where the framing is known): each message
    stamped with its record's time, a frame the decode refuses as a BAD_DATA."""
    mav = mav2().MAVLink(None)
    out, end = [], 0
    for t, f in entries:
        end += 8 + len(f)
        if size is not None and end > size:
            break
        try:
            m = mav.decode(bytearray(f))
            m._timestamp = t * 1e-6
        except Exception:           # noqa: BLE001 - what pymavlink refuses
            m = _Bad(f)
        out.append(m)
    return out


def assert_framing_is_pymavlinks(path: Path, vehicle=(1, 1), ref=None) -> Counter:
    """For a tlog whose records all frame (whole, or bad records that are whole frames,
    or a cut last record): every event of the framer against plain pymavlink's messages,
    one for one: the same types, times and sources, BAD_DATA where pymavlink has one;
    the vehicle's decoded messages equal field by field (the numeric types as the tuple
    of pymavlink's values, bit for bit), the others reduced to their time_boot_ms (the
    vehicle's) or to nothing (other sources). The cut tail, which pymavlink keeps in its
    buffer, is the framer's last bad event. `ref`: the messages expected (default:
    those plain pymavlink reads)."""
    ref = plain_pymavlink_messages(path) if ref is None else ref
    got = tlog_events_of(path, vehicle)
    if got and got[-1][0] == tlog.BAD and got[-1][3].startswith("file ends"):
        got = got[:-1]
    assert len(got) == len(ref)
    how = Counter()
    for i, (g, m) in enumerate(zip(got, ref)):
        if g[0] == tlog.BAD:
            assert m.get_type() == "BAD_DATA" and g[2] == len(m.get_msgbuf()), (i, g)
            how["bad"] += 1
            continue
        src = (m.get_srcSystem(), m.get_srcComponent())
        if g[0].startswith("UNKNOWN_"):
            # pymavlink's message of an unknown id has no header (source 0/0); the
            # framer keeps the frame's
            assert (g[0], g[1], g[3]) == (m.get_type(), m._timestamp, tlog._NO_STAMP)
            how["unknown"] += 1
            continue
        assert (g[0], g[1], g[2]) == (m.get_type(), m._timestamp, src), (i, g, m)
        msg = g[3]
        if msg is None:
            assert src != vehicle
            how["other source"] += 1
        elif msg is tlog._NO_STAMP:
            assert "time_boot_ms" not in m.get_fieldnames()
            how["no stamp"] += 1
        elif isinstance(msg, tlog._Stamp):
            assert g[0] not in DECODED and msg.time_boot_ms == m.time_boot_ms
            how["stamp"] += 1
        elif type(msg) is tuple:
            assert g[0] in DECODED and same(msg, fields_of(m)), (i, g[0], msg, fields_of(m))
            how["values"] += 1
        else:
            assert same(msg.to_dict(), m.to_dict())
            how["decoded"] += 1
    return how


@needs_tlog
def test_framing_of_the_dronekit_log_is_pymavlinks():
    how = assert_framing_is_pymavlinks(TLOG)
    assert how["bad"] > 1000 and how["other source"] > 1000
    assert how["stamp"] > 10_000 and how["no stamp"] > 10_000
    assert how["values"] > 10_000 and how["decoded"] > 10


def _mixed_frames(rng):
    """(t_us, frame) of two systems, MAVLink 1 and 2, decoded and counted types (one with
    a char field), short MAVLink 1 frames after MAVLink 2 frames, signed frames and an
    id the dialect does not know."""
    mod = mav2()
    veh = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mod.MAVLink(None, srcSystem=255, srcComponent=0)
    signer = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(range(1, 33))
    signer.signing.sign_outgoing = True
    signer.signing.link_id = 1
    signer.signing.timestamp = 1
    out, t = [], T0_US
    for k in range(300):
        t += 10_000
        tb = 10 * k
        v1 = bool(k % 7 == 3)
        out.append((t, mod.MAVLink_attitude_message(tb, 0.1 * rng.normal(), 0.0, 0.0, 0.0, 0.0,
                                                    0.0).pack(veh, force_mavlink1=v1)))
        out.append((t, mod.MAVLink_scaled_pressure_message(tb, 1000.0, 0.0, 2000, 0)
                    .pack(veh, force_mavlink1=not v1)))
        out.append((t, mod.MAVLink_raw_imu_message(1000 * tb, 1, 2, 3, 4, 5, 6, 7, 8, 9)
                    .pack(veh)))
        if k % 10 == 0:
            out.append((t, mod.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(gcs)))
            out.append((t, mod.MAVLink_sys_status_message(0, 0, 0, 0, 11800, -1, -1, 0, 0,
                                                          0, 0, 0, 0).pack(veh)))
            out.append((t, mod.MAVLink_param_request_list_message(1, 1)
                        .pack(gcs, force_mavlink1=True)))
        if k % 25 == 5:
            out.append((t, mod.MAVLink_attitude_message(tb, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
                        .pack(signer)))
        if k % 40 == 7:        # an id the dialect does not know, with a valid-looking frame
            payload = bytes(5)
            hdr = bytes([0xFD, len(payload), 0, 0, k % 256, 1, 1]) + (60_001).to_bytes(3, "little")
            out.append((t, hdr + payload + b"\x12\x34"))
        if k % 50 == 9:
            out.append((t, mod.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(veh)))
        if k % 10 == 4:        # a type with a char field: pymavlink's decode
            out.append((t, mod.MAVLink_statustext_message(6, b"step %d" % k)
                        .pack(veh, force_mavlink1=bool(k % 20 == 4))))
    return out


def test_framing_of_whole_and_cut_tlogs_is_pymavlinks(tmp_path):
    # Given mixed logs (signed frames, an unknown id, MAVLink 1 and 2, two systems) and
    # numeric ones (zero-truncated payloads, float32 specials), whole and cut, when
    # framed, then the events are the written frames as pymavlink's decode reads them,
    # one for one.
    rng = np.random.default_rng(29)
    total = Counter()
    for name, entries in (("mixed", _mixed_frames(rng)),
                          ("numeric", numeric_frames(np.random.default_rng(41)))):
        data = tlog_bytes(entries)
        cut = int(rng.integers(20, len(data)))
        for case, content, size in ((name, data, None), (f"{name}-cut", data[:cut], cut)):
            f = tmp_path / f"{case}.tlog"
            f.write_bytes(content)
            try:
                total += assert_framing_is_pymavlinks(f, ref=decoded_entries(entries, size))
            except AssertionError as exc:
                raise AssertionError(f"{case}: {exc}") from None
    assert total["bad"] == 0 and total["stamp"] > 500 and total["values"] > 1000
    assert total["decoded"] > 20 and total["no stamp"] > 500 and total["other source"] > 100
    assert total["unknown"] > 5


def _spans(entries) -> list[tuple[int, int]]:
    """(start, end) byte span of each record of tlog_bytes(entries)."""
    out, p = [], 0
    for _, f in entries:
        out.append((p, p + 8 + len(f)))
        p += 8 + len(f)
    return out


def _damage(data: bytes, spans, rng, kind: str, k: int):
    """(damaged bytes, the spans of the records the damage left whole, moved to where
    they are in the damaged bytes)."""
    if kind == "flip":
        b = bytearray(data)
        hit = set(int(p) for p in rng.integers(0, len(b), 1 + 3 * k))
        for p in hit:
            b[p] ^= int(rng.integers(1, 256))
        return bytes(b), [s for s in spans if not any(s[0] <= p < s[1] for p in hit)]
    i = int(rng.integers(0, len(data) - 200))
    m = int(rng.integers(1, 40 * k + 2))
    if kind == "garbage":
        junk = rng.integers(0, 256, m, dtype=np.uint8).tobytes()
        return data[:i] + junk + data[i:], \
            [s for s in spans if s[1] <= i] + [(a + m, b + m) for a, b in spans if a >= i]
    return data[:i] + data[i + m:], \
        [s for s in spans if s[1] <= i] + [(a - m, b - m) for a, b in spans if a >= i + m]


def test_framer_on_damaged_tlogs_reads_every_record_left_whole(tmp_path):
    # Given a mixed log with bytes flipped, garbage inserted or bytes lost, when framed,
    # then the events tile the file (each byte in one record or one bad part), every
    # record the damage left whole is read where it is, and every frame read is one of
    # the log's (the damage invents none; a signature, outside the CRC, may be hit).
    rng = np.random.default_rng(31)
    entries = _mixed_frames(rng)
    data = tlog_bytes(entries)
    def signed_part(f: bytes) -> bytes:          # the frame without its signature
        return f[:(10 if f[0] == 0xFD else 6) + f[1] + 2]
    frames_of_log = {signed_part(f) for _, f in entries}
    table = tlog._table(tlog._mavlink2_module(), DECODED)
    checked = 0
    for kind in ("flip", "garbage", "lost"):
        for k in range(8):
            damaged, whole = _damage(data, _spans(entries), rng, kind, k)
            events = list(tlog.frames(damaged, table))
            assert events[0][0] == 0 and events[-1][1] == len(damaged)
            assert all(a[1] == b[0] for a, b in zip(events, events[1:]))
            valid = {(e[0], e[1]) for e in events if e[2] is not None}
            assert set(whole) <= valid, (kind, k, sorted(set(whole) - valid)[:3])
            crc_valid = [(e[0], e[1]) for e in events if e[2] is not None and e[2][7]]
            assert all(signed_part(damaged[a + 8:b]) in frames_of_log for a, b in crc_valid)
            assert sum(e[2] is None for e in events) >= (kind != "flip")
            checked += len(whole)
    assert checked > 20_000


# --------------------------------------------------------------------------- values decode
#
# The vehicle's messages of the numeric types replay converts are decoded by the tlog
# reader itself (tlog._value_decoders: pymavlink's struct, field order and
# zero-extension, no message object), held against plain pymavlink above
# (assert_framing_is_pymavlinks: message by message, field by field) and here by the
# records against those of pymavlink's message objects.

NUMERIC_TYPES = {"ATTITUDE", "LOCAL_POSITION_NED", "BATTERY_STATUS", "SYS_STATUS", "HEARTBEAT",
                 "GLOBAL_POSITION_INT", "SERVO_OUTPUT_RAW"}
FLOAT32_SPECIALS = [0.0, -0.0, math.nan, math.inf, -math.inf, 1e-40, -3.4e38, 1.0 / 3.0]
INT_RANGES = {"uint8_t": (0, 2**8), "int8_t": (-2**7, 2**7), "uint16_t": (0, 2**16),
              "int16_t": (-2**15, 2**15), "uint32_t": (0, 2**32), "int32_t": (-2**31, 2**31),
              "uint64_t": (0, 2**64), "int64_t": (-2**63, 2**63)}


def plain_pymavlink_messages(path: Path) -> list:
    """The messages of a tlog (BAD_DATA included) as plain pymavlink reads them:
    mavutil.mavlink_connection and recv_match, MAVLink 2 dialect (it reads MAVLink 1
    frames too); pymavlink's global state is restored after."""
    from pymavlink import mavutil
    saved, env = mavutil.current_dialect, os.environ.get("MAVLINK20")
    os.environ["MAVLINK20"] = "1"
    try:
        mavutil.set_dialect("ardupilotmega")
        conn = mavutil.mavlink_connection(str(path), robust_parsing=True)
        msgs = []
        while True:
            m = conn.recv_match()
            if m is None:
                break
            msgs.append(m)
        conn.close()
    finally:
        if env is None:
            del os.environ["MAVLINK20"]
        else:
            os.environ["MAVLINK20"] = env
        mavutil.set_dialect(saved)
    return msgs


def _random_value(ftype: str, rng, zero_p: float):
    if rng.random() < zero_p:
        return 0.0 if ftype in ("float", "double") else 0
    if ftype in ("float", "double"):
        if rng.random() < 0.2:
            return FLOAT32_SPECIALS[int(rng.integers(len(FLOAT32_SPECIALS)))]
        return float(rng.normal() * 10.0 ** int(rng.integers(-6, 7)))
    lo, hi = INT_RANGES[ftype]
    return int(rng.integers(lo, hi, dtype=np.uint64 if hi > 2**63 else np.int64))


def random_message(cls, rng, zero_p: float = 0.3):
    """A message of cls with random values (zeros often: trailing zero bytes that MAVLink
    2 truncates), arrays as lists."""
    values = []
    for f, ftype in zip(cls.fieldnames, cls.fieldtypes):
        n = cls.array_lengths[cls.ordered_fieldnames.index(f)]
        values.append([_random_value(ftype, rng, zero_p) for _ in range(n)] if n
                      else _random_value(ftype, rng, zero_p))
    return cls(*values)


def numeric_frames(rng, n_steps: int = 120) -> list:
    """(t_us, frame): every numeric decoded type from the vehicle (1/1), MAVLink 1 and 2
    (payloads zero-truncated), some signed, some from a GCS (255/190); time_boot_ms
    increasing so that no restart is seen."""
    mod = mav2()
    veh = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    gcs = mod.MAVLink(None, srcSystem=255, srcComponent=190)
    signer = mod.MAVLink(None, srcSystem=1, srcComponent=1)
    signer.signing.secret_key = bytes(range(1, 33))
    signer.signing.sign_outgoing = True
    signer.signing.timestamp = 1
    classes = [c for c in mod.mavlink_map.values() if c.msgname in NUMERIC_TYPES]
    out, t = [], T0_US
    for k in range(n_steps):
        for cls in classes:
            t += 1000
            m = random_message(cls, rng)
            if "time_boot_ms" in cls.fieldnames:
                m.time_boot_ms = 1000 + 10 * k
            if cls.msgname == "SERVO_OUTPUT_RAW" and k % 3:
                m.port = 0                          # motors, mostly
            r = rng.random()
            if r < 0.1:
                out.append((t, m.pack(signer)))
            elif r < 0.2:
                out.append((t, m.pack(gcs, force_mavlink1=bool(k % 2))))
            else:
                out.append((t, m.pack(veh, force_mavlink1=r < 0.45)))
    return out


def damaged_cases(data: bytes, rng, n: int = 6) -> dict:
    cases = {"whole": data}
    for k in range(n):
        b = bytearray(data)
        for pos in rng.integers(0, len(b), 1 + 2 * k):
            b[pos] ^= int(rng.integers(1, 256))
        cases[f"flip{k}"] = bytes(b)
        i = int(rng.integers(0, len(data)))
        cases[f"garbage{k}"] = data[:i] + rng.integers(0, 256, 30 * k + 1,
                                                       dtype=np.uint8).tobytes() + data[i:]
        cases[f"cut{k}"] = data[:int(rng.integers(20, len(data)))]
    return cases


def test_values_decoders_cover_the_numeric_types():
    mod = mav2()
    dec = tlog._value_decoders(mod, DECODED)
    assert {mod.mavlink_map[k].msgname for k in dec} == NUMERIC_TYPES
    t = numeric_frames(np.random.default_rng(1), 3)
    truncated = [f for _, f in t if f[0] == 0xFD and f[7] in dec and
                 f[1] < mod.mavlink_map[f[7]].unpacker.size]
    assert truncated                                # zero-truncated payloads are made


def _canon_records(records) -> list:
    return [(r.t_s, r.src, r.kind, type(r.data), vars(r.data)) for r in records]


def assert_same_records(a, b):
    ca, cb = _canon_records(a), _canon_records(b)
    assert len(ca) == len(cb)
    for i, (x, y) in enumerate(zip(ca, cb)):
        assert x[1:4] == y[1:4] and same(x[0], y[0]) and same(x[4], y[4]), (i, x, y)


def _read_through_pymavlink_messages(path: Path, monkeypatch, **kwargs):
    """read_all with the values decode off: the vehicle's messages decoded by pymavlink
    and converted from its message objects (the handler's general path)."""
    with monkeypatch.context() as mp:
        mp.setattr(tlog, "_value_decoders", lambda mod, wanted: {})
        mp.setattr(tlog, "_TABLES", {})
        return read_all(path, **kwargs)


@pytest.mark.parametrize("source", ["numeric", "dronekit"])
def test_tlog_records_are_those_of_pymavlinks_messages(tmp_path, monkeypatch, source):
    # Given tlogs (made-up and damaged, the dronekit log), when read with the values
    # decode and with pymavlink's message objects, then the records (values bit for bit,
    # types, order) and every count and note are the same.
    rng = np.random.default_rng(43)
    if source == "dronekit":
        if not TLOG.exists():
            pytest.skip("shared fixture missing")
        cases = {"dronekit": TLOG.read_bytes()}
        cases["cut"] = cases["dronekit"][:400_000]
    else:
        cases = damaged_cases(tlog_bytes(numeric_frames(rng)), rng, 4)
    for name, content in cases.items():
        f = tmp_path / f"{name}.tlog"
        f.write_bytes(content)
        for kwargs in ({}, {"motor_map": (3, 1, 4, 2), "pwm_range_us": (1100.0, 1900.0)}):
            got, st = read_all(f, **kwargs)
            ref, rst = _read_through_pymavlink_messages(f, monkeypatch, **kwargs)
            assert_same_records(got, ref)
            assert vars(st) == vars(rst), name


def test_tlog_records_hold_plain_pymavlinks_fields(tmp_path):
    # Given a made-up tlog (no GPS position: every LOCAL_POSITION_NED is a real one),
    # when read, then each record holds the fields of the vehicle's message of that type
    # plain pymavlink reads, in order: the pass-through fields bit for bit, MOTORS the
    # mapped servo outputs and their normalised values (logsource.normalise_pwm).
    rng = np.random.default_rng(47)
    frames = [(t, f) for t, f in numeric_frames(rng) if f[7 if f[0] == 0xFD else 5] != 33]
    path = tmp_path / "fields.tlog"
    path.write_bytes(tlog_bytes(frames))
    motor_map, pwm = (2, 4, 1, 3), (1000.0, 2000.0)
    records, stats = read_all(path, motor_map=motor_map, pwm_range_us=pwm)
    plain = [m for m in plain_pymavlink_messages(path) if m.get_type() != "BAD_DATA"
             and (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)]
    expected = []
    for m in plain:
        kind = m.get_type()
        if kind == "SERVO_OUTPUT_RAW":
            if m.port == 0:
                raw = tuple(getattr(m, f"servo{c}_raw") for c in motor_map)
                expected.append(("MOTORS", {"norm": tuple(float(v) for v in
                                                          logsource.normalise_pwm(raw, pwm)),
                                            "raw": raw}))
        elif kind in logsource.KIND_FIELDS:
            d = {f: getattr(m, f) for f in logsource.KIND_FIELDS[kind]}
            expected.append((kind, d))
    got = [(r.kind, vars(r.data)) for r in records]
    assert len(got) == len(expected) > 500
    for g, e in zip(got, expected):
        assert g[0] == e[0] and same(g[1], e[1]), (g, e)
    assert stats.messages_bad == 0 and stats.restarts == 0
    assert stats.messages_used["SERVO_OUTPUT_RAW"] == sum(k == "MOTORS" for k, _ in expected)


def test_normalised_pwm_of_ints_is_normalise_pwm():
    rng = np.random.default_rng(53)
    for lo, hi in [(1000.0, 2000.0), (1100.0, 1900.0), (0.0, 1.0), (900.5, 2100.25)]:
        for _ in range(200):
            n = 4 if rng.random() < 0.8 else int(rng.integers(1, 9))
            raw = tuple(int(v) for v in rng.integers(0, 65536, n))
            if rng.random() < 0.5:
                raw = tuple(int(v) for v in rng.integers(int(lo) - 5, int(hi) + 5, n))
            ref = tuple(float(v) for v in logsource.normalise_pwm(raw, (lo, hi)))
            assert same(records_mod.normalise_pwm_ints(raw, (lo, hi)), ref), (raw, lo, hi)


# --------------------------------------------------------------------------- MCAP records


def _mcap_reference(path: Path, vehicle=(1, 1)) -> tuple[list, int, Counter]:
    """(records as (t_s, kind, fields), bad messages, used by type/topic) of an MCAP log
    without restarts, GPS positions or clock steps, by mcap's own reader, json.loads
    and the conversions written out plainly (JSON null = NaN; /measurement through
    frames.ned_from_paper_state, numpy)."""
    from mcap.reader import make_reader
    from companion.link.telemetry import frames

    def nan(v):
        if v is None:
            return math.nan
        return [nan(x) for x in v] if isinstance(v, list) else v

    out, bad, used = [], 0, Counter()
    with path.open("rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            t, topic = msg.log_time / 1e9, ch.topic
            if not (topic.startswith("/mavlink/") or topic in ("/command", "/measurement",
                                                               "/applied")):
                continue
            try:
                d = json.loads(msg.data)
                assert type(d) is dict
            except (ValueError, AssertionError):
                bad += 1
                continue
            kind = topic[9:]
            try:
                if kind in logsource.KIND_FIELDS and kind not in ("MOTORS", "COMMAND",
                                                                  "RESTART"):
                    fields = {f: nan(d[f]) for f in logsource.KIND_FIELDS[kind]}
                    for f in ("voltages", "controls"):
                        if f in fields:
                            fields[f] = list(fields[f])
                    for f in ("name", "text"):
                        if f in fields:
                            fields[f] = str(fields[f]).rstrip("\x00")
                    out.append((t, kind, fields))
                elif topic == "/command":
                    u = tuple(float(math.nan if x is None else x) for x in d["u_pwm"])
                    assert len(u) == 4
                    tu = d["time_usec"]
                    out.append((t, "COMMAND", {"u_pwm": u,
                                               "time_usec": math.nan if tu is None else tu}))
                elif topic == "/measurement":
                    x = np.array([math.nan if v is None else float(v)
                                  for v in d["x_paper_noisy"]])
                    assert x.shape == (12,)
                    pos, vel, att, rates = (a.tolist() for a in frames.ned_from_paper_state(x))
                    tb = int(round(float(d["t_s"]) * 1000.0))
                    v = math.nan if d.get("voltage_v") is None else float(d["voltage_v"])
                    for p in d.get("payload_kg") or ():
                        if p is not None:
                            out.append((t, "NAMED_VALUE_FLOAT", {"name": "payload_kg",
                                                                 "value": float(p)}))
                    out.append((t, "LOCAL_POSITION_NED", dict(
                        time_boot_ms=tb, x=pos[0], y=pos[1], z=pos[2], vx=vel[0], vy=vel[1],
                        vz=vel[2])))
                    out.append((t, "BATTERY_STATUS", {
                        "voltages": battery_voltages_mv(v)}))
                    out.append((t, "ATTITUDE", dict(
                        time_boot_ms=tb, roll=att[0], pitch=att[1], yaw=att[2],
                        rollspeed=rates[0], pitchspeed=rates[1], yawspeed=rates[2])))
                elif topic == "/applied":
                    norm = tuple(math.nan if x is None else float(x) for x in d["controls"])
                    raw = tuple(math.nan if x is None else float(x) for x in d["u_pwm"])
                    assert len(norm) == len(raw) == 4
                    out.append((t, "MOTORS", {"norm": norm, "raw": raw}))
                else:
                    continue                # a MAVLink type replay does not convert
            except (KeyError, TypeError, ValueError, AssertionError):
                bad += 1
                continue
            used[kind if topic.startswith("/mavlink/") else topic] += 1
    return out, bad, used


def _odd_mcap(path: Path, rng) -> None:
    """This project's topics with what other writers might put in them: keys reordered,
    extra keys (nested lists, nulls), nulls and ints in the fields, missing fields, odd
    types, plus the SITL's topics."""
    log = McapLog(path, flush_s=0.0 if rng.random() < 0.5 else 0.5)
    att_f = logsource.KIND_FIELDS["ATTITUDE"]
    lpn_f = logsource.KIND_FIELDS["LOCAL_POSITION_NED"]
    for k in range(300):
        t, tb = 0.01 * k, 1000 + 10 * k
        att = {f: float(rng.normal()) for f in att_f}
        lpn = {f: float(rng.normal()) for f in lpn_f}
        att["time_boot_ms"] = lpn["time_boot_ms"] = tb
        r = k % 17
        if r == 1:
            att["roll"] = math.nan                  # written as null
        elif r == 2:
            att = dict(reversed(list(att.items())))
        elif r == 3:
            att["extra"] = [1, [None, [2.5]], None]
        elif r == 4:
            del att["yaw"]                          # bad
        elif r == 5:
            lpn["x"], lpn["vy"], lpn["z"] = None, math.inf, 3
        elif r == 6:
            att["pitch"] = "0.5"
        elif r == 7:
            att["note"] = "null [["
        log.log("/mavlink/LOCAL_POSITION_NED", t, lpn)
        log.log("/mavlink/ATTITUDE", t, att)
        ctl = [0.5, 0.25, math.nan if r == 8 else 0.75, 1.0, 0.0, 0.0, 0.0, 0.0]
        act = {"time_usec": 1000 * tb, "group_mlx": 0, "controls": ctl}
        if r == 9:
            act = {"group_mlx": 0, "controls": ctl}  # bad
        log.log("/mavlink/ACTUATOR_CONTROL_TARGET", t, act)
        cmd = {"t_s": t, "time_usec": 1000 * tb, "u_pwm": [0.02, 0.021, 0.022, 0.023],
               "controls": [0.4] * 4, "ref_pos_m": [0.0, 0.0, 1.0]}
        if r == 10:
            cmd["u_pwm"] = [None, None, None, None] if k % 2 else [0.02, None, 1, 0.02]
        elif r == 11:
            cmd["u_pwm"] = [0.02] * 3               # bad
        elif r == 12:
            cmd["time_usec"] = None
        log.log("/command", t, cmd)
        log.log("/estimate", t, {"t_s": t, "x_hat": [0.0] * 12})
        x = rng.normal(size=12)
        x[rng.integers(0, 12)] = math.nan if r in (13, 14) else x[0]
        meas = {"t_s": t, "x_paper_noisy": x, "voltage_v": math.nan if r == 15 else 12.1}
        if r == 16:
            meas["payload_kg"] = [0.2, None]
        log.log("/measurement", t, meas)
        log.log("/applied", t, {"t_s": t, "u_pwm": [0.03] * 4,
                                "controls": [0.6, 0.6, math.nan, 0.6], "source": "companion"})
        if k % 10 == 0:
            log.log("/mavlink/BATTERY_STATUS", t, {"id": 0, "time_boot_ms": tb, "voltages":
                                                   [12000 + k, 65535, None] + [65535] * 7,
                                                   "voltages_ext": [0, 0, 0, 0]})
            log.log("/mavlink/SYS_STATUS", t, {"voltage_battery": 11000 if k else None,
                                               "load": 0})
            log.log("/mavlink/SYSTEM_TIME", t, {"time_unix_usec": 0, "time_boot_ms": tb})
            log.log("/mavlink/NAMED_VALUE_FLOAT", t, {"time_boot_ms": tb, "name": "payload_kg",
                                                      "value": 0.1})
            log.log("/mavlink/STATUSTEXT", t, {"severity": 1, "text": "hi\x00", "id": 0,
                                               "chunk_seq": 0})
            log.log("/mavlink/HEARTBEAT", t, {"type": 2, "autopilot": 3, "base_mode": 0})
    log.close()


def _raw_mcap(path: Path) -> None:
    """Payloads no McapLog writes: JSON that is not an object, cut, with extra data,
    NaN / Infinity literals, non-ASCII and invalid UTF-8, duplicate keys."""
    from mcap.writer import Writer
    att = b'"roll":0.1,"pitch":0,"yaw":0,"rollspeed":0,"pitchspeed":0,"yawspeed":0'
    payloads = [b'{"time_boot_ms":1,' + att + b'}', b'{"time_boot_ms":2,' + att + b'} ',
                b'{"time_boot_ms":3,"roll":0.1', b'[1,2]', b'', b'\xef\xbb\xbf{"a":1}',
                b'{"time_boot_ms":4,' + att.replace(b"0.1", b"NaN") + b'}',
                b'{"time_boot_ms":5,' + att.replace(b"0.1", b"1e999") + b'}',
                b'{"time_boot_ms":6,' + att + b'}{}',
                b'{"time_boot_ms":7,' + att.replace(b"0.1", b'"\xc3\xa9"') + b'}',
                b'{"time_boot_ms":8,' + att.replace(b"0.1", b'"\xc3"') + b'}',
                b'{"time_boot_ms":9,"time_boot_ms":10,' + att + b'}',
                b'{"time_boot_ms":11,' + att + b',"x":[[[[1]]]]}']
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        chans = [w.register_channel(topic=t, message_encoding="json", schema_id=sid)
                 for t in ("/mavlink/ATTITUDE", "/command", "/measurement")]
        for i, p in enumerate(payloads):
            w.add_message(channel_id=chans[0], log_time=i * 1000, publish_time=0, data=p)
            w.add_message(channel_id=chans[1], log_time=i * 1000, publish_time=0,
                          data=b'{"u_pwm":[0.02,0.02,null,0.02],"time_usec":5}' if i % 2
                          else b'{"u_pwm":[0.02,"a",0.02,0.02],"time_usec":5}')
            w.add_message(channel_id=chans[2], log_time=i * 1000, publish_time=0,
                          data=b'{"t_s":0.01,"x_paper_noisy":[0.1,null,0.2,0,0,0,0,0,0,0,0,3.5],'
                          b'"voltage_v":12.1,"payload_kg":[0.2]}' if i % 3 else
                          b'{"t_s":0.01,"x_paper_noisy":[0.1,0.2],"voltage_v":null}')
        w.finish()


@pytest.mark.parametrize("which", ["odd", "raw"])
def test_mcap_records_are_what_mcaps_reader_holds(tmp_path, which):
    # Given MCAP logs with the project's topics written as other writers might (keys
    # reordered, extra keys, nulls, ints, strings, missing fields, bad JSON), when read,
    # then the records are the ones made plainly from what mcap's own reader and
    # json.loads give, values bit for bit and fields in KIND_FIELDS order, and the bad
    # and used counts agree.
    path = tmp_path / f"{which}.mcap"
    if which == "odd":
        _odd_mcap(path, np.random.default_rng(59))
    else:
        _raw_mcap(path)
    records, stats = read_all(path)
    ref, bad, used = _mcap_reference(path)
    got = [(r.t_s, r.kind, vars(r.data)) for r in records]
    assert len(got) == len(ref) > 10
    for g, e in zip(got, ref):
        assert g[:2] == e[:2] and same(g[2], e[2]), (g, e)
        assert list(g[2]) == list(logsource.KIND_FIELDS[g[1]])
    assert stats.messages_bad == bad > 3
    assert stats.messages_used == dict(used)
    assert stats.restarts == 0 and not any("damaged" in n for n in stats.notes)


def test_heartbeat_scan_finds_the_heartbeats_plain_pymavlink_reads(tmp_path):
    # Given heartbeats of several sources, MAVLink 1 and 2 (zero-truncated payloads:
    # type and autopilot 0), signed, among other frames, when the vehicle selection
    # scans the raw bytes, then it finds each heartbeat plain pymavlink reads, in the
    # order of a search per frame head (MAVLink 1, then MAVLink 2 by length).
    mod = mav2()
    rng = np.random.default_rng(67)
    entries, t = [], T0_US
    senders = [mod.MAVLink(None, srcSystem=s, srcComponent=c)
               for s, c in ((1, 1), (2, 1), (255, 190), (1, 191))]
    senders[1].signing.secret_key = bytes(range(32))
    senders[1].signing.sign_outgoing = True
    for k in range(200):
        t += 5000
        snd = senders[int(rng.integers(len(senders)))]
        hb = mod.MAVLink_heartbeat_message(int(rng.choice([0, 2, 6, 18])),
                                           int(rng.choice([0, 3])), 0, 0,
                                           int(rng.integers(0, 2)), 3 * int(rng.integers(0, 2)))
        entries.append((t, hb.pack(snd, force_mavlink1=bool(rng.random() < 0.3)
                                   and snd is not senders[1])))
        entries.append((t, random_message(mod.MAVLink_attitude_message, rng).pack(senders[0])))
    path = tmp_path / "hb.tlog"
    path.write_bytes(tlog_bytes(entries))
    hb_cls = mod.MAVLink_heartbeat_message
    with path.open("rb") as fh:
        data = fh.read()
    found = [(s, c, p[4]) for s, c, p in tlog._scan_frames(data, hb_cls.id, 9,
                                                                 hb_cls.crc_extra)]
    plain = [m for m in plain_pymavlink_messages(path) if m.get_type() == "HEARTBEAT"]
    heads = {}
    for m in plain:
        buf = m.get_msgbuf()
        heads.setdefault((0,) if buf[0] == 0xFE else (1, buf[1]), []).append(
            (m.get_srcSystem(), m.get_srcComponent(), m.type))
    assert found == [h for key in sorted(heads) for h in heads[key]]
    assert len(found) == 200 and len(heads) > 2


def _numbers_mcap(path: Path) -> None:
    """The hot topics (ATTITUDE, LOCAL_POSITION_NED, ACTUATOR_CONTROL_TARGET, /command)
    with numbers at the edges of JSON's: integers of 19 and 20 digits (the edges of 64
    bits, as fields, list items and extra keys), floats of 19-digit integer parts,
    exponents, -0, bools, big floats, nulls, and the NaN and Infinity literals other
    writers write (orjson refuses them; json reads them). This project never writes an
    integer beyond 64 bits, so none is here."""
    from mcap.writer import Writer
    edge = [b"0", b"-0", b"-0.0", b"1", b"true", b"false", b"9223372036854775807",
            b"9223372036854775808", b"-9223372036854775808", b"18446744073709551615",
            b"1234567890123456789.0", b"1e19", b"9.2e18", b"-9.3E18", b"1.5e308",
            b"0.0000000000000000000012345", b"12345678901234567890e-5", b"null", b"0.1",
            b"-2.5e-300", b"4503599627370497", b"NaN", b"-Infinity"]
    att_f = logsource.KIND_FIELDS["ATTITUDE"]
    lpn_f = logsource.KIND_FIELDS["LOCAL_POSITION_NED"]

    def obj(fields, values, extra=b""):
        return b"{" + b",".join(b'"%s":%s' % (f.encode(), v) for f, v in
                                zip(fields, values)) + extra + b"}"
    with path.open("wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name="x", encoding="jsonschema", data=b"{}")
        chans = {t: w.register_channel(topic=t, message_encoding="json", schema_id=sid)
                 for t in ("/mavlink/ATTITUDE", "/mavlink/LOCAL_POSITION_NED",
                           "/mavlink/ACTUATOR_CONTROL_TARGET", "/command")}
        k = 0
        for i, e in enumerate(edge):
            for j in range(8):
                tb = b"%d" % (1000 + 10 * k)
                vals = [b"0.125"] * 7
                vals[0] = tb
                if j < 7 and (j or len(e) < 400):   # the time too (restarts, bad ones;
                    vals[j] = e                 # math.isfinite of 400 digits raises)
                extra = b',"x":%s' % e if j == 7 else b""
                k += 1
                t = k * 10_000_000
                w.add_message(channel_id=chans["/mavlink/ATTITUDE"], log_time=t,
                              publish_time=0, data=obj(att_f, vals, extra))
                w.add_message(channel_id=chans["/mavlink/LOCAL_POSITION_NED"], log_time=t,
                              publish_time=0, data=obj(lpn_f, vals[::-1] if j == 3 else vals,
                                                       extra))
                ctl = [b"0.5"] * 8
                ctl[j] = e
                act = [b"%d" % (1000 * (1000 + 10 * k)), b"0", b"[" + b",".join(ctl) + b"]"]
                if j == 5:
                    act[0] = e
                elif j == 6:
                    act[1] = e
                elif j == 7:
                    act[2] = b"[]" if i % 2 else b"[[0.5],0.5]"
                w.add_message(channel_id=chans["/mavlink/ACTUATOR_CONTROL_TARGET"],
                              log_time=t, publish_time=0,
                              data=obj(("time_usec", "group_mlx", "controls"), act, extra))
                u = [b"0.02"] * 4
                u[j % 4] = e if len(e) < 400 else b"1e300"     # (float() of it raises)
                cmd = [b"%d" % (1000 * (1000 + 10 * k)), b"[" + b",".join(u) + b"]"]
                if j >= 4:
                    cmd = [e, b"[0.02,0.02,0.02,0.02]"] if j < 7 else cmd[::-1]
                w.add_message(channel_id=chans["/command"], log_time=t, publish_time=0,
                              data=obj(("time_usec", "u_pwm"), cmd,
                                       b',"x":[%s]' % e if j % 2 else b""))
        w.finish()


def test_mcap_hot_records_hold_json_loads_numbers(tmp_path):
    # Given the hot topics holding numbers at the edges (orjson decodes them, json what
    # it refuses), when read, then the records are the plain json.loads ones, of the
    # same types bit for bit, and the counts agree.
    path = tmp_path / "numbers.mcap"
    _numbers_mcap(path)
    records, stats = read_all(path)
    if stats.restarts:          # the reference has none: compare without the RESTARTs
        records = [r for r in records if r.kind != "RESTART"]
    ref, bad, used = _mcap_reference(path)
    got = [(r.t_s, r.kind, vars(r.data)) for r in records]
    assert len(got) == len(ref) > 500
    for g, e in zip(got, ref):
        assert g[:2] == e[:2] and same(g[2], e[2]), (g, e)
    assert stats.messages_bad == bad > 10
    assert stats.messages_used == dict(used)
