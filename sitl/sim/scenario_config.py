"""Scenario files (`sitl/scenarios/*.toml`): loader and event schedule. Pure.

A scenario fixes what the plant does (true mass, motor faults, battery voltage), what
the operator announces to the companion (payload changes), the reference trajectory
and the measurement noise. All quantities are in the paper frame (x north, y west,
z up) and SI units. Sections:

    [scenario]   number, title, duration_s, t_fault_s, metrics_from, gains, physics_hz,
                 control_hz, start_on_ground, initial_pos_m, initial_mass_kg,
                 announced_mass_kg
    [noise]      std (12 values, state units), measured (state names)
    [battery]    v_start_v until drain_start_s, linear to v_end_v at drain_end_s, then held
    [[fault]]    zero or more: from t_s on, the per-motor effectiveness is eff (4 values)
    [[payload]]  zero or more: from t_s on, the true total mass is mass_kg; announced
                 says whether the companion is told
    [[waypoint]] one or more, increasing t_s: pos_m, yaw_rad; the reference is the
                 piecewise-linear interpolation, held before the first and after the last
    [plant]      optional: the vehicle that flies (sitl.sim.mismatch.PlantConfig, each key
                 over DEFAULT_PLANT, the pack in a sub-table [plant.battery_pack]); without
                 it the default mismatched plant flies
    [failure]    optional: the failure judge's limits (sitl.sim.failure.FailureLimits,
                 each key over DEFAULT_LIMITS)

Every key is required and range-checked (companion.core.config.spec / load_table); a bad,
unknown or missing key raises ConfigError naming the file, the key, its unit and range.

Schedule functions (all pure): `truth_at(sc, t)` -> sitl.sim.plant.Truth, `voltage_at`,
`reference_at(sc, t)` -> (pos_m (3,), vel_m_s (3,), yaw_rad), `announcements(sc, t0, t1)`,
`events(sc)`. Events take effect "from t_s on": at t == t_s the new value holds.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path

import numpy as np

from companion.core import mission
from companion.core.mission import Waypoint
from companion.core.config import (STATE_NAMES, ConfigError, check_sections, config_hash,
                                   load_table, read_toml, spec)

from . import mismatch
from .failure import DEFAULT_LIMITS, FailureLimits
from .plant import Truth

SCENARIO_DIR = Path(__file__).resolve().parents[1] / "scenarios"
MAX_DURATION_S = 3600.0


@dataclass(frozen=True)
class ScenarioHeader:
    """The [scenario] table."""
    number: int = spec("-", 1, 3, doc="scenario of the paper, section 4.1")
    title: str = spec("-")
    duration_s: float = spec("s", 0.01, MAX_DURATION_S)
    t_fault_s: float = spec("s", 0.0, MAX_DURATION_S,
                            doc="time the metrics call 'the fault' (first event)")
    metrics_from: str = spec("-", choices=("fault", "takeoff"),
                             doc="start of the position ISE")
    gains: str = spec("-", doc="gain file name in the gains/ folder")
    physics_hz: int = spec("Hz", 10, 100000, doc="RK4 rate of the plant")
    control_hz: int = spec("Hz", 1, 10000, doc="measurement and command rate")
    start_on_ground: bool = spec("-", doc="vehicle starts resting on the ground (z = 0)")
    initial_pos_m: tuple[float, ...] = spec("m", -1000.0, 1000.0, n=3,
                                            doc="paper frame, x north, y west, z up")
    initial_mass_kg: float = spec("kg", 0.01, 50.0, doc="true total mass at t = 0")
    announced_mass_kg: float = spec("kg", 0.01, 50.0,
                                    doc="mass the operator tells the companion at start")


@dataclass(frozen=True)
class NoiseConfig:
    """The [noise] table: additive Gaussian noise on the measured states."""
    std: tuple[float, ...] = spec("m, m/s, rad, rad/s", 0.0, 10.0, n=12,
                                  doc="standard deviation per state, STATE_NAMES order")
    measured: tuple[str, ...] = spec("-", choices=STATE_NAMES, doc="measured states")

    @property
    def measured_idx(self) -> tuple[int, ...]:
        """Indices of the measured states, in STATE_NAMES order."""
        return tuple(i for i, n in enumerate(STATE_NAMES) if n in self.measured)


@dataclass(frozen=True)
class BatteryProfile:
    """The [battery] table: true pack voltage over time."""
    v_start_v: float = spec("V", 1.0, 100.0)
    v_end_v: float = spec("V", 1.0, 100.0)
    drain_start_s: float = spec("s", 0.0, MAX_DURATION_S)
    drain_end_s: float = spec("s", 0.0, MAX_DURATION_S)


@dataclass(frozen=True)
class FaultEvent:
    """One [[fault]] table: from t_s on, the per-motor effectiveness is eff."""
    t_s: float = spec("s", 0.0, MAX_DURATION_S)
    eff: tuple[float, ...] = spec("1", 0.0, 1.0, n=4, doc="motors 1..4, 1 healthy, 0 failed")


@dataclass(frozen=True)
class PayloadEvent:
    """One [[payload]] table: from t_s on, the true total mass is mass_kg."""
    t_s: float = spec("s", 0.0, MAX_DURATION_S)
    mass_kg: float = spec("kg", 0.01, 50.0)
    announced: bool = spec("-", doc="a payload_kg announcement reaches the companion")


@dataclass(frozen=True)
class Scenario(ScenarioHeader):
    """A loaded scenario: the [scenario] keys as fields, plus the nested tables."""
    noise: NoiseConfig
    battery: BatteryProfile
    faults: tuple[FaultEvent, ...]
    payloads: tuple[PayloadEvent, ...]
    waypoints: tuple[Waypoint, ...]
    plant: mismatch.PlantConfig     # the vehicle that flies ([plant], else DEFAULT_PLANT)
    failure: FailureLimits          # the failure judge ([failure], else DEFAULT_LIMITS)
    source: str     # file it was loaded from
    hash: str       # companion.core.config.config_hash of the parsed file

    @property
    def n_sub(self) -> int:
        """Physics substeps per control period."""
        return self.physics_hz // self.control_hz


def _array(doc: dict, name: str, path: Path, required: bool) -> list:
    if name not in doc:
        if required:
            raise ConfigError(f"{path}: missing section [[{name}]]")
        return []
    value = doc[name]
    if not isinstance(value, list) or not value:
        raise ConfigError(f"{path}: {name}: expected one or more [[{name}]] tables")
    return value


def _increasing(items, path: Path, name: str) -> None:
    for i in range(1, len(items)):
        if not items[i].t_s > items[i - 1].t_s:
            raise ConfigError(f"{path}: {name}[{i}].t_s = {items[i].t_s} [s] must be greater "
                              f"than {name}[{i - 1}].t_s = {items[i - 1].t_s}")


def _validate(sc: Scenario, path: Path) -> None:
    where = f"{path}: scenario"
    if sc.physics_hz % sc.control_hz:
        raise ConfigError(f"{where}.physics_hz = {sc.physics_hz} [Hz] must be a multiple of "
                          f"control_hz = {sc.control_hz} [Hz]")
    if not sc.t_fault_s <= sc.duration_s:
        raise ConfigError(f"{where}.t_fault_s = {sc.t_fault_s} [s] is out of range "
                          f"[0, duration_s = {sc.duration_s}]")
    z0 = sc.initial_pos_m[2]
    if sc.start_on_ground and z0 != 0.0:
        raise ConfigError(f"{where}.initial_pos_m: z = {z0} [m] must be 0 with start_on_ground")
    if not sc.start_on_ground and not z0 > 0.0:
        raise ConfigError(f"{where}.initial_pos_m: z = {z0} [m] must be above the ground "
                          "(or set start_on_ground = true)")
    gains = sc.gains
    if not gains.endswith(".json") or "/" in gains or "\\" in gains or gains.startswith("."):
        raise ConfigError(f"{where}.gains = {gains!r}: expected a bare file name ending in .json")
    if not sc.noise.measured:
        raise ConfigError(f"{path}: noise.measured: expected at least one state name")
    if len(set(sc.noise.measured)) != len(sc.noise.measured):
        raise ConfigError(f"{path}: noise.measured: a state name is repeated")
    b = sc.battery
    if not b.drain_end_s >= b.drain_start_s:
        raise ConfigError(f"{path}: battery.drain_end_s = {b.drain_end_s} [s] must be >= "
                          f"drain_start_s = {b.drain_start_s} [s]")
    for name, items in (("fault", sc.faults), ("payload", sc.payloads),
                        ("waypoint", sc.waypoints)):
        _increasing(items, path, name)
        for i, item in enumerate(items):
            if item.t_s > sc.duration_s:
                raise ConfigError(f"{path}: {name}[{i}].t_s = {item.t_s} [s] is out of range "
                                  f"[0, duration_s = {sc.duration_s}]")


def _load_failure(table, path: Path) -> FailureLimits:
    """[failure] over DEFAULT_LIMITS (absent: the defaults)."""
    if table is None:
        return DEFAULT_LIMITS
    if not isinstance(table, dict):
        raise ConfigError(f"{path}: failure: expected a table")
    return load_table(FailureLimits, {**asdict(DEFAULT_LIMITS), **table}, f"{path}: failure")


def with_plant(sc: Scenario, nominal: bool | None = None,
               delay_ms: float | None = None) -> Scenario:
    """sc with its plant changed: nominal=True flies mismatch.NOMINAL_PLANT (the
    controller's own model, the map battery, no delay), False the scenario's own plant
    made non-nominal; delay_ms (after nominal) sets the sample-to-actuation delay.
    None leaves a setting as it is."""
    plant = sc.plant
    if nominal is True:
        plant = replace(mismatch.NOMINAL_PLANT, pack=plant.pack)
    elif nominal is False and plant.nominal:
        plant = replace(plant, nominal=False)
    if delay_ms is not None:
        if not 0.0 <= float(delay_ms) <= 1000.0:
            raise ConfigError(f"plant delay {delay_ms} [ms] is out of range [0, 1000]")
        plant = replace(plant, delay_ms=float(delay_ms))
    return replace(sc, plant=plant)


def load_scenario(path_or_number) -> Scenario:
    """Load and validate a scenario file; an int N loads sitl/scenarios/scenarioN.toml."""
    if isinstance(path_or_number, bool):
        raise ConfigError(f"scenario: expected a path or a number 1..3, got {path_or_number!r}")
    if isinstance(path_or_number, int):
        if not 1 <= path_or_number <= 3:
            raise ConfigError(f"scenario number {path_or_number} is out of range [1, 3]")
        path = SCENARIO_DIR / f"scenario{path_or_number}.toml"
    else:
        path = Path(path_or_number)
    doc = read_toml(path)
    # [[waypoint]] is required too: _array says so in its own words.
    required = ("scenario", "noise", "battery")
    check_sections(doc, path, required, ("waypoint",) + tuple(
        s for s in mission.SIMULATOR_SECTIONS if s not in required))
    header = load_table(ScenarioHeader, doc["scenario"], f"{path}: scenario")
    noise = load_table(NoiseConfig, doc["noise"], f"{path}: noise")
    battery = load_table(BatteryProfile, doc["battery"], f"{path}: battery")
    tables = {}
    for name, cls, required in (("fault", FaultEvent, False), ("payload", PayloadEvent, False),
                                ("waypoint", Waypoint, True)):
        tables[name] = tuple(load_table(cls, t, f"{path}: {name}[{i}]")
                             for i, t in enumerate(_array(doc, name, path, required)))
    sc = Scenario(**{f.name: getattr(header, f.name) for f in fields(ScenarioHeader)},
                  noise=noise, battery=battery, faults=tables["fault"],
                  payloads=tables["payload"], waypoints=tables["waypoint"],
                  plant=mismatch.load_plant(doc.get("plant"), f"{path}: plant"),
                  failure=_load_failure(doc.get("failure"), path),
                  source=str(path), hash=config_hash(doc))
    _validate(sc, path)
    return sc


# --------------------------------------------------------------------------- schedule


def _last_before(items, t: float):
    """The last event with t_s <= t, or None."""
    out = None
    for item in items:
        if item.t_s <= t:
            out = item
        else:
            break
    return out


def voltage_at(sc: Scenario, t: float) -> float:
    """True pack voltage (V) at time t (s): v_start, linear drain, then v_end."""
    b = sc.battery
    if t >= b.drain_end_s:
        return b.v_end_v
    if t <= b.drain_start_s:
        return b.v_start_v
    frac = (t - b.drain_start_s) / (b.drain_end_s - b.drain_start_s)
    return b.v_start_v + frac * (b.v_end_v - b.v_start_v)


def truth_at(sc: Scenario, t: float) -> Truth:
    """True plant parameters at time t (s): latest fault, latest payload mass, voltage."""
    fault = _last_before(sc.faults, t)
    payload = _last_before(sc.payloads, t)
    return Truth(fault=np.array(fault.eff) if fault else np.ones(4),
                 mass_kg=payload.mass_kg if payload else sc.initial_mass_kg,
                 voltage_v=voltage_at(sc, t))


def reference_at(sc: Scenario, t: float):
    """Reference at time t (s): (pos_m (3,), vel_m_s (3,), yaw_rad), paper frame; the
    companion's own `companion.core.mission.reference_at` over the scenario's waypoints."""
    return mission.reference_at(sc.waypoints, t)


def announcements(sc: Scenario, t0: float, t1: float) -> list[tuple[float, float]]:
    """Announced payload events with t0 < t_s <= t1, as (t_s, mass_kg).

    The mass announced at the start is sc.announced_mass_kg (not an event).
    """
    return [(p.t_s, p.mass_kg) for p in sc.payloads if p.announced and t0 < p.t_s <= t1]


def events(sc: Scenario) -> list[tuple[float, str, str]]:
    """Every scheduled event as (t_s, kind, text), sorted by time, for logging.

    kinds: "fault", "payload", "battery", "waypoint", "metrics" (t_fault_s).
    """
    out = [(sc.t_fault_s, "metrics", f"event time for the metrics (from {sc.metrics_from})")]
    for f in sc.faults:
        out.append((f.t_s, "fault", "effectiveness " + ", ".join(f"{e:g}" for e in f.eff)))
    for p in sc.payloads:
        out.append((p.t_s, "payload", f"true mass {p.mass_kg:g} kg, "
                    + ("announced" if p.announced else "not announced")))
    b = sc.battery
    if b.v_start_v != b.v_end_v:
        out.append((b.drain_start_s, "battery", f"drain starts at {b.v_start_v:g} V"))
        out.append((b.drain_end_s, "battery", f"drain ends at {b.v_end_v:g} V"))
    for w in sc.waypoints:
        out.append((w.t_s, "waypoint", "pos " + ", ".join(f"{v:g}" for v in w.pos_m)
                    + f" m, yaw {w.yaw_rad:g} rad"))
    order = {"metrics": 0, "battery": 1, "fault": 2, "payload": 3, "waypoint": 4}
    return sorted(out, key=lambda e: (e[0], order[e[1]]))
