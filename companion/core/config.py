"""Configuration: TOML files loaded once into frozen dataclasses.

Every key is declared beside its field with its unit and its allowed range. The loader
refuses an unknown key, a missing key, a wrong type or a value out of range with a
ConfigError that names the file, the key, its unit and the allowed range. Nothing is
defaulted silently: a key the file does not give is an error.

Files (all shipped with the package, all overridable on the command line):
- airframe (`companion/config/airframe.toml`): Table 3 of the paper, drag (assumed),
  battery voltage-to-effectiveness map;
- controller (`companion/config/controller.toml`): estimator, detection, switching,
  state estimator, allocation and voltage-compensation tuning;
- design (`gains/config/*.toml`): scheduling polytope and LMI weights for synthesis;
- scenario (`sitl/scenarios/*.toml`): plant events, references, noise.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PACKAGE_DIR = Path(__file__).resolve().parent.parent
DEFAULT_AIRFRAME = PACKAGE_DIR / "config" / "airframe.toml"
DEFAULT_CONTROLLER = PACKAGE_DIR / "config" / "controller.toml"

# State order of the paper (section 1), paper frame (x north, y west, z up).
STATE_NAMES = ("x", "vx", "y", "vy", "z", "vz", "phi", "p", "theta", "q", "psi", "r")
N_STATES = 12
N_MOTORS = 4


class ConfigError(ValueError):
    """A configuration file is missing, malformed or holds an invalid value."""


def spec(unit: str, lo: float | None = None, hi: float | None = None, *,
         n: int | None = None, choices: tuple[str, ...] | None = None, doc: str = ""):
    """Declare a config key: unit, inclusive range [lo, hi], list length n, choices."""
    return field(metadata={"unit": unit, "lo": lo, "hi": hi, "n": n,
                           "choices": choices, "doc": doc})


def _range_text(md: dict) -> str:
    if md["choices"]:
        return "one of " + ", ".join(md["choices"])
    lo = "-inf" if md["lo"] is None else repr(md["lo"])
    hi = "inf" if md["hi"] is None else repr(md["hi"])
    text = f"[{lo}, {hi}]"
    if md["n"] is not None:
        text = f"{md['n']} values in {text}"
    return text


def _check_number(value: Any, kind: type, md: dict, where: str) -> float | int:
    unit = md["unit"]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(f"{where}: expected a number [{unit}] in {_range_text(md)}, "
                          f"got {value!r}")
    if kind is int and not isinstance(value, int):
        raise ConfigError(f"{where}: expected an integer [{unit}], got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise ConfigError(f"{where}: must be finite [{unit}], got {value!r}")
    if (md["lo"] is not None and value < md["lo"]) or (md["hi"] is not None and value > md["hi"]):
        raise ConfigError(f"{where} = {value!r} [{unit}] is out of range {_range_text(md)}")
    return kind(value)


def load_table(cls, table: Any, where: str):
    """Build the frozen dataclass `cls` from a TOML table, checking every key."""
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table, got {type(table).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.metadata}
    unknown = sorted(set(table) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key '{unknown[0]}' (allowed: "
                          f"{', '.join(sorted(fields))})")
    values = {}
    for name, f in fields.items():
        md = f.metadata
        key = f"{where}.{name}"
        if name not in table:
            raise ConfigError(f"{key}: missing key [{md['unit']}], expected {_range_text(md)}")
        value = table[name]
        tp = f.type if isinstance(f.type, str) else f.type.__name__
        if tp == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{key}: expected true or false, got {value!r}")
        elif tp == "str":
            if not isinstance(value, str):
                raise ConfigError(f"{key}: expected a string, got {value!r}")
            if md["choices"] and value not in md["choices"]:
                raise ConfigError(f"{key} = {value!r} is not {_range_text(md)}")
        elif tp in ("float", "int"):
            value = _check_number(value, float if tp == "float" else int, md, key)
        elif tp.startswith("tuple"):
            elem = int if "int" in tp else (str if "str" in tp else float)
            if not isinstance(value, list):
                raise ConfigError(f"{key}: expected a list [{md['unit']}], got {value!r}")
            if md["n"] is not None and len(value) != md["n"]:
                raise ConfigError(f"{key}: expected {md['n']} values, got {len(value)}")
            if elem is str:
                bad = [v for v in value if not isinstance(v, str) or
                       (md["choices"] and v not in md["choices"])]
                if bad:
                    raise ConfigError(f"{key}: {bad[0]!r} is not {_range_text(md)}")
                value = tuple(value)
            else:
                value = tuple(_check_number(v, elem, md, f"{key}[{i}]")
                              for i, v in enumerate(value))
        else:  # pragma: no cover - a programming error in a dataclass declaration
            raise TypeError(f"unsupported config field type {tp} for {key}")
        values[name] = value
    return cls(**values)


def read_toml(path: Path) -> dict:
    """Read a TOML file, turning every failure into a one-line ConfigError."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except PermissionError:
        raise ConfigError(f"{path}: permission denied") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    except RecursionError:
        raise ConfigError(f"{path}: not valid TOML (nested too deeply)") from None
    except MemoryError:
        raise ConfigError(f"{path}: too large to read") from None


