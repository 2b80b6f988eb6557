"""Re-verify gain files with numpy and scipy alone (`lpvftc verify [FILE ...]`).

Input: gain files (format "lpvftc-gains/1", see `companion.core.gainfile`); with no file,
every gain file shipped in this package folder. Output: a table with one row per check
per file (file, check, PASS/FAIL, worst value); exit status 0 when every check holds,
1 when one fails, 2 when a file cannot be read.

The checks themselves live in `companion.core.certificate` (so that the companion can refuse
a gain file whose certificate fails without importing gains/): file consistency,
stability at the vertices and on a grid, the controller LMIs (43)-(44) and their
certificate, the observer LMI (23) and its poles, and the config hash. This module is
their command line. With `--margins` it also reports, per vertex and for the baseline
gain, the sampled loop's margins as flown (companion.core.margins: the airframe's
motor lag, the control rate, a sample-to-actuation delay): the delay margin, the
damping, and each wrench axis's gain and phase margin. That is the scope of what the
certificate does not cover; a report, not a pass/fail check.

This module imports neither cvxpy nor gains.synth (gains.synth imports it instead), so it
runs on a companion board.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.core import margins
from companion.core.certificate import Report, Row, certify_file
from companion.core.config import DEFAULT_AIRFRAME, ConfigError, load_airframe
from companion.core.gainfile import GainFileError, load_gains, shipped_gain_files


def verify_file(path) -> Report:
    """Run every check on one gain file. Raises GainFileError when it cannot be read."""
    return certify_file(path)


def format_table(rows: list[Row]) -> str:
    head = ("file", "check", "result", "worst")
    cells = [head] + [(r.file, r.check, "PASS" if r.ok else "FAIL", r.worst) for r in rows]
    widths = [max(len(c[k]) for c in cells) for k in range(3)]
    lines = []
    for c in cells:
        lines.append("  ".join(c[k].ljust(widths[k]) for k in range(3)) + "  " + c[3])
    return "\n".join(lines)


def format_margins(path, rows: list[dict], delay_ms: float) -> str:
    head = (f"{Path(path).name}: sampled-loop margins with motor lag (delay margin; at "
            f"{delay_ms:g} ms: damping, gain margin x / phase margin deg per axis)")
    lines = [head]
    for r in rows:
        axes = "  ".join(f"{a} {gm:.3g}x/{pm:.3g}deg" for a, (gm, pm) in
                         ((a, r[a]) for a in margins.CHANNELS))
        lines.append(f"  {r['gain']:24s} delay margin {r['delay_margin_ms']:.3g} ms  "
                     f"damping {r['damping']:.3g}  {axes}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="lpvftc verify",
        description="Re-check gain files (stability over the polytope, LMI certificates, "
                    "config hash) with numpy alone.")
    parser.add_argument("files", nargs="*", metavar="FILE",
                        help="gain files (default: every shipped gain file)")
    parser.add_argument("--margins", action="store_true",
                        help="also report the sampled loop's delay, gain and phase margins")
    parser.add_argument("--rate-hz", type=float, default=100.0,
                        help="control rate of the margins (default 100)")
    parser.add_argument("--delay-ms", type=float, default=5.0,
                        help="sample-to-actuation delay of the margins (default 5)")
    parser.add_argument("--airframe", type=Path, default=DEFAULT_AIRFRAME,
                        help="airframe of the margins (its motor lag)")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if not (1.0 <= args.rate_hz <= 10000.0) or not (0.0 <= args.delay_ms <= 1000.0):
        print("lpvftc verify: --rate-hz must be in [1, 10000] and --delay-ms in [0, 1000]",
              file=sys.stderr)
        return 2
    files = [Path(f) for f in args.files] or shipped_gain_files()
    if not files:
        print("lpvftc verify: no gain files given and none shipped", file=sys.stderr)
        return 2
    rows, unreadable = [], False
    for f in files:
        try:
            rows.extend(verify_file(f).rows)
        except GainFileError as exc:
            print(f"lpvftc verify: {str(exc).splitlines()[0]}", file=sys.stderr)
            unreadable = True
    if rows:
        print(format_table(rows))
    if args.margins and not unreadable:
        try:
            af = load_airframe(args.airframe).airframe
        except ConfigError as exc:
            print(f"lpvftc verify: {str(exc).splitlines()[0]}", file=sys.stderr)
            return 2
        for f in files:
            report = margins.gain_report(load_gains(f), af, 1.0 / args.rate_hz,
                                         args.delay_ms * 1e-3)
            print(format_margins(f, report, args.delay_ms))
    if unreadable:
        return 2
    failed = sum(not r.ok for r in rows)
    print(f"lpvftc verify: {len(rows) - failed}/{len(rows)} checks passed"
          + ("" if not failed else f", {failed} FAILED"))
    return 1 if failed else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
