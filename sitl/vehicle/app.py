"""`lpvftc sitl`: the nonlinear plant flown as a MAVLink 2 vehicle (system 1, component 1).

The companion talks to this process as it would to an autopilot: it receives noisy
telemetry and sends per-motor commands. The truth (faults, mass, voltage) stays here.

Where it lives (sitl/vehicle/): this module is the command's entry (`main`); options.py
the command line (`parse_options` -> `Options`); telemetry.py what is sent each step and
in which order (pure `telemetry`, `payload_announcements`, `applied_report`);
commands.py command intake and the hold / stabilise / failsafe law (pure
`parse_command`, `fallback_pwm`); link.py the links and receiving; loop.py the clock,
the periods and the log (`Vehicle`). The measurement is sitl.sim.sensing.sense, the
same as the in-process runner's; the frame change is companion.link.frames'.

State: the plant state s (16,) of `sitl.sim.plant` (paper frame, SI units), the held motor
    command (PWM, [0, pwm_max]), the offboard-loss failsafe mode and the counters.
Inputs (wire): SET_ACTUATOR_CONTROL_TARGET (PWM = controls[i] * pwm_max, motors 1..4),
    TIMESYNC requests, HEARTBEAT; on the companion link only from the companion's ids
    (--companion-id, default 1/191): a command from any other id is refused
    ("wrong_source") and nothing from another id counts as a sign of life.
Outputs (wire): each control period k, t_k = k / control_hz s, time_boot_ms =
    round(1000 t_k), the telemetry of telemetry.py on both links, ATTITUDE last; the
    MCAP log (topics /truth, /measurement, /applied, /events, /stats, log time = sim time).
Parameters: the scenario (sitl/scenarios/*.toml), the airframe (companion/config/
    airframe.toml), and the options of `options.build_parser`.

Clocks: with --lockstep the plant waits for the command answering each step (matched
by time_usec == 1000 * time_boot_ms of the step) for at most --lockstep-timeout wall
seconds, then holds the last valid command: same seed and same commands give the same
truth. Without it the plant advances one control period every 1 / (control_hz * speed)
wall seconds and a command takes effect at the physics substep it arrives in (then the
applied command reported is the period's time-weighted mean, `applied_report`).

Link blackout (--link-blackout T0:DURATION, sim seconds, repeatable; fault injection for
tests): for steps with T0 <= t_k < T0 + DURATION nothing is sent on the companion link
and everything received on it is dropped unread (counted as "blackout_dropped", not a
sign of life), as if the radio were out; the GCS link is not affected. In lockstep the
blacked-out steps are paced at real time (one control period of wall time each,
instead of waiting for a command that cannot come), so the companion sees the gap in
wall time as in flight and its stale-telemetry timeout (wall time) acts as it would;
the blackout itself falls on the same steps in every run (sitl.tools.netem's blackouts are
in wall time since the proxy started, which in lockstep falls on arbitrary sim times).

Offboard-loss failsafe: see commands.py (armed by the first valid command, as PX4 arms
its offboard-loss check only once offboard has been engaged).

Signing (--signing-key FILE, see companion.link.signing): every packet sent on both links
is signed; every message received on either link that fails the guard is dropped before
it is looked at (no sign of life either), counted by kind and link (/stats
"signing_rejected", "gcs_signing_rejected"). SETUP_SIGNING is never acted on nor
forwarded ("setup_signing_refused"). Every rejection (commands by reason, bad data per
link, signing by kind and link) is told in one stderr status line at most every 10 s
while there are new ones, and at exit (`companion.link.signing.StatusReporter`), with
one /events record per group; /stats holds them as "rejections" {group: {kind: n}}.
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
