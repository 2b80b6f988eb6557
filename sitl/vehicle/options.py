"""The command line of `lpvftc sitl`: parsing and validation into `Options`.

Every refusal is a ConfigError with a one-line message (exit status 2 in app.main).
"""
from __future__ import annotations

import argparse
import math
import re
from dataclasses import dataclass
from pathlib import Path

from companion.core.config import (DEFAULT_AIRFRAME, AirframeConfig, ConfigError,
                                   load_airframe)
from companion.link.signing import add_key_option, load_key_option
from sitl.sim.scenario_config import Scenario, load_scenario, with_plant

PROG = "lpvftc sitl"
_LINK_RE = re.compile(r"^(udpin|udpout):([^:\s]+):(\d{1,5})$")


class _ArgParser(argparse.ArgumentParser):
    def error(self, message):          # one line, exit status 2 (companion.cli style)
        raise ConfigError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _ArgParser(prog=PROG, description="The nonlinear plant as a MAVLink 2 vehicle "
                    "(system 1, component 1).")
    ap.add_argument("--scenario", default="2", help="scenario number 1..3 or a TOML file")
    ap.add_argument("--seed", type=int, default=1,
                    help="seed of the measurement noise and of the vehicle's mismatch")
    ap.add_argument("--nominal-plant", action="store_true",
                    help="fly the controller's own model (no mismatch, the map battery, no "
                         "delay), as the paper's figures; default: the scenario's [plant]")
    ap.add_argument("--plant-delay-ms", type=float, default=None, metavar="MS",
                    help="delay from sample to actuation, ms (default: the scenario's)")
    ap.add_argument("--listen", default="udpin:127.0.0.1:14540",
                    help="companion link, udpin:HOST:PORT or udpout:HOST:PORT")
    ap.add_argument("--gcs", default="udpout:127.0.0.1:14550",
                    help="ground-station link (same forms), or none")
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", action="store_true",
                      help="advance only when the companion has answered each step")
    mode.add_argument("--speed", type=float, default=1.0, help="real-time factor")
    ap.add_argument("--offboard-timeout", type=float, default=0.5,
                    help="sim seconds without a valid command before the failsafe")
    ap.add_argument("--hold-timeout", type=float, default=0.1,
                    help="sim seconds the last valid command is held as it was; after that, "
                         "until commands return or the failsafe, the vehicle stabilises "
                         "itself (level, brake, hold altitude, last collective); 0: hold "
                         "the raw command until the failsafe")
    ap.add_argument("--command-max-age", type=float, default=0.1,
                    help="sim seconds: a command answering a sample older than this, by "
                         "the vehicle's clock at its arrival, is refused (every mode)")
    ap.add_argument("--lockstep-timeout", type=float, default=0.5,
                    help="wall seconds to wait for a step's command")
    ap.add_argument("--log", type=Path, default=None, help="MCAP log file")
    ap.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME)
    ap.add_argument("--duration", type=float, default=None,
                    help="sim seconds (default: the scenario's)")
    ap.add_argument("--wait-companion", type=float, default=30.0,
                    help="lockstep: wall seconds to wait for the companion's HEARTBEAT")
    add_key_option(ap)
    ap.add_argument("--companion-id", type=int, nargs=2, default=(1, 191),
                    metavar=("SYS", "COMP"),
                    help="MAVLink system and component id of the companion: commands from "
                         "any other id are refused, and its messages are no sign of life")
    ap.add_argument("--link-blackout", action="append", default=[], metavar="T0:DURATION",
                    help="fault injection: the companion link is dead from sim time T0 s "
                         "for DURATION s (repeatable)")
    return ap


def parse_blackout(text: str) -> tuple[float, float]:
    """'T0:DURATION' (sim s) -> (t0, t1); ConfigError when malformed or out of range."""
    t0, sep, dur = text.partition(":")
    try:
        a, d = float(t0), float(dur)
    except ValueError:
        a = d = math.nan
    if not sep or not (math.isfinite(a) and math.isfinite(d) and a >= 0.0 and 0.0 < d <= 3600.0):
        raise ConfigError(f"--link-blackout = {text!r}: expected T0:DURATION in sim seconds, "
                          "T0 >= 0, 0 < DURATION <= 3600")
    return a, a + d


