"""Missions: feasibility for the airframe, unknown sections, the lookup over many waypoints."""
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core import mission
from companion.core.config import DEFAULT_FLIGHT_LIMITS, ConfigError, FlightLimits, load_airframe
from sitl.sim.scenario_config import SCENARIO_DIR

ROOT = Path(__file__).resolve().parents[1]


def _mission(tmp_path, points, extra=""):
    text = extra + "".join(f"\n[[waypoint]]\nt_s = {t}\npos_m = {list(p)}\nyaw_rad = 0.0\n"
                           for t, p in points)
    path = tmp_path / "m.toml"
    path.write_text(text)
    return path


def test_every_shipped_scenario_is_a_feasible_mission():
    limits = load_airframe().limits
    paths = sorted(SCENARIO_DIR.glob("*.toml")) + sorted((SCENARIO_DIR / "library").glob("*.toml"))
    assert paths
    for p in paths:
        assert len(mission.load_mission(p, limits)) >= 1


def test_a_segment_too_fast_is_refused_naming_it_and_the_limit(tmp_path):
    path = _mission(tmp_path, [(0.0, (0, 0, 1)), (2.0, (0, 0, 1)), (6.0, (1000.0, 0, 1))])
    with pytest.raises(ConfigError, match=r"waypoint\[1\] -> waypoint\[2\] needs 250 m/s.*max_speed_m_s = 5"):
        mission.load_mission(path)


def test_a_velocity_change_too_abrupt_is_refused_at_its_waypoint(tmp_path):
    # 4 m/s (within the speed limit) reached from the hover of the first segment within
    # 0.5 s on either side: 4 / 0.5 = 8 m/s^2 at waypoint[1]
    path = _mission(tmp_path, [(0.0, (0, 0, 1)), (1.0, (0, 0, 1)), (2.0, (4.0, 0, 1)), (10.0, (4.0, 0, 1))])
    with pytest.raises(ConfigError, match=r"waypoint\[1\] changes the reference velocity at 8 m/s\^2"):
        mission.load_mission(path)
    # the same move is accepted by an airframe allowed 10 m/s^2
    assert len(mission.load_mission(path, FlightLimits(5.0, 10.0))) == 4


@pytest.mark.parametrize("extra", ["[[wayppoint]]\nt_s = 1.0\n", "[extra]\nkey = 1\n"])
def test_unknown_sections_are_refused(tmp_path, extra):
    path = _mission(tmp_path, [(0.0, (0, 0, 1))], extra)
    with pytest.raises(ConfigError, match="unknown section"):
        mission.load_mission(path)


def test_the_companion_refuses_an_infeasible_mission_in_one_line(tmp_path):
    path = _mission(tmp_path, [(0.0, (0, 0, 1)), (4.0, (1000.0, 0, 1))])
    res = subprocess.run([sys.executable, "-m", "companion.cli", "companion", "--gains",
                          str(ROOT / "gains" / "scenario1.json"), "--mission", str(path),
                          "--connect", "udpout:127.0.0.1:9"], cwd=ROOT, capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "max_speed_m_s" in lines[0] and "Traceback" not in res.stderr


def test_lookup_over_a_long_mission_equals_the_plain_one():
    rng = np.random.default_rng(5)
    n = 20000
    t = np.cumsum(rng.uniform(0.5, 1.5, n))
    tables = [{"t_s": float(ti), "pos_m": [float(v) for v in rng.uniform(-1, 1, 3)],
               "yaw_rad": 0.0} for ti in t]
    wps = mission.parse_waypoints(tables, "long", limits=None)
    plain = tuple(wps)
    assert isinstance(wps, mission.Waypoints) and not hasattr(plain, "times")
    for tq in rng.uniform(-1.0, t[-1] + 1.0, 200):
        a, b = mission.reference_at(wps, tq), mission.reference_at(plain, tq)
        assert np.array_equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and a[2] == b[2]


def test_default_limits_are_within_what_the_airframe_can_do():
    af = load_airframe().airframe
    lift_ratio = 4 * af.km_n * af.pwm_max / (af.mass_kg * af.gravity_m_s2)
    # the upward acceleration the thrust margin gives bounds the acceleration limit
    assert DEFAULT_FLIGHT_LIMITS.max_accel_m_s2 < (lift_ratio - 1.0) * af.gravity_m_s2


def test_lpvftc_scenario_refuses_an_infeasible_waypoint_in_one_line(tmp_path):
    text = (SCENARIO_DIR / "scenario2.toml").read_text().replace(
        "pos_m = [1.0, 1.0, 1.5]", "pos_m = [100.0, 1.0, 1.5]")
    path = tmp_path / "fast.toml"
    path.write_text(text)
    res = subprocess.run([sys.executable, "-m", "companion.cli", "scenario", str(path),
                          "--controller", "baseline", "--out", str(tmp_path / "o"), "--no-plots"],
                         cwd=ROOT, capture_output=True, text=True, timeout=120)
    lines = res.stderr.strip().splitlines()
    assert res.returncode == 2 and len(lines) == 1 and "max_speed_m_s" in lines[0], res.stderr
