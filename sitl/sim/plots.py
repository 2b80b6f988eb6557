"""Figures of a scenario run in the manner of the paper's Figs. 4-16: controllers
overlaid, fault estimates against the truth, position, attitude and PWM per motor."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {"baseline": "tab:red", "voltage-comp": "tab:orange", "lpv": "tab:blue",
         "lpv-nosm": "tab:cyan", "oracle": "tab:green"}


def _figure(sc, rows, figsize, draw, title: str, path: Path, ncol: int | None = 3) -> Path:
    """One figure of stacked panels sharing t: `draw(axis, row)` fills each panel, then
    the fault time, a grid, the legend on the first panel."""
    fig, axes = plt.subplots(len(rows), 1, figsize=figsize, sharex=True)
    for axis, row in zip(axes, rows):
        draw(axis, row)
        axis.axvline(sc.t_fault_s, color="0.6", lw=0.8, ls=":")
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8, **({} if ncol is None else {"ncol": ncol}))
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"Scenario {sc.number}: {title}")
    return _save(fig, path)


def _runs(axis, logs: dict, column, lw: float) -> None:
    """One line per controller: column(log) against log.t_s."""
    for name, log in logs.items():
        axis.plot(log.t_s, column(log), color=STYLE.get(name), lw=lw, label=name)


def figures(sc, logs: dict, out: Path) -> list[Path]:
    first = next(iter(logs.values()))

    def position(axis, i):          # x, y, z against the reference
        axis.plot(first.t_s, first.ref_pos[:, i], "k--", lw=1, label="reference")
        _runs(axis, logs, lambda log: log.x_true[:, 2 * i], 1.1)
        axis.set_ylabel(("x [m]", "y [m]", "z [m]")[i])

    def attitude(axis, row):
        idx, label = row
        _runs(axis, logs, lambda log: log.x_true[:, idx], 1.0)
        axis.set_ylabel(label)

    def pwm(axis, m):
        _runs(axis, logs, lambda log: log.u_pwm[:, m], 0.8)
        axis.set_ylabel(f"PWM {m + 1}")
        axis.set_ylim(-0.002, 0.052)

    paths = [
        _figure(sc, range(3), (8, 7), position, "position (paper frame, z up)",
                out / "position.png"),
        _figure(sc, ((6, "phi [rad]"), (8, "theta [rad]"), (10, "psi [rad]")), (8, 7),
                attitude, "attitude", out / "attitude.png"),
        _figure(sc, range(4), (8, 8), pwm, "motor commands", out / "pwm.png")]

    # Fault estimates against the truth.
    est = {n: lg for n, lg in logs.items() if not np.all(np.isnan(lg.l_hat))}
    if est:
        first_est = next(iter(est.values()))

        def fault(axis, m):
            axis.plot(first_est.t_s, first_est.fault_true[:, m], "k--", lw=1, label="true")
            _runs(axis, est, lambda log: log.l_hat[:, m], 1.0)
            axis.set_ylabel(f"l_{m + 1}")
            axis.set_ylim(0.3, 1.1)

        paths.append(_figure(sc, range(4), (8, 8), fault, "loss-of-effectiveness estimates",
                             out / "fault_estimate.png", ncol=None))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
