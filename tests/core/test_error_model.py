"""F and every H against finite differences of the nonlinear models, and Gauss-Markov against its closed form.

The nonlinear continuous dynamics here are written out afresh from the paper's eq. 5 (not taken
from mav_ahrs.core.strapdown), and the error is defined independently as x_true (-) x_nominal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from mav_ahrs.core import earth as E
from mav_ahrs.core import wind_shear
from mav_ahrs.core.aid_sources import baro_height, gravity, horizontal_constraint, mag_heading
from mav_ahrs.core.error_model import (
    error_dynamics,
    gauss_markov_discrete,
    process_noise_diagonal,
    transition_matrix,
)
from mav_ahrs.core.estimator_state import EstimatorState
from mav_ahrs.core.params import Coefficients, EstimatorParams
from mav_ahrs.core.state import ERROR_STATE_SIZE, POS_D, SLICES, VEL, NominalState

PARAMS = EstimatorParams(latitude_deg=40.0, longitude_deg=-105.0, gyro_bias_tau_s=(150.0, 200.0, 250.0))
COEFFS = Coefficients.from_params(PARAMS)
# The take-off point's height (the wind shear's profile is in the height above it). Far below the
# nominal 1600 m, so that the 100 m position steps of the finite differences stay on the profile.
GROUND_M = 0.0


def shear_factor(height_m: float) -> float:
    """k(h) written out: the shear at h above the ground over that at 10 m, constant below 1 m."""
    return (10.0 / max(height_m - GROUND_M, 1.0)) ** PARAMS.wind_shear_profile_exponent
GYRO_MEAS = np.array([0.3, -0.2, 0.5])
ACCEL_MEAS = np.array([1.2, -0.8, -9.6])


def qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = p
    w2, x2, y2, z2 = q
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def qexp(v: np.ndarray) -> np.ndarray:
    a = np.linalg.norm(v)
    if a < 1e-15:
        return np.array([1.0, *(0.5 * v)])
    return np.array([math.cos(a / 2), *(math.sin(a / 2) * v / a)])


def qlog(q: np.ndarray) -> np.ndarray:
    q = q if q[0] >= 0 else -q
    s = np.linalg.norm(q[1:])
    if s < 1e-15:
        return 2.0 * q[1:]
    return 2.0 * math.atan2(s, q[0]) * q[1:] / s


def dcm(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


# Whole state as a dict of numpy arrays: lat, lon, h, v(3), q(4), bg(3), ba(3), sg (the z gyro's
# scale error, it reads (1 + sg) w_z + b_z), dl (the declination's correction to the WMM's), bm(3),
# ws (the wind shear dw/dh, north and east: it moves an air-relative velocity in a climb).
def nominal() -> dict[str, np.ndarray]:
    q = qexp(np.array([0.3, -0.4, 2.0]))
    return {
        "pos": np.array([math.radians(40.0), math.radians(-105.0), 1600.0]),
        "v": np.array([14.0, -9.0, 1.5]),
        "q": q,
        "bg": np.array([0.01, -0.02, 0.005]),
        "ba": np.array([0.1, 0.05, -0.2]),
        "sg": np.array([0.004]),
        "dl": np.array([0.003]),
        "bm": np.array([0.05, -0.03, 0.02]),
        "ws": np.array([0.08, -0.12]),
    }


def derivative(x: dict[str, np.ndarray], air: bool = False) -> dict[str, np.ndarray]:
    """Eq. 5 with Gauss-Markov biases (eqs. 1-2), written from scratch. ``air``: the velocity is the
    air's, which a climb through the wind shear moves (dv/dt += S v_D; S decays over L of height)."""
    lat, _, h = x["pos"]
    vn, ve, vd = x["v"]
    rm, rn = E.radii_of_curvature(lat)
    w_ie = E.EARTH_RATE_RAD_S * np.array([math.cos(lat), 0.0, -math.sin(lat)])
    w_en = np.array([ve / (rn + h), -vn / (rm + h), -ve * math.tan(lat) / (rn + h)])
    c = dcm(x["q"])
    f_b = ACCEL_MEAS - x["ba"]
    w_ib = GYRO_MEAS - x["bg"]
    w_ib[2] /= 1.0 + x["sg"][0]
    g = np.array([0.0, 0.0, E.normal_gravity(lat, h)])
    v_dot = c @ f_b - np.cross(2 * w_ie + w_en, x["v"]) + g
    ws_dot = np.zeros(2)
    if air:
        v_dot[:2] += x["ws"] * shear_factor(h) * vd
        ws_dot = -x["ws"] * abs(vd) / PARAMS.wind_shear_height_scale_m
    pos_dot = np.array([vn / (rm + h), ve / ((rn + h) * math.cos(lat)), -vd])
    q_dot = 0.5 * qmul(x["q"], np.array([0.0, *w_ib])) - 0.5 * qmul(np.array([0.0, *(w_ie + w_en)]), x["q"])
    return {
        "pos": pos_dot,
        "v": v_dot,
        "q": q_dot,
        "bg": -x["bg"] * np.asarray(COEFFS.gyro_bias_inv_tau),
        "ba": -x["ba"] * np.asarray(COEFFS.accel_bias_inv_tau),
        "sg": np.zeros(1),
        "dl": np.zeros(1),
        "bm": np.zeros(3),
        "ws": ws_dot,
    }


