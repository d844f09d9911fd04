"""The compiled filter kernels against their numpy reference, and the estimator under both backends."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mav_ahrs import Estimator
from mav_ahrs.core import kernels
from mav_ahrs.core.state import ERROR_STATE_SIZE as N

ROOT = Path(__file__).resolve().parents[2]


def _problem(rng: np.random.Generator, m: int) -> tuple[np.ndarray, ...]:
    a = rng.normal(size=(N, N))
    p = a @ a.T + 0.1 * np.eye(N)
    h = np.zeros((m, N))
    cols = rng.choice(N, size=6, replace=False)  # sparse, as the aids' Jacobians are
    h[:, cols] = rng.normal(size=(m, 6))
    r = rng.uniform(0.01, 1.0, size=m)
    r_gate = r * rng.uniform(0.1, 1.0, size=m)
    residual = rng.normal(size=m)
    mask = (rng.random(N) > 0.3).astype(float)
    return p, h, r, r_gate, residual, mask


@pytest.mark.parametrize("m", [1, 2, 3])
def test_compiled_kernels_equal_the_numpy_reference(m: int) -> None:
    compiled = kernels.compiled()
    if compiled is None:
        pytest.skip("numba is not installed (pip install mav-ahrs[fast])")
    ref = (kernels.NUMPY.innovation, kernels.NUMPY.joseph, kernels.NUMPY.reset_attitude)
    rng = np.random.default_rng(m)
    for _ in range(50):
        p, h, r, r_gate, residual, mask = _problem(rng, m)
        # innovation covariance and test ratios
        s_ref, ratio_ref = ref[0](p, h, r, r_gate, residual, 0.7)
        s_nb, ratio_nb = compiled[0](p, h, r, r_gate, residual, 0.7)
        np.testing.assert_allclose(s_nb, s_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ratio_nb, ratio_ref, rtol=1e-12)
        # the masked Joseph update, in place
        p_ref, p_nb = p.copy(), p.copy()
        dx_ref = ref[1](p_ref, h, s_ref, r, residual, mask)
        dx_nb = compiled[1](p_nb, h, s_ref, r, residual, mask)
        np.testing.assert_allclose(p_nb, p_ref, rtol=1e-11, atol=1e-11)
        np.testing.assert_allclose(dx_nb, dx_ref, rtol=1e-11, atol=1e-14)
        assert np.array_equal(p_nb, p_nb.T) and np.all(dx_nb[mask == 0] == 0.0)
        # the attitude reset
        phi = tuple(rng.normal(size=3) * 0.01)
        p_ref, p_nb = p.copy(), p.copy()
        ref[2](p_ref, 6, *phi)
        compiled[2](p_nb, 6, *phi)
        np.testing.assert_allclose(p_nb, p_ref, rtol=1e-13, atol=1e-13)


def test_joseph_reference_is_the_textbook_joseph_form() -> None:
    # An independent check of the multiplied-out form: (I - KH) P (I - KH)^T + K R K^T with K masked.
    rng = np.random.default_rng(7)
    p, h, r, _, residual, mask = _problem(rng, 3)
    s = h @ p @ h.T + np.diag(r)
    k = p @ h.T @ np.linalg.inv(s) * mask[:, None]
    i_kh = np.eye(N) - k @ h
    expected = i_kh @ p @ i_kh.T + k @ np.diag(r) @ k.T
    dx = kernels.NUMPY.joseph(p, h, s, r, residual, mask)
    np.testing.assert_allclose(p, expected, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(dx, k @ residual, rtol=1e-10, atol=1e-14)


def test_bad_backend_name_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="kernels 'fortran': expected numba or numpy"):
        Estimator(kernels="fortran")


def test_the_backend_is_the_constructor_argument_not_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    # GIVEN the variable that once chose the backend
    monkeypatch.setenv("MAV_AHRS_KERNELS", "numba")
    # WHEN an estimator is made without a choice, and one with "numpy"
    # THEN both run the numpy reference
    assert Estimator()._kernels is kernels.NUMPY
    assert Estimator(kernels="numpy")._kernels is kernels.NUMPY
    assert Estimator(kernels=kernels.NUMPY)._kernels is kernels.NUMPY
    if kernels.compiled() is not None:
        assert Estimator(kernels="numba")._kernels.name == "numba"


def _scores(backend: str) -> dict[str, object]:
    from mav_ahrs.pipeline.batch import run_batch
    from mav_ahrs.replay.sitl_eval import SCENARIO_PARAMS, gnss_samples, params_for_site
    from sitl import simulate
    from sitl.mavlink_out import heartbeat_type

    run = simulate("maneuver", seed=1)
    params = params_for_site(run, **SCENARIO_PARAMS.get("maneuver", {}))
    est = Estimator(params, kernels=backend)
    est.set_vehicle_type(heartbeat_type(run))
    r = run_batch(
        params, run.imu.t_s, run.imu.gyro_rad_s, run.imu.accel_m_s2, run.mag.t_s, run.mag.field_gauss,
        run.baro.t_s, run.baro.pressure_pa, estimator=est, gnss=gnss_samples(run),
    )  # fmt: skip
    return {"q_end": list(r.quat_wxyz[-1]), "alt_end": float(r.altitude_amsl_m[-1])}


def test_the_estimator_scores_the_same_on_both_backends() -> None:
    if kernels.compiled() is None:
        pytest.skip("numba is not installed (pip install mav-ahrs[fast])")
    a, b = _scores("numpy"), _scores("numba")
    # Round-off only (summation order): the same attitude and height at the end.
    np.testing.assert_allclose(b["q_end"], a["q_end"], atol=1e-9)
    assert b["alt_end"] == pytest.approx(a["alt_end"], abs=1e-6)


def test_the_default_backend_is_numpy_and_numba_is_not_even_imported() -> None:
    # The live service's memory budget: numba (LLVM) would add ~160 MB to every process.
    code = (
        "import sys; from mav_ahrs import Estimator; "
        "print(Estimator()._kernels.name, 'numba' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert out.stdout.split() == ["numpy", "False"], out.stderr


REAL_ULG = ROOT.parent / "shared" / "data" / "real" / "px4_auav_x21_sample.ulg"


@pytest.mark.skipif(not REAL_ULG.exists(), reason="../shared/data/real not beside the checkout")
def test_replay_fast_on_a_short_log_keeps_numpy_and_never_imports_numba() -> None:
    # GIVEN a real 4 MB log (~16 k IMU samples), replayed as `mav-ahrs replay --fast` asks (auto)
    code = (
        "import sys; from pathlib import Path; from mav_ahrs.replay.engine import ReplayOptions, replay_log; "
        "from mav_ahrs.core import kernels; "
        f"r = replay_log(Path({str(REAL_ULG)!r}), ReplayOptions(kernels='auto', background=False)); "
        "print([n for n in r.notes if n.startswith('kernels:')], kernels.load(), 'numba' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    # THEN the numpy kernels ran, the note says why, and numba (0.5 s, 120 MB) was never loaded
    line = out.stdout.strip().splitlines()[-1]
    assert "too few for the compiled kernels" in line, out.stdout + out.stderr
    assert line.endswith("numpy False"), line


def test_auto_picks_numba_on_a_long_log_and_the_estimate_extrapolates_the_survey() -> None:
    from mav_ahrs.replay.log_survey import FAST_MIN_IMU_SAMPLES, Survey, auto_kernels, estimated_imu_samples

    sv = Survey()
    sv.imu_times["IMU[0]"] = [0.005 * k for k in range(12_000)]  # the survey's minute at 200 Hz
    sv.bytes_read = 1_000_000
    assert estimated_imu_samples(sv, 30_000_000) == 360_000
    assert estimated_imu_samples(sv, 500_000) == 12_000  # a survey never reads more than the file
    before = kernels.load()
    try:
        note = auto_kernels(sv, 30_000_000)
        if kernels.numba_installed():
            assert note.startswith("kernels: numba") and kernels.load() == "numba"
        else:
            assert "not installed" in note and kernels.load() == "numpy"
        assert FAST_MIN_IMU_SAMPLES <= 360_000
        assert auto_kernels(sv, 1_000_000).startswith("kernels: numpy") and kernels.load() == "numpy"
    finally:
        kernels.select(before)
