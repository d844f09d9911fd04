"""Estimator parameters: every tunable, its unit, default and effect, documented where it is defined.

Params are what a user sets; :class:`Coefficients` are derived from them once; the mutable
filter state lives in :mod:`mav_ahrs.core.state`. Defaults suit a typical low-cost MEMS IMU
(MPU-6000 / ICM-20602 class), a consumer magnetometer and an MS5611-class barometer.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from mav_ahrs.core.params_checks import check_params

MagUnit = Literal["gauss", "milligauss", "tesla", "microtesla", "nanotesla"]
VEHICLE_MODELS = ("auto", "multirotor", "fixed_wing", "handheld", "other")
MAG_UNIT_TO_GAUSS: dict[str, float] = {
    "gauss": 1.0,
    "milligauss": 1e-3,
    "tesla": 1e4,
    "microtesla": 1e-2,
    "nanotesla": 1e-5,
}

Vec3 = tuple[float, float, float]




@dataclass(frozen=True)
class EstimatorParams:
    """Tunables of the estimator. All are SI unless the name says otherwise."""

    # --- Site (gravity, earth rate, declination). None = unknown. --------------------------
    latitude_deg: float | None = None
    """Geodetic latitude. Unknown: earth rate is not modelled (the gyro-bias states absorb it),
    normal gravity is taken at 45 deg (within 0.03 m/s^2 anywhere) and SITE_UNKNOWN is set."""
    longitude_deg: float | None = None
    """Longitude, used with latitude for the WMM declination and field reference."""
    altitude_m: float | None = None
    """Site height above mean sea level. Used until the barometer gives height."""
    declination_deg: float | None = None
    """Magnetic declination, east positive. Overrides the WMM value. Unknown and no site:
    heading is magnetic and the HEADING_MAGNETIC flag is set."""
    decimal_year: float = 2027.0
    """Date for the World Magnetic Model (the core has no clock)."""

    # --- Inertial sensor noise and bias models (eqs. 1-2: first-order Gauss-Markov) ---------
    gyro_noise_rad_s_sqrt_hz: float = 1.5e-4
    """Gyro white-noise density (angle random walk). 1.5e-4 rad/s/sqrt(Hz) = 0.0086 deg/s/sqrt(Hz)."""
    accel_noise_m_s2_sqrt_hz: float = 2.5e-3
    """Accelerometer white-noise density (velocity random walk), about 250 ug/sqrt(Hz)."""
    gyro_scale_misalignment: float = 0.003
    """Unmodelled gyro scale-factor and axis-misalignment error (fraction; the SITL IMU has 0.3 %
    and 2 mrad). Adds attitude process noise in proportion to the rotation rate, so that long
    turns keep sigma honest."""
    gyro_bias_tau_s: Vec3 = (1000.0, 1000.0, 1000.0)
    """Gauss-Markov correlation time of the gyro bias, per axis. Long, so that the model does not
    pull a real bias back toward zero: ArduPilot SITL's common-mode drift ramps at 0.05 deg/s per
    minute to 0.25 deg/s, and with 200 s the estimate lagged it by 0.05-0.14 deg/s."""
    gyro_bias_sigma_rad_s: Vec3 = (5e-3, 5e-3, 5e-3)
    """Steady-state sigma of the Gauss-Markov gyro bias, per axis (0.29 deg/s): turn-on bias plus
    in-run drift of an uncalibrated MEMS gyro. Its driving noise sigma * sqrt(2 / tau) =
    2.2e-4 rad/s/sqrt(s) lets the estimate follow a 0.05 deg/s/min ramp (8.7e-4 rad/s a minute).
    Tuned on the ArduPilot SITL logs: cruise total attitude RMSE 7.9 -> 1.0 deg with GNSS."""
    accel_bias_tau_s: Vec3 = (3000.0, 3000.0, 3000.0)
    """Gauss-Markov correlation time of the accelerometer bias, per axis. Long, because the bias
    is mostly a turn-on offset that stays put, with slow in-run wander."""
    accel_bias_sigma_m_s2: Vec3 = (0.1, 0.1, 0.1)
    """Steady-state sigma of the Gauss-Markov accelerometer bias, per axis (10 mg): the whole
    spread, turn-on plus in-run, so that the variance does not decay below the real uncertainty.
    In-run wander is sigma * sqrt(2 / tau) per sqrt(s)."""
    gyro_bias_initial_sigma_rad_s: float = 0.01
    """Initial gyro-bias uncertainty when alignment could not average a stationary gyro."""
    gyro_scale_z_initial_sigma: float = 0.005
    """Initial uncertainty of the z gyro's scale factor (fraction). Observable in sustained yaw
    turns, where an unmodelled one turns into a bias that flips with the turn's direction:
    ArduPilot SITL's z gyro reads 0.9963 of the true rate on the plane log, 0.998 on cruise
    (regressed on SIM_STATE in steady turns). Adding the state: cruise total RMSE 0.77 -> 0.69 deg,
    plane 0.64 -> 0.58. 0.5 %, not the 1-3 % of a consumer MEMS data sheet: 1 % gains 0.01-0.03 deg
    there but costs the real Pixhawk log's no-GNSS pitch 2.61 -> 2.74 deg."""
    gyro_scale_z_noise_per_sqrt_s: float = 1.0e-5
    """Random walk of the z gyro's scale factor (fraction per sqrt(s)): slow, thermal."""
    gyro_scale_z_learn_max_rate_rad_s: float = 0.8
    """The scale factor learns only while the body rotates slower than this (46 deg/s). Faster, a
    rate-proportional heading error is as much the autopilot's sampling and low-pass lag as scale:
    on a real Pixhawk log (50 Hz IMU, ACRO flips) it learned +2.1 % at 6 sigma from its prior, on
    the vibe log +0.2 % from 120 deg/s swings (truth 0.0 %). With this limit: +0.9 % and the
    Pixhawk log's roll / pitch RMSE against EKF1 2.15 / 1.79 deg (2.22 / 1.80 without it)."""
    accel_bias_learn_max_rate_rad_s: float = 0.5
    """No aid teaches the horizontal (body x, y) accelerometer bias while the body rotates faster
    than this (29 deg/s, the rate low-passed over 0.5 s). Fast rotation brings accelerations the
    model lacks (the IMU's lever arm to the centre of rotation, w^2 r and dw/dt r; sampling and
    filter lag), and what they leave in the velocity innovations would be taken as a bias that
    hover cannot correct: on a real Pixhawk log (log171, 50 Hz IMU) 3 s of +-25 deg pitch swings
    taught +0.4 m/s^2 on x that stayed. PX4 EKF2 gates its accel-bias learning on the rate the same
    way (EKF2_ABL_GYRLIM, 3 rad/s). With 0.5: log171's roll / pitch RMSE against EKF1 1.30 / 0.94
    -> 0.74 / 0.92 deg, without GNSS 1.94 / 1.30 -> 1.22 / 1.28. ArduPilot SITL logs: totals no
    worse than +0.01 deg (vibe 0.96 -> 0.92, plane 0.51 -> 0.49), no-GNSS vibe tilt 0.75 -> 0.77.
    0.3-0.4 cost the plane's loiter (0.58-0.64 > EKF3's 0.55). The z bias keeps learning: the baro
    and the GNSS vertical velocity see it in any attitude. 0: never inhibited."""
    accel_bias_initial_sigma_m_s2: float = 0.1
    """Initial accelerometer-bias uncertainty (residual after a six-position calibration, 10 mg)."""
    motor_gyro_bias_shift_sigma_rad_s: float = 0.0
    """How far the gyro bias may move when the motors start or stop, per axis (0: not modelled).
    For an IMU known to shift with the motors (vibration rectification, motor currents): a real
    Pixhawk's two IMUs (log171) differ by 0.3-1.2 deg/s on gyro x in flight, within 0.04 at rest.
    Off by default, measured: on our SITL's ``motor_bias`` scenario 0.2 deg/s takes the share within
    2 sigma 0.74 -> 0.91, but on the ArduPilot SITL logs (whose IMUs do not shift) it costs tilt
    without GNSS (compass 0.38 -> 0.51 deg) and on log171 roll against EKF1 1.30 -> 1.45 deg."""
    motor_accel_bias_shift_sigma_m_s2: float = 0.0
    """The same for the accelerometer bias (log171: -0.2 m/s^2 on accel y in flight, -0.03 at rest).
    Off by default: 0.1 m/s^2 alone took the ArduPilot vibe log's total attitude RMSE with GNSS
    0.96 -> 1.15 deg (EKF3: 0.97); with 0.5 deg/s it took ``motor_bias`` to 0.97 within 2 sigma."""
    motor_bias_shift_window_s: float = 30.0
    """After an arming change the bias states take the shifts above as process noise over this long:
    the shift comes with the throttle (take-off), a little after arming, and goes at once at disarm."""

    # --- Multi-rate -------------------------------------------------------------------------
    filter_rate_hz: float = 12.5
    """Covariance propagation and measurement-update rate. The nominal state propagates on
    every IMU sample. The paper's multi-rate design: acquisition fastest, outputs (50 Hz) in between,
    Kalman updates slowest. On SITL 12.5 Hz scores as 50 Hz does (maneuver roll/pitch 0.32 deg,
    heading 1.41 vs 1.38 deg, altitude 0.48 m; worst 2-sigma consistency 0.95 vs 0.97) and on the real
    logs within 0.05 deg of it, for a quarter of the covariance work; at 10 Hz accuracy starts to go."""

    # --- Power-on alignment -----------------------------------------------------------------
    alignment_duration_s: float = 2.0
    """Stationary window averaged for coarse levelling, heading and the initial gyro bias."""
    alignment_timeout_s: float = 15.0
    """If the vehicle never stays still this long, align in motion (flag ALIGNED_IN_MOTION)."""
    alignment_gyro_std_max_rad_s: float = 0.02
    """Max gyro standard deviation in the window for it to count as stationary."""
    alignment_accel_std_max_m_s2: float = 0.3
    """Max accelerometer standard deviation in the window for it to count as stationary."""

    # --- Gravity / level aid ----------------------------------------------------------------
    gravity_noise_m_s2: float = 0.6
    """1-sigma noise of the gravity observation: sensor noise plus unmodelled vehicle acceleration."""
    gravity_error_correlation_s: float = 0.2
    """Time over which gravity-observation errors (manoeuvres, vibration) stay correlated; see
    kalman.correlated_noise_variance. 0 treats every filter step as independent."""
    gravity_norm_tolerance_m_s2: float = 0.8
    """Reject the observation when | |f| - g | exceeds this: the vehicle is accelerating."""
    gravity_gate_sigma: float = 3.0
    """Innovation gate in sigmas."""
    gravity_recovery_s: float = 10.0
    """After this long gate-rejected while |f| is near g, trust gravity again (recovers a bad tilt)."""
    gravity_lowpass_tau_s: float = 3.0
    """vehicle_model 'handheld', no velocity aid: the gravity aid fuses the NED specific force
    low-passed over this (VQF's tauAcc), where oscillation cancels (aid_sources.gravity); 0: off.
    Our SITL's handheld shake: tilt 1.95 -> 0.89 deg, 2-sigma 0.89 -> 1.00. A vehicle's sustained
    pushes would read as tilt (unaided maneuver 0.48 -> 1.90 deg): so a configured model only."""

    # --- Magnetic heading aid (eq. 4) -------------------------------------------------------
    mag_unit: MagUnit = "gauss"
    """Unit of the values given to push_mag."""
    mag_heading_noise_rad: float = 0.05
    """1-sigma noise of the tilt-compensated magnetic heading (about 3 deg)."""
    mag_error_correlation_s: float = 4.0
    """Time over which magnetic-heading errors (residual soft iron, tilt coupling) stay correlated."""
    mag_delay_s: float = 0.05
    """Magnetometer latency behind the IMU stamp it arrives with, until the data have taught it
    (mav_ahrs.core.latency, 0-0.3 s, learned while GNSS is in use). ArduPilot SITL's RAW_IMU
    compass measures 50 ms (heading from the compass with the true tilt against SIM_STATE's yaw in
    10 deg/s turns: the rate-proportional error vanishes at 0.05 s on cruise and plane); ArduPilot's
    EKF3 assumes 60 ms (magDelay_ms). Was 0: no-GNSS heading RMSE cruise 1.20 -> 0.95 deg, plane
    1.41 -> 1.21, vibe 2.25 -> 2.06."""
    mag_gate_sigma: float = 3.0
    """Innovation gate for the magnetic heading, in sigmas."""
    mag_norm_tolerance: float = 0.1
    """Reject the magnetometer when its field norm differs from the reference by more than this fraction."""
    mag_inclination_tolerance_deg: float = 5.0
    """Reject the magnetometer when its inclination differs from the reference by more than this."""
    mag_reference_learn_s: float = 30.0
    """Time constant with which the field norm and dip reference follow accepted samples."""
    mag_reference_new_s: float = 20.0
    """A field off the reference that holds steady this long becomes the new reference (a lasting
    change, not a passing disturbance): the longest a steady disturbance is rejected."""
    mag_reference_first_s: float = 5.0
    """The same, before any sample confirmed the prior (WMM or alignment): a prior that is off is
    given up quickly."""
    mag_bias_initial_gauss: Vec3 = (0.0, 0.0, 0.0)
    """Hard-iron offset seed (from a factory calibration), body frame, gauss."""
    mag_bias_initial_sigma_gauss: float = 0.03
    """Uncertainty of that seed: 30 mG suits a calibrated compass; say 0.2 G for an uncalibrated one."""
    mag_bias_noise_gauss_sqrt_s: float = 1.0e-5
    """Random-walk noise of the hard-iron states (slow drift from current and temperature)."""
    mag_declination_sigma_deg: float = 1.0
    """1-sigma of the declination prior (the WMM's, or ``declination_deg``): the WMM models the core
    field only, and the crust adds local deviations of a degree and more. The filter learns the
    difference where GNSS makes the yaw observable without the compass (turns, accelerations)."""
    mag_declination_noise_rad_sqrt_s: float = 1.0e-5
    """Random-walk noise of the declination correction (the field's direction changes along a flight)."""
    mag_bias_learn_min_rate_rad_s: float = 0.1
    """Hard-iron states learn only while the low-passed rotation rate exceeds this (observability)."""
    enable_mag_learner: bool = True
    """Learn the hard iron (and the horizontal soft iron) in flight from the raw magnetometer samples
    over rotation (mav_ahrs.core.mag_learner: a sphere fit with the field-along-gravity constraint,
    independent of heading); an accepted fit becomes the MAG_BIAS value with its own covariance."""
    mag_learner_sample_interval_s: float = 0.2
    """One raw magnetometer sample (with the filter's body-down vector) every this many seconds goes
    to the learner (decimation: consecutive compass samples carry the same errors)."""
    mag_learner_window_s: float = 240.0
    """The learner fits the samples of this long a window (the newest ones)."""
    mag_learner_fit_interval_s: float = 5.0
    """A fit runs at most this often (numpy least squares over the window, a few ms)."""
    enable_mag_learner_soft_iron: bool = True
    """Fit the horizontal soft iron (the xx, yy, xy of S in m = S (u - b)) as well as the hard iron."""
    mag_learner_max_sigma_gauss: float = 0.015
    """A fit is accepted only if its horizontal hard-iron 1-sigma is below this (15 mG: about 6 deg
    of heading at a 150 mG horizontal field; later fits over more turns refine it)."""
    mag_learner_max_rms_gauss: float = 0.02
    """A fit is accepted only if its RMS residual is below this (ArduPilot's COMPASS_CAL_FIT is 16 mG)."""
    mag_learner_min_heading_sectors: int = 6
    """A fit is accepted only if the corrected field's heading covered this many of eight 45 deg
    sectors (the vehicle turned through at least 270 deg while the window filled)."""
    mag_learner_field_prior_fraction: float = 0.05
    """1-sigma of the WMM field-strength prior of the fit, as a fraction (the WMM inclination's is
    3 deg); without a known site the fit has no field prior."""
    mag_hard_iron_suspect_fraction: float = 0.2
    """A compass whose field strength (with the hard iron subtracted) differs from the WMM's by more
    than this fraction, before the learner has accepted a fit, carries an unknown hard iron of at
    least that difference: the hard-iron sigma grows to it and the yaw sigma by what it can turn
    the heading, so HEADING_VALID does not claim a heading the compass cannot give yet."""
    mag_hard_iron_suspect_horizontal_fraction: float = 0.3
    """The same for the horizontal field, which is what the heading is read from: a horizontal
    strength off the WMM's by more than this fraction (ArduPilot SITL's uncompensated 144 mG hard iron
    at Helsinki: 57 % below; a real Pixhawk: 4 %) is an unknown hard iron of at least that much."""
    mag_field_gauss: float | None = None
    """Reference field strength. None: WMM from the site, else measured at alignment."""
    mag_inclination_deg: float | None = None
    """Reference inclination (dip), down positive. None: WMM from the site, else measured at alignment."""

    # --- Barometric height aid (eq. 3) ------------------------------------------------------
    baro_noise_m: float = 0.4
    """1-sigma noise of barometric height."""
    baro_gate_sigma: float = 5.0
    """Innovation gate for barometric height, in sigmas."""
    baro_timeout_s: float = 1.0
    """Altitude is flagged invalid when no baro sample was fused for this long."""
    baro_delay_s: float = 0.03
    """Barometer latency behind the stamp its sample arrives with (the wait for the filter step is
    added per sample). Not learned: against 0.4 m of baro noise a 50 ms lag at 1 m/s (5 cm) is not
    separable from the data. 0.03 s from ArduPilot SITL's four development logs, where it beat 0
    and 0.06 on every one (altitude and attitude; their plain ISA height reads 58 ms behind
    SIM_STATE); a MEMS baro's conversion and averaging take some tens of ms."""

    # --- Horizontal channel constraint (no GNSS) --------------------------------------------
    horizontal_velocity_sigma_m_s: float = 5.0
    """Weak zero-horizontal-velocity pseudo-measurement: bounds the velocity covariance."""
    horizontal_constraint_rate_hz: float = 1.0
    """How often the pseudo-measurement is fused. It only bounds P; fused at a 50 Hz filter rate
    it becomes strong enough to bend the tilt through its velocity correlations (measured on
    SITL: roll/pitch RMSE on fixedwing 1.0 deg at 50 Hz, 0.3 deg at 1 Hz)."""
    horizontal_position_sigma_m: float = 500.0
    """Weak position-hold pseudo-measurement: bounds the horizontal position covariance."""

    # --- GNSS aid (velocity and horizontal position) ----------------------------------------
    gnss_velocity_noise_m_s: float = 0.3
    """1-sigma noise floor of GNSS horizontal velocity (the receiver's speed accuracy wins if larger)."""
    gnss_position_noise_m: float = 2.0
    """1-sigma noise floor of GNSS horizontal position (the receiver's hAcc wins if larger)."""
    gnss_delay_s: float = 0.1
    """Age of a GNSS solution at its stamp (receiver plus link latency) until the data have taught
    it (mav_ahrs.core.latency, 0-0.6 s, from speed changes; a steady turn teaches nothing). On
    ArduPilot's SITL GPS_RAW_INT is stamped 0.08 s before it arrives and describes the vehicle
    0.17-0.30 s before arrival (against SIM_STATE); SIM_GPS_LAG_MS defaults to 100 ms."""
    gnss_gate_sigma: float = 5.0
    """Innovation gate for GNSS, in sigmas."""
    gnss_min_satellites: int = 6
    """Fewer satellites than this (where reported) and the fix is not used."""
    gnss_max_horizontal_accuracy_m: float = 5.0
    """A fix whose reported hAcc exceeds this is not used."""
    gnss_max_speed_accuracy_m_s: float = 1.0
    """A fix whose reported speed accuracy exceeds this is not used."""
    gnss_timeout_s: float = 2.0
    """GNSS counts as in use while a fix was fused within this; past it the no-GNSS aids take over."""
    enable_gnss_amsl: bool = True
    """Reference the AMSL altitude output to the GNSS's MSL altitude (mav_ahrs.core.amsl_datum); the
    baro-inertial height (ALTITUDE.altitude_monotonic) is the baro's either way. False: AMSL is the
    ISA pressure altitude, tens of metres off on most days."""
    gnss_altitude_noise_m: float = 2.0
    """1-sigma floor of a GNSS MSL altitude (the receiver's vAcc wins if larger)."""
    amsl_datum_drift_m_s_sqrt_hz: float = 0.01
    """Random walk of the pressure altitude's offset from MSL (weather, baro drift): 0.25 m in 10 min.
    With 2 m altitude noise at 5 Hz the datum averages the GNSS over about 90 s."""
    amsl_datum_gate_sigma: float = 5.0
    """Innovation gate of a fix's altitude against the datum, in sigmas."""

    # --- Vehicle model aids (aid_sources.drag) ----------------------------------------------
    vehicle_model: str = "auto"
    """'auto' (HEARTBEAT's MAV_TYPE), 'multirotor', 'fixed_wing', 'other' or 'handheld' (set, never
    detected): a body whose acceleration averages out in seconds (``gravity_lowpass_tau_s``)."""
    drag_linear_per_s: float = 0.25
    """Rotor (momentum) drag: body-horizontal specific force per m/s of air speed along that axis, at
    hover thrust (scaled by ``drag_thrust_exponent`` away from it)."""
    drag_thrust_exponent: float = 1.0
    """The rotor drag grows with thrust as (T / T_hover) ** this, T from the accelerometer's body z
    (the lumped blade-flapping and induced-drag term is -T D v: Mahony, Kumar & Corke, IEEE RAM
    19(3), 2012; momentum theory alone gives 0.5). Measured without GNSS, tilt RMSE against
    SIM_STATE at 0 / 0.5 / 1 / 2: ArduPilot cruise 0.46 / 0.38 / 0.32 / 0.33 deg, compass 0.39 /
    0.38 / 0.37 / 0.36, vibe 0.71 / 0.70 / 0.71 / 0.75; log171 against EKF1 1.23 / 1.29 deg at 0,
    1.22 / 1.28 at 1. 0: a constant coefficient (PX4 EKF2's EKF2_MCOEF)."""
    drag_quadratic_per_m: float = 0.035
    """Quadratic (bluff-body) drag: specific force per (m/s)^2 along each body-horizontal axis."""
    drag_noise_m_s2: float = 0.5
    """1-sigma error of the drag model per filter step (turbulence, thrust changes, vibration)."""
    drag_gate_sigma: float = 5.0
    """Innovation gate for the drag aid, in sigmas."""
    air_velocity_noise_m_s2_sqrt_hz: float = 0.15
    """Random-walk density of the horizontal air velocity while the drag or airspeed aid carries the
    velocity: gusts change it with no inertial acceleration. 0.15 is light turbulence (a Dryden gust
    of 0.5 m/s over L / V = 20 s: sqrt(2 sigma^2 / tau))."""
    wind_shear_sigma_per_s: float = 0.1
    """1-sigma of the wind's change with height (m/s per m, north and east) while the velocity is
    air-relative (mav_ahrs.core.wind_shear): near the ground the wind grows roughly as log(h), and
    its gradient is 0.1-0.3 /s below 10 m in a moderate wind (ArduPilot SITL's 7 m/s at 60 m:
    0.2 at 5 m, 0.09 at 25 m)."""
    wind_shear_height_scale_m: float = 100.0
    """Over how many metres of climb or descent the wind shear decorrelates (its Gauss-Markov length).
    The profile below carries the change with height near the ground, so what is left varies slowly:
    on ArduPilot SITL's vibe log without GNSS, tilt RMSE 0.69 / 0.67 / 0.67 deg at 20 / 100 / 200 m
    (profile exponent 0.5)."""
    wind_shear_profile_exponent: float = 1.0
    """How the shear grows toward the ground: dw/dh = S (10 m / h)^beta at h above the take-off point
    (mav_ahrs.core.wind_shear), S the state. 1 is the neutral surface layer's logarithmic law
    (dw/dh ~ 1 / h); a power-law wind w ~ h^alpha has beta = 1 - alpha, so the 1/7 law 0.86 and
    ArduPilot SITL's sqrt(h / 60 m) (SIM_WIND_T = 0) 0.5. 0: a shear that does not depend on the
    height. Measured without GNSS (tilt RMSE at 0 / 0.5 / 1): ArduPilot SITL's vibe log 0.71 / 0.67 /
    0.66 deg, cruise 0.32 / 0.31 / 0.31, compass 0.37 / 0.37 / 0.38, plane 0.44 / 0.44 / 0.45; our
    SITL over seeds 1-4, copter_shear (sqrt) 0.529 / 0.514 / 0.519, copter_shear_log 0.671 / 0.632 /
    0.589 (the first at the 20 m decorrelation length it had, the rest at 100 m)."""
    drag_wind_sigma_m_s: float = 4.0
    """1-sigma of the unknown wind, added to the horizontal velocity variance at lift-off, or when the
    drag aid takes over from GNSS: the velocity it carries is the air's, and until then it was the
    ground's. (GNSS lost on the ground after arming: added then, not again at lift-off.)"""
    airspeed_noise_m_s: float = 1.0
    """1-sigma error of the true airspeed (pitot noise, position error, the EAS -> TAS density)."""
    airspeed_sideslip_sigma_rad: float = 0.1
    """1-sigma sideslip of a fixed-wing in flight (the constraint's noise is this times the speed)."""
    airspeed_gate_sigma: float = 5.0
    """Innovation gate for the airspeed aid, in sigmas."""
    airspeed_min_m_s: float = 8.0
    """Below this equivalent airspeed the airspeed aid does not run (on the ground, a pitot at rest)."""
    airspeed_timeout_s: float = 2.0
    """After this long without a fused airspeed the aid restarts: velocity from the airspeed again."""
    gravity_motion_inflation: float = 1.0
    """Gravity-aid noise grows by this times the horizontal acceleration that the aided velocity
    shows (GNSS or drag): an orbit's centripetal acceleration is not read as tilt."""

    # --- Aid switches (all off = the paper's "pure SINS" baseline) ---------------------------
    enable_gravity_aid: bool = True
    """Fuse the accelerometer's gravity vector (roll, pitch)."""
    enable_mag_aid: bool = True
    """Fuse the magnetic heading."""
    enable_baro_aid: bool = True
    """Fuse barometric height."""
    enable_horizontal_constraint: bool = True
    """Fuse the weak zero-velocity / position-hold pseudo-measurement (only while GNSS is not in use)."""
    enable_drag_aid: bool = True
    """Fuse the rotor-drag model (multirotors only, while GNSS is not in use)."""
    enable_airspeed_aid: bool = True
    """Fuse airspeed and the sideslip constraint (fixed-wings only, while GNSS is not in use)."""
    enable_gnss_aid: bool = True
    """Fuse GNSS velocity and position when the autopilot sends them. Off gives an estimator that is
    dissimilar to the autopilot's (no shared GNSS errors)."""

    # --- Input checks -----------------------------------------------------------------------
    imu_max_dt_s: float = 0.1
    """A gap between IMU samples longer than this is a time jump: not integrated, flagged."""
    gyro_range_rad_s: float = math.radians(2000.0)
    """Gyro full scale; samples at or beyond it are flagged as clipped."""
    accel_range_m_s2: float = 16.0 * 9.80665
    """Accelerometer full scale; samples at or beyond it are flagged as clipped."""

    # --- Validity thresholds ----------------------------------------------------------------
    attitude_valid_sigma_rad: float = math.radians(5.0)
    """Roll/pitch are valid only while their 1-sigma is below this."""
    attitude_valid_confirm_s: float = 1.0
    """After a disruption (gap, reboot, near-full-scale IMU, covariance reset) the tilt aid must
    have fused, without tripping its gate, this long before roll/pitch are valid again."""
    heading_valid_sigma_rad: float = math.radians(15.0)
    """Heading is valid only while its 1-sigma is below this (for heading_valid_confirm_s)."""
    heading_valid_confirm_s: float = 3.0
    """The yaw sigma must have stayed below heading_valid_sigma_rad this long: a sigma that has
    just collapsed (take-off, the first turns) has not yet pulled a wrong heading in."""
    heading_gyro_only_max_s: float = 30.0
    """Heading stays valid at most this long without a fused magnetometer (gyro-only heading drifts
    and the sigma does not see a disturbance that made the compass rejected)."""

    def __post_init__(self) -> None:
        check_params(self, VEHICLE_MODELS, MAG_UNIT_TO_GAUSS)

    @property
    def mag_scale_to_gauss(self) -> float:
        return MAG_UNIT_TO_GAUSS[self.mag_unit]

    @property
    def site_known(self) -> bool:
        return self.latitude_deg is not None


@dataclass(frozen=True)
class Coefficients:
    """Quantities derived once from the params (VQF's params / coefficients / state split)."""

    filter_period_s: float
    gyro_bias_inv_tau: Vec3
    accel_bias_inv_tau: Vec3
    mag_scale_to_gauss: float
    latitude_rad: float
    earth_rate_enabled: bool

    @staticmethod
    def from_params(p: EstimatorParams) -> Coefficients:
        def inv(t: Vec3) -> Vec3:
            return (1.0 / t[0], 1.0 / t[1], 1.0 / t[2])

        return Coefficients(
            filter_period_s=1.0 / p.filter_rate_hz,
            gyro_bias_inv_tau=inv(p.gyro_bias_tau_s),
            accel_bias_inv_tau=inv(p.accel_bias_tau_s),
            mag_scale_to_gauss=p.mag_scale_to_gauss,
            latitude_rad=math.radians(p.latitude_deg) if p.latitude_deg is not None else math.radians(45.0),
            earth_rate_enabled=p.site_known,
        )
