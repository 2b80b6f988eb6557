"""The outputs of `lpvftc replay`: estimates.csv, estimates.mcap, summary.json and
replay.png, and the progress line on a terminal.

Input: the estimate rows, in batches, as `replay` makes them: tuples of ROW_FIELDS
(t_s log time and vehicle_t_s in s, voltage_v in V, eff_v, eff_v_outside, l_hat (4),
mass_kg and mass_est_kg in kg, detected, inputs_known, x_hat (12, paper frame)), then
the summary. Output: the files, each written under a ".partial" name and renamed when
all are written, so that a replay that fails or is interrupted leaves an earlier one's
outputs as they were.
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.config import ConfigError
from companion.logs.mcaplog import McapLog

ROW_FIELDS = ("t_s", "vehicle_t_s", "voltage_v", "eff_v", "eff_v_outside", "l_hat",
              "mass_kg", "mass_est_kg", "detected", "inputs_known", "x_hat")
ROW_WIDTH = 25                  # the row's numbers: l_hat and x_hat spread out
CSV_HEADER = ("t_s,vehicle_t_s,voltage_v,eff_v,eff_v_outside,l_hat_1,l_hat_2,l_hat_3,"
              "l_hat_4,mass_kg,mass_est_kg,detected,inputs_known\r\n")
CSV_ROW = "%.6f,%.3f,%.4f,%.6f,%d,%.6f,%.6f,%.6f,%.6f,%.4f,%.4f,%d,%d\r\n"


def row_dict(r) -> dict:
    """One row as the record of the CSV and MCAP (the keys of ROW_FIELDS)."""
    return {"t_s": r[0], "vehicle_t_s": r[1], "voltage_v": r[2], "eff_v": r[3],
            "eff_v_outside": bool(r[4]), "l_hat": list(r[5:9]), "mass_kg": r[9],
            "mass_est_kg": r[10], "detected": bool(r[11]), "inputs_known": bool(r[12]),
            "x_hat": list(r[13:25])}


class Collect:
    """The sink of `replay` when none is given: keeps the rows, as dicts."""

    def __init__(self):
        self.kept: list[dict] = []

    def add(self, rows: list[tuple]) -> None:
        self.kept.extend(map(row_dict, rows))

    def rows(self) -> list[dict]:
        return self.kept


class OutputError(ConfigError):
    """The outputs cannot be written (one line, exit status 2)."""


class OutputWriter:
    """Writes the outputs into `out` as the rows come: estimates.csv and estimates.mcap
    row by row, then at `finish` the summary record, summary.json and replay.png. Each
    file is written under a ".partial" name and renamed at `finish`, so a replay that
    fails (or is interrupted) leaves the outputs of an earlier one as they were; one
    that succeeds leaves only its own (an earlier run's plot goes when this one makes
    none)."""

    NAMES = ("estimates.csv", "estimates.mcap", "summary.json", "replay.png")

    def __init__(self, out: Path, plot: bool):
        self.out = out
        self.plot = plot
        self.written: set[str] = set()
        self.csv = None
        self.mcap = None
        try:
            self.csv = self._part("estimates.csv").open("w", newline="")
            self.written.add("estimates.csv")
            self.csv.write(CSV_HEADER)
        except OSError as exc:
            self.abort()
            raise OutputError(f"--out {self.out}: {exc.strerror or exc}") from None
        self.mcap = McapLog(self._part("estimates.mcap"), quiet=True)
        self.written.add("estimates.mcap")
        if self.mcap.error:
            self.abort()
            raise OutputError(f"--out {self.out}: {self.mcap.error}")
        self.plot_rows: list[tuple] = []
        self.last_t = 0.0
        self.busy_s = 0.0           # wall time in `add` (writing the rows), s

    def _part(self, name: str) -> Path:
        return self.out / f"{name}.partial"

    def add(self, rows: list[tuple]) -> None:
        t0 = time.perf_counter()
        try:
            self._add(rows)
        except OSError as exc:
            raise OutputError(f"--out {self.out}: {exc.strerror or exc}") from None
        self.busy_s += time.perf_counter() - t0

    def _add(self, rows: list[tuple]) -> None:
        csv_row = CSV_ROW
        self.csv.write("".join([csv_row % r[:13] for r in rows]))
        log = self.mcap.log_plain
        for r in rows:
            log("/replay/estimate", r[0], row_dict(r))
        if self.mcap.error:                           # the disk is full, say
            raise OSError(self.mcap.error)
        if rows:
            self.last_t = rows[-1][0]
        if self.plot:
            self.plot_rows.extend(r[:13] for r in rows)

    def finish(self, summary: dict) -> None:
        try:
            self.csv.close()
            self.mcap.log("/replay/summary", self.last_t, summary)
            self.mcap.close()
            if self.mcap.error:
                raise OSError(self.mcap.error)
            self.written.add("summary.json")
            self._part("summary.json").write_text(json.dumps(summary, indent=2) + "\n")
            if self.plot and self.plot_rows:
                self.written.add("replay.png")
                if not plot(self._part("replay.png"), summary,
                            np.array(self.plot_rows, dtype=float)):
                    self.written.discard("replay.png")
            self._rename()
        except OSError as exc:
            self.abort()
            raise OutputError(f"--out {self.out}: {exc.strerror or exc}") from None
        except BaseException:
            self.abort()
            raise

    def _rename(self) -> None:
        for name in self.NAMES:
            if name in self.written:
                os.replace(self._part(name), self.out / name)
            else:                     # an earlier run's, which would not match
                for stale in (self.out / name, self._part(name)):
                    try:
                        stale.unlink()
                    except FileNotFoundError:
                        pass

    def abort(self) -> None:
        """Drop what was written (the .partial files); the folder is as it was."""
        try:
            if self.csv is not None:
                self.csv.close()
        except OSError:
            pass
        if self.mcap is not None:
            self.mcap.close()
        for name in self.written:
            try:
                self._part(name).unlink()
            except OSError:
                pass


def plot(path: Path, summary: dict, cols: np.ndarray) -> bool:
    """The PNG of the estimates (cols: the first 13 row fields, one row per sample);
    False when matplotlib is not installed."""
    try:
        import matplotlib
    except ImportError:
        print("lpvftc replay: matplotlib not installed, no plot", file=sys.stderr)
        return False
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    t = cols[:, 0]
    fig, ax = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    ax[0].plot(t, cols[:, 2], lw=0.8)
    ax[0].set_ylabel("pack [V]")
    ax[1].plot(t, cols[:, 3], lw=0.8)
    out_t = t[cols[:, 4] != 0.0]
    if out_t.size:
        ax[1].plot(out_t, np.full(out_t.size, 0.4), "|", color="tab:red",
                   label="outside range")
        ax[1].legend(fontsize=8)
    ax[1].set_ylabel("eff from V")
    for i in range(4):
        ax[2].plot(t, cols[:, 5 + i], lw=0.8, label=f"motor {i + 1}")
    ax[2].set_ylabel("l_hat")
    ax[2].legend(fontsize=8, ncol=4)
    ax[3].plot(t, cols[:, 10], lw=0.8, label="mass estimate")
    ax[3].plot(t, (cols[:, 11] != 0.0).astype(float), lw=0.8, label="detected")
    ax[3].set_ylabel("kg / flag")
    ax[3].legend(fontsize=8)
    ax[3].set_xlabel("log time [s]")
    for a in ax:
        a.grid(alpha=0.3)
    fig.suptitle(f"replay of {Path(summary['log']).name} ({summary['format']})")
    fig.tight_layout()
    fig.savefig(path, dpi=100, format="png")
    plt.close(fig)
    return True


class Progress:
    """A one-line progress bar on a terminal (stderr), silent otherwise, and silent for
    replays that take under a second. `total_s`: the log's span (`log_span`), 0 when it
    is not known: then the line counts the log time done instead."""

    def __init__(self, total_s: float, enabled: bool | None = None):
        self.total = total_s
        self.on = sys.stderr.isatty() if enabled is None else enabled
        self.start = time.monotonic()
        self.next = self.start + 1.0
        self.t0: float | None = None
        self.drawn = False

    def update(self, t_s: float) -> None:
        if self.t0 is None:
            self.t0 = t_s
        if not self.on:
            return
        now = time.monotonic()
        if now < self.next:
            return
        self.next = now + 0.2
        done = t_s - self.t0
        if self.total > 0:
            frac = min(1.0, max(0.0, done / self.total))
            line = f"replay [{'#' * int(frac * 40):<40s}] {100 * frac:5.1f} %"
        else:
            line = f"replay: {done:9.1f} s of log"
        print(f"\r{line}", end="", file=sys.stderr, flush=True)
        self.drawn = True

    def done(self) -> None:
        if self.drawn:
            line = f"replay [{'#' * 40}] 100.0 %" if self.total > 0 else "replay: done"
            print(f"\r{line}", file=sys.stderr, flush=True)
            self.drawn = False

    def abandon(self) -> None:
        """Clear a drawn line (the replay failed or was interrupted: its message goes on
        a clean line)."""
        if self.drawn:
            print("\r\x1b[K", end="", file=sys.stderr, flush=True)
            self.drawn = False