def inject(x: dict[str, np.ndarray], dx: np.ndarray) -> dict[str, np.ndarray]:
    lat, lon, h = x["pos"]
    rm, rn = E.radii_of_curvature(lat)
    p = SLICES["position_ned_m"]
    y = {k: v.copy() for k, v in x.items()}
    y["pos"] = np.array(
        [
            lat + dx[p.start] / (rm + h),
            lon + dx[p.start + 1] / ((rn + h) * math.cos(lat)),
            h - dx[p.start + 2],
        ]
    )
    y["v"] = x["v"] + dx[SLICES["velocity_ned_m_s"]]
    y["q"] = qmul(qexp(dx[SLICES["attitude_rad"]]), x["q"])
    y["bg"] = x["bg"] + dx[SLICES["gyro_bias_rad_s"]]
    y["ba"] = x["ba"] + dx[SLICES["accel_bias_m_s2"]]
    y["sg"] = x["sg"] + dx[SLICES["gyro_scale_z"]]
    y["dl"] = x["dl"] + dx[SLICES["declination_rad"]]
    y["bm"] = x["bm"] + dx[SLICES["mag_bias_gauss"]]
    y["ws"] = x["ws"] + dx[SLICES["wind_shear_per_s"]]
    return y


def difference(xt: dict[str, np.ndarray], xn: dict[str, np.ndarray]) -> np.ndarray:
    lat, _, h = xn["pos"]
    rm, rn = E.radii_of_curvature(lat)
    d = np.zeros(ERROR_STATE_SIZE)
    p = SLICES["position_ned_m"]
    d[p.start] = (xt["pos"][0] - lat) * (rm + h)
    d[p.start + 1] = (xt["pos"][1] - xn["pos"][1]) * (rn + h) * math.cos(lat)
    d[p.start + 2] = -(xt["pos"][2] - h)
    d[SLICES["velocity_ned_m_s"]] = xt["v"] - xn["v"]
    d[SLICES["attitude_rad"]] = qlog(qmul(xt["q"], xn["q"] * np.array([1, -1, -1, -1])))
    d[SLICES["gyro_bias_rad_s"]] = xt["bg"] - xn["bg"]
    d[SLICES["accel_bias_m_s2"]] = xt["ba"] - xn["ba"]
    d[SLICES["gyro_scale_z"]] = xt["sg"] - xn["sg"]
    d[SLICES["declination_rad"]] = xt["dl"] - xn["dl"]
    d[SLICES["mag_bias_gauss"]] = xt["bm"] - xn["bm"]
    d[SLICES["wind_shear_per_s"]] = xt["ws"] - xn["ws"]
    return d


def step(x: dict[str, np.ndarray], h: float, air: bool = False) -> dict[str, np.ndarray]:
    d = derivative(x, air)
    y = {k: x[k] + h * d[k] for k in x}
    y["q"] = y["q"] / np.linalg.norm(y["q"])
    return y


