"""The physics of one run: the vehicle that flies, its pack, the delay to its motors and
the failure judge, as one object. Both the in-process runner (sitl.sim.runner) and the
MAVLink vehicle's loop (sitl.vehicle.loop) fly through it, so they cannot drift apart.

State: the plant state s (16,) of sitl.sim.plant (paper frame, SI), the `TruePlant`
    drawn by `mismatch.draw(af, sc.plant, seed)` (its airframe, per-motor thrust factors,
    mass offset, delay, battery kind), the `Actuator` (commands in flight for delay_s),
    the charge drawn from the pack (Ah), the failure monitor and the failure ('' while
    the run survives) with its time.
Per control period k (t_k = k / control_hz):
    begin_period(t_k)  the truth of the period: the scenario's fault and mass (plus the
                       vehicle's mass offset), the pack's loaded voltage and thrust scale
                       (`battery_pack.pack_step` at the rotor thrusts of t_k, when the pack
                       has physics; else the scenario's scripted voltage through the
                       airframe's two-point map, as the paper);
    voltage_v          what a voltage sensor reads (before its noise): the loaded voltage;
    push(t, u)         a command decided at t; it acts from t + delay_s on;
    integrate(n)       n physics substeps, each piece under the command acting on it
                       (`Actuator.segments`, snapped to the substep grid);
    end_period(ref)    the failure judge (`failure.step`) on the period just flown;
                       returns the failure's name, '' while the run survives.
`period(u, ref)` is push + integrate(n_sub) + end_period, the in-process loop's step.
The truth is read here, by the metrics and by the oracle controller only.
"""
from __future__ import annotations

import math

import numpy as np

from companion.core.config import AirframeConfig, ConfigError, N_MOTORS

from . import battery_pack, failure, mismatch, plant
from .actuation import Actuator
from .scenario_config import Scenario, truth_at


class Flight:
    """The vehicle of one run (scenario sc, airframe config af, seed)."""

    def __init__(self, sc: Scenario, af: AirframeConfig, seed: int):
        self.sc = sc
        self.vehicle = mismatch.draw(af.airframe, sc.plant, seed)
        self.af = self.vehicle.airframe           # the airframe that flies
        self.battery = af.battery                 # the map, when the pack has no physics
        self.dt = 1.0 / sc.control_hz
        self.n_sub = max(1, int(round(sc.physics_hz / sc.control_hz)))
        self.q_used_ah = 0.0
        self.current_a = 0.0
        self.monitor = failure.MonitorState()
        self.failure = ""
        self.t_fail_s = math.nan
        pos0 = np.asarray(sc.initial_pos_m, dtype=float)
        hover_n = (sc.initial_mass_kg + self.vehicle.mass_offset_kg) * self.af.gravity_m_s2 / N_MOTORS
        self.s = np.zeros(plant.N_PLANT)
        if sc.start_on_ground:
            self.s[0], self.s[2] = pos0[0], pos0[1]
            self._truth_at(0.0, self.s[plant.THRUST])
            u0 = np.zeros(N_MOTORS)
        else:
            truth0 = self._truth_at(0.0, [hover_n] * N_MOTORS)
            self.s = plant.hover_state(self.af, self.battery, truth0, pos_m=pos0)
            try:    # before the first command the motors hold the hover trim
                u0 = plant.hover_pwm(self.af, self.battery, truth0)
            except ValueError as exc:
                raise ConfigError(f"{sc.source}: cannot start hovering: {exc}") from None
        self.u_initial = u0
        self.actuator = Actuator(u_now=u0.copy(), delay_s=self.vehicle.delay_s)
        self.t = 0.0
        self.done = 0
        self.s_before = self.s

    def _truth_at(self, t_s: float, thrusts_n) -> plant.Truth:
        """The truth at t_s with the rotors at thrusts_n (N): sets self.truth."""
        base = truth_at(self.sc, t_s)
        v = base.voltage_v
        scale = None
        if self.vehicle.physics_battery:
            r = battery_pack.pack_step(self.vehicle.pack, self.q_used_ah, base.voltage_v,
                                       thrusts_n, self.dt)
            v, scale, self.current_a, self._q_next = (r.voltage_v, r.thrust_scale,
                                                      r.current_a, r.q_used_ah)
        self.truth = plant.Truth(fault=base.fault,
                                 mass_kg=base.mass_kg + self.vehicle.mass_offset_kg,
                                 voltage_v=v, km_scale=self.vehicle.km_scale,
                                 thrust_scale=scale)
        return self.truth

    # ------------------------------------------------------------------ a period

    def begin_period(self, t_s: float) -> plant.Truth:
        """Start the period at t_s: its truth (the pack drawn at the present thrusts)."""
        self.t = float(t_s)
        self.done = 0
        self.s_before = self.s
        truth = self._truth_at(self.t, self.s[plant.THRUST])
        if self.vehicle.physics_battery:
            self.q_used_ah = self._q_next
        return truth

    @property
    def voltage_v(self) -> float:
        """The pack voltage a sensor reads (noise-free): the loaded voltage."""
        return self.truth.voltage_v

    def push(self, t_sample_s: float, u_pwm) -> None:
        """A command decided at t_sample_s; it acts from t_sample_s + delay_s on."""
        self.actuator.push(t_sample_s, u_pwm)

    def integrate(self, n: int) -> None:
        """n physics substeps from where the period stands, each piece under the command
        acting on it."""
        if n <= 0:
            return
        h = self.dt / self.n_sub
        t0 = self.t + self.done * h
        j = 0
        cum = 0.0
        segments = self.actuator.segments(t0, t0 + n * h)
        for i, (dur, u) in enumerate(segments):
            cum += dur
            j_end = n if i == len(segments) - 1 else min(n, int(round(cum / h)))
            m = j_end - j
            if m > 0:
                # One whole period is advanced over exactly dt (the pre-delay runner did).
                span = self.dt if m == self.n_sub else m * self.dt / self.n_sub
                self.s = plant.advance(self.s, u, span, m, self.af, self.battery, self.truth)
            j = j_end
        self.done += n

    def end_period(self, ref_pos) -> str:
        """Judge the period just flown (ref_pos (3,): the reference at its start);
        returns the failure's name ('' while the run survives; a failure stays)."""
        if self.failure:
            return self.failure
        t_end = self.t + self.dt
        self.monitor, name = failure.step(self.monitor, t_end, self.s_before, self.s, ref_pos,
                                          self.sc.failure, yaw_given_up=False)
        if name:
            self.failure, self.t_fail_s = name, t_end
        return name

    def period(self, u_pwm, ref_pos) -> str:
        """The in-process step: u_pwm decided at the period's start, flown over the
        period, judged."""
        self.push(self.t, u_pwm)
        self.integrate(self.n_sub)
        return self.end_period(ref_pos)
