"""Delay, gain and phase margins of the sampled loop u = K x_a. Pure (numpy, scipy).

The continuous certificates say nothing about what a real link adds: the command
computed from the sample of t_k acts from t_k + d on, d = the companion's compute time
plus the link plus the autopilot's scheduler, and the rotors follow it through their
lag. This module judges a gain on the loop as it is flown:

    plant        x_dot = A x + B u (u held between samples, zero-order hold), optionally
                 with the motor lag T_dot = omega_m (u - T) between the command and B
                 (`with_motor_lag`);
    delay        d = n dt + f, 0 <= f < dt: over period k the input is u_{k-n-1} for
                 the first f seconds and u_{k-n} for the rest (the modified z-transform),
                 so x_{k+1} = Phi x_k + Gamma_late u_{k-n-1} + Gamma_now u_{k-n};
    loop         u_k = K x_k, with a line of the n + 1 commands still in flight.

`delay_margin` is the smallest delay at which the sampled loop loses stability
(spectral radius >= 1); `loop_margins` breaks the loop at one input channel (a motor,
or with `mix` a wrench axis: thrust, pitch, roll, yaw) with the others closed and gives
the classical gain margin (factor) and phase margin (degrees) of that channel.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import expm


def with_motor_lag(A: np.ndarray, B: np.ndarray, omega_m: float):
    """(A', B') with the rotor states T (one per input) between the command and B:
    x' = [x; T], x_dot = A x + B T, T_dot = omega_m (u - T)."""
    n, m = B.shape
    A2 = np.zeros((n + m, n + m))
    A2[:n, :n], A2[:n, n:] = A, B
    A2[n:, n:] = -omega_m * np.eye(m)
    B2 = np.zeros((n + m, m))
    B2[n:, :] = omega_m * np.eye(m)
    return A2, B2


def _zoh_parts(A: np.ndarray, B: np.ndarray, t: float):
    """(e^{A t}, int_0^t e^{A s} ds B) by one matrix exponential."""
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * t, B * t
    E = expm(M)
    return E[:n, :n], E[:n, n:]


