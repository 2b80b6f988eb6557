"""Shared fixtures. `lqr_gainset` builds a GainSet whose vertex gains are Riccati LQR
gains of each vertex model: an independent reference controller, so the tests of the
control step do not depend on the LMI synthesis or on committed gain files."""
from __future__ import annotations

import os
from pathlib import Path

from companion.cli import single_thread_blas

# One BLAS thread for the test process, as the subcommands get (companion.cli), set
# before numpy is imported: small matrices on a loaded 2-core machine are many times
# slower with OpenBLAS's pool. A thread count the user chose stands.
single_thread_blas("scenario")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
import scipy.linalg  # noqa: E402

from companion.core import model, scheduling
from companion.core.config import STATE_NAMES, load_airframe, load_controller, load_design
from companion.core.gainfile import GainSet

ROOT = Path(__file__).resolve().parent.parent
# The real flight logs (dronekit-flight.tlog, px4-sitl-takeoff.ulg) some tests replay:
# the folder LPVFTC_SHARED_DATA names, else shared/data beside the checkout (where the
# project's workspace lays it). A clone without them skips those tests.
SHARED_DATA_ENV = "LPVFTC_SHARED_DATA"
SHARED_DATA = (Path(os.environ[SHARED_DATA_ENV]).expanduser().resolve()
               if os.environ.get(SHARED_DATA_ENV) else ROOT.parent / "shared" / "data")


def linear_plant(af, mass_kg, fault, dt):
    """Exact ZOH discretisation of the design model plus the first-order motor lag:
    z = [x (12); rotor command after the lag (4)], the rotor thrust being Km l lag.
    Returns (F, G, d) with z+ = F z + G u_pwm + d."""
    n = 16
    A = np.zeros((n, n))
    A[:12, :12] = model.state_matrix(af)
    A[:12, 12:] = model.input_matrix(af, mass_kg, fault)
    A[12:, 12:] = -af.omega_m_rad_s * np.eye(4)
    B = np.zeros((n, 4))
    B[12:, :] = af.omega_m_rad_s * np.eye(4)
    d = np.zeros(n)
    d[:12] = model.gravity_vector()[:, 0] * af.gravity_m_s2
    big = np.zeros((n + 5, n + 5))
    big[:n, :n], big[:n, n:n + 4], big[:n, n + 4] = A, B, d
    E = scipy.linalg.expm(big * dt)
    return E[:n, :n], E[:n, n:n + 4], E[:n, n + 4]


def make_lqr_gainset(design_path: Path) -> GainSet:
    d = load_design(design_path)
    af = d.airframe.airframe
    verts = scheduling.vertex_table(d.variables, d.airframe.battery, d.weights.nominal_mass_kg)
    Q, R = np.diag(d.weights.q_diag), np.diag(d.weights.r_diag)
    K = []
    for v in verts:
        Aa, Ba, _ = model.augmented(af, v.mass_kg, v.eff)
        P = scipy.linalg.solve_continuous_are(Aa, Ba, Q, R)
        K.append(-np.linalg.solve(R, Ba.T @ P))
    nv = len(verts)
    return GainSet(path=str(design_path), mode="common", variables=d.variables, vertices=verts,
                   K=np.array(K), Ko=np.stack([5.0 * np.eye(12)] * nv),
                   P_obs=np.stack([np.eye(12)] * nv), measured=STATE_NAMES,
                   measured_idx=tuple(range(12)), nominal_mass_kg=d.weights.nominal_mass_kg,
                   input_scale_pwm=af.pwm_max, config_hash=d.hash, worst_real_part=-0.5)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real flight logs (see SHARED_DATA). A folder named by LPVFTC_SHARED_DATA
    must exist, and CI lays shared/ beside the clone: there a missing folder is a
    failure; elsewhere the tests that need it skip, saying where they looked."""
    if not SHARED_DATA.is_dir():
        if os.environ.get(SHARED_DATA_ENV) or os.environ.get("CI"):
            pytest.fail(f"{SHARED_DATA} is missing ({SHARED_DATA_ENV} names the folder "
                        "of the real flight logs)")
        pytest.skip(f"no real flight logs: {SHARED_DATA} is missing (set "
                    f"{SHARED_DATA_ENV} to the folder holding them)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def airframe_cfg():
    return load_airframe()


@pytest.fixture(scope="session")
def controller_cfg():
    return load_controller()


@pytest.fixture(scope="session")
def lqr_gains():
    cache = {}

    def get(n: int) -> GainSet:
        if n not in cache:
            cache[n] = make_lqr_gainset(ROOT / "gains" / "config" / f"scenario{n}.toml")
        return cache[n]
    return get
