"""The galvo least-squares fit (paper eqs. 3-6), its refusals, its file, and the staleness check."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.oct.calibration import (
    CalibrationError,
    FitLimits,
    GalvoCalibration,
    assess,
    calibrate,
    fit_affine,
    load_and_assess,
    residuals_px,
    voltage_grid,
)

R_TRUE = np.array([[48.0, -9.0], [7.0, 51.0]])  # px / V, a slight rotation and anisotropy
T_TRUE = np.array([318.0, 243.0])


def _points(V: np.ndarray, noise_px: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return V @ R_TRUE.T + T_TRUE + rng.normal(0.0, noise_px, size=V.shape)


def test_fit_recovers_known_R_T_with_noise():
    V = voltage_grid(np.array([-3.0, -3.0]), np.array([3.0, 3.0]), n=7)
    X = _points(V, noise_px=0.4)
    R, T = fit_affine(V, X)
    assert np.allclose(R, R_TRUE, rtol=0, atol=0.15)
    assert np.allclose(T, T_TRUE, rtol=0, atol=0.3)
    # The closed form is the least-squares solution: same as a generic solver on [V 1].
    A = np.hstack([V, np.ones((len(V), 1))])
    sol, *_ = np.linalg.lstsq(A, X, rcond=None)
    assert np.allclose(R, sol[:2].T, atol=1e-9) and np.allclose(T, sol[2], atol=1e-9)
    cal = calibrate(V, X, "rig0", 1000.0)
    assert 0.2 < cal.rms_px < 0.8 and cal.residuals_px.shape == (49,)
    assert np.allclose(cal.residuals_px, residuals_px(R, T, V, X))


def test_exact_data_has_zero_residuals_and_inverts():
    V = voltage_grid(np.array([-2.0, -1.0]), np.array([2.0, 1.0]), n=4)
    cal = calibrate(V, _points(V, 0.0), "rig0", 0.0)
    assert cal.max_px < 1e-9
    x = np.array([100.0, 400.0])
    assert np.allclose(cal.pixel_for(cal.voltage_for(x)), x)
    assert np.allclose(cal.R @ cal.delta_voltage_for(np.array([3.0, -4.0])), [3.0, -4.0])


def test_near_singular_R_is_refused_with_what_to_check():
    V = voltage_grid(np.array([-3.0, -3.0]), np.array([3.0, 3.0]), n=5)
    rng = np.random.default_rng(1)
    # The second galvo does not move the spot: X depends on V1 only.
    X = np.outer(V[:, 0], [50.0, 20.0]) + T_TRUE + rng.normal(0, 0.05, V.shape)
    with pytest.raises(CalibrationError, match="near singular") as exc:
        calibrate(V, X, "rig0", 0.0)
    assert "galvo" in str(exc.value) and "condition number" in str(exc.value)


def test_degenerate_voltage_grid_is_refused():
    V = np.column_stack([np.linspace(-2, 2, 9), np.linspace(-1, 1, 9)])  # all on one line
    with pytest.raises(CalibrationError, match="degenerate"):
        calibrate(V, _points(V, 0.1), "rig0", 0.0)
    with pytest.raises(CalibrationError, match="singular"):
        fit_affine(V, _points(V, 0.1))


def test_outlier_is_refused_and_named():
    V = voltage_grid(np.array([-3.0, -3.0]), np.array([3.0, 3.0]), n=5)
    X = _points(V, 0.2)
    X[7] += [25.0, -10.0]  # the detector found a reflection instead of the spot
    with pytest.raises(CalibrationError, match="residuals too large") as exc:
        calibrate(V, X, "rig0", 0.0)
    msg = str(exc.value)
    assert "point 7" in msg and "spot detection" in msg
    # The same data without the outlier passes.
    keep = np.arange(len(V)) != 7
    assert calibrate(V[keep], X[keep], "rig0", 0.0).max_px < 1.0


def test_rms_threshold_is_configurable():
    V = voltage_grid(np.array([-3.0, -3.0]), np.array([3.0, 3.0]), n=6)
    X = _points(V, 1.0, seed=3)
    with pytest.raises(CalibrationError, match="rms"):
        calibrate(V, X, "rig0", 0.0, FitLimits(max_rms_px=0.5, max_point_px=50.0))
    assert calibrate(V, X, "rig0", 0.0, FitLimits(max_rms_px=2.0, max_point_px=50.0)).rms_px > 0.5


def test_too_few_points_is_refused():
    V = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(CalibrationError, match="only 3"):
        calibrate(V, _points(V, 0.0), "rig0", 0.0)


def test_save_load_roundtrip_and_assess(tmp_path):
    V = voltage_grid(np.array([-3.0, -3.0]), np.array([3.0, 3.0]), n=5)
    cal = calibrate(V, _points(V, 0.3), "rig7", 5000.0)
    path = cal.save(tmp_path / "cal" / "galvo_rig7.json")
    data = json.loads(path.read_text())
    assert data["rig_id"] == "rig7" and data["n_points"] == 25 and len(data["points"]) == 25
    assert data["rms_residual_px"] == pytest.approx(cal.rms_px)
    back = GalvoCalibration.load(path)
    assert (
        np.allclose(back.R, cal.R) and np.allclose(back.T, cal.T) and np.allclose(back.residuals_px, cal.residuals_px)
    )

    assert load_and_assess(path, "rig7", 5000.0 + 60.0, max_age_s=3600.0).status == "ok"
    old = load_and_assess(path, "rig7", 5000.0 + 7200.0, max_age_s=3600.0)
    assert old.status == "stale" and "old" in old.message and not old.usable
    other = load_and_assess(path, "rig8", 5000.0, max_age_s=3600.0)
    assert other.status == "stale" and "rig8" in other.message
    missing = load_and_assess(tmp_path / "nope.json", "rig7", 5000.0, 3600.0)
    assert missing.status == "missing" and "eyesurg calibrate galvo" in missing.message
    (tmp_path / "bad.json").write_text("{not json")
    assert load_and_assess(tmp_path / "bad.json", "rig7", 5000.0, 3600.0).status == "invalid"
    (tmp_path / "other.json").write_text(json.dumps({"format": "something else"}))
    assert load_and_assess(tmp_path / "other.json", "rig7", 5000.0, 3600.0).status == "invalid"
    assert assess(None, "rig7", 0.0, 1.0).status == "missing"
