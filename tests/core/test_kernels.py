"""The compiled filter kernels against their numpy reference, and the estimator under both backends."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mav_ahrs.core import kernels

ROOT = Path(__file__).resolve().parents[2]


def _problem(rng: np.random.Generator, m: int) -> tuple[np.ndarray, ...]:
    a = rng.normal(size=(18, 18))
    p = a @ a.T + 0.1 * np.eye(18)
    h = np.zeros((m, 18))
    cols = rng.choice(18, size=6, replace=False)  # sparse, as the aids' Jacobians are
    h[:, cols] = rng.normal(size=(m, 6))
    r = rng.uniform(0.01, 1.0, size=m)
    r_gate = r * rng.uniform(0.1, 1.0, size=m)
    residual = rng.normal(size=m)
    mask = (rng.random(18) > 0.3).astype(float)
    return p, h, r, r_gate, residual, mask


@pytest.mark.parametrize("m", [1, 2, 3])
def test_compiled_kernels_equal_the_numpy_reference(m: int) -> None:
    compiled = kernels.compiled()
    if compiled is None:
        pytest.skip("numba is not installed (pip install mav-ahrs[fast])")
    ref = kernels.reference()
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
    i_kh = np.eye(18) - k @ h
    expected = i_kh @ p @ i_kh.T + k @ np.diag(r) @ k.T
    dx = kernels.joseph(p, h, s, r, residual, mask)  # whichever backend this process uses
    np.testing.assert_allclose(p, expected, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(dx, k @ residual, rtol=1e-10, atol=1e-14)


def test_bad_backend_name_is_a_clear_error() -> None:
    out = subprocess.run(
        [sys.executable, "-c", "from mav_ahrs.core import kernels; kernels.load()"],
        env={**os.environ, "MAV_AHRS_KERNELS": "fortran"},
        capture_output=True, text=True, cwd=ROOT,
    )  # fmt: skip
    assert out.returncode != 0 and "MAV_AHRS_KERNELS='fortran': expected numba or numpy" in out.stderr


_RUN = """
import json, sys
from mav_ahrs.core import kernels
from mav_ahrs.replay.sitl_eval import evaluate
m, _, result = evaluate("maneuver", seed=1)
print(json.dumps({"backend": kernels.load(), "rp": m.roll_pitch_rmse_deg, "hdg": m.heading_rmse_deg,
                  "alt": m.altitude_rmse_m, "q_end": list(result.quat_wxyz[-1])}))
"""


def test_the_estimator_scores_the_same_on_both_backends() -> None:
    if kernels.compiled() is None:
        pytest.skip("numba is not installed (pip install mav-ahrs[fast])")
    runs = {}
    for backend in ("numpy", "numba"):
        out = subprocess.run(
            [sys.executable, "-c", _RUN], env={**os.environ, "MAV_AHRS_KERNELS": backend},
            capture_output=True, text=True, cwd=ROOT, check=True,
        )  # fmt: skip
        runs[backend] = json.loads(out.stdout.strip().splitlines()[-1])
        assert runs[backend]["backend"] == backend
    a, b = runs["numpy"], runs["numba"]
    print(f"\nnumpy: {a}\nnumba: {b}")
    # Round-off only (summation order): the same figures, the same attitude at the end.
    for key in ("rp", "hdg", "alt"):
        assert b[key] == pytest.approx(a[key], rel=1e-6)
    np.testing.assert_allclose(b["q_end"], a["q_end"], atol=1e-9)


def test_the_default_backend_is_numpy_and_numba_is_not_even_imported() -> None:
    # The live service's memory budget: numba (LLVM) would add ~160 MB to every process.
    code = (
        "import sys; from mav_ahrs import Estimator; from mav_ahrs.core import kernels; "
        "Estimator(); print(kernels.load(), 'numba' in sys.modules)"
    )
    env = {k: v for k, v in os.environ.items() if k != "MAV_AHRS_KERNELS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT)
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
    env = {k: v for k, v in os.environ.items() if k != "MAV_AHRS_KERNELS"}
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, cwd=ROOT)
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
        assert 360_000 >= FAST_MIN_IMU_SAMPLES
        assert auto_kernels(sv, 1_000_000).startswith("kernels: numpy") and kernels.load() == "numpy"
    finally:
        kernels.select(before)
