"""The wire fuzzer (sitl.tools.fuzz) and the fast part of the campaign (sitl.tools.campaign --quick).

Generator: each kind yields what it says, checked with pymavlink's own parser (a bad
CRC fails its CRC check, a truncated frame is shorter than its header says, ...).
Processes: the quick campaign fuzzes the real `lpvftc companion` and `lpvftc sitl`
through their UDP sockets: no crash, no stall, no late answer, no bad command out or
applied, and the rejection counters of each process moved for the datagrams that must
be rejected (at least half of them counted: the rest can be eaten by the parser when a
malformed datagram before them leaves it mid-frame). Known failures are probed alone
and marked xfail with the reason.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from conftest import ROOT  # noqa: E402
from companion.core.mission import load_mission  # noqa: E402
from sitl.tools import campaign, fuzz, fuzz_session  # noqa: E402

SEEDS = range(8)
MIN_COUNTED_FRACTION = 0.5


def parse(data: bytes) -> list:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    return mav.parse_buffer(data) or []


def known(msgs) -> list:
    return [m for m in msgs if m.get_type() != "BAD_DATA" and m.get_msgId() >= 0]


def vehicle_ctx(rng, t_ms=5000):
    mission = load_mission(fuzz.SCENARIO)
    prev = fuzz._vehicle_step(rng, mission, t_ms - fuzz.STEP_MS, 1, 0)
    return fuzz.VehicleStep(t_ms, fuzz._vehicle_step(rng, mission, t_ms, 2, 10), prev, 20)


def command_ctx(t_ms=5000):
    controls = [0.5, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0, 0.0]
    g = fuzz.pack(fuzz._command_msg(t_ms * 1000, controls), fuzz.COMPANION, 3)
    prev = [fuzz.pack(fuzz._command_msg((t_ms - 10 * i) * 1000, controls), fuzz.COMPANION, i)
            for i in (2, 1)]
    return fuzz.CommandStep(t_ms, controls, g, prev, 4)


def generated(kind, seed):
    rng = np.random.default_rng(seed)
    if kind in fuzz.COMPANION_KINDS:
        yield "companion", fuzz.companion_hostile(kind, rng, vehicle_ctx(rng))
    if kind in fuzz.SITL_KINDS:
        yield "sitl", fuzz.sitl_hostile(kind, rng, command_ctx())


def floats_of(m) -> list[float]:
    return [float(v) for k, v in m.to_dict().items() if isinstance(v, float)] + \
        ([float(c) for c in m.controls] if hasattr(m, "controls") else [])


# --------------------------------------------------------------------------- generator


def test_bad_crc_fails_pymavlinks_crc_check_and_the_original_passes():
    rng = np.random.default_rng(0)
    good = fuzz.pack(fuzz._attitude(1234, rng=rng), fuzz.VEHICLE, 7)
    assert [m.get_type() for m in parse(good)] == ["ATTITUDE"]
    for seed in SEEDS:
        for _, items in generated("bad_crc", seed):
            (it,) = items
            msgs = parse(it.data)
            assert len(it.data) == fuzz.declared_length(it.data)
            assert [m.get_type() for m in msgs] == ["BAD_DATA"]
            assert "invalid MAVLink CRC" in msgs[0].reason
            assert it.expect == "bad_data"


def test_truncated_is_shorter_than_its_header_says():
    for seed in SEEDS:
        for _, items in generated("truncated", seed):
            (it,) = items
            assert 3 <= len(it.data) < fuzz.declared_length(it.data)
            assert it.data[0] == mavlink2.PROTOCOL_MARKER_V2
            assert known(parse(it.data)) == []


def test_garbage_and_oversized():
    for seed in SEEDS:
        for _, items in generated("garbage", seed):
            (it,) = items
            assert 1 <= len(it.data) < 300
            assert not [m for m in known(parse(it.data)) if m.get_msgId() in mavlink2.mavlink_map]
        for _, items in generated("oversized", seed):
            (it,) = items
            assert fuzz.MAX_FRAME_V2 < len(it.data) <= fuzz.MAX_DATAGRAM == 65507


def test_unknown_message_id_is_outside_the_dialect():
    for seed in SEEDS:
        for _, items in generated("unknown_msgid", seed):
            (it,) = items
            msg_id = int.from_bytes(it.data[7:10], "little")
            assert msg_id not in mavlink2.mavlink_map
            assert len(it.data) == fuzz.declared_length(it.data)
            (m,) = parse(it.data)
            assert m.get_type() == f"UNKNOWN_{msg_id}"


def test_wrong_source_parses_and_comes_from_other_ids():
    for seed in SEEDS:
        for target, items in generated("wrong_source", seed):
            expected = fuzz.VEHICLE if target == "companion" else fuzz.COMPANION
            (it,) = items
            (m,) = parse(it.data)
            assert m.get_type() != "BAD_DATA"
            assert (m.get_srcSystem(), m.get_srcComponent()) != expected


def test_non_finite_carries_a_nan_or_inf_in_a_float_field():
    types = set()
    for seed in range(40):
        for target, items in generated("non_finite", seed):
            (it,) = items
            (m,) = known(parse(it.data))
            types.add(m.get_type())
            assert not all(math.isfinite(v) for v in floats_of(m))
            if target == "sitl":
                assert not all(math.isfinite(c) for c in m.controls[:4])
                assert it.expect == "non_finite"
    assert {"ATTITUDE", "LOCAL_POSITION_NED", "NAMED_VALUE_FLOAT",
            "SET_ACTUATOR_CONTROL_TARGET"} <= types


def test_battery_voltages_0_60_and_unknown():
    seen = set()
    for seed in range(40):
        (_, items), = generated("battery", seed)
        (m,) = known(parse(items[0].data))
        mv = m.voltages[0] if m.get_type() == "BATTERY_STATUS" else m.voltage_battery
        assert mv in (0, 60000, 65535)
        seen.add((m.get_type(), mv))
        assert (items[0].expect == "battery_unknown") == (m.get_type() == "BATTERY_STATUS"
                                                          and mv == 65535)
    assert {mv for _, mv in seen} == {0, 60000, 65535}


def test_bad_commands_are_out_of_range_or_misaddressed():
    for seed in range(40):
        (_, items), = generated("bad_command", seed)
        (m,) = known(parse(items[0].data))
        c = m.controls[:4]
        out_of_range = any(x < 0.0 or x > 1.0 for x in c)
        misaddressed = (m.target_system, m.target_component) != fuzz.VEHICLE
        assert out_of_range + misaddressed + (m.group_mlx != 0) == 1
        assert items[0].expect == ("out_of_range" if out_of_range else "wrong_target"
                                   if misaddressed else "wrong_group")


def test_timestamps_jump_back_stall_or_forward():
    rng = np.random.default_rng(1)
    ctx = vehicle_ctx(rng)
    for seed in SEEDS:
        rng = np.random.default_rng(seed)
        back = known(parse(fuzz.companion_hostile("time_back", rng, ctx)[0].data))[0]
        stall = known(parse(fuzz.companion_hostile("time_stall", rng, ctx)[0].data))[0]
        ahead = known(parse(fuzz.companion_hostile("time_forward", rng, ctx)[0].data))[0]
        assert back.time_boot_ms < ctx.t_ms == stall.time_boot_ms
        assert ahead.time_boot_ms >= ctx.t_ms + 10_000
        cmd = command_ctx()
        for kind, ok in (("time_back", lambda u: u < cmd.t_ms * 1000),
                         ("time_stall", lambda u: u == cmd.t_ms * 1000),
                         ("time_forward", lambda u: u > cmd.t_ms * 1000)):
            (m,) = known(parse(fuzz.sitl_hostile(kind, rng, cmd)[0].data))
            assert ok(m.time_usec)


def test_duplicate_reorder_and_flood_repeat_genuine_datagrams():
    rng = np.random.default_rng(2)
    ctx = vehicle_ctx(rng)
    assert [h.data for h in fuzz.companion_hostile("duplicate", rng, ctx)] == [ctx.genuine[-1]]
    assert [h.data for h in fuzz.companion_hostile("reorder", rng, ctx)] == ctx.previous
    flood = fuzz.companion_hostile("flood", rng, ctx)
    assert len(flood) == fuzz.FLOOD_FACTOR * len(ctx.genuine)
    assert {h.data for h in flood} == set(ctx.genuine)
    cmd = command_ctx()
    assert [h.data for h in fuzz.sitl_hostile("duplicate", rng, cmd)] == [cmd.genuine]
    sflood = fuzz.sitl_hostile("flood", rng, cmd)
    assert len(sflood) == fuzz.FLOOD_FACTOR * 2
    kinds = {m.get_type() for h in sflood for m in parse(h.data)}
    assert kinds == {"SET_ACTUATOR_CONTROL_TARGET", "HEARTBEAT", "TIMESYNC"}


def test_mavlink1_and_signed_frames():
    for seed in SEEDS:
        for _, items in generated("mavlink1", seed):
            (it,) = items
            assert it.data[0] == mavlink2.PROTOCOL_MARKER_V1
            assert len(it.data) == fuzz.declared_length(it.data)
            assert known(parse(it.data))
        for _, items in generated("signed", seed):
            (it,) = items
            assert it.data[0] == mavlink2.PROTOCOL_MARKER_V2 and it.data[2] & 0x01
            assert len(it.data) == fuzz.declared_length(it.data) == 10 + it.data[1] + 2 + 13
            assert known(parse(it.data))          # a receiver without a key takes it


def test_bad_text_is_not_utf8():
    for seed in SEEDS:
        (_, items), = generated("bad_text", seed)
        (m,) = known(parse(items[0].data))
        text = m.name if m.get_type() == "NAMED_VALUE_FLOAT" else m.text
        assert "\ufffd" in text             # pymavlink met bytes that are not UTF-8
        assert any(b >= 0xF8 for b in items[0].data[fuzz.HEADER_V2:-2])


def test_generators_are_seeded_and_expectations_are_counters():
    for kind in fuzz.KINDS:
        a = [h.data for _, items in generated(kind, 5) for h in items]
        b = [h.data for _, items in generated(kind, 5) for h in items]
        assert a == b and a
        for target, items in generated(kind, 5):
            keys = fuzz.COMPANION_COUNTERS if target == "companion" else fuzz.SITL_COUNTERS
            assert all(h.expect is None or h.expect in keys for h in items)


def test_picker_balances_datagrams_per_kind():
    picker = fuzz.KindPicker(["a", "b", "c"], np.random.default_rng(0))
    for _ in range(300):
        k = picker.pick()
        picker.count(k, 10 if k == "a" else 1)
    n = picker.sent
    assert max(n.values()) - min(n.values()) <= 10


def test_check_command():
    ok = [0.2, 0.3, 0.4, 0.5, 0, 0, 0, 0]
    assert fuzz.check_command(ok, (1, 1)) is None
    assert fuzz.check_command([math.nan] + ok[1:], (1, 1))
    assert fuzz.check_command([1.01] + ok[1:], (1, 1))
    assert fuzz.check_command([-0.01] + ok[1:], (1, 1))
    assert fuzz.check_command(ok[:4] + [0.1, 0, 0, 0], (1, 1))
    assert fuzz.check_command(ok, (1, 2))


def test_counter_paths():
    stats = {"rejected": {"bad data": 4}, "ignored": {"UNKNOWN_5": 2, "UNKNOWN_9": 3, "X": 7},
             "commands_stale": 1, "commands_future": 2}
    assert fuzz.counter_value(stats, ("rejected", "bad data")) == 4
    assert fuzz.counter_value(stats, ("ignored", "UNKNOWN_*")) == 5
    assert fuzz.counter_value(stats, [("bad_data", "companion"), ("rejected", "bad data")]) == 4
    assert fuzz.counter_value(stats, fuzz.SITL_COUNTERS["other_step"]) == 3
    assert fuzz.counter_value(stats, ("missing",)) == 0


# --------------------------------------------------------------------------- processes


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("campaign")
    res = subprocess.run([sys.executable, "-m", "sitl.tools.campaign", "--quick", "--json",
                          str(out / "c.json"), "--out", str(out / "logs")],
                         cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert (out / "c.json").is_file(), res.stderr[-3000:]
    doc = json.loads((out / "c.json").read_text())
    return res, {s["target"]: s for s in doc["fuzz"] if s["session"] == "mix"}


@pytest.mark.parametrize("target", ["companion", "sitl"])
def test_quick_fuzz_no_crash_stall_or_bad_command(quick, target):
    res, mixes = quick
    s = mixes[target]
    assert s["total_tried"] == campaign.QUICK_N
    assert set(s["tried"]) == set(campaign.mix_kinds(target))
    assert not s["crashed"] and s["exit_code"] == 0, s["stderr_tail"]
    assert s["stalls"] == [] and s["late"] == 0
    assert s["n_bad_out"] == 0 and s["foreign_applied"] == 0
    assert s["recovered"] and s["log_readable"]
    assert s["outputs"] > 0.5 * s["steps"]
    assert res.returncode == 0 and "wire fuzz" in res.stdout


@pytest.mark.parametrize("target", ["companion", "sitl"])
def test_quick_fuzz_rejections_counted(quick, target):
    _, mixes = quick
    s = mixes[target]
    keys = fuzz.COMPANION_COUNTERS if target == "companion" else fuzz.SITL_COUNTERS
    assert s["expected"] and set(s["expected"]) <= set(keys)
    for key, n in s["expected"].items():
        assert s["counted"][key] >= max(1, MIN_COUNTED_FRACTION * n), (key, n, s["counted"])


def test_campaign_bad_arguments_one_line_exit_2(tmp_path):
    res = subprocess.run([sys.executable, "-m", "sitl.tools.campaign", "--quick", "--n", "0"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "--n 0" in lines[0] and "Traceback" not in res.stderr


# ------------------------------------------- failures the first campaign found (fixed)


def test_companion_survives_a_future_timestamp(tmp_path):
    """One ATTITUDE stamped in the future locked the companion out for good (every
    genuine sample after it was 'not increasing'); link.TIMELINE_SWITCH bounds it."""
    r = fuzz_session.fuzz_companion(tmp_path, 20, 1, kinds=["time_forward"], max_wall_s=60)
    assert not r.crashed
    assert r.stalls == [] and r.recovered


def test_vehicle_ignores_commands_from_other_ids(tmp_path):
    """The vehicle obeyed a command for the current step from any system/component."""
    r = fuzz_session.fuzz_sitl(tmp_path, 50, 1, kinds=["wrong_source"], max_wall_s=60)
    assert not r.crashed and r.steps > 0
    assert r.foreign_applied == 0


def test_companion_keeps_up_with_oversized_datagrams(tmp_path):
    """64 KB datagrams of ~3000 valid frames each put the companion seconds behind the
    telemetry; companion.link.framing drops them whole (and caps frames per datagram)."""
    r = fuzz_session.fuzz_companion(tmp_path, 200, 1, kinds=["oversized"], max_wall_s=60)
    assert not r.crashed
    assert r.stalls == [] and r.late == 0