def _positive(name: str, value: float, hi: float) -> float:
    if not (math.isfinite(value) and 0.0 < value <= hi):
        raise ConfigError(f"{name} = {value!r} is out of range (0, {hi:g}]")
    return value


def check_link(name: str, text: str, allow_none: bool = False) -> str | None:
    """A link option as given, or None for 'none'; refuses anything but udpin/udpout."""
    if allow_none and text.strip().lower() == "none":
        return None
    m = _LINK_RE.match(text)
    if not m or not 1 <= int(m.group(3)) <= 65535:
        raise ConfigError(f"{name} = {text!r}: expected udpin:HOST:PORT or udpout:HOST:PORT"
                          + (" or none" if allow_none else ""))
    return text


@dataclass(frozen=True)
class Options:
    sc: Scenario
    af: AirframeConfig
    seed: int
    listen: str
    gcs: str | None
    lockstep: bool
    speed: float
    offboard_timeout_s: float
    lockstep_timeout_s: float
    log: Path | None
    duration_s: float
    wait_companion_s: float
    signing_key: bytes | None = None       # 32 bytes: sign and verify on both links
    link_blackouts: tuple = ()             # ((t0, t1), ...) sim s: companion link dead
    companion_id: tuple = (1, 191)         # (system, component) whose commands are obeyed
    hold_timeout_s: float = 0.1            # sim s holding the last command, then stabilise
    command_max_age_s: float = 0.1         # sim s: older answers refused (commands_stale)


def parse_options(argv) -> Options:
    """Parse and validate the command line; raises ConfigError with a one-line message."""
    a = build_parser().parse_args(argv)
    key = load_key_option(a.signing_key)
    sc = load_scenario(int(a.scenario) if a.scenario.isdigit() else Path(a.scenario))
    sc = with_plant(sc, nominal=True if a.nominal_plant else None, delay_ms=a.plant_delay_ms)
    af = load_airframe(a.airframe)
    if a.seed < 0:
        raise ConfigError(f"--seed = {a.seed} must be >= 0")
    duration = sc.duration_s if a.duration is None else _positive("--duration", a.duration,
                                                                    3600.0)
    if not math.isfinite(a.wait_companion) or a.wait_companion < 0.0:
        raise ConfigError(f"--wait-companion = {a.wait_companion!r} must be >= 0")
    return Options(
        sc=sc, af=af, seed=a.seed, listen=check_link("--listen", a.listen),
        gcs=check_link("--gcs", a.gcs, allow_none=True), lockstep=a.lockstep,
        speed=_positive("--speed", a.speed, 1000.0),
        offboard_timeout_s=_positive("--offboard-timeout", a.offboard_timeout, 3600.0),
        lockstep_timeout_s=_positive("--lockstep-timeout", a.lockstep_timeout, 3600.0),
        log=a.log, duration_s=duration, wait_companion_s=a.wait_companion, signing_key=key,
        link_blackouts=tuple(parse_blackout(b) for b in a.link_blackout),
        companion_id=_mavlink_id("--companion-id", a.companion_id),
        hold_timeout_s=_hold_timeout(a.hold_timeout),
        command_max_age_s=_positive("--command-max-age", a.command_max_age, 3600.0))


def _hold_timeout(hold: float) -> float:
    """--hold-timeout; at or above --offboard-timeout there is no stabilising stage."""
    if not (math.isfinite(hold) and 0.0 <= hold <= 3600.0):
        raise ConfigError(f"--hold-timeout = {hold!r} is out of range [0, 3600] s")
    return hold


def _mavlink_id(name: str, ids) -> tuple[int, int]:
    sys_id, comp_id = ids
    if not (1 <= sys_id <= 255 and 0 <= comp_id <= 255):
        raise ConfigError(f"{name} = {sys_id} {comp_id}: system 1..255, component 0..255")
    return int(sys_id), int(comp_id)

