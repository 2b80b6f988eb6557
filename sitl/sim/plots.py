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


def _vline(ax, sc):
    ax.axvline(sc.t_fault_s, color="0.6", lw=0.8, ls=":")


def figures(sc, logs: dict, out: Path) -> list[Path]:
    paths = []
    # Position: x, y, z against the reference.
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for i, (axis, label) in enumerate(zip(axes, ("x [m]", "y [m]", "z [m]"))):
        first = next(iter(logs.values()))
        axis.plot(first.t_s, first.ref_pos[:, i], "k--", lw=1, label="reference")
        for name, log in logs.items():
            axis.plot(log.t_s, log.x_true[:, 2 * i], color=STYLE.get(name), lw=1.1, label=name)
        axis.set_ylabel(label)
        _vline(axis, sc)
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"Scenario {sc.number}: position (paper frame, z up)")
    paths.append(_save(fig, out / "position.png"))

    # Attitude.
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for axis, idx, label in zip(axes, (6, 8, 10), ("phi [rad]", "theta [rad]", "psi [rad]")):
        for name, log in logs.items():
            axis.plot(log.t_s, log.x_true[:, idx], color=STYLE.get(name), lw=1.0, label=name)
        axis.set_ylabel(label)
        _vline(axis, sc)
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"Scenario {sc.number}: attitude")
    paths.append(_save(fig, out / "attitude.png"))

    # PWM per motor.
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for m, axis in enumerate(axes):
        for name, log in logs.items():
            axis.plot(log.t_s, log.u_pwm[:, m], color=STYLE.get(name), lw=0.8, label=name)
        axis.set_ylabel(f"PWM {m + 1}")
        axis.set_ylim(-0.002, 0.052)
        _vline(axis, sc)
        axis.grid(alpha=0.3)
    axes[0].legend(fontsize=8, ncol=3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"Scenario {sc.number}: motor commands")
    paths.append(_save(fig, out / "pwm.png"))

    # Fault estimates against the truth.
    est = {n: lg for n, lg in logs.items() if not np.all(np.isnan(lg.l_hat))}
    if est:
        fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
        for m, axis in enumerate(axes):
            first = next(iter(est.values()))
            axis.plot(first.t_s, first.fault_true[:, m], "k--", lw=1, label="true")
            for name, log in est.items():
                axis.plot(log.t_s, log.l_hat[:, m], color=STYLE.get(name), lw=1.0, label=name)
            axis.set_ylabel(f"l_{m + 1}")
            axis.set_ylim(0.3, 1.1)
            _vline(axis, sc)
            axis.grid(alpha=0.3)
        axes[0].legend(fontsize=8)
        axes[-1].set_xlabel("t [s]")
        fig.suptitle(f"Scenario {sc.number}: loss-of-effectiveness estimates")
        paths.append(_save(fig, out / "fault_estimate.png"))
    return paths


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