def error_rate(dx0: np.ndarray, air: bool = False) -> np.ndarray:
    """d/dt of (x_true (-) x_nominal) at t = 0, by a central difference in time.

    Position changes by ~1e-6 rad/s: a long step resolves it above float rounding of lat/lon,
    while the fast attitude and velocity rows need a short one.
    """
    xn = nominal()
    xt = inject(xn, dx0)
    rates = []
    for h in (1e-4, 10.0):
        ahead = difference(step(xt, h, air), step(xn, h, air))
        behind = difference(step(xt, -h, air), step(xn, -h, air))
        rates.append((ahead - behind) / (2 * h))
    out = rates[0]
    out[SLICES["position_ned_m"]] = rates[1][SLICES["position_ned_m"]]
    return out


def as_nominal_state(x: dict[str, np.ndarray]) -> NominalState:
    return NominalState(
        latitude_rad=float(x["pos"][0]),
        longitude_rad=float(x["pos"][1]),
        height_m=float(x["pos"][2]),
        velocity_ned_m_s=tuple(x["v"]),
        quat_wxyz=tuple(x["q"]),
        gyro_bias_rad_s=tuple(x["bg"]),
        accel_bias_m_s2=tuple(x["ba"]),
        mag_bias_gauss=tuple(x["bm"]),
        gyro_scale_z=float(x["sg"][0]),
        wind_shear_per_s=(float(x["ws"][0]), float(x["ws"][1])),
    )


@pytest.mark.parametrize("air", [False, True], ids=["ground velocity", "air velocity"])
def test_error_dynamics_matches_finite_differences(air: bool) -> None:
    # GIVEN a moving, rotating nominal state at 40 deg latitude (its velocity the air's, or the ground's)
    xn = nominal()
    state = as_nominal_state(xn)
    earth = E.local_earth(state.latitude_rad, state.height_m)
    f_ned = dcm(xn["q"]) @ (ACCEL_MEAS - xn["ba"])
    # WHEN F is evaluated analytically and by perturbing the nonlinear model
    rate_z = (GYRO_MEAS[2] - xn["bg"][2]) / (1.0 + xn["sg"][0])
    f_analytic = error_dynamics(state, earth, tuple(f_ned), COEFFS, rate_z)
    if air:
        es = EstimatorState(nominal=state, ground_height_m=GROUND_M)
        wind_shear.update_factor(es, PARAMS)
        wind_shear.add_dynamics(f_analytic, es, PARAMS)
    eps = np.array(
        [100.0] * 3 + [1e-2] * 3 + [1e-3] * 3 + [1e-4] * 3 + [1e-4] * 3 + [1e-4] * 2 + [1e-4] * 3 + [1e-4] * 2
    )
    f_numeric = np.zeros_like(f_analytic)
    for i in range(ERROR_STATE_SIZE):
        e = np.zeros(ERROR_STATE_SIZE)
        e[i] = eps[i]
        f_numeric[:, i] = (error_rate(e, air) - error_rate(-e, air)) / (2 * eps[i])
    # THEN every entry agrees to 0.1 %, with an absolute floor of 1e-8 for rounding in the
    # differences (the neglected dR/dlat terms are ~1e-12)
    excess = np.abs(f_analytic - f_numeric) - (1e-3 * np.abs(f_numeric) + 1e-8)
    assert excess.max() <= 0.0, np.unravel_index(np.argmax(excess), excess.shape)
    # and the physically important couplings are really there (not both zero)
    v, a = SLICES["velocity_ned_m_s"], SLICES["attitude_rad"]
    assert np.abs(f_analytic[v, a]).max() > 5.0  # specific-force coupling ~ g
    # and a height error feeds a vertical-velocity error of the same sign: the unstable vertical channel
    assert f_analytic[v.start + 2, SLICES["position_ned_m"].start + 2] > 3e-6
    # and a z gyro scale error turns the attitude in proportion to the z rate
    assert np.abs(f_analytic[a, SLICES["gyro_scale_z"]]).max() > 0.5 * abs(rate_z)
    # and the wind shear moves an air-relative horizontal velocity in a climb, and nothing else
    ws = SLICES["wind_shear_per_s"]
    if air:
        assert f_analytic[v.start, ws.start] == pytest.approx(xn["v"][2] * shear_factor(xn["pos"][2]))
        assert f_analytic[v.start, ws.start] != 0.0
    else:
        assert not f_analytic[:, ws].any() and not f_analytic[ws, :].any()