def check_sections(doc: dict, path: Path, names: tuple[str, ...],
                   optional: tuple[str, ...] = ()) -> None:
    """The file holds every section of `names`, may hold those of `optional`, no other."""
    allowed = names + optional
    unknown = sorted(set(doc) - set(allowed))
    if unknown:
        raise ConfigError(f"{path}: unknown section [{unknown[0]}] (allowed: {', '.join(allowed)})")
    missing = [n for n in names if n not in doc]
    if missing:
        raise ConfigError(f"{path}: missing section [{missing[0]}]")


def config_hash(doc: dict) -> str:
    """SHA-256 of a parsed config, canonicalised (key order and formatting do not count)."""
    text = json.dumps(doc, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()


# --------------------------------------------------------------------------- airframe


@dataclass(frozen=True)
class Airframe:
    """Table 3 of the paper plus the assumed drag of model (1)."""
    mass_kg: float = spec("kg", 0.1, 50.0, doc="airframe mass without payload")
    gravity_m_s2: float = spec("m/s^2", 9.0, 10.0)
    km_n: float = spec("N", 1.0, 1000.0, doc="thrust per unit PWM, Km")
    omega_m_rad_s: float = spec("rad/s", 0.1, 1000.0, doc="motor bandwidth, omega_m")
    cm_m: float = spec("N.m/N", 0.0, 10.0, doc="yaw torque per unit thrust, Cm")
    arm_m: float = spec("m", 0.01, 5.0, doc="arm length L")
    ix_kg_m2: float = spec("kg.m^2", 1e-4, 10.0)
    iy_kg_m2: float = spec("kg.m^2", 1e-4, 10.0)
    iz_kg_m2: float = spec("kg.m^2", 1e-4, 10.0)
    pwm_max: float = spec("PWM", 1e-3, 1.0, doc="upper PWM bound; lower bound is 0")
    drag_lin_n_s_m: tuple[float, ...] = spec("N.s/m", 0.0, 10.0, n=3, doc="K1..K3 (assumed)")
    drag_rot_n_m_s_rad: tuple[float, ...] = spec("N.m.s/rad", 0.0, 10.0, n=3, doc="K4..K6 (assumed)")

    def hover_pwm(self, mass_kg: float, eff: float = 1.0) -> float:
        """PWM per motor that holds `mass_kg` at hover with uniform effectiveness `eff`."""
        return mass_kg * self.gravity_m_s2 / (N_MOTORS * self.km_n * eff)


@dataclass(frozen=True)
class BatteryMap:
    """Two-point linear voltage-to-effectiveness map (PAPER-NOTES defect 11)."""
    v_full_v: float = spec("V", 1.0, 100.0)
    eff_full: float = spec("1", 0.0, 2.0)
    v_low_v: float = spec("V", 1.0, 100.0)
    eff_low: float = spec("1", 0.0, 2.0)

    def __post_init__(self):
        if self.v_full_v == self.v_low_v:
            raise ConfigError("battery: v_full_v and v_low_v must differ")

    def eff(self, voltage_v: float) -> float:
        """Effectiveness at `voltage_v`, linear through both points (not clamped)."""
        slope = (self.eff_full - self.eff_low) / (self.v_full_v - self.v_low_v)
        return self.eff_low + slope * (voltage_v - self.v_low_v)


@dataclass(frozen=True)
class AirframeConfig:
    airframe: Airframe
    battery: BatteryMap
    source: str
    doc: dict
    limits: "FlightLimits" = None        # the [limits] table, or DEFAULT_FLIGHT_LIMITS

    def __post_init__(self):
        if self.limits is None:
            object.__setattr__(self, "limits", DEFAULT_FLIGHT_LIMITS)


@dataclass(frozen=True)
class FlightLimits:
    """The optional [limits] table of an airframe file: what a mission may ask of the
    vehicle (companion.core.mission.check_feasible)."""
    max_speed_m_s: float = spec("m/s", 0.01, 100.0, doc="reference speed of a segment")
    max_accel_m_s2: float = spec("m/s^2", 0.01, 100.0,
                                 doc="reference speed change at a waypoint over half "
                                     "the shorter segment beside it")


# About half of what the paper's airframe can do: its thrust lifts 1.75x its own weight
# (a lateral acceleration of up to about 14 m/s^2, 7 m/s^2 upward).
DEFAULT_FLIGHT_LIMITS = FlightLimits(max_speed_m_s=5.0, max_accel_m_s2=3.0)


def load_airframe(path: Path = DEFAULT_AIRFRAME) -> AirframeConfig:
    path = Path(path)
    doc = read_toml(path)
    check_sections(doc, path, ("airframe", "battery"), ("limits",))
    limits = (load_table(FlightLimits, doc["limits"], f"{path}: limits") if "limits" in doc
              else DEFAULT_FLIGHT_LIMITS)
    return AirframeConfig(
        airframe=load_table(Airframe, doc["airframe"], f"{path}: airframe"),
        battery=load_table(BatteryMap, doc["battery"], f"{path}: battery"),
        source=str(path), doc=doc, limits=limits)


# --------------------------------------------------------------------------- controller


@dataclass(frozen=True)
class EstimatorTuning:
    """Finite-time adaptive fault estimator, PAPER-NOTES section 3 and defects 2-3."""
    kappa_s: float = spec("s", 0.005, 5.0, doc="regressor filter time constant")
    k_ff_1_s: float = spec("1/s", 0.01, 100.0, doc="forgetting factor of M and N")
    gamma: float = spec("1/s", 0.0, 1e6, doc="adaptation gain Gamma (diagonal)")
    omega_f1: float = spec("1", 0.0, 1e3, doc="finite-time (sliding) term weight")
    omega_f2: float = spec("1", 0.0, 1e3, doc="linear term weight")
    sliding_boundary: float = spec("1", 1e-9, 10.0, doc="boundary layer of the finite-time term")
    observer_weight: float = spec("1", 0.0, 1e3, doc="weight of the Phi^T P e_x term")
    eff_min: float = spec("1", 0.0, 1.0, doc="lower projection bound of estimates")
    row_weight: tuple[float, ...] = spec("1", 0.0, 1e6, n=4,
                                         doc="relative trust in the vz, q, p, r rows")
    reset_residual: float = spec("1", 0.0, 1e6, doc="normalised residual that resets")
    mass_k_ff_1_s: float = spec("1/s", 0.01, 100.0, doc="forgetting of the mass estimate")


@dataclass(frozen=True)
class DetectionTuning:
    band: float = spec("1", 0.0, 1.0, doc="|estimate - 1| beyond which a motor is suspect")
    dwell_s: float = spec("s", 0.0, 10.0, doc="time beyond the band before detection")


@dataclass(frozen=True)
class SwitchTuning:
    tau_1_s: float = spec("1/s", 0.01, 1000.0, doc="rate tau of smooth switching (50)")
    bumpless: bool = spec("-", doc="re-initialise integrators when the gain changes")
    trim_feedforward: bool = spec("-", doc="hover trim scheduled on mass and effectiveness")
    antiwindup: bool = spec("-", doc="freeze integrators while the allocation saturates")


@dataclass(frozen=True)
class StateEstimatorTuning:
    """Kalman filter over the design model (filterpy)."""
    accel_noise_m_s2: float = spec("m/s^2", 1e-6, 100.0, doc="process noise, translation")
    ang_accel_noise_rad_s2: float = spec("rad/s^2", 1e-6, 1000.0, doc="process noise, rotation")
    meas_noise_std: tuple[float, ...] = spec("m, m/s, rad, rad/s", 1e-6, 10.0, n=12)
    gate_sigma: float = spec("1", 1.0, 1e6, doc="innovation gate: standard deviations "
                             "of the predicted measurement beyond which a field is refused")
    gate_floor: tuple[float, ...] = spec("m, m/s, rad, rad/s", 0.0, 1e6, n=12,
                                         doc="innovation gate: smallest refused innovation")
    gate_reinit_samples: int = spec("samples", 1, 100000, doc="consecutive refusals of a "
                                    "field after which its state restarts from it")


@dataclass(frozen=True)
class VoltageTuning:
    lpf_tau_s: float = spec("s", 0.0, 100.0, doc="low-pass time constant of the voltage")
    valid_min_v: float = spec("V", 0.0, 1000.0, doc="readings below are rejected")
    valid_max_v: float = spec("V", 0.0, 1000.0, doc="readings above are rejected")


@dataclass(frozen=True)
class VoltageCompTuning:
    """ArduPilot-style battery compensation (MOT_BAT_VOLT_MAX/MIN, MOT_THST_EXPO)."""
    v_max_v: float = spec("V", 1.0, 100.0)
    v_min_v: float = spec("V", 1.0, 100.0)
    expo: float = spec("1", 0.0, 1.0)
    lpf_hz: float = spec("Hz", 0.01, 100.0)


@dataclass(frozen=True)
class AllocationTuning:
    wrench_weight: tuple[float, ...] = spec("1/N, 1/(N.m)", 1e-6, 1e6, n=4,
                                            doc="priority of thrust, pitch, roll, yaw")


@dataclass(frozen=True)
class ControllerConfig:
    estimator: EstimatorTuning
    detection: DetectionTuning
    switching: SwitchTuning
    state_estimator: StateEstimatorTuning
    voltage: VoltageTuning
    voltage_comp: VoltageCompTuning
    allocation: AllocationTuning
    source: str


def load_controller(path: Path = DEFAULT_CONTROLLER) -> ControllerConfig:
    path = Path(path)
    doc = read_toml(path)
    names = ("estimator", "detection", "switching", "state_estimator", "voltage",
             "voltage_comp", "allocation")
    check_sections(doc, path, names)
    kinds = (EstimatorTuning, DetectionTuning, SwitchTuning, StateEstimatorTuning,
             VoltageTuning, VoltageCompTuning, AllocationTuning)
    parts = {n: load_table(k, doc[n], f"{path}: {n}") for n, k in zip(names, kinds)}
    return ControllerConfig(**parts, source=str(path))


# --------------------------------------------------------------------------- design


@dataclass(frozen=True)
class SchedVar:
    """One scheduling variable of the polytope.

    kind "eff": effectiveness in [lo, hi] of the listed motors (1-based);
    kind "voltage": pack voltage in [lo, hi] V, mapped to the effectiveness of the
      listed motors through the airframe's battery map;
    kind "mass": total mass in [lo, hi] kg. Weights are computed on 1/m, in which the
      design model's B is affine, so that the interpolated B is exact.
    """
    name: str = spec("-")
    kind: str = spec("-", choices=("eff", "voltage", "mass"))
    lo: float = spec("1 | V | kg", 0.0, 1000.0)
    hi: float = spec("1 | V | kg", 0.0, 1000.0)
    motors: tuple[int, ...] = spec("-", 1, 4, doc="motors an eff/voltage variable acts on")


@dataclass(frozen=True)
class DesignWeights:
    q_diag: tuple[float, ...] = spec("1/unit^2", 0.0, 1e9, n=16,
                                     doc="state weight: 4 integrals then 12 states")
    r_diag: tuple[float, ...] = spec("1", 1e-9, 1e9, n=4, doc="input weight, scaled input")
    gamma: float = spec("1", 1e-6, 1e12, doc="fixed gamma of (42)")
    margin: float = spec("1", 0.0, 100.0, doc="strictness: every LMI <= -margin * I")
    nominal_mass_kg: float = spec("kg", 0.1, 50.0, doc="design mass when no variable schedules it")


@dataclass(frozen=True)
class LoopDesign:
    """The optional [robustness] section of a design config: the least-norm choice of
    the vertex gains (gains/synth.py solve_controller) and the sampled loop the gains
    must hold in (companion.core.margins): the control rate, the nominal
    sample-to-actuation delay at which damping and the gain and phase margins are
    reported, and the smallest delay margin accepted."""
    gain_regularization: float = spec("1", 0.0, 1e6, doc="weight of sum_i ||Y_i||^2 (scaled "
                                      "states) in the objective: the least-norm vertex gains")
    motor_lag: bool = spec("-", doc="design on the model with the motor lag "
                           "(model.augmented_lag): gains with rotor-state feedback")
    rotor_weight: float = spec("1", 0.0, 1e9, doc="Q weight of each rotor state (mixer "
                               "channels, scaled units) when motor_lag")
    rate_hz: float = spec("Hz", 1.0, 10000.0, doc="control rate of the sampled loop")
    delay_ms: float = spec("ms", 0.0, 1000.0, doc="nominal sample-to-actuation delay")
    min_delay_margin_ms: float = spec("ms", 0.0, 1000.0,
                                      doc="smallest delay margin accepted, every vertex, "
                                          "the grid and the baseline")


@dataclass(frozen=True)
class ObserverDesign:
    decay_1_s: float = spec("1/s", 0.0, 1000.0, doc="observer decay rate alpha")
    max_eig_1_s: float = spec("1/s", 0.1, 1e4, doc="disk radius bounding observer poles")
    measured: tuple[str, ...] = spec("-", choices=STATE_NAMES, doc="measured states")


@dataclass(frozen=True)
class DesignConfig:
    variables: tuple[SchedVar, ...]
    weights: DesignWeights
    observer: ObserverDesign
    airframe: AirframeConfig
    source: str
    hash: str
    loop: LoopDesign | None = None      # [robustness], if any


def load_design(path: Path, airframe_path: Path | None = None) -> DesignConfig:
    """Load a synthesis config. Its hash covers the design file and the airframe file."""
    path = Path(path)
    doc = read_toml(path)
    check_sections(doc, path, ("polytope", "design", "observer"), optional=("robustness",))
    poly = doc["polytope"]
    if not isinstance(poly, dict) or set(poly) != {"variable"} or not isinstance(poly["variable"], list):
        raise ConfigError(f"{path}: polytope: expected one or more [[polytope.variable]] tables")
    variables = tuple(load_table(SchedVar, v, f"{path}: polytope.variable[{i}]")
                      for i, v in enumerate(poly["variable"]))
    if not 1 <= len(variables) <= 3:
        raise ConfigError(f"{path}: polytope: 1 to 3 scheduling variables, got {len(variables)}")
    for i, v in enumerate(variables):
        if not v.lo < v.hi:
            raise ConfigError(f"{path}: polytope.variable[{i}]: lo must be below hi")
        if v.kind == "eff" and not (0.0 < v.lo and v.hi <= 1.5):
            raise ConfigError(f"{path}: polytope.variable[{i}]: eff range must lie in (0, 1.5]")
        if v.kind == "mass" and v.lo <= 0:
            raise ConfigError(f"{path}: polytope.variable[{i}]: mass must be positive")
    if sum(v.kind == "mass" for v in variables) > 1:
        raise ConfigError(f"{path}: polytope: at most one mass variable")
    af = load_airframe(airframe_path or DEFAULT_AIRFRAME)
    for i, v in enumerate(variables):
        if v.kind == "voltage" and min(af.battery.eff(v.lo), af.battery.eff(v.hi)) <= 0:
            raise ConfigError(f"{path}: polytope.variable[{i}]: voltage range maps to "
                              "non-positive effectiveness")
    return DesignConfig(
        variables=variables,
        weights=load_table(DesignWeights, doc["design"], f"{path}: design"),
        observer=load_table(ObserverDesign, doc["observer"], f"{path}: observer"),
        airframe=af, source=str(path),
        hash=config_hash({"design": doc, "airframe": af.doc}),
        loop=(load_table(LoopDesign, doc["robustness"], f"{path}: robustness")
              if "robustness" in doc else None))
