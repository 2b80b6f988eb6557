"""`python -m sitl.tools.bench.regen BENCH.json`: print the markdown of a bench JSON
again, through the same report.format_report that `lpvftc bench` printed it with (for
BENCHMARKS.md). A file that is missing or no bench JSON: one line, exit status 2."""
from __future__ import annotations

import json
import sys
from pathlib import Path

from .report import format_report


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python -m sitl.tools.bench.regen BENCH.json", file=sys.stderr)
        return 2
    try:
        text = format_report(json.loads(Path(argv[0]).read_text()))
    except (OSError, ValueError, KeyError, TypeError, IndexError) as exc:
        print(f"bench regen: {argv[0]}: not a bench JSON ({type(exc).__name__}: {exc})",
              file=sys.stderr)
        return 2
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