def residual_fd(residual_fn, x: dict[str, np.ndarray]) -> np.ndarray:
    """-d residual / d dx by central differences (residual = z - h(x) ~ r0 - H dx)."""
    r0 = np.atleast_1d(residual_fn(x))
    jac = np.zeros((r0.size, ERROR_STATE_SIZE))
    for i in range(ERROR_STATE_SIZE):
        e = np.zeros(ERROR_STATE_SIZE)
        # Metres of position must move lat/lon well above their rounding.
        eps = 1e-2 if i < SLICES["velocity_ned_m_s"].start else 1e-6
        e[i] = eps
        jac[:, i] = -(
            np.atleast_1d(residual_fn(inject(x, e))) - np.atleast_1d(residual_fn(inject(x, -e)))
        ) / (2 * eps)
    return jac


def test_gravity_jacobian() -> None:
    x = nominal()
    g = 9.79
    obs = gravity.observe(tuple(x["q"]), tuple(x["ba"]), tuple(ACCEL_MEAS), g, 0.1)

    def residual(y: dict[str, np.ndarray]) -> np.ndarray:
        return ACCEL_MEAS - y["ba"] + dcm(y["q"]).T @ np.array([0.0, 0.0, g])

    np.testing.assert_allclose(obs.residual, residual(x), atol=1e-12)
    np.testing.assert_allclose(obs.jacobian, residual_fd(residual, x), atol=1e-6)
    # Gravity cannot see yaw.
    assert np.allclose(obs.jacobian[:, SLICES["attitude_rad"].start + 2], 0.0)


def euler(q: np.ndarray) -> tuple[float, float, float]:
    c = dcm(q)
    return math.atan2(c[2, 1], c[2, 2]), -math.asin(c[2, 0]), math.atan2(c[1, 0], c[0, 0])


def test_mag_heading_jacobian() -> None:
    x = nominal()
    mag = np.array([0.18, -0.07, 0.41])
    declination = math.radians(8.0)
    obs = mag_heading.observe(tuple(x["q"]), tuple(mag), tuple(x["bm"]), declination, 0.01)
    roll0, pitch0, yaw0 = euler(x["q"])
    cr, sr, cp, sp = math.cos(roll0), math.sin(roll0), math.cos(pitch0), math.sin(pitch0)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])

    def levelled_heading(m_body: np.ndarray) -> float:
        # Eq. 4 with the filter's (nominal) roll and pitch held, as the measurement is formed.
        m_h = ry @ rx @ m_body
        return math.atan2(-m_h[1], m_h[0])

    # The field the compass sees, in NED, linearised about the nominal state.
    m_ned = dcm(x["q"]) @ (mag - x["bm"])

    def turned_east(m: np.ndarray, angle: float) -> np.ndarray:
        c, s = math.cos(angle), math.sin(angle)
        return np.array([c * m[0] - s * m[1], s * m[0] + c * m[1], m[2]])

    def residual(y: dict[str, np.ndarray]) -> float:
        # Measured minus predicted: the prediction is the same levelling of the field a vehicle at
        # attitude y would read, so a tilt error reaches the heading through the dip; in state y the
        # field itself points (dl_y - dl_x) further east than the nominal declination says.
        field_y = turned_east(m_ned, float(y["dl"][0] - x["dl"][0]))
        r = levelled_heading(mag - y["bm"]) - levelled_heading(dcm(y["q"]).T @ field_y)
        return (r + math.pi) % (2 * math.pi) - math.pi

    assert obs.residual[0] == pytest.approx(
        (levelled_heading(mag - x["bm"]) + declination - yaw0 + math.pi) % (2 * math.pi) - math.pi, abs=1e-12
    )
    np.testing.assert_allclose(obs.jacobian, residual_fd(residual, x), atol=1e-5)