def delayed_system(A, B, dt: float, delay_s: float):
    """(F, H, n_line): the sampled plant with its line of commands in flight.

    State xi_k = [x_k; u_{k-1}; ...; u_{k-n-1}] (n_line = n + 1 stored commands), input
    u_k: xi_{k+1} = F xi_k + H u_k. With delay_s = 0 this is the plain zero-order hold
    x_{k+1} = Phi x_k + Gamma u_k (n_line = 0).
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    nx, m = B.shape
    n_per = int(math.floor(delay_s / dt + 1e-12))
    f = delay_s - n_per * dt
    phi, g_now = _zoh_parts(A, B, dt - f)        # the part of the period under u_{k-n}
    if f > 1e-15:
        e_f, g_f = _zoh_parts(A, B, f)
        phi_full = phi @ e_f
        g_late = phi @ g_f                       # the first f seconds, under u_{k-n-1}
    else:
        phi_full, g_late = phi, np.zeros_like(g_now)
    n_line = n_per + (1 if f > 1e-15 else 0)
    if n_line == 0:
        return phi_full, g_now, 0
    size = nx + m * n_line
    F = np.zeros((size, size))
    H = np.zeros((size, m))
    F[:nx, :nx] = phi_full
    # u_{k-n} and u_{k-n-1} sit at line slots n-1 and n (slot 0 holds u_{k-1}); with
    # n = 0 the current command acts directly (through H).
    def slot(i):
        return slice(nx + m * i, nx + m * (i + 1))
    if n_per == 0:
        H[:nx] += g_now
    else:
        F[:nx, slot(n_per - 1)] += g_now
    if f > 1e-15:
        F[:nx, slot(n_per)] += g_late
    H[slot(0)] = np.eye(m)
    for i in range(1, n_line):
        F[slot(i), slot(i - 1)] = np.eye(m)
    return F, H, n_line


def loop_matrices(A, B, K, dt: float, delay_s: float, model_lag=None):
    """(Az, Bz, Cz) of the sampled loop, z_{k+1} = Az z_k + Bz u_k with the controller's
    output u_c = Cz z (closed: u = u_c).

    Without `model_lag`, z = xi of `delayed_system` and u_c = K x_k. With
    model_lag = (K_rotor (m x m), omega_m) the controller also feeds back its own model
    T^ of the rotors, driven by the commands it computes (not by the delayed ones the
    rotors get: what companion.core.control does with ControllerState.lag),
    T^_{k+1} = e T^_k + (1 - e) u_c,k, e = exp(-omega_m dt); then z = [xi; T^] and
    u_c = K x_k + K_rotor T^_k."""
    F, H, _ = delayed_system(A, B, dt, delay_s)
    K = np.asarray(K, float)
    m = K.shape[0]
    Cz = np.zeros((m, F.shape[0]))
    Cz[:, :K.shape[1]] = K
    if model_lag is None:
        return F, H, Cz
    K_model, omega_m = model_lag
    e = math.exp(-omega_m * dt)
    n = F.shape[0]
    Cz = np.hstack([Cz, np.asarray(K_model, float)])
    Az = np.zeros((n + m, n + m))
    Az[:n, :n] = F
    Az[n:, :] = (1.0 - e) * Cz
    Az[n:, n:] += e * np.eye(m)
    Bz = np.vstack([H, np.zeros((m, m))])
    return Az, Bz, Cz


def closed_loop(A, B, K, dt: float, delay_s: float, model_lag=None) -> np.ndarray:
    """The sampled closed loop z_{k+1} = (Az + Bz Cz) z_k (`loop_matrices`)."""
    Az, Bz, Cz = loop_matrices(A, B, K, dt, delay_s, model_lag)
    return Az + Bz @ Cz


def spectral_radius(M: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def delay_margin(A, B, K, dt: float, max_delay_s: float = 0.2, step_s: float = 1e-3,
                 tol_s: float = 1e-5, model_lag=None) -> float:
    """Smallest delay (s) at which the sampled loop is no longer stable, scanned from 0
    in steps of step_s and refined by bisection to tol_s; 0.0 if it is unstable with no
    delay, math.inf if stable up to max_delay_s (model_lag: `loop_matrices`)."""
    def unstable(d):
        return spectral_radius(closed_loop(A, B, K, dt, d, model_lag)) >= 1.0
    if unstable(0.0):
        return 0.0
    lo, d = 0.0, step_s
    while d <= max_delay_s + 1e-12:
        if unstable(d):
            hi = d
            while hi - lo > tol_s:
                mid = 0.5 * (lo + hi)
                if unstable(mid):
                    hi = mid
                else:
                    lo = mid
            return hi
        lo, d = d, d + step_s
    return math.inf


def damping(A, B, K, dt: float, delay_s: float, model_lag=None) -> float:
    """Smallest damping ratio of the sampled loop's poles (s = ln z / dt); poles on the
    real axis count as 1, unstable ones as negative."""
    z = np.linalg.eigvals(closed_loop(A, B, K, dt, delay_s, model_lag))
    z = z[np.abs(z) > 1e-12]
    s = np.log(z.astype(complex)) / dt
    mag = np.abs(s)
    zeta = np.where(mag > 1e-12, -s.real / np.maximum(mag, 1e-300), 1.0)
    return float(np.min(zeta))


def loop_margins(A, B, K, dt: float, delay_s: float, channel: int, mix=None,
                 n_freq: int = 3000, model_lag=None) -> tuple[float, float]:
    """(gain margin factor, phase margin deg) of the loop broken at input `channel`.

    mix (m x m, optional): the channels are w = mix u (for example the wrench of the
    motor commands), the loop broken at w[channel]; default the inputs themselves.
    The loop gain is L = -T with T the transfer from the injected channel command to
    the controller's output for it, the other channels closed. The gain margin is the
    upper one (the smallest gain increase that destabilises); math.inf where L never
    crosses -180 degrees below unity gain, or never crosses unity gain.
    """
    Az, Bz, Cz = loop_matrices(A, B, K, dt, delay_s, model_lag)
    m = Cz.shape[0]
    # the loop broken at an axis of w = mix u (with the motor lag, mix acts on the
    # commands): the plant's input u = mix^-1 w, the controller's output in w
    mix = np.eye(m) if mix is None else np.asarray(mix, float)
    Bw, Cw = Bz @ np.linalg.inv(mix), mix @ Cz
    others = [i for i in range(m) if i != channel]
    Ao = Az + Bw[:, others] @ Cw[others]
    bo, co = Bw[:, channel], Cw[channel]
    w = np.linspace(1e-3, math.pi / dt, n_freq)
    eye = np.eye(Az.shape[0])
    L = np.array([-(co @ np.linalg.solve(np.exp(1j * wk * dt) * eye - Ao, bo)) for wk in w])
    mag, ph = np.abs(L), np.unwrap(np.angle(L))
    gm = pm = math.inf
    # phase crossings of -180 deg (mod 360) and the unity-gain crossings
    k180 = np.nonzero(np.diff(np.floor((ph + math.pi) / (2 * math.pi))) != 0)[0]
    # the upper gain margin: the smallest gain increase that reaches -1 (crossings where
    # |L| > 1 are those a gain *decrease* would reach, the loop's integrators make them)
    up = [1.0 / mag[k] for k in k180 if mag[k] < 1.0]
    if up:
        gm = float(min(up))
    k1 = np.nonzero(np.diff(np.sign(mag - 1.0)) != 0)[0]
    if k1.size:
        # 180 deg + the angle of L, wrapped to [-180, 180): negative when unstable
        pm = float(min(math.degrees((ph[k] + 2 * math.pi) % (2 * math.pi) - math.pi)
                       for k in k1))
    return gm, pm


# --------------------------------------------------------------------------- gain files

CHANNELS = ("thrust", "pitch", "roll", "yaw")       # the wrench axes, model.py's order


def gain_report(gs, af, dt: float, delay_s: float) -> list[dict]:
    """The sampled-loop margins of every gain of a gain file (`gainfile.GainSet`) on the
    airframe `af` (config.Airframe), with its motor lag: per vertex (and the baseline
    gain at its own point) the delay margin, the smallest damping at `delay_s`, and
    each wrench axis's gain margin (factor) and phase margin (deg) at `delay_s`, the
    loop broken there (mix = Km pwm_max Mix diag(eff): the wrench of the scaled input).
    What this proves is the frozen loop at each point, not a time-varying schedule."""
    from .model import mixer
    K_rotor = gs.K_rotor if gs.K_rotor is not None else [None] * len(gs.vertices)
    points = [(f"vertex {tuple(round(v, 4) for v in vx.values)}", vx.mass_kg, vx.eff, K, Kr)
              for vx, K, Kr in zip(gs.vertices, gs.K, K_rotor)]
    if gs.K_baseline is not None:
        mass, eff = gs.baseline_point
        points.append(("baseline", mass, eff, gs.K_baseline, gs.K_rotor_baseline))
    rows = []
    for name, mass, eff, K, Kr in points:
        Al, Bl = _lagged(af, mass, eff)
        K_lag, ml = _with_lag_columns(K), _model_lag(af, Kr)
        mix = af.km_n * af.pwm_max * mixer(af) * np.asarray(eff, float)
        row = {"gain": name,
               "delay_margin_ms": 1e3 * delay_margin(Al, Bl, K_lag, dt, step_s=SCAN_STEP_S,
                                                     tol_s=SCAN_TOL_S, model_lag=ml),
               "damping": damping(Al, Bl, K_lag, dt, delay_s, model_lag=ml)}
        for c, axis in enumerate(CHANNELS):
            row[axis] = loop_margins(Al, Bl, K_lag, dt, delay_s, c, mix=mix, n_freq=800,
                                     model_lag=ml)
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- certificate

MAX_DELAY_MS = 200.0        # the delay-margin scan's end: a margin reported as 200 is >= 200
LOOP_GRID_POINTS = 5        # points per scheduling variable of the loop's grid
# The delay scans of the certificate: steps of 2.5 ms (a window of instability narrower
# than that, below the first crossing, would be missed), bisection to 0.05 ms.
SCAN_STEP_S, SCAN_TOL_S = 2.5e-3, 5e-5


def _lagged(af, mass_kg: float, eff):
    from .model import augmented
    A, B, _ = augmented(af, mass_kg, eff, scaled=True)
    return with_motor_lag(A, B, af.omega_m_rad_s)


def _with_lag_columns(K: np.ndarray) -> np.ndarray:
    """A gain on x_a extended by zeros on the plant's rotor states of `with_motor_lag`
    (the controller never sees them; a rotor gain acts on its own model, _model_lag)."""
    K = np.asarray(K, float)
    return np.hstack([K, np.zeros((K.shape[0], K.shape[0]))])


def _model_lag(af, K_rotor):
    """loop_matrices' model_lag of a rotor gain (None: no rotor feedback)."""
    return None if K_rotor is None else (np.asarray(K_rotor, float), af.omega_m_rad_s)


