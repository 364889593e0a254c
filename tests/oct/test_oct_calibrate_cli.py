"""`eyesurg calibrate galvo` end to end on the twin: sweep, fit, report, save; and a refused fit."""

from __future__ import annotations

import json

import numpy as np

from eyesurg.cli import main as eyesurg
from shared.twin.rig import Rig


def test_calibrate_galvo_on_the_twin(tmp_path, capsys):
    out = tmp_path / "galvo_rig0.json"
    assert eyesurg(["calibrate", "galvo", "--out", str(out), "--grid", "4"]) == 0
    text = capsys.readouterr().out
    assert "per-point residuals" in text and f"saved {out}" in text
    data = json.loads(out.read_text())
    assert data["rig_id"] == "rig0" and data["n_points"] == 16 and data["created_unix"] > 0
    R_true, T_true = Rig(eye="eye1").galvo_RT()  # evaluation only: the twin's true mapping
    assert np.allclose(data["R"], R_true, atol=1.0) and np.allclose(data["T"], T_true, atol=1.5)
    assert data["rms_residual_px"] < 1.0 and all("residual_px" in p for p in data["points"])


def test_calibrate_galvo_refuses_and_says_what_to_check(tmp_path, capsys):
    out = tmp_path / "galvo.json"
    rc = eyesurg(["calibrate", "galvo", "--out", str(out), "--grid", "3", "--max-rms", "0.01"])
    err = capsys.readouterr().err
    assert rc == 1 and "calibration refused" in err and "Check the spot detection" in err
    assert not out.exists()
    assert eyesurg(["calibrate", "galvo", "--v-max", "9", "9", "--out", str(out)]) == 2  # beyond the galvo limits
    assert eyesurg(["calibrate", "nothing"]) != 0