def test_baro_and_horizontal_jacobians() -> None:
    x = nominal()
    obs = baro_height.observe(float(x["pos"][2]), 1601.3, 0.2)
    np.testing.assert_allclose(obs.jacobian, residual_fd(lambda y: 1601.3 - y["pos"][2], x), atol=1e-6)
    lat0, lon0 = x["pos"][0] - 1e-5, x["pos"][1] + 2e-5
    rm, rn = E.radii_of_curvature(x["pos"][0])
    h = x["pos"][2]

    def residual(y: dict[str, np.ndarray]) -> np.ndarray:
        dn = (y["pos"][0] - lat0) * (rm + h)
        de = (y["pos"][1] - lon0) * (rn + h) * math.cos(x["pos"][0])
        return -np.array([y["v"][0], y["v"][1], dn, de])

    r = residual(x)
    obs = horizontal_constraint.observe(x["v"][0], x["v"][1], -r[2], -r[3], 1.0, 1.0)
    np.testing.assert_allclose(obs.residual, r)
    np.testing.assert_allclose(obs.jacobian, residual_fd(residual, x), atol=1e-6)


def test_gauss_markov_discretisation_matches_closed_form() -> None:
    # GIVEN a bias with sigma and tau, starting known (variance 0)
    sigma, tau, dt = 0.02, 120.0, 0.02
    a, _q = gauss_markov_discrete(sigma, tau, dt)
    assert a == pytest.approx(math.exp(-dt / tau))
    # WHEN the filter's own Phi and Q propagate the covariance for 10 minutes
    params = EstimatorParams(gyro_bias_sigma_rad_s=(sigma,) * 3, gyro_bias_tau_s=(tau,) * 3)
    coeffs = Coefficients.from_params(params)
    f = np.zeros((ERROR_STATE_SIZE, ERROR_STATE_SIZE))
    f[SLICES["gyro_bias_rad_s"], SLICES["gyro_bias_rad_s"]] = -np.eye(3) / tau
    phi = transition_matrix(f, dt, coeffs)
    qd = np.diag(process_noise_diagonal(params, dt))
    p = np.zeros((ERROR_STATE_SIZE, ERROR_STATE_SIZE))
    i = SLICES["gyro_bias_rad_s"].start
    for k in range(1, 30001):
        p = phi @ p @ phi.T + qd
        if k in (100, 6000, 30000):
            # THEN the variance follows sigma^2 (1 - exp(-2 t / tau)) exactly
            t = k * dt
            assert p[i, i] == pytest.approx(sigma**2 * (1 - math.exp(-2 * t / tau)), rel=1e-9)
    assert p[i, i] == pytest.approx(sigma**2, rel=1e-3)


def test_the_wind_shear_grows_toward_the_ground_as_its_profile_says() -> None:
    # GIVEN an air-relative velocity descending at 0.5 m/s with S = 0.1 /s north at 10 m
    def f_at(height_above_ground_m: float, exponent: float) -> np.ndarray:
        params = EstimatorParams(wind_shear_profile_exponent=exponent)
        x = NominalState(height_m=500.0 + height_above_ground_m, velocity_ned_m_s=(0.0, 0.0, 0.5))
        x.wind_shear_per_s = (0.1, 0.0)
        es = EstimatorState(nominal=x, ground_height_m=500.0)
        wind_shear.update_factor(es, params)
        f = np.zeros((ERROR_STATE_SIZE, ERROR_STATE_SIZE))
        wind_shear.add_dynamics(f, es, params)
        return f

    v, w = VEL.start, SLICES["wind_shear_per_s"].start
    # THEN with the sqrt profile (exponent 0.5) the velocity sees 2 S at 2.5 m, S / 2 at 40 m
    assert f_at(2.5, 0.5)[v, w] == pytest.approx(0.5 * 2.0)
    assert f_at(40.0, 0.5)[v, w] == pytest.approx(0.5 * 0.5)
    # AND below 1 m it stops growing, and an exponent of 0 is the height-independent shear
    assert f_at(0.2, 0.5)[v, w] == f_at(1.0, 0.5)[v, w] == pytest.approx(0.5 * 10**0.5)
    assert f_at(2.5, 0.0)[v, w] == f_at(40.0, 0.0)[v, w] == 0.5
    # AND a height error moves the velocity as the profile's slope says (down is +pos_d)
    h, dh = 5.0, 1e-4
    slope = (0.1 * 0.5) * ((10.0 / (h - dh)) ** 0.5 - (10.0 / (h + dh)) ** 0.5) / (2 * dh)
    assert f_at(h, 0.5)[v, POS_D] == pytest.approx(slope, rel=1e-6)
    assert f_at(0.5, 0.5)[v, POS_D] == 0.0
