"""`lpvftc sitl`: the nonlinear plant flown as a MAVLink 2 vehicle (system 1, component 1).

The companion talks to this process as it would to an autopilot: it receives noisy
telemetry and sends per-motor commands. The truth (faults, mass, voltage) stays here.

State: the plant state s (16,) of `sitl.sim.plant` (paper frame, SI units), the held motor
    command (PWM, [0, pwm_max]), the offboard-loss failsafe mode and the counters.
Inputs (wire): SET_ACTUATOR_CONTROL_TARGET (motors 1..4 as controls[0..3], normalized
    to [0, 1]: PWM = controls[i] * pwm_max), TIMESYNC requests, HEARTBEAT; on the
    companion link only from the companion's ids (--companion-id, default 1/191): a
    command from any other id is refused ("wrong_source") and nothing from another id
    counts as a sign of life.
Outputs (wire), each control period k, t_k = k / control_hz s, time_boot_ms =
    round(1000 t_k), in this order:
      LOCAL_POSITION_NED (noisy, NED, m and m/s);
      BATTERY_STATUS and SYS_STATUS at 10 Hz (pack voltage in mV);
      SYSTEM_TIME and HEARTBEAT at 1 Hz (sim time);
      NAMED_VALUE_FLOAT "payload_kg" = announced total mass - airframe mass, for every
        announced payload event in (t_{k-1}, t_k], repeated in the next 4 periods;
      ACTUATOR_CONTROL_TARGET: the command actually applied to the motors over the
        period (t_{k-1}, t_k] that just ended (see "Applied command" below);
      ATTITUDE (noisy, FRD in NED, rad and rad/s) LAST: the end of step k's telemetry.
    The same telemetry goes to the ground station link (--gcs).
Parameters: the scenario (sitl/scenarios/*.toml), the airframe (companion/config/
    airframe.toml), and the options of `build_parser`.

Frames: the measurement is taken in the paper frame (plant.measure) and converted once,
by companion.link.frames.ned_from_paper_state. Unmeasured states go out as NaN.

Clocks: with --lockstep the plant waits for the command answering each step (matched
by time_usec == 1000 * time_boot_ms of the step) for at most --lockstep-timeout wall
seconds, then holds the last valid command: same seed and same commands give the same
truth. Without it the plant advances one control period every 1 / (control_hz * speed)
wall seconds and a command takes effect at the physics substep it arrives in.

Applied command: what an autopilot's own actuator-output log holds, not ground truth.
    ACTUATOR_CONTROL_TARGET group_mlx 0, time_usec = 1000 * time_boot_ms of step k,
    controls[0..3] = motors 1..4 as PWM / pwm_max in [0, 1], controls[4..7] = 0: the
    companion's command, the command held after a lost or late one, or the failsafe's
    (zeros once disarmed). When the command changed within the period (without
    lockstep a command takes effect at the physics substep it arrives in, and the
    failsafe may end mid-period) it is the time-weighted mean over the period's physics
    substeps, which is what drives the regression of a first-order model over the
    period; otherwise it is that command exactly. Step 0 reports the command held
    before it (the initial hover trim). The MCAP log holds the same as "/applied":
    {t_s = t_k, u_pwm (4), controls (4, in [0, 1]), source}, source "companion" (a
    command of the companion took effect in the period), "hold" (the previous command
    held: none arrived, or before the first), "stabilise" (no command for the hold
    timeout: the vehicle's own law at its altitude) or "failsafe" (the fallback
    descending, or disarmed);
    with several in one period, the last one's.

Link blackout (--link-blackout T0:DURATION, sim seconds, repeatable; fault injection for
tests): for steps with T0 <= t_k < T0 + DURATION nothing is sent on the companion link
and everything received on it is dropped unread (counted as "blackout_dropped", not a
sign of life), as if the radio were out; the GCS link is not affected. In lockstep the
blacked-out steps are paced at real time (one control period of wall time each,
instead of waiting for a command that cannot come), so the companion sees the gap in
wall time as in flight and its stale-telemetry timeout (wall time) acts as it would;
the blackout itself falls on the same steps in every run (sitl.tools.netem's blackouts are
in wall time since the proxy started, which in lockstep falls on arbitrary sim times).

Offboard-loss failsafe (armed by the first valid command, as PX4 arms its offboard-loss
check only once offboard has been engaged): the last valid command is held as it was
for --hold-timeout s (0.1) of sim time; then the vehicle stabilises itself with its own
fallback law (`fallback_pwm` at the altitude it had: level, brake the horizontal
velocity, the collective of the last command), since a raw motor command held open
loop tilts it further every period; with no valid command for --offboard-timeout s
(0.5) the failsafe proper: the same law descending at 0.3 m/s, then disarm on the
ground. A valid command while still armed leaves either.

Signing (--signing-key FILE, see companion.link.signing): every packet sent on both links is
signed (one random link id per process, timestamps from the wall clock); every message
received on either link that is unsigned, wrongly signed, replayed or too far in the
future is dropped before it is looked at (it does not count as a sign of life either),
and counted by kind and link (/stats "signing_rejected", "gcs_signing_rejected"; a
stderr status line at most every 10 s while there are new rejections). SETUP_SIGNING is
never acted on nor forwarded, signed or not ("setup_signing_refused").

Pure core: `telemetry` (wire values of one step), `parse_command` (command
validation), `fallback_pwm` (the autopilot's fallback controller). The rest is the shell:
sockets, clocks, signals and the MCAP log (topics /truth, /measurement, /events, /stats,
log time = sim time). Rejections (invalid commands by reason, bad data per link,
signing by kind and link) are counted; a stderr status line lists them all at most
every 10 s while there are new ones, and again at exit (`companion.link.signing.
StatusReporter`), with one /events record per group with new rejections; /stats holds
them at exit as "rejections" {group: {kind: n}}.
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import select
import signal
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

# pymavlink picks the wire protocol from this variable when a dialect is loaded; it is
# set before mavutil is imported, and the dialect is loaded again in `open_link` in case
# mavutil was imported earlier by someone else.
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

import numpy as np  # noqa: E402

from companion.core.config import (DEFAULT_AIRFRAME, N_MOTORS, N_STATES, Airframe,  # noqa: E402
                              AirframeConfig, ConfigError, load_airframe)
from companion.link.frames import ned_from_paper_state  # noqa: E402
from companion.logs.mcaplog import McapLog  # noqa: E402
from companion.core.model import mixer  # noqa: E402
from companion.link.framing import align_datagrams  # noqa: E402
from companion.link.signing import (SETUP_SIGNING_ID, StatusReporter,  # noqa: E402
                               guard_connection, load_key, new_link_id)

from sitl.sim import plant  # noqa: E402
from sitl.sim.scenario_config import (Scenario, announcements, events, load_scenario,  # noqa: E402
                              reference_at, truth_at)

PROG = "lpvftc sitl"
SYSTEM_ID = 1                     # the vehicle's MAVLink system id
COMPONENT_ID = 1                  # MAV_COMP_ID_AUTOPILOT1
VOLTAGE_NOISE_STD_V = 0.02        # V, as sitl.sim.runner.VOLTAGE_NOISE_STD_V (a test pins it)
BATTERY_HZ = 10                   # BATTERY_STATUS and SYS_STATUS rate, sim time
SLOW_HZ = 1                       # HEARTBEAT and SYSTEM_TIME rate, sim time
PAYLOAD_REPEATS = 4               # a payload announcement is sent 1 + 4 times
PAYLOAD_NAME = b"payload_kg"      # NAMED_VALUE_FLOAT name (exactly char[10])
CONTROL_TOL = 1e-6                # accepted slack outside [0, 1] on a normalized command
UINT16_MAX = 65535                # "not sent" in the uint16 voltage fields
MV_MAX = 65534                    # largest voltage a uint16 mV field can carry
INT16_MAX = 32767                 # BATTERY_STATUS temperature: unknown
COMPANION_LOST_WALL_S = 5.0       # lockstep: no message at all this long -> do not wait
UDP_CLIENT_TIMEOUT_S = 5.0        # udpin: forget a second client silent this long
POLL_MAX_S = 0.05                 # longest single select(), so signals are seen quickly
RESYNC_BEHIND_S = 0.25            # real time: this far behind schedule -> restart clock
STATUS_COMPLETE = "scenario complete"
STATUS_LOST = "offboard lost: failsafe"
STATUS_REGAINED = "offboard regained"
STATUS_DISARMED = "failsafe: landed, disarmed"
REJECT_REASONS = ("malformed", "wrong_target", "wrong_group", "non_finite", "out_of_range",
                  "wrong_source")
APPLIED_SOURCES = ("companion", "hold", "stabilise", "failsafe")
STATUS_CHECK_S = 0.25             # wall s between checks of the status line
_LINK_RE = re.compile(r"^(udpin|udpout):([^:\s]+):(\d{1,5})$")


# --------------------------------------------------------------------------- pure core


@dataclass(frozen=True)
class Telemetry:
    """Wire values of one control step (NED/FRD, MAVLink units).

    pos_ned_m, vel_ned_m_s, att_frd_rad, rates_frd_rad_s: 3 floats each (NaN where not
    measured); voltage_mv: SYS_STATUS voltage_battery; cells_mv: the 10 BATTERY_STATUS
    voltages; battery_due / slow_due: BATTERY_STATUS + SYS_STATUS, and HEARTBEAT +
    SYSTEM_TIME, go out this step; payloads: (time_boot_ms of the event, payload_kg) of
    each announcement sent this step.
    """
    time_boot_ms: int
    pos_ned_m: tuple
    vel_ned_m_s: tuple
    att_frd_rad: tuple
    rates_frd_rad_s: tuple
    voltage_mv: int
    cells_mv: tuple
    battery_due: bool
    slow_due: bool
    payloads: tuple


def step_time_s(k: int, control_hz: int) -> float:
    """t_k = k / control_hz, in s."""
    return k / control_hz


def time_boot_ms(t_s: float) -> int:
    """MAVLink time_boot_ms of sim time t_s."""
    return int(round(t_s * 1000.0))


def due(k: int, control_hz: int, rate_hz: int) -> bool:
    """True when a rate_hz stream sends at step k: at k = 0 and whenever
    floor(t_k * rate_hz) steps on (every step if rate_hz >= control_hz)."""
    return k == 0 or (k * rate_hz) // control_hz != ((k - 1) * rate_hz) // control_hz


def battery_mv(voltage_v: float) -> tuple[int, tuple]:
    """(SYS_STATUS voltage_battery, BATTERY_STATUS voltages[10]) of a pack voltage in V.

    Cells unknown: voltages[0] is the whole pack; above 65534 mV it carries 65534 and the
    excess goes into voltages[1] (MAVLink BATTERY_STATUS); unused entries are UINT16_MAX.
    """
    mv = int(round(min(max(float(voltage_v), 0.0), 2 * MV_MAX / 1000.0) * 1000.0))
    if mv > MV_MAX:
        cells = (MV_MAX, mv - MV_MAX) + (UINT16_MAX,) * 8
    else:
        cells = (mv,) + (UINT16_MAX,) * 9
    return min(mv, MV_MAX), cells


def payload_announcements(sc: Scenario, k: int, airframe_mass_kg: float) -> tuple:
    """Announcements on the wire at step k: ((time_boot_ms of the event, payload_kg), ...).

    An announced payload event with t_{k-1} < t_s <= t_k is sent at step k and again at
    the next PAYLOAD_REPEATS steps, so step k sends the events in (t_{k-5}, t_k]. As in
    sitl.sim.runner, nothing is announced at k = 0 (the start mass is announced_mass_kg,
    known in advance), hence the lower bound is clipped at 0.
    """
    if k <= 0:
        return ()
    hz = sc.control_hz
    lo = max(step_time_s(k - 1 - PAYLOAD_REPEATS, hz), 0.0)
    return tuple((time_boot_ms(t_s), float(mass_kg) - float(airframe_mass_kg))
                 for t_s, mass_kg in announcements(sc, lo, step_time_s(k, hz)))


def telemetry(y_paper, voltage_v: float, k: int, sc: Scenario,
              airframe_mass_kg: float) -> Telemetry:
    """Wire values of step k from the noisy paper-frame measurement y_paper (12,) and
    the noisy pack voltage (V). Pure."""
    pos, vel, att, rates = ned_from_paper_state(np.asarray(y_paper, dtype=float))
    hz = sc.control_hz
    v_mv, cells = battery_mv(voltage_v)
    return Telemetry(
        time_boot_ms=time_boot_ms(step_time_s(k, hz)),
        pos_ned_m=tuple(float(v) for v in pos), vel_ned_m_s=tuple(float(v) for v in vel),
        att_frd_rad=tuple(float(v) for v in att),
        rates_frd_rad_s=tuple(float(v) for v in rates),
        voltage_mv=v_mv, cells_mv=cells,
        battery_due=due(k, hz, BATTERY_HZ), slow_due=due(k, hz, SLOW_HZ),
        payloads=payload_announcements(sc, k, airframe_mass_kg))


def parse_command(fields, pwm_max: float):
    """Validate a SET_ACTUATOR_CONTROL_TARGET given as a field mapping (msg.to_dict()).

    Returns (pwm (4,) in [0, pwm_max], "ok") or (None, reason), reason in
    REJECT_REASONS. Accepted: target (SYSTEM_ID, COMPONENT_ID), group_mlx 0, controls[0..3]
    (motors 1..4) finite and within [0, 1] up to CONTROL_TOL (then clipped). Channels
    4..7 are not motors and are not checked. time_usec is the shell's business.
    """
    try:
        target = (int(fields["target_system"]), int(fields["target_component"]))
        group = int(fields["group_mlx"])
        controls = [float(c) for c in fields["controls"]]
    except (KeyError, TypeError, ValueError):
        return None, "malformed"
    if target != (SYSTEM_ID, COMPONENT_ID):
        return None, "wrong_target"
    if group != 0:
        return None, "wrong_group"
    if len(controls) < N_MOTORS:
        return None, "malformed"
    c = np.array(controls[:N_MOTORS])
    if not np.all(np.isfinite(c)):
        return None, "non_finite"
    if np.any(c < -CONTROL_TOL) or np.any(c > 1.0 + CONTROL_TOL):
        return None, "out_of_range"
    return np.clip(c, 0.0, 1.0) * float(pwm_max), "ok"


def applied_report(segments, held_pwm, held_source: str, pwm_max: float):
    """What the motors were driven with over one control period. Pure.

    segments: ((n_substeps, pwm (4,), source), ...) in time order, as integrated; empty
    for a period not integrated yet (step 0), then (held_pwm, held_source) is reported.
    Returns (pwm (4,) PWM, controls: 8 floats of ACTUATOR_CONTROL_TARGET, source):
    the single command when all segments carry the same one (bit for bit), otherwise
    the substep-weighted mean sum n_i pwm_i / sum n_i; source of the last segment.
    """
    if not segments:
        pwm, source = np.asarray(held_pwm, dtype=float), held_source
    else:
        first = np.asarray(segments[0][1], dtype=float)
        if all(np.array_equal(first, seg[1]) for seg in segments[1:]):
            pwm = first
        else:
            n = sum(seg[0] for seg in segments)
            pwm = sum(seg[0] * np.asarray(seg[1], dtype=float) for seg in segments) / n
        source = segments[-1][2]
    pwm = np.clip(pwm, 0.0, pwm_max)
    controls = [float(v) for v in np.clip(pwm / pwm_max, 0.0, 1.0)] + [0.0] * 4
    return pwm, controls, source


def in_blackout(t_s: float, blackouts) -> bool:
    """True when t_s lies in one of the [t0, t1) windows (sim s)."""
    return any(t0 - 1e-9 <= t_s < t1 - 1e-9 for t0, t1 in blackouts)


@dataclass(frozen=True)
class FallbackGains:
    """Gains of the vehicle's own fallback controller (`fallback_pwm`).

    Attitude: critically damped at 4 rad/s, well inside the 15 rad/s motor lag.
    Horizontal: the velocity is braked at brake_1_s (1 rad/s, well below the attitude
    loop) through a tilt reference limited to max_tilt_rad (PX4's failsafe descends
    with its position controller holding; a level-only fallback kept the drift a
    companion's failure had left, 3 m/s in one campaign run).
    Vertical: PD on the error to a target descending at descent_m_s.
    """
    att_kp_1_s2: float = 16.0      # rad/s^2 per rad, roll and pitch
    att_kd_1_s: float = 8.0        # rad/s^2 per rad/s, roll and pitch
    yaw_rate_kd_1_s: float = 4.0   # rad/s^2 per rad/s, yaw rate damping (yaw angle free)
    z_kp_1_s2: float = 2.0         # m/s^2 per m
    z_kd_1_s: float = 2.5          # m/s^2 per m/s
    descent_m_s: float = 0.3       # m/s, descent speed
    min_tilt_cos: float = 0.5      # tilt compensation is limited to 1 / 0.5
    brake_1_s: float = 1.0         # m/s^2 per m/s, horizontal velocity braking
    max_tilt_rad: float = 0.2      # rad, limit of the braking tilt reference


FALLBACK = FallbackGains()
# Holding on its own between the hold timeout and the failsafe: the same law at the
# altitude it had, without descending.
STABILISE = dataclasses.replace(FALLBACK, descent_m_s=0.0)


def fallback_pwm(s, collective_pwm: float, z_target_m: float, af: Airframe,
                 gains: FallbackGains = FALLBACK) -> np.ndarray:
    """The autopilot's fallback: PWM (4,) that brakes the vehicle level and descends. Pure.

    s: true plant state (16,), paper frame (the autopilot knows its own state);
    collective_pwm: mean of the last valid command, the hover thrust it held, PWM;
    z_target_m: altitude target (paper z up), which the caller lowers at descent_m_s.
    Nominal model only (no knowledge of faults or battery):
        T_hold = 4 Km collective,  m_hat = T_hold / g
        u_z     = (T_hold + m_hat (kp_z (z_t - z) + kd_z (-v_d - vz))) / (cos phi cos theta)
        theta_r = clip(-brake (c vx + s vy) / g), phi_r = clip(-brake (s vx - c vy) / g)
                  (c, s of psi; clipped to +-max_tilt; small angles in (1) give
                  v_dot = -brake v in the world frame whatever the heading)
        u_phi   = Ix (kp (phi_r - phi) - kd p),   u_theta = Iy (kp (theta_r - theta) - kd q),
        u_psi   = Iz (-kd_r r)
        thrusts = Mix^-1 [u_z, u_theta, u_phi, u_psi],  PWM = thrust / Km, clipped.
    """
    x = np.asarray(s, dtype=float)
    vx, vy = x[1], x[3]
    z, vz, phi, p, theta, q, r = x[4], x[5], x[6], x[7], x[8], x[9], x[11]
    g = gains
    lim = g.max_tilt_rad
    # Small angles in (1): [x'', y''] = g [[c, s], [s, -c]] [theta, phi] (c, s of psi);
    # that matrix is its own inverse, so a = -brake v needs these tilts.
    cpsi, spsi = math.cos(x[10]), math.sin(x[10])
    k = g.brake_1_s / af.gravity_m_s2
    theta_r = min(max(-k * (cpsi * vx + spsi * vy), -lim), lim)
    phi_r = min(max(-k * (spsi * vx - cpsi * vy), -lim), lim)
    thrust_hold = N_MOTORS * af.km_n * max(float(collective_pwm), 0.0)
    m_hat = thrust_hold / af.gravity_m_s2
    tilt = max(math.cos(phi) * math.cos(theta), g.min_tilt_cos)
    acc_z = g.z_kp_1_s2 * (z_target_m - z) + g.z_kd_1_s * (-g.descent_m_s - vz)
    u_z = max(thrust_hold + m_hat * acc_z, 0.0) / tilt
    u_theta = af.iy_kg_m2 * (g.att_kp_1_s2 * (theta_r - theta) - g.att_kd_1_s * q)
    u_phi = af.ix_kg_m2 * (g.att_kp_1_s2 * (phi_r - phi) - g.att_kd_1_s * p)
    u_psi = af.iz_kg_m2 * (-g.yaw_rate_kd_1_s * r)
    thrusts = np.linalg.solve(mixer(af), np.array([u_z, u_theta, u_phi, u_psi]))
    return np.clip(thrusts / af.km_n, 0.0, af.pwm_max)


# --------------------------------------------------------------------------- shell


class _ArgParser(argparse.ArgumentParser):
    def error(self, message):          # one line, exit status 2 (companion.cli style)
        raise ConfigError(message)


def build_parser() -> argparse.ArgumentParser:
    ap = _ArgParser(prog=PROG, description="The nonlinear plant as a MAVLink 2 vehicle "
                    "(system 1, component 1).")
    ap.add_argument("--scenario", default="2", help="scenario number 1..3 or a TOML file")
    ap.add_argument("--seed", type=int, default=1, help="measurement-noise seed")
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
    ap.add_argument("--lockstep-timeout", type=float, default=0.5,
                    help="wall seconds to wait for a step's command")
    ap.add_argument("--log", type=Path, default=None, help="MCAP log file")
    ap.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME)
    ap.add_argument("--duration", type=float, default=None,
                    help="sim seconds (default: the scenario's)")
    ap.add_argument("--wait-companion", type=float, default=30.0,
                    help="lockstep: wall seconds to wait for the companion's HEARTBEAT")
    ap.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="MAVLink 2 signing: 32 raw bytes or 64 hex characters, mode 600; "
                         "sign everything sent, drop unsigned or badly signed input")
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


def parse_options(argv) -> Options:
    """Parse and validate the command line; raises ConfigError with a one-line message."""
    a = build_parser().parse_args(argv)
    key = load_key(a.signing_key) if a.signing_key is not None else None
    sc = load_scenario(int(a.scenario) if a.scenario.isdigit() else Path(a.scenario))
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
        hold_timeout_s=_hold_timeout(a.hold_timeout))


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


def open_link(device: str):
    """A pymavlink connection as system 1, component 1, MAVLink 2, common dialect.

    pymavlink binds udpin sockets with SO_REUSEADDR, so on Linux a second vehicle could
    bind the same port and silently share its traffic: a plain bind first refuses a port
    in use (OSError).
    """
    m = _LINK_RE.match(device)
    if m and m.group(1) == "udpin":
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.bind((m.group(2), int(m.group(3))))
    mavutil.set_dialect("common")
    conn = mavutil.mavlink_connection(device, source_system=SYSTEM_ID,
                                      source_component=COMPONENT_ID, robust_parsing=True,
                                      udp_timeout=UDP_CLIENT_TIMEOUT_S)
    conn.framing = align_datagrams(conn)      # one datagram at a time (udpframing)
    return conn


class _Stop:
    """SIGINT / SIGTERM set a flag; the loop checks it at least every POLL_MAX_S."""

    def __init__(self):
        self.flag = False
        self._old = {}

    def install(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._old[sig] = signal.signal(sig, self._handler)
            except ValueError:      # not the main thread: leave signals alone
                pass

    def restore(self):
        for sig, old in self._old.items():
            signal.signal(sig, old)

    def _handler(self, signum, frame):
        self.flag = True


class Vehicle:
    """The process loop around the pure core: one instance per run."""

    def __init__(self, opt: Options, companion, gcs, log: McapLog | None, stop: _Stop):
        self.opt = opt
        self.sc = opt.sc
        self.af = opt.af.airframe
        self.battery = opt.af.battery
        self.links = [("companion", companion)] + ([("gcs", gcs)] if gcs is not None else [])
        self.log = log
        self.stop = stop
        self.rng = np.random.default_rng(opt.seed)
        self.hz = self.sc.control_hz
        self.dt = 1.0 / self.hz
        self.n_sub = self.sc.n_sub
        self.noise_std = np.asarray(self.sc.noise.std, dtype=float)
        self.measured_idx = list(self.sc.noise.measured_idx)
        truth0 = truth_at(self.sc, 0.0)
        pos0 = np.asarray(self.sc.initial_pos_m, dtype=float)
        if self.sc.start_on_ground:
            self.s = np.zeros(plant.N_PLANT)
            self.s[0], self.s[2] = pos0[0], pos0[1]
            self.cmd = np.zeros(N_MOTORS)
        else:
            self.s = plant.hover_state(self.af, self.battery, truth0, pos_m=pos0)
            # Before the first command the vehicle holds its initial hover trim.
            try:
                self.cmd = plant.hover_pwm(self.af, self.battery, truth0)
            except ValueError as exc:
                raise ConfigError(f"{self.sc.source}: cannot start hovering: {exc}") from None
        self.applied = self.cmd.copy()
        self.applied_source = "hold"              # of self.applied, see APPLIED_SOURCES
        self.segments: list = []                  # this period: (substeps, pwm, source)
        self.blacked = False                      # the companion link is dead this step
        self.blackout_wall0 = 0.0                 # lockstep: wall time and step at the
        self.blackout_start_k = 0                 # current blackout's first step, and
        self.blackout_last_k = -2                 # the last blacked-out step
        self.t_last_cmd: float | None = None     # sim time of the last valid command
        self.failsafe = False
        self.disarmed = False
        self.fs_collective = 0.0
        self.hold_z: float | None = None          # altitude kept while stabilising
        self.fs_z0 = 0.0
        self.fs_t0 = 0.0
        self.k = 0
        self.t = 0.0
        self.truth = truth0
        self.tick_wall = time.monotonic()
        self.companion_seen = False
        self.last_companion_rx = time.monotonic()
        self.expect_usec: int | None = None       # lockstep: time_usec being waited for
        self.step_cmd = None                      # lockstep: this step's command
        self.arrivals: list = []                  # real time: (wall s, pwm) accepted
        self.event_i = 0
        self.events = list(events(self.sc))
        self.rejected = Counter({r: 0 for r in REJECT_REASONS})
        self.ignored: Counter = Counter()
        self.gcs_ignored: Counter = Counter()
        self.count = Counter({k: 0 for k in (
            "steps", "commands_accepted", "commands_stale", "commands_future",
            "commands_while_disarmed", "lockstep_timeouts", "timesync_answered",
            "heartbeats_received", "failsafe_entries", "overruns", "impacts",
            "setup_signing_refused", "blackout_steps", "blackout_dropped")})
        self.bad_data: Counter = Counter()        # undecodable input, per link
        # Signing: one guard per link, one link id for the process.
        self.guards: dict = {}
        if opt.signing_key is not None:
            link_id = new_link_id()
            self.guards = {name: guard_connection(link, opt.signing_key, link_id)
                           for name, link in self.links}
        self.reporter = StatusReporter(time.monotonic())
        self.next_status_check = 0.0

    # ------------------------------------------------------------------ receiving

    def vehicle_time_ns(self) -> int:
        """Sim time now, ns: t_k, plus the elapsed part of the period in real time."""
        t = self.t
        if not self.opt.lockstep:
            t += min(max(time.monotonic() - self.tick_wall, 0.0) * self.opt.speed, self.dt)
        return int(round(t * 1e9))

    def poll(self, timeout_s: float) -> None:
        """Wait up to timeout_s for input on any link and handle everything queued."""
        fds = {link.port.fileno(): (name, link) for name, link in self.links}
        try:
            ready, _, _ = select.select(list(fds), [], [], max(timeout_s, 0.0))
        except InterruptedError:       # pragma: no cover - PEP 475 retries select
            return
        for fd in ready:
            name, link = fds[fd]
            self._drain(name, link)
        now = time.monotonic()
        if now >= self.next_status_check:
            self.next_status_check = now + STATUS_CHECK_S
            self._report_status(final=False)

    def _drain(self, name: str, link) -> None:
        for _ in range(10000):         # bounded: at most this many messages per call
            msg = link.recv_msg()
            if msg is None:
                # recv_msg reads one datagram per call; keep going while more are queued.
                more, _, _ = select.select([link.port], [], [], 0.0)
                if not more:
                    return
                continue
            self._handle(name, link, msg)

    def _handle(self, name: str, link, msg) -> None:
        if self.blacked and name == "companion":
            self.count["blackout_dropped"] += 1    # the radio is out: never seen
            return
        guard = self.guards.get(name)
        if guard is not None and guard.screen(msg):
            return                             # counted by the guard; not a sign of life
        kind = msg.get_type()
        if kind == "BAD_DATA":
            self.bad_data[name] += 1
            return
        if msg.get_msgId() == SETUP_SIGNING_ID:
            self.count["setup_signing_refused"] += 1   # never acted on nor forwarded
            return
        if kind.startswith("UNKNOWN"):
            # An id outside the dialect: pymavlink gives it no source ids; never acted on.
            (self.ignored if name == "companion" else self.gcs_ignored)["UNKNOWN"] += 1
            return
        if name == "companion" and \
                (msg.get_srcSystem(), msg.get_srcComponent()) != self.opt.companion_id:
            # Someone else on the companion's port: never obeyed, no sign of life.
            if kind == "SET_ACTUATOR_CONTROL_TARGET":
                self.rejected["wrong_source"] += 1
            else:
                self.ignored["other source"] += 1
            return
        if kind == "TIMESYNC":
            if msg.tc1 == 0:
                link.mav.timesync_send(self.vehicle_time_ns(), msg.ts1)
                self.count["timesync_answered"] += 1
            else:
                (self.ignored if name == "companion" else self.gcs_ignored)["TIMESYNC_reply"] += 1
            if name == "companion":
                self.last_companion_rx = time.monotonic()
            return
        if name != "companion":
            if kind != "HEARTBEAT":
                self.gcs_ignored[kind] += 1
            return
        self.last_companion_rx = time.monotonic()
        if kind == "HEARTBEAT":
            self.companion_seen = True
            self.count["heartbeats_received"] += 1
        elif kind == "SET_ACTUATOR_CONTROL_TARGET":
            self._command(msg)
        else:
            self.ignored[kind] += 1

    def _command(self, msg) -> None:
        pwm, reason = parse_command(msg.to_dict(), self.af.pwm_max)
        if pwm is None:
            self.rejected[reason] += 1
            return
        if self.opt.lockstep:
            if self.expect_usec is None or self.step_cmd is not None:
                self.count["commands_stale"] += 1      # between steps or a duplicate
                return
            if msg.time_usec < self.expect_usec:
                self.count["commands_stale"] += 1
                return
            if msg.time_usec > self.expect_usec:
                self.count["commands_future"] += 1
                return
            self.step_cmd = pwm
        else:
            self.arrivals.append((time.monotonic(), pwm))
        self.count["commands_accepted"] += 1

    # ------------------------------------------------------------------ sending

    def _each(self, send) -> None:
        for name, link in self.links:
            if self.blacked and name == "companion":
                continue                           # the companion link is dead
            send(link.mav)

    def statustext(self, severity: int, text: str) -> None:
        data = text.encode("ascii")[:50]
        self._each(lambda mav: mav.statustext_send(severity, data))

    def heartbeat(self) -> None:
        m = mavutil.mavlink
        base = m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self.disarmed:
            status = m.MAV_STATE_STANDBY
        else:
            base |= m.MAV_MODE_FLAG_SAFETY_ARMED
            status = m.MAV_STATE_CRITICAL if self.failsafe else m.MAV_STATE_ACTIVE
        self._each(lambda mav: mav.heartbeat_send(m.MAV_TYPE_QUADROTOR,
                                                  m.MAV_AUTOPILOT_GENERIC, base, 0, status))

    def send_telemetry(self, tel: Telemetry, applied_controls=None) -> None:
        """Step k's telemetry; applied_controls: the 8 controls of the command applied
        over the period that just ended (ACTUATOR_CONTROL_TARGET, before ATTITUDE)."""
        ms = tel.time_boot_ms
        pos, vel = tel.pos_ned_m, tel.vel_ned_m_s
        self._each(lambda mav: mav.local_position_ned_send(ms, *pos, *vel))
        if tel.battery_due:
            self._each(lambda mav: mav.battery_status_send(
                0, 0, 0, INT16_MAX, list(tel.cells_mv), -1, -1, -1, -1))
            self._each(lambda mav: mav.sys_status_send(
                0, 0, 0, 0, tel.voltage_mv, -1, -1, 0, 0, 0, 0, 0, 0))
        if tel.slow_due:
            unix_us = int(time.time() * 1e6)
            self._each(lambda mav: mav.system_time_send(unix_us, ms))
            self.heartbeat()
        for ev_ms, value in tel.payloads:
            self._each(lambda mav: mav.named_value_float_send(ev_ms, PAYLOAD_NAME, value))
        if applied_controls is not None:
            self._each(lambda mav: mav.actuator_control_target_send(ms * 1000, 0,
                                                                    applied_controls))
        att, rates = tel.att_frd_rad, tel.rates_frd_rad_s
        self._each(lambda mav: mav.attitude_send(ms, *att, *rates))   # last: end of step

    def signing_rejected(self) -> dict:
        """Rejections by kind: the companion link's as they are, the GCS link's as
        'gcs <kind>'."""
        out: Counter = Counter()
        for name, guard in self.guards.items():
            for kind, n in guard.counts.items():
                out[kind if name == "companion" else f"{name} {kind}"] += n
        return out

    def rejections(self) -> dict:
        """Every rejection count by group and kind: {group: {kind: n}}."""
        groups = {"commands": dict(self.rejected),
                  "bad data": {name: self.bad_data[name] for name, _ in self.links}}
        for name, link in self.links:
            framing = getattr(link, "framing", None)
            if framing is not None:
                groups["framing" if name == "companion" else f"{name} framing"] = \
                    dict(framing.counts)
        for name, guard in self.guards.items():
            groups["signing" if name == "companion" else f"{name} signing"] = dict(guard.counts)
        return groups

    def _report_status(self, final: bool) -> None:
        now = time.monotonic()
        if not final and not self.reporter.due(now):
            return
        groups = self.rejections()
        rep = self.reporter.flush(groups, now) if final else self.reporter.poll(groups, now)
        if rep is not None:
            print(f"{PROG}: {rep.line}", file=sys.stderr, flush=True)
            for group, text in rep.parts.items():
                self._event(self.t, group, text)

    # ------------------------------------------------------------------ logging

    def _log(self, topic: str, t_s: float, msg: dict) -> None:
        if self.log is not None:
            self.log.log(topic, t_s, msg)

    def _event(self, t_s: float, kind: str, text: str) -> None:
        self._log("/events", t_s, {"t_s": t_s, "kind": kind, "text": text})

    def _scenario_events(self, t: float) -> None:
        while self.event_i < len(self.events) and self.events[self.event_i][0] <= t + 1e-12:
            t_s, kind, text = self.events[self.event_i]
            self._event(t_s, kind, text)
            self.event_i += 1

    # ------------------------------------------------------------------ modes

    def _valid_command(self, pwm, t_cmd: float) -> None:
        """A valid command takes effect (not once disarmed); it ends the failsafe."""
        if self.disarmed:
            self.count["commands_while_disarmed"] += 1
            return
        self.cmd = pwm
        self.t_last_cmd = t_cmd
        self.applied = pwm
        self.applied_source = "companion"
        self.hold_z = None
        if self.failsafe:
            self.failsafe = False
            self.statustext(mavutil.mavlink.MAV_SEVERITY_NOTICE, STATUS_REGAINED)
            self._event(t_cmd, "failsafe", STATUS_REGAINED)

    def _update_failsafe(self, t: float) -> None:
        """Enter the failsafe when commands stopped; set the command of the period."""
        if self.disarmed:
            self.applied = np.zeros(N_MOTORS)
            self.applied_source = "failsafe"
            return
        if (not self.failsafe and self.t_last_cmd is not None
                and t - self.t_last_cmd >= self.opt.offboard_timeout_s - 1e-9):
            self.failsafe = True
            self.fs_collective = float(np.mean(self.cmd))
            self.fs_z0, self.fs_t0 = float(self.s[4]), t
            self.count["failsafe_entries"] += 1
            self.statustext(mavutil.mavlink.MAV_SEVERITY_WARNING, STATUS_LOST)
            self._event(t, "failsafe", STATUS_LOST)
        if not self.failsafe:
            hold = self.opt.hold_timeout_s
            if (hold > 0.0 and self.t_last_cmd is not None
                    and t - self.t_last_cmd >= hold - 1e-9):
                # A raw motor command held open loop tilts the vehicle further every
                # period (its differences are torques): stabilise on the autopilot's
                # own law, at the last collective, until commands or the failsafe.
                if self.hold_z is None:
                    self.hold_z = float(self.s[4])
                    self.count["stabilise_entries"] += 1
                    self._event(t, "hold", "no command: stabilising")
                self.applied = fallback_pwm(self.s, float(np.mean(self.cmd)), self.hold_z,
                                            self.af, STABILISE)
                self.applied_source = "stabilise"
            return
        if plant.on_ground(self.s):
            self.disarmed = True
            self.applied = np.zeros(N_MOTORS)
            self.applied_source = "failsafe"
            self.s = self.s.copy()
            self.s[plant.THRUST] = 0.0
            self.statustext(mavutil.mavlink.MAV_SEVERITY_WARNING, STATUS_DISARMED)
            self._event(t, "failsafe", STATUS_DISARMED)
            self.heartbeat()
            return
        z_target = self.fs_z0 - FALLBACK.descent_m_s * (t - self.fs_t0)
        self.applied = fallback_pwm(self.s, self.fs_collective, z_target, self.af)
        self.applied_source = "failsafe"

    def _integrate(self, n: int) -> None:
        """Advance the plant by n physics substeps with the applied command."""
        if n <= 0:
            return
        self.segments.append((n, self.applied, self.applied_source))
        if self.disarmed:
            return
        self.s = plant.advance(self.s, self.applied, n * self.dt / self.n_sub, n, self.af,
                               self.battery, self.truth)

    # ------------------------------------------------------------------ periods

    def _begin_period(self) -> None:
        """A new period: nothing integrated yet; a command of an earlier period that
        keeps driving the motors is now held."""
        self.segments = []
        if self.applied_source == "companion":
            self.applied_source = "hold"

    def _period_blackout_lockstep(self) -> None:
        """Lockstep, companion link dead: one period of wall time per step (no command
        can come), serving the GCS link meanwhile."""
        if self.blackout_last_k != self.k - 1:
            self.blackout_wall0 = time.monotonic()
            self.blackout_start_k = self.k
        self.blackout_last_k = self.k
        deadline = self.blackout_wall0 + (self.k - self.blackout_start_k + 1) * self.dt
        while not self.stop.flag:
            remaining = deadline - time.monotonic()
            if remaining <= 0.0:
                break
            self.poll(min(remaining, POLL_MAX_S))
        self._update_failsafe(self.t)
        self._integrate(self.n_sub)

    def _period_lockstep(self) -> None:
        if self.blacked:
            self._period_blackout_lockstep()
            return
        self.expect_usec = time_boot_ms(self.t) * 1000
        self.step_cmd = None
        now = time.monotonic()
        lost = now - self.last_companion_rx > COMPANION_LOST_WALL_S
        end = now + (0.0 if lost else self.opt.lockstep_timeout_s)
        while self.step_cmd is None and not self.stop.flag:
            remaining = end - time.monotonic()
            if remaining <= 0.0:
                break
            self.poll(min(remaining, POLL_MAX_S))
        if lost:
            self.poll(0.0)
        self.expect_usec = None
        if self.step_cmd is not None:
            self._valid_command(self.step_cmd, self.t)
        else:
            self.count["lockstep_timeouts"] += 1
        self._update_failsafe(self.t)
        self._integrate(self.n_sub)

    def _period_realtime(self, start_wall: float) -> float:
        """One period in real time; returns the (possibly re-synchronised) start."""
        period_wall = self.dt / self.opt.speed
        tick = start_wall + self.k * period_wall
        deadline = tick + period_wall
        self.tick_wall = tick
        self._update_failsafe(self.t)
        done = 0
        while not self.stop.flag:
            now = time.monotonic()
            if now >= deadline:
                break
            self.poll(min(deadline - now, POLL_MAX_S))
            for wall, pwm in self.arrivals:
                j = min(max(int((wall - tick) / period_wall * self.n_sub), done), self.n_sub)
                self._integrate(j - done)
                done = j
                self._valid_command(pwm, self.t + j * self.dt / self.n_sub)
            self.arrivals.clear()
        self._integrate(self.n_sub - done)
        behind = time.monotonic() - deadline
        if behind > RESYNC_BEHIND_S:
            self.count["overruns"] += 1
            return time.monotonic() - (self.k + 1) * period_wall
        return start_wall

    # ------------------------------------------------------------------ run

    def wait_companion(self) -> bool:
        """Lockstep: wait for the companion's HEARTBEAT, sending ours at 1 Hz (wall)."""
        end = time.monotonic() + self.opt.wait_companion_s
        next_hb = 0.0
        while not self.companion_seen and not self.stop.flag:
            now = time.monotonic()
            if now >= end:
                return False
            if now >= next_hb:
                # Also on the companion link: with --listen udpout the companion learns
                # the vehicle's address from this heartbeat.
                self.heartbeat()
                next_hb = now + 1.0
            self.poll(min(end - now, next_hb - now, POLL_MAX_S))
        return True

    def run(self) -> dict:
        """Fly until the duration (or a signal); returns the /stats record."""
        n = int(round(self.opt.duration_s * self.hz)) + 1
        wall0 = time.monotonic()
        start_wall = wall0
        self.last_companion_rx = wall0
        step_records: list = []
        for k in range(n):
            if self.stop.flag:
                break
            self.k, self.t = k, step_time_s(k, self.hz)
            self.truth = truth_at(self.sc, self.t)
            y = plant.measure(self.s, self.rng, self.noise_std, self.measured_idx)
            v_meas = self.truth.voltage_v + VOLTAGE_NOISE_STD_V * self.rng.standard_normal()
            self._scenario_events(self.t)
            self.tick_wall = time.monotonic()
            u_pwm, controls, source = applied_report(self.segments, self.applied,
                                                     self.applied_source, self.af.pwm_max)
            self.blacked = in_blackout(self.t, self.opt.link_blackouts)
            if self.blacked:
                self.count["blackout_steps"] += 1
            tel = telemetry(y, v_meas, k, self.sc, self.af.mass_kg)
            self.send_telemetry(tel, controls)
            # The last step's records are written now, while the companion computes
            # (off the lockstep's critical path), in the same order as before.
            for topic, rec in step_records:
                self._log(topic, rec["t_s"], rec)
            self._log("/applied", self.t, {"t_s": self.t, "u_pwm": u_pwm,
                                           "controls": controls[:N_MOTORS], "source": source})
            self._begin_period()
            s_before = self.s
            if self.opt.lockstep:
                self._period_lockstep()
            else:
                start_wall = self._period_realtime(start_wall)
            if plant.impact(s_before, self.s):
                self.count["impacts"] += 1
                self._event(self.t, "impact", "hard touchdown")
            step_records = self._step_records(s_before, y, v_meas, tel.payloads)
            self.count["steps"] += 1
        for topic, rec in step_records:
            self._log(topic, rec["t_s"], rec)
        self.blacked = False                      # the end is told on every link
        completed = self.count["steps"] == n
        if completed:
            for i in range(3):
                self.statustext(mavutil.mavlink.MAV_SEVERITY_INFO, STATUS_COMPLETE)
                if i < 2:
                    time.sleep(0.005)
        wall = time.monotonic() - wall0
        return self._finish(wall, completed)

    def _step_records(self, s_k, y, v_meas, payloads=()) -> list:
        """The /truth and /measurement records of the step just flown, as (topic, record),
        built now (every array in them is a fresh one: nothing changes them later)."""
        if self.log is None:
            return []
        pos_ref, _, yaw_ref = reference_at(self.sc, self.t)
        return [
            ("/truth", {
                "t_s": self.t, "x_paper": s_k[:N_STATES], "fault": self.truth.fault,
                "mass_kg": self.truth.mass_kg, "voltage_v": self.truth.voltage_v,
                "pwm": self.applied, "failsafe": bool(self.failsafe),
                "armed": not self.disarmed, "ref_pos_m": pos_ref,
                "ref_yaw_rad": float(yaw_ref)}),
            # What went on the wire this step: the noisy state, the pack voltage and the
            # payload announcements (NAMED_VALUE_FLOAT payload_kg values, kg).
            ("/measurement", {"t_s": self.t, "x_paper_noisy": y, "voltage_v": float(v_meas),
                              "payload_kg": [float(v) for _, v in payloads]})]

    def _finish(self, wall_s: float, completed: bool) -> dict:
        n_rej = sum(self.rejected.values())
        summary = ", ".join(f"{r} {c}" for r, c in self.rejected.items() if c) or "none"
        self._event(self.t, "commands", f"rejected {n_rej} commands: {summary}")
        stats = {"t_s": self.t, "completed": completed, **dict(self.count),
                 "commands_rejected": dict(self.rejected),
                 "ignored": dict(self.ignored), "gcs_ignored": dict(self.gcs_ignored),
                 "wall_s": wall_s,
                 "steps_per_wall_s": self.count["steps"] / wall_s if wall_s > 0 else 0.0}
        self._report_status(final=True)
        stats["rejections"] = self.rejections()
        stats["bad_data"] = dict(self.bad_data)
        if self.guards:
            stats["signing_link_id"] = self.guards["companion"].link_id
            stats["signing_rejected"] = dict(self.guards["companion"].counts)
            if "gcs" in self.guards:
                stats["gcs_signing_rejected"] = dict(self.guards["gcs"].counts)
        self._log("/stats", self.t, stats)
        return stats


def main(argv=None) -> int:
    """`lpvftc sitl [options]`: 0 done or stopped by a signal, 2 bad input."""
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        opt = parse_options(argv)
    except SystemExit as exc:          # --help
        return int(exc.code or 0)
    except ConfigError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        return 2
    links = []
    try:
        companion = open_link(opt.listen)
        links.append(companion)
        gcs = open_link(opt.gcs) if opt.gcs else None
        if gcs is not None:
            links.append(gcs)
    except (OSError, ValueError) as exc:
        for link in links:
            link.close()
        print(f"{PROG}: cannot open a link ({exc})", file=sys.stderr)
        return 2
    stop = _Stop()
    stop.install()
    log = None
    try:
        try:
            vehicle = Vehicle(opt, companion, gcs, None, stop)
        except ConfigError as exc:
            print(f"{PROG}: {exc}", file=sys.stderr)
            return 2
        if vehicle.guards:
            print(f"{PROG}: signing on: link id {vehicle.guards['companion'].link_id}",
                  file=sys.stderr)
        if opt.lockstep and not vehicle.wait_companion():
            if stop.flag:
                return 0
            print(f"{PROG}: no HEARTBEAT from a companion on {opt.listen} within "
                  f"{opt.wait_companion_s:g} s", file=sys.stderr)
            return 2
        if stop.flag:
            return 0
        if opt.log is not None:
            log = McapLog(opt.log, profile="lpvftc-sitl")
            vehicle.log = log
        stats = vehicle.run()
        print(f"{PROG}: {'scenario complete' if stats['completed'] else 'stopped'} at "
              f"t = {stats['t_s']:.2f} s, {stats['steps']} steps, "
              f"{stats['steps_per_wall_s']:.0f} steps per wall second")
        return 0
    finally:
        if log is not None:
            log.close()
        for link in links:
            link.close()
        stop.restore()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
