"""Re-verify gain files with numpy and scipy alone (`lpvftc verify [FILE ...]`).

Input: gain files (format "lpvftc-gains/1", see `companion.core.gainfile`); with no file,
every gain file shipped in this package folder. Output: a table with one row per check
per file (file, check, PASS/FAIL, worst value); exit status 0 when every check holds,
1 when one fails, 2 when a file cannot be read.

The checks themselves live in `companion.core.certificate` (so that the companion can refuse
a gain file whose certificate fails without importing gains/): file consistency,
stability at the vertices and on a grid, the controller LMIs (43)-(44) and their
certificate, the observer LMI (23) and its poles, and the config hash. This module is
their command line.

This module imports neither cvxpy nor gains.synth (gains.synth imports it instead), so it
runs on a companion board.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from companion.core.certificate import Report, Row, certify_file
from companion.core.gainfile import GainFileError, shipped_gain_files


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


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(
        prog="lpvftc verify",
        description="Re-check gain files (stability over the polytope, LMI certificates, "
                    "config hash) with numpy alone.")
    parser.add_argument("files", nargs="*", metavar="FILE",
                        help="gain files (default: every shipped gain file)")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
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
    if unreadable:
        return 2
    failed = sum(not r.ok for r in rows)
    print(f"lpvftc verify: {len(rows) - failed}/{len(rows)} checks passed"
          + ("" if not failed else f", {failed} FAILED"))
    return 1 if failed else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