def point_delay_margin_ms(af, mass_kg: float, eff, K, dt: float, K_rotor=None) -> float:
    """The delay margin (ms, capped at MAX_DELAY_MS) of u = K x_a (+ K_rotor T) at one
    plant point, with the motor lag, at the sample time dt."""
    Al, Bl = _lagged(af, mass_kg, eff)
    dm = delay_margin(Al, Bl, _with_lag_columns(K), dt, max_delay_s=MAX_DELAY_MS / 1e3,
                      step_s=SCAN_STEP_S, tol_s=SCAN_TOL_S, model_lag=_model_lag(af, K_rotor))
    return min(1e3 * dm, MAX_DELAY_MS)


def loop_section(gs, af, rate_hz: float, delay_ms: float, min_delay_margin_ms: float,
                 grid) -> dict:
    """The gain file's section "loop": the margins of `gain_report` per vertex and for
    the baseline (delay margins capped at MAX_DELAY_MS, an infinite gain or phase margin
    as null), and the smallest delay margin of the interpolated gain K(delta) over `grid`
    = [(mass_kg, eff (4,), K (4, 16), K_rotor (4, 4) or None), ...], the schedule frozen
    at each point. What is
    certified is each frozen loop, not a time-varying schedule."""
    dt = 1.0 / rate_hz
    rows = []
    for r in gain_report(gs, af, dt, delay_ms / 1e3):
        row = {"gain": r["gain"], "delay_margin_ms": min(r["delay_margin_ms"], MAX_DELAY_MS),
               "damping": r["damping"]}
        for axis in CHANNELS:
            row[axis] = [x if math.isfinite(x) else None for x in r[axis]]
        rows.append(row)
    worst = min(point_delay_margin_ms(af, mass, eff, K, dt, Kr) for mass, eff, K, Kr in grid)
    return {"rate_hz": rate_hz, "delay_ms": delay_ms,
            "min_delay_margin_ms": min_delay_margin_ms,
            "grid_points_per_var": LOOP_GRID_POINTS, "worst_delay_margin_ms": worst,
            "gains": rows}


def loop_worst_ms(section: dict) -> float:
    """The smallest delay margin a loop section states: vertices, baseline and grid."""
    return min([section["worst_delay_margin_ms"]]
               + [r["delay_margin_ms"] for r in section["gains"]])
