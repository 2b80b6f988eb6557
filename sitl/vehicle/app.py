"""`lpvftc sitl`: the nonlinear plant flown as a MAVLink 2 vehicle (system 1, component 1).

The companion talks to this process as it would to an autopilot: it receives noisy
telemetry and sends per-motor commands. The truth (faults, mass, voltage) stays here.

Where it lives (sitl/vehicle/): this module is the command's entry (`main`); options.py
the command line (`parse_options` -> `Options`); telemetry.py what is sent (pure
`telemetry`, `payload_announcements`, `applied_report`, and the sending);
commands.py command intake and the hold / stabilise / failsafe law (pure
`parse_command`, `fallback_pwm`); link.py the links and receiving; loop.py the clock,
the periods and the log (`Vehicle`). The measurement is sitl.sim.sensing.sense, the
same as the in-process runner's.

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

Frames: the measurement is taken in the paper frame (sitl.sim.sensing.sense) and
converted once, by companion.link.frames.ned_from_paper_state. Unmeasured states go out as NaN.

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

The shell (sockets, clocks, signals and the MCAP log: topics /truth, /measurement,
/applied, /events, /stats, log time = sim time) counts rejections (invalid commands by
reason, bad data per link, signing by kind and link); a stderr status line lists them
all at most every 10 s while there are new ones, and again at exit
(`companion.link.signing.StatusReporter`), with one /events record per group with new
rejections; /stats holds them at exit as "rejections" {group: {kind: n}}.
"""
from __future__ import annotations

import sys

from companion.core.config import ConfigError
from companion.logs.mcaplog import McapLog

# Re-exported for the tests and sitl/tools, which import them from here.
from .commands import (FALLBACK, STATUS_DISARMED, STATUS_LOST, STATUS_REGAINED,  # noqa: F401
                       fallback_pwm, in_blackout, parse_command)
from .link import open_link
from .loop import STATUS_COMPLETE, Vehicle, _Stop  # noqa: F401
from .options import PROG, parse_blackout, parse_options  # noqa: F401
from .telemetry import (INT16_MAX, PAYLOAD_NAME, applied_report, due,  # noqa: F401
                        payload_announcements, telemetry)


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
